"""Fusion: the 10 Hz reflex loop turning the latest scores into ``cmd/velocity``.

Reads:     ``scores/clip``, ``scores/detic``, ``sensors/scan`` (latest-only),
           ``cmd/instruction`` (current; its ``mode`` overrides ``--fusion-mode``),
           ``cmd/estop`` (latched).
Publishes: ``cmd/velocity`` (Velocity) every period, with ``reason`` one of
           track, blocked, stale, idle, estop and ``mode`` the modalities used.
Answers:   ``held/fusion/<id>/instruction``: the instruction it drives by
           (what ``reflexnav say`` confirms from); ``cmd/instruction`` and
           ``cmd/estop`` for late joiners.
Settings:  ``python -m services.fusion --help``; ``--preset paper`` gives the
           paper's numbers (n_extract 2, turn threshold 0.6 rad, k 0.5,
           10 Hz, 1.0 m/s).

The math is in services.fusion.logic, the rules in
services.fusion.controller; this module only wires them to the bus.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from dataclasses import dataclass

from common.bus import Bus, Traffic
from common.clock import ticks
from common.estop import LatchedEStop
from common.instruction import CurrentInstruction
from common.log import RateLimitedLog
from common.messages import Scan, Scores, Velocity
from common.service import instance_id
from common.settings import Settings as _Base
from common.settings import SettingsError, setting
from services.fusion.controller import ControlParams, Decision, ReflexController
from services.fusion.logic import DRIVES, FUSION_MODES

log = logging.getLogger("fusion")


@dataclass(frozen=True)
class Settings(_Base):
    PRESETS = {
        "paper": {
            "n_extract": 2,
            "turn_threshold_rad": 0.6,
            "k_turn": 0.5,
            "rate_hz": 10.0,
            "linear_speed_mps": 1.0,
            # the paper's law exactly: none of the project's rules (docs/design.md, "Where the method differs")
            "brake": "fixed",
            "stop_distance_m": 0.7,
            "arrive": False,
            "heading_smoothing": 0.0,
        }
    }

    preset: str = setting("", "named set of defaults: 'paper' for the paper's values", choices=("", "paper"))
    rate_hz: float = setting(10.0, "control loop rate (paper: 10)", min=0.1, max=1000.0)
    fusion_mode: str = setting("all", "modalities: all (CLIP x Detic), clip, detic; an instruction may override it", choices=FUSION_MODES)
    drive: str = setting("diff", "diff: differential drive, omni: omnidirectional", choices=DRIVES)
    n_extract: int = setting(2, "how many best sectors make the heading (paper: 2)", min=1, max=256)
    turn_threshold_rad: float = setting(0.6, "drive forward only when |heading| is below this (paper: 0.6)", min=0.0, max=3.1416)
    k_turn: float = setting(0.5, "angular gain: omega = k_turn * heading (paper: 0.5)", min=0.0, max=10.0)
    linear_speed_mps: float = setting(0.3, "forward speed when tracking (paper: 1.0)", min=0.0, max=5.0)
    stale_after_ms: float = setting(1000.0, "scores older than this are ignored", min=1.0, max=60000.0)
    stop_distance_m: float = setting(
        0.5, "the corridor kept free at standstill, from the base centre (brake speed adds the braking distance; "
        "brake fixed: the whole stop distance, paper 0.7)", min=0.0, max=20.0,
    )  # fmt: skip
    brake: str = setting(
        "speed", "stop distance: speed (v^2/(2 brake_decel) + v * loop_latency + stop_distance_m, v the commanded "
        "speed, slowing for what lies within it) or fixed (stop_distance_m; paper)", choices=("speed", "fixed"),
    )  # fmt: skip
    brake_decel_mps2: float = setting(0.75, "deceleration the stop distance assumes (Fetch: 0.75)", min=0.05, max=20.0)
    loop_latency_ms: float = setting(300.0, "capture to command latency the stop distance assumes", min=0.0, max=5000.0)
    min_speed_mps: float = setting(0.05, "brake speed: slowing for an obstacle below this speed is blocked", min=0.001, max=5.0)
    arrive: bool = setting(True, "rest (zero, reason arrived) when blocked with the goal ahead; paper: off (turns for good)")
    arrive_release_s: float = setting(1.0, "at rest, drive again once the corridor has stayed clear this long", min=0.0, max=60.0)
    heading_smoothing: float = setting(
        0.5, "against dithering at the turn threshold: weight of the past heading in an average that follows "
        "the robot's turning (0: off, the paper's)", min=0.0, max=0.99,
    )  # fmt: skip
    reach: bool = setting(False, "the reachability extension (opt-in, not the paper's): when the heading is blocked, "
                          "turn to a free direction with evidence and follow it for reach_commit_s")  # fmt: skip
    reach_m: float = setting(1.5, "reach: how far a direction must be free to be a way around", min=0.1, max=20.0)
    reach_escape: float = setting(
        0.25, "reach: a free direction (within 90 deg of the heading) is taken when its e is at least this share of "
        "the best", min=0.0, max=1.0,
    )  # fmt: skip
    reach_commit_s: float = setting(3.0, "reach: how long the way around is followed before the reflex decides again",
                                    min=0.0, max=30.0)  # fmt: skip
    robot_half_width_m: float = setting(0.3, "half the robot's width (Fetch: 0.3)", min=0.0, max=5.0)
    margin_m: float = setting(0.05, "extra clearance on each side of the corridor", min=0.0, max=5.0)
    require_scan: bool = setting(True, "no linear motion without a fresh scan (turn off only in simulation)")
    scan_timeout_ms: float = setting(500.0, "a scan older than this is not fresh", min=1.0, max=60000.0)
    ema_alpha: float = setting(0.0, "smoothing of a_i over frames: weight of the past, 0 = off", min=0.0, max=0.99)
    max_clock_skew_ms: float = setting(
        2000.0, "scores and scans stamped further than this from their arrival are not fresh (a skewed clock)",
        min=1.0, max=60000.0,
    )

    def check(self) -> None:
        if self.stop_distance_m and self.stop_distance_m < self.robot_half_width_m:
            raise SettingsError(
                f"stop_distance_m: {self.stop_distance_m} is inside the robot (robot_half_width_m {self.robot_half_width_m})"
            )

    def control(self) -> ControlParams:
        names = {f.name for f in dataclasses.fields(ControlParams)}
        return ControlParams(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})


class DecisionLog:
    """Logs each change of decision. The obstacle gate's flapping (blocked and back to track at an obstacle's
    edge, up to the control rate: 234 warnings in a 70 s demo) at most once per ``interval_s`` per kind, with
    the count of those left out; every other change (a fallback, staleness, the e-stop) at once."""

    def __init__(self, interval_s: float = 5.0) -> None:
        self._limited = RateLimitedLog(log, interval_s)
        self._last: tuple[str, str] | None = None

    def note(self, decision: Decision) -> None:
        v = decision.velocity
        if (decision.note, v.reason) == self._last:
            return
        was = self._last[1] if self._last is not None else ""
        self._last = (decision.note, v.reason)
        level = logging.INFO if v.reason in ("track", "idle") and not decision.note else logging.WARNING
        message = decision.note or v.reason
        fields = {"reason": v.reason, "mode": v.mode or "-"}
        if v.reason == "blocked" or (v.reason == "track" and not decision.note and was == "blocked"):
            self._limited.log(level, v.reason, message, **fields)
        else:
            log.log(level, message, extra={"fields": fields})


async def main(settings: Settings, bus: Bus) -> None:
    keys = bus.keys
    instruction = CurrentInstruction(bus)
    # What fusion drives by, confirmed under its own identity (`reflexnav say` counts only this answer).
    bus.serve_held(keys.held("fusion", instance_id(), "instruction"), instruction.sub)
    estop = LatchedEStop(bus)
    clip = bus.subscribe_latest(keys.scores_clip, Scores.decode)
    detic = bus.subscribe_latest(keys.scores_detic, Scores.decode)
    scan = bus.subscribe_latest(keys.sensors_scan, Scan.decode)
    pub = bus.publisher(keys.cmd_velocity, Traffic.CONTROL)
    controller = ReflexController(settings.control())
    log.info(
        "driving at most linear_speed_mps; the base bridge clamps to its own --max-linear-mps (default 0.5 m/s)",
        extra={"fields": {"linear_speed_mps": settings.linear_speed_mps, "drive": settings.drive,
                          "rate_hz": settings.rate_hz, "preset": settings.preset or "-"}},
    )
    skew_log = RateLimitedLog(log)
    changes = DecisionLog()
    try:
        async for _ in ticks(settings.rate_hz, bus.clock):
            decision = controller.step(
                bus.clock.time_ns(), instruction.current(), clip.latest(), detic.latest(), scan.latest(), estop.engaged
            )
            pub.put(decision.velocity)
            while controller.skew_ns:
                key, skew = controller.skew_ns.popitem()
                skew_log.warning(key, "clock skew: a message stamped far from its arrival is not used as fresh",
                                 key=key, skew_s=round(skew / 1e9, 2))  # fmt: skip
            changes.note(decision)
    finally:
        # Leaving the loop (shutdown, crash): tell the base to stop now rather than at its timeout.
        pub.put(Velocity(bus.clock.time_ns(), 0.0, 0.0, 0.0, reason="idle"))
        await asyncio.shield(bus.flush())
