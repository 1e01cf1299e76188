"""The reflex controller's math: pure numpy, no bus, no clock of its own.

Exactly the method of the paper (docs/design.md, "The method"):

* e_i = a_clip_i · a_detic_i (mode ``all``), a_clip_i (``clip``), a_detic_i (``detic``);
* the ``n_extract`` largest e_i, ties to the lower index, leaving out the
  sectors at the minimum of e (no evidence: extracting one pulls the heading
  toward an arbitrary direction); weights w_j = n_extract + 1 − j over those
  taken; b = Σ w_j b_ij / Σ w_j; θ = atan2(b_y, b_x) ∈ (−π, π]; every e_i
  equal → no preferred direction;
* differential drive: v = speed if |θ| < turn_threshold else 0, ω = k_turn·θ;
  omnidirectional: (v_x, v_y) = speed·(cos θ, sin θ), ω = 0;
* obstacles: if the corridor the robot would sweep in its direction of travel
  (half-width + margin) holds a laser return closer than the stop distance,
  the linear part is zeroed; rotation stays allowed. The stop distance is
  this project's (:func:`stop_distance`: from the speed, the deceleration and
  the loop's latency), or the paper's constant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.messages import Scan
from common.sectors import wrap_angle

FUSION_MODES = ("all", "clip", "detic")
DRIVES = ("diff", "omni")
#: e_i within this of the minimum count as the minimum (no evidence).
MIN_TIE = 1e-9


def fuse(a_clip: np.ndarray | None, a_detic: np.ndarray | None, mode: str) -> np.ndarray:
    """e_i for ``mode``; raises ValueError when a needed modality is missing or sizes differ."""
    if mode == "all":
        if a_clip is None or a_detic is None:
            raise ValueError("mode all needs both modalities")
        a_clip, a_detic = np.asarray(a_clip, float), np.asarray(a_detic, float)
        if a_clip.shape != a_detic.shape:
            raise ValueError(f"sector counts differ: clip {a_clip.shape}, detic {a_detic.shape}")
        return a_clip * a_detic
    if mode == "clip":
        if a_clip is None:
            raise ValueError("mode clip needs CLIP scores")
        return np.asarray(a_clip, float)
    if mode == "detic":
        if a_detic is None:
            raise ValueError("mode detic needs Detic scores")
        return np.asarray(a_detic, float)
    raise ValueError(f"unknown fusion mode {mode!r}; expected one of {FUSION_MODES}")


@dataclass(frozen=True)
class Heading:
    """The fused direction: θ, the weighted vector b, and the sectors it came from.

    ``sectors`` is empty when every e_i ties: there is no preferred direction.
    """

    theta_rad: float
    b: tuple[float, float]
    sectors: tuple[int, ...]

    @property
    def defined(self) -> bool:
        """False when no sector stands out, or the weighted vectors cancel out."""
        return bool(self.sectors) and math.hypot(*self.b) > 1e-9


def extract(e: np.ndarray, n_extract: int) -> np.ndarray:
    """Indices of the ``n_extract`` largest e_i, ties to the lower index, none at the minimum of e.

    Sectors at the minimum (within :data:`MIN_TIE`) carry no evidence and are
    never taken, so fewer than ``n_extract`` may come back; when every e_i
    ties, none does.
    """
    e = np.asarray(e, dtype=np.float64)
    above = np.flatnonzero(e > e.min() + MIN_TIE)
    order = above[np.argsort(-e[above], kind="stable")]  # stable: equal e keep index order
    return order[: max(1, n_extract)]


def top_heading(e: np.ndarray, sector_yaw_rad: np.ndarray, n_extract: int) -> Heading:
    """Weighted mean direction of the best sectors (see :func:`extract`)."""
    e = np.asarray(e, dtype=np.float64)
    yaw = np.asarray(sector_yaw_rad, dtype=np.float64)
    if e.ndim != 1 or e.shape != yaw.shape or e.size == 0:
        raise ValueError(f"e {e.shape} and sector yaws {yaw.shape} must be the same non-empty 1-D shape")
    if not np.isfinite(e).all():
        raise ValueError("non-finite e_i")
    order = extract(e, n_extract)
    if order.size == 0:
        return Heading(0.0, (0.0, 0.0), ())
    weights = (max(1, n_extract) + 1 - np.arange(1, order.size + 1)).astype(np.float64)
    vectors = np.stack([np.cos(yaw[order]), np.sin(yaw[order])], axis=1)
    b = (weights[:, None] * vectors).sum(axis=0) / weights.sum()
    theta = float(wrap_angle(math.atan2(b[1], b[0])))
    return Heading(theta, (float(b[0]), float(b[1])), tuple(int(i) for i in order))


def stop_distance(speed_mps: float, decel_mps2: float, latency_s: float, margin_m: float) -> float:
    """How far ahead the corridor must be free, from the base centre, to stop in time at ``speed_mps`` (m).

    The braking distance at ``decel_mps2`` (v²/2a), plus what is travelled
    during the loop's latency from capture to command (v·latency), plus
    ``margin_m`` (the robot's front and a clearance: the distance kept at
    standstill). Revised: the paper's gate is a constant, and a fixed 0.7 m
    collided in 4 of 6 runs at 1.0 m/s.
    """
    v = abs(speed_mps)
    return margin_m + v * v / (2.0 * decel_mps2) + v * latency_s


def safe_speed(distance_m: float, decel_mps2: float, latency_s: float, margin_m: float) -> float:
    """The highest speed whose :func:`stop_distance` fits in ``distance_m`` (0 when it is within the margin).

    The root of v²/(2a) + v·latency = distance − margin: approaching an
    obstacle, the robot slows so that it could always stop at the margin.
    """
    room = distance_m - margin_m
    if room <= 0.0:
        return 0.0
    return decel_mps2 * (-latency_s + math.sqrt(latency_s * latency_s + 2.0 * room / decel_mps2))


def diff_drive(theta_rad: float, linear_speed_mps: float, turn_threshold_rad: float, k_turn: float) -> tuple[float, float]:
    """(v, ω) of the paper's differential-drive rule."""
    v = linear_speed_mps if abs(theta_rad) < turn_threshold_rad else 0.0
    return v, k_turn * theta_rad


