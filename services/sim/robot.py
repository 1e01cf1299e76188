"""The simulated base: a round robot that follows a velocity command, and stops at what it touches.

Model (numbers in :class:`RobotLimits`, reasons in docs/sim.md):

* The command is a planar twist in the robot frame (``linear_x_mps``,
  ``linear_y_mps``, ``angular_z_radps``: :class:`Twist`, or anything with
  those fields such as ``common.messages.Velocity``). A differential base
  ignores ``linear_y_mps``; an omnidirectional one follows it too.
* Each axis is clamped to its speed limit and approaches the command at no
  more than its acceleration limit, speeding up and slowing down alike, the
  way the Fetch's base controller (robot_controllers' DiffDriveBaseController)
  limits it: 1.0 m/s, 0.75 m/s² linear; 3.0 rad/s² angular, and 1.5 rad/s, the
  base bridge's clamp, rather than the controller's 4.5 rad/s.
* :func:`step` integrates in substeps of at most 1/50 s. Inside a substep
  each axis's speed is piecewise linear in time (ramping, then holding), and
  the pose is integrated piece by piece with the twist's mean over the
  piece, as an exact arc (constant speeds give the exact circle; distance
  and heading are exact during ramps too).
* Collision: the footprint circle may not overlap a wall or the footprint of
  an object or support. A substep that would make it overlap is cut short
  where it first touches (bisection to 1e-6 of the substep), the robot is
  left there with zero speed, and the step returns the :class:`Obstacle`
  touched. A robot already overlapping (placed there) may still move away;
  any motion deeper in is refused the same way. Turning in place never
  collides (the footprint is round).

Pure: no clock; time advances by the ``dt_s`` the caller passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from common.sectors import wrap_angle
from services.base.safety import Command  # what step() reads from a command
from services.base.safety import Twist  # the command the robot receives, as the base sends it
from services.fusion.logic import DRIVES
from services.sim.scene import Obstacle, Scene

__all__ = ["PHYSICS_HZ", "RobotLimits", "RobotState", "Twist", "step"]

PHYSICS_HZ = 50.0


@dataclass(frozen=True)
class RobotLimits:
    """Speed and acceleration limits per axis (the linear ones apply to x and, omnidirectional, to y)."""

    max_linear_mps: float = 1.0
    max_angular_radps: float = 1.5
    max_linear_accel_mps2: float = 0.75
    max_angular_accel_radps2: float = 3.0

    def __post_init__(self) -> None:
        for name in ("max_linear_mps", "max_angular_radps", "max_linear_accel_mps2", "max_angular_accel_radps2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}: must be finite and positive, got {value}")


@dataclass(frozen=True)
class RobotState:
    """Pose in the world frame and speeds in the robot frame."""

    x_m: float
    y_m: float
    yaw_rad: float
    #: Forward speed (m/s).
    v_mps: float = 0.0
    #: Turn rate (rad/s, counter-clockwise).
    w_radps: float = 0.0
    #: Sideways speed (m/s, to the left; omnidirectional only).
    vy_mps: float = 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x_m, self.y_m, self.yaw_rad)


def _ramp(v0: float, target: float, accel: float, t: float) -> float:
    """Speed after ``t`` s moving from ``v0`` toward ``target`` at ``accel``."""
    dv = target - v0
    return target if abs(dv) <= accel * t else v0 + math.copysign(accel * t, dv)


def _arc(x: float, y: float, yaw: float, vx: float, vy: float, w: float, dt: float) -> tuple[float, float, float]:
    """Pose after ``dt`` s at a constant body twist (vx, vy, w): the exact arc."""
    dth = w * dt
    if abs(dth) < 1e-7:  # series of sin(wt)/w and (1 − cos wt)/w
        s, c = dt * (1.0 - dth * dth / 6.0), 0.5 * dth * dt
    else:
        s, c = math.sin(dth) / w, (1.0 - math.cos(dth)) / w
    bx, by = vx * s - vy * c, vx * c + vy * s
    cy, sy = math.cos(yaw), math.sin(yaw)
    return x + cy * bx - sy * by, y + sy * bx + cy * by, yaw + dth


def _advance(state: RobotState, target: tuple[float, float, float], t: float, limits: RobotLimits) -> RobotState:
    """State after ``t`` s of following ``target`` (vx, vy, w), with each axis ramping at its limit."""
    cur = (state.v_mps, state.vy_mps, state.w_radps)
    acc = (limits.max_linear_accel_mps2, limits.max_linear_accel_mps2, limits.max_angular_accel_radps2)
    breaks = sorted({min(abs(g - c) / a, t) for c, g, a in zip(cur, target, acc)} | {t})
    x, y, yaw = state.x_m, state.y_m, state.yaw_rad
    t_prev, v_prev = 0.0, cur
    for tb in breaks:
        if tb <= t_prev:
            continue
        v_b = tuple(_ramp(c, g, a, tb) for c, g, a in zip(cur, target, acc))
        mean = [(p + q) / 2 for p, q in zip(v_prev, v_b)]  # exact for a speed linear over the piece
        x, y, yaw = _arc(x, y, yaw, mean[0], mean[1], mean[2], tb - t_prev)
        t_prev, v_prev = tb, v_b
    return RobotState(x, y, yaw, v_prev[0], v_prev[2], v_prev[1])


def _target(cmd: Command, drive: str, limits: RobotLimits) -> tuple[float, float, float]:
    vx, vy, w = float(cmd.linear_x_mps), float(cmd.linear_y_mps), float(cmd.angular_z_radps)
    if not all(math.isfinite(v) for v in (vx, vy, w)):
        raise ValueError(f"non-finite command ({vx}, {vy}, {w})")
    lim, ang = limits.max_linear_mps, limits.max_angular_radps
    vx, w = max(-lim, min(lim, vx)), max(-ang, min(ang, w))
    vy = max(-lim, min(lim, vy)) if drive == "omni" else 0.0
    return vx, vy, w


def step(
    state: RobotState,
    cmd: Command,
    dt_s: float,
    scene: Scene,
    *,
    drive: str = "diff",
    limits: RobotLimits = RobotLimits(),
    radius_m: float | None = None,
    physics_hz: float = PHYSICS_HZ,
) -> tuple[RobotState, Obstacle | None]:
    """Follow ``cmd`` for ``dt_s`` seconds; returns the new state and what was touched (None if nothing).

    ``radius_m`` defaults to the scene's robot radius. On a collision the
    step ends at the contact, with zero speed, even if ``dt_s`` had more
    substeps left.
    """
    if drive not in DRIVES:
        raise ValueError(f"drive {drive!r}: expected one of {DRIVES}")
    if not (math.isfinite(dt_s) and dt_s >= 0.0):
        raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
    radius = scene.robot.radius if radius_m is None else radius_m
    target = _target(cmd, drive, limits)
    n = max(1, math.ceil(dt_s * physics_hz - 1e-9))
    h = dt_s / n
    for _ in range(n):
        state, touched = _substep(state, target, h, scene, radius, limits)
        if touched is not None:
            return state, touched
    return replace(state, yaw_rad=float(wrap_angle(state.yaw_rad))), None


def _substep(state, target, h, scene, radius, limits) -> tuple[RobotState, Obstacle | None]:
    new = _advance(state, target, h, limits)
    gap_new, _ = scene.clearance(new.x_m, new.y_m)
    if gap_new >= radius:
        return new, None
    gap_now, _ = scene.clearance(state.x_m, state.y_m)
    if gap_new >= gap_now:  # already overlapping, moving out (or along): allowed
        return new, None
    # Cut the substep where the circle first touches: the largest free time, by bisection.
    floor_gap = min(radius, gap_now)

    def free(t: float) -> bool:
        s = _advance(state, target, t, limits)
        return scene.clearance(s.x_m, s.y_m)[0] >= floor_gap

    lo, hi = 0.0, h
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        if free(mid):
            lo = mid
        else:
            hi = mid
    stopped = _advance(state, target, lo, limits)
    _, what = scene.clearance(*_advance(state, target, hi, limits).pose[:2])
    return RobotState(stopped.x_m, stopped.y_m, float(wrap_angle(stopped.yaw_rad))), what
