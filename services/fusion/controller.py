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
   part zeroed, ``blocked``; rotation stays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.bus import Received
from common.messages import Instruction, Scan, Scores, Velocity
from services.fusion.logic import corridor, diff_drive, fuse, omni_drive, top_heading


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


class ReflexController:
    def __init__(self, params: ControlParams) -> None:
        self.p = params
        #: Keys whose last message was stamped too far from its arrival: key -> skew (ns, + = ahead of us).
        self.skew_ns: dict[str, int] = {}
        self._smooth = {"clip": _Smoother(params.ema_alpha), "detic": _Smoother(params.ema_alpha)}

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
        heading = top_heading(e, np.asarray(ref.sector_yaw_rad), self.p.n_extract)
        if not heading.sectors:
            return stop("track", label, note="no preferred direction: every sector scores the same", frame_seq=frame_seq)
        if not heading.defined:
            return stop("track", label, note="best directions cancel out: holding still", frame_seq=frame_seq)
        theta = heading.theta_rad
        if self.p.drive == "omni":
            vx, vy = omni_drive(theta, self.p.linear_speed_mps)
            wz, travel = 0.0, theta
        else:
            vx, wz = diff_drive(theta, self.p.linear_speed_mps, self.p.turn_threshold_rad, self.p.k_turn)
            vy, travel = 0.0, 0.0
        reason = "track"
        if vx != 0.0 or vy != 0.0:
            scan_msg = self._fresh_scan(scan, now_ns)
            if scan_msg is not None or self.p.require_scan:
                gate = corridor(scan_msg, travel, self.p.robot_half_width_m + self.p.margin_m, self.p.stop_distance_m)
                if not gate.clear:
                    vx = vy = 0.0
                    reason = "blocked"
                    note = f"{note}; {gate.why}" if note else gate.why
        return Decision(Velocity(now_ns, vx, vy, wz, theta, label, reason, frame_seq), note)
