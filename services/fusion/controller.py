"""The reflex controller: latest scores, scan and instruction in, one Velocity out.

Stateful only for the optional smoothing; time comes in as ``now_ns`` so
tests drive it with a fake clock. The rules, in order:

1. e-stop engaged → zero, ``estop``;
2. no instruction or the empty one → zero, ``idle``;
3. scores are used only while fresh (younger than ``stale_after_ms`` by both
   the frame's stamp and the local receive time, and stamped within
   ``max_clock_skew_ms`` of their arrival: a skewed clock is reported, not
   trusted; scans likewise) and for the current
   instruction id; mode ``all`` with one modality fresh falls back to it
   (``mode`` says ``all:clip`` / ``all:detic``); none fresh → zero, ``stale``;
4. heading and command by the paper's rules (services.fusion.logic); no
   sector above the others (every e_i equal) → zero, ``track``, with a note
   saying there is no preferred direction;
5. a corridor not clear (or, with ``require_scan``, no fresh scan) → linear
   part zeroed, ``blocked``; rotation stays. With ``brake`` ``speed`` (the
   project's rule) the corridor is as long as the stop distance of the
   commanded speed (:func:`services.fusion.logic.stop_distance`), and an
   obstacle inside it first slows the robot to the speed that could still
   stop at ``stop_distance_m`` (:func:`~services.fusion.logic.safe_speed`),
   blocking it only below ``min_speed_mps``; ``fixed`` (the paper's gate):
   ``stop_distance_m``, nothing slows;
6. (``arrive``, the project's rule) blocked with the goal ahead (|θ| below
   the turn threshold) → zero, ``arrived``: the robot is at its goal. It
   rests until |θ| reaches the threshold (turning resumes), the instruction
   changes, or the corridor has stayed clear for ``arrive_release_s`` (what
   blocked it went away). The paper's ω = k·θ never rests: with N = 8 and
   the 2:1 weights θ = 0 cannot occur, and a robot blocked in front of its
   goal turned back and forth for good.

``--preset paper`` turns the project's rules off (``brake fixed``, no
``arrive``): the paper's law exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.bus import Received
from common.messages import Instruction, Scan, Scores, Velocity
from services.fusion.logic import (
    corridor,
    diff_drive,
    fuse,
    omni_drive,
    safe_speed,
    scan_covers,
    stop_distance,
    top_heading,
)


@dataclass(frozen=True)
class ControlParams:
    """The controller's knobs (the service's Settings carries them)."""

    fusion_mode: str = "all"
    drive: str = "diff"
    n_extract: int = 2
    turn_threshold_rad: float = 0.6
    k_turn: float = 0.5
    linear_speed_mps: float = 0.3
    stale_after_ms: float = 1000.0
    stop_distance_m: float = 0.7
    robot_half_width_m: float = 0.3
    margin_m: float = 0.05
    require_scan: bool = True
    scan_timeout_ms: float = 500.0
    ema_alpha: float = 0.0
    max_clock_skew_ms: float = 2000.0
    brake: str = "speed"
    brake_decel_mps2: float = 0.75
    loop_latency_ms: float = 300.0
    min_speed_mps: float = 0.05
    arrive: bool = True
    arrive_release_s: float = 1.0
    heading_smoothing: float = 0.5
    reach: bool = False
    reach_m: float = 1.5
    reach_escape: float = 0.25
    reach_commit_s: float = 3.0

    @property
    def stop_distance_m_now(self) -> float:
        """The corridor's length: from the commanded speed (``brake`` speed), or the constant (fixed)."""
        if self.brake == "fixed":
            return self.stop_distance_m
        return stop_distance(self.linear_speed_mps, self.brake_decel_mps2, self.loop_latency_ms / 1e3, self.stop_distance_m)


@dataclass(frozen=True)
class Decision:
    velocity: Velocity
    #: A human-readable account of anything unusual (fallback, block); "" when nominal.
    note: str = ""


class _Smoother:
    """Exponential moving average of a_i per modality (alpha = weight of the past)."""

    def __init__(self, alpha: float) -> None:
        self.alpha = alpha
        self._avg: np.ndarray | None = None
        self._key: tuple[int, int] | None = None  # (instruction id, N)
        self._last_seq: int | None = None

    def __call__(self, scores: Scores) -> np.ndarray:
        a = np.asarray(scores.normalized, dtype=np.float64)
        if self.alpha <= 0.0:
            return a
        key = (scores.instruction_id, a.size)
        if self._avg is None or key != self._key:
            self._avg, self._key, self._last_seq = a, key, scores.frame_seq
        elif scores.frame_seq != self._last_seq:  # average per new frame, not per tick
            self._avg = self.alpha * self._avg + (1.0 - self.alpha) * a
            self._last_seq = scores.frame_seq
        return self._avg