def omni_drive(theta_rad: float, linear_speed_mps: float) -> tuple[float, float]:
    """(v_x, v_y) translating along θ; the omnidirectional base does not turn."""
    return linear_speed_mps * math.cos(theta_rad), linear_speed_mps * math.sin(theta_rad)


@dataclass(frozen=True)
class Corridor:
    """The swept corridor check's outcome."""

    clear: bool
    #: Distance along the travel direction to the nearest return inside the corridor (inf if none).
    nearest_m: float
    #: Why it is not clear, for logs ("" when clear).
    why: str = ""


def scan_points(scan: Scan) -> np.ndarray:
    """Valid returns of ``scan`` as (x, y) points in the base frame, shape (M, 2)."""
    r = np.asarray(scan.ranges_m, dtype=np.float64)
    angles = scan.angle_min_rad + scan.angle_increment_rad * np.arange(r.size) + scan.sensor_yaw_rad
    valid = np.isfinite(r) & (r >= scan.range_min_m) & (r <= scan.range_max_m)
    r, angles = r[valid], angles[valid]
    return np.stack([scan.sensor_x_m + r * np.cos(angles), scan.sensor_y_m + r * np.sin(angles)], axis=1)


def scan_covers(scan: Scan, direction_rad: float) -> bool:
    """Whether the scan's field of view includes ``direction_rad`` as seen from the sensor."""
    n = len(scan.ranges_m)
    if n == 0:
        return False
    lo = scan.angle_min_rad + scan.sensor_yaw_rad
    span = scan.angle_increment_rad * (n - 1)
    start, stop = (lo, lo + span) if span >= 0 else (lo + span, lo)
    if stop - start >= 2 * math.pi - 1e-6:
        return True
    offset = (direction_rad - start) % (2 * math.pi)
    return offset <= stop - start


def corridor(scan: Scan | None, direction_rad: float, half_width_m: float, stop_distance_m: float) -> Corridor:
    """Is the straight corridor of ``half_width_m`` toward ``direction_rad`` free for ``stop_distance_m``?

    Distances are measured from the base origin. No scan, or a direction the
    scan does not see, counts as not clear: the robot never drives blind.
    """
    if scan is None:
        return Corridor(False, math.inf, "no fresh scan")
    if not scan_covers(scan, direction_rad):
        return Corridor(False, math.inf, "travel direction outside the scan's field of view")
    pts = scan_points(scan)
    d = np.array([math.cos(direction_rad), math.sin(direction_rad)])
    along = pts @ d
    lateral = np.abs(pts[:, 0] * d[1] - pts[:, 1] * d[0])
    inside = (along > 0.0) & (lateral <= half_width_m)
    nearest = float(along[inside].min()) if inside.any() else math.inf
    if nearest < stop_distance_m:
        return Corridor(False, nearest, f"obstacle {nearest:.2f} m ahead in the corridor")
    return Corridor(True, nearest)