def _same_sectors(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Whether two scorers' sectors are the same (count first: 8 and 6 do not even compare element-wise)."""
    return len(a) == len(b) and bool(np.allclose(a, b, atol=1e-6))


@dataclass
class _Rest:
    """The robot at its goal (rule 6): for which instruction, and since when the corridor is clear (None: it is not)."""

    instruction_id: int
    clear_since_ns: int | None = None


@dataclass
class _Escape:
    """The reachability extension's way around (opt-in): for which instruction, since when, toward where."""

    instruction_id: int
    since_ns: int
    direction_rad: float


class _HeadingFilter:
    """The heading against dithering at the turn threshold (``heading_smoothing``, the project's rule).

    An exponential average of the heading's unit vector, turned by the
    rotation commanded since the last tick so that it follows the robot's
    own turning: two best sectors that trade places from one frame to the
    next (+0.71 and −0.65 rad, each just outside the 0.6 rad gate) average to
    a heading the robot can drive along, where the paper's θ turned it back
    and forth on the spot. Chosen by the evaluation over a hysteresis on the
    gate and a committed heading (docs/design.md). 0 turns it off.
    """

    def __init__(self, alpha: float) -> None:
        self.alpha = alpha
        self.reset(0)

    def reset(self, instruction_id: int) -> None:
        self.instruction_id = instruction_id
        self.u: tuple[float, float] | None = None
        self.last_ns: int | None = None
        self.last_wz = 0.0

    def turned(self, now_ns: int) -> float:
        """The rotation commanded since the last tick (rad)."""
        dt = (now_ns - self.last_ns) / 1e9 if self.last_ns is not None else 0.0
        return self.last_wz * max(0.0, min(dt, 1.0))

    def __call__(self, now_ns: int, theta: float) -> float:
        if self.alpha <= 0.0:
            return theta
        turned = self.turned(now_ns)
        x, y = math.cos(theta), math.sin(theta)
        if self.u is not None:
            c, s = math.cos(-turned), math.sin(-turned)
            ux, uy = c * self.u[0] - s * self.u[1], s * self.u[0] + c * self.u[1]
            x, y = self.alpha * ux + (1 - self.alpha) * x, self.alpha * uy + (1 - self.alpha) * y
        n = math.hypot(x, y)
        if n < 1e-9:  # opposite headings cancel out: take the new one
            x, y, n = math.cos(theta), math.sin(theta), 1.0
        self.u = (x / n, y / n)
        return math.atan2(self.u[1], self.u[0])

    def commanded(self, now_ns: int, wz: float) -> None:
        self.last_ns, self.last_wz = now_ns, wz


class ReflexController:
    def __init__(self, params: ControlParams) -> None:
        self.p = params
        #: Keys whose last message was stamped too far from its arrival: key -> skew (ns, + = ahead of us).
        self.skew_ns: dict[str, int] = {}
        self._smooth = {"clip": _Smoother(params.ema_alpha), "detic": _Smoother(params.ema_alpha)}
        self._rest: _Rest | None = None
        self._heading = _HeadingFilter(params.heading_smoothing)
        self._escape_to: _Escape | None = None

    def _fresh(self, got: Received, stamp_ns: int, now_ns: int, limit_ms: float) -> bool:
        """Younger than ``limit_ms`` by its stamp and by its arrival, and stamped by a clock that agrees with ours.

        A stamp further than ``max_clock_skew_ms`` from the moment the
        message arrived (10 s ahead, or behind) is a skewed or broken clock:
        the message is not fresh, and :attr:`skew_ns` says so per key.
        """
        skew_ns = stamp_ns - got.received_ns
        if abs(skew_ns) > self.p.max_clock_skew_ms * 1e6:
            self.skew_ns[got.key] = skew_ns
            return False
        age_ns = max(now_ns - stamp_ns, now_ns - got.received_ns)
        return age_ns < limit_ms * 1e6

    def _fresh_scores(self, got: Received[Scores] | None, now_ns: int, ins: Instruction) -> Scores | None:
        if got is None or got.msg.instruction_id != ins.id:
            return None
        return got.msg if self._fresh(got, got.msg.frame_stamp_ns, now_ns, self.p.stale_after_ms) else None

    def _fresh_scan(self, got: Received[Scan] | None, now_ns: int) -> Scan | None:
        if got is None:
            return None
        return got.msg if self._fresh(got, got.msg.stamp_ns, now_ns, self.p.scan_timeout_ms) else None

    def step(
        self,
        now_ns: int,
        instruction: Instruction | None,
        clip: Received[Scores] | None,
        detic: Received[Scores] | None,
        scan: Received[Scan] | None,
        estop_engaged: bool,
    ) -> Decision:
        def stop(reason: str, mode: str = "", note: str = "", frame_seq: int = 0) -> Decision:
            return Decision(Velocity(now_ns, 0.0, 0.0, 0.0, 0.0, mode, reason, frame_seq), note)

        if estop_engaged:
            return stop("estop", note="e-stop engaged")
        if instruction is None or instruction.is_stop:
            return stop("idle")
        mode = instruction.mode or self.p.fusion_mode
        fresh = {"clip": self._fresh_scores(clip, now_ns, instruction), "detic": self._fresh_scores(detic, now_ns, instruction)}
        used = [m for m in ("clip", "detic") if fresh[m] is not None and (mode == "all" or mode == m)]
        if not used:
            return stop("stale", mode, note=f"no fresh {'scores' if mode == 'all' else mode + ' scores'}")
        note = ""
        label = mode
        if mode == "all" and len(used) == 1:
            label = f"all:{used[0]}"
            missing = "detic" if used[0] == "clip" else "clip"
            note = f"{missing} stale, falling back to {used[0]}"
        if len(used) == 2 and not _same_sectors(fresh["clip"].sector_yaw_rad, fresh["detic"].sector_yaw_rad):
            return stop("stale", mode, note="clip and detic sectors differ (check n_split): not fusing")
        a = {m: self._smooth[m](fresh[m]) for m in used}
        effective = "all" if len(used) == 2 else used[0]
        e = fuse(a.get("clip"), a.get("detic"), effective)
        ref = fresh[used[0]]
        frame_seq = max(fresh[m].frame_seq for m in used)
        yaws = np.asarray(ref.sector_yaw_rad)
        heading = top_heading(e, yaws, self.p.n_extract)
        if not heading.sectors:
            return stop("track", label, note="no preferred direction: every sector scores the same", frame_seq=frame_seq)
        if not heading.defined:
            return stop("track", label, note="best directions cancel out: holding still", frame_seq=frame_seq)
        if self._heading.instruction_id != instruction.id:
            self._heading.reset(instruction.id)
        theta = self._heading(now_ns, heading.theta_rad)
        escaping = self._escaping(now_ns, instruction)
        if escaping is not None:  # the reachability extension: on the way around what blocked the heading
            theta, note = escaping, "escape: along a free direction, around what blocks the best one"
        stop_m = self.p.stop_distance_m_now
        half_width = self.p.robot_half_width_m + self.p.margin_m

        def gate(direction: float):  # the corridor toward ``direction``, or None when it need not be checked
            scan_msg = self._fresh_scan(scan, now_ns)
            if scan_msg is None and not self.p.require_scan:
                return None
            return corridor(scan_msg, direction, half_width, stop_m)

        if self.p.drive == "omni":
            vx, vy = omni_drive(theta, self.p.linear_speed_mps)
            wz, travel = 0.0, theta
        else:
            vx, wz = diff_drive(theta, self.p.linear_speed_mps, self.p.turn_threshold_rad, self.p.k_turn)
            vy, travel = 0.0, 0.0
            rest = self._resting(now_ns, instruction, theta, gate)
            if rest is not None and self.p.reach and self._escape(e, yaws, self._fresh_scan(scan, now_ns), theta) is not None:
                rest, self._rest = None, None  # a way on has opened beside the goal that was never reached
            if rest is not None:
                self._heading.commanded(now_ns, 0.0)
                return Decision(Velocity(now_ns, 0.0, 0.0, 0.0, theta, label, "arrived", frame_seq), rest)
        reason = "track"
        if vx != 0.0 or vy != 0.0:
            g = gate(travel)
            if g is not None and not g.clear and self.p.brake == "speed" and math.isfinite(g.nearest_m):
                # Braking from speed: slow so that the robot could stop before the margin; blocked once that is crawling.
                v = safe_speed(g.nearest_m, self.p.brake_decel_mps2, self.p.loop_latency_ms / 1e3, self.p.stop_distance_m)
                if v >= self.p.min_speed_mps:
                    scale = v / self.p.linear_speed_mps
                    vx, vy = vx * scale, vy * scale
                    g = None
            if g is not None and not g.clear:
                vx = vy = 0.0
                reason = "blocked"
                note = f"{note}; {g.why}" if note else g.why
                escape = self._escape(e, yaws, self._fresh_scan(scan, now_ns), theta) if self.p.reach and escaping is None else None
                if escaping is not None:  # still facing what blocks: keep turning toward the way around
                    wz = self.p.k_turn * theta
                    reason = "track"
                elif escape is not None:  # blocked, but a free direction with evidence: turn to it and follow it a while
                    self._escape_to = _Escape(instruction.id, now_ns, escape)
                    theta = escape
                    vx, wz = 0.0, self.p.k_turn * theta
                    reason, note = "track", f"escape: best direction blocked ({g.why}), turning to a free one"
                elif self.p.arrive and self.p.drive != "omni" and math.isfinite(g.nearest_m):
                    # blocked by an obstacle (not by a missing scan) with the goal ahead: at the goal (rule 6)
                    self._rest = _Rest(instruction.id)
                    self._heading.commanded(now_ns, 0.0)
                    return Decision(Velocity(now_ns, 0.0, 0.0, 0.0, theta, label, "arrived", frame_seq), f"arrived: {g.why}")
        self._heading.commanded(now_ns, wz)
        return Decision(Velocity(now_ns, vx, vy, wz, theta, label, reason, frame_seq), note)

    def _escaping(self, now_ns: int, instruction: Instruction) -> float | None:
        """The escape direction in the robot's frame while an escape lasts (``reach_commit_s``), else None.

        The direction is kept in the frame the robot had when it chose it, turned by the rotation commanded
        since: the only memory of the extension, and it lasts seconds.
        """
        esc = self._escape_to
        if esc is None:
            return None
        if esc.instruction_id != instruction.id or (now_ns - esc.since_ns) / 1e9 >= self.p.reach_commit_s:
            self._escape_to = None
            return None
        esc.direction_rad = math.remainder(esc.direction_rad - self._heading.turned(now_ns), math.tau)
        return esc.direction_rad

    def _escape(self, e: np.ndarray, yaws: np.ndarray, scan_msg: Scan | None, theta: float) -> float | None:
        """Where to turn when the heading is blocked (the reachability extension), or None: rest there.

        The best sector within 90° of the heading whose corridor is free for
        ``reach_m`` (a way on, not a nook beside the goal) and whose e is at
        least ``reach_escape`` of the best; at a goal the other directions
        are short or show little, so the robot rests.
        """
        if scan_msg is None or e.max() <= 0.0:
            return None
        half_width = self.p.robot_half_width_m + self.p.margin_m
        for i in np.argsort(-e, kind="stable"):
            if e[i] < self.p.reach_escape * e.max():
                return None
            yaw = float(yaws[i])
            if abs(math.remainder(yaw - theta, math.tau)) > math.pi / 2 or not scan_covers(scan_msg, yaw):
                continue
            if corridor(scan_msg, yaw, half_width, self.p.reach_m).clear:
                return yaw
        return None

    def _resting(self, now_ns: int, instruction: Instruction, theta: float, gate) -> str | None:  # type: ignore[no-untyped-def]
        """Whether the robot stays at rest (rule 6), and the note that says so; None when it is not (or no longer)."""
        rest = self._rest
        if rest is None:
            return None
        if rest.instruction_id != instruction.id or abs(theta) >= self.p.turn_threshold_rad:
            self._rest = None  # a new instruction, or the goal is no longer ahead: turning resumes
            return None
        g = gate(0.0)
        if g is None or g.clear or not math.isfinite(g.nearest_m):  # clear, or nothing seen to rest against
            rest.clear_since_ns = rest.clear_since_ns if rest.clear_since_ns is not None else now_ns
            if (now_ns - rest.clear_since_ns) / 1e9 >= self.p.arrive_release_s:
                self._rest = None  # what blocked it has gone
                return None
        else:
            rest.clear_since_ns = None
        return "arrived: at rest before the goal"
