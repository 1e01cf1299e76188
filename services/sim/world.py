"""One simulated run: a scene, the robot in it, and its sensors, on the caller's clock.

:class:`World` holds the robot's state and advances only when told
(:meth:`World.step` with a ``dt_s``): the fast evaluation drives it on a
simulated clock, the real-time service on the wall clock, and both see the
same physics. It offers the camera band and its ground truth
(:meth:`World.band`), the laser (:meth:`World.scan`), odometry
(:meth:`World.odom`) and the figures an evaluation reports: distance to a
target, path length, time, and whether (and on what) the robot collided.

Randomness (the start perturbation and the laser noise) comes from one
:class:`numpy.random.Generator` seeded with ``seed``, so a run is repeatable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from common.sectors import wrap_angle
from services.base.safety import Command
from services.fusion.logic import DRIVES
from services.sim import lidar, render
from services.sim.robot import PHYSICS_HZ, RobotLimits, RobotState
from services.sim.robot import step as robot_step
from services.sim.scene import Obstacle, Scene

#: Draws of a perturbed start before giving up (each one that overlaps something is drawn again).
MAX_START_DRAWS = 100


@dataclass(frozen=True)
class Odometry:
    """Pose in the odometry frame (the start pose is its origin, as on a robot just switched on) and body twist."""

    x_m: float
    y_m: float
    yaw_rad: float
    linear_x_mps: float
    linear_y_mps: float
    angular_z_radps: float


class World:
    """A scene with one robot in it (see the module docstring)."""

    def __init__(
        self,
        scene: Scene,
        seed: int = 0,
        drive: str = "diff",
        start_perturbation: Sequence[float] | None = None,
        *,
        start_pose: Sequence[float] | None = None,
        limits: RobotLimits = RobotLimits(),
        laser: lidar.LaserModel = lidar.LaserModel(),
        band_width: int = 2000,
        band_height: int = 500,
        physics_hz: float = PHYSICS_HZ,
    ) -> None:
        """``start_perturbation`` = (dx m, dy m, dyaw rad): the start is drawn uniformly within ± each of
        them around the scene's start (or ``start_pose``), again while it overlaps something."""
        if drive not in DRIVES:
            raise ValueError(f"drive {drive!r}: expected one of {DRIVES}")
        self.scene, self.drive, self.limits, self.laser = scene, drive, limits, laser
        self.band_width, self.band_height, self.physics_hz = band_width, band_height, physics_hz
        self.rng = np.random.default_rng(seed)
        base = tuple(float(v) for v in (start_pose or (scene.robot.x, scene.robot.y, scene.robot.yaw)))
        self.start = self._draw_start(base, start_perturbation)
        self.state = RobotState(*self.start)
        self.time_s = 0.0
        self.path_m = 0.0
        self.collision: Obstacle | None = None
        self.collision_time_s: float | None = None

    def _draw_start(self, base: tuple[float, ...], perturbation: Sequence[float] | None) -> tuple[float, float, float]:
        x, y, yaw = base
        radius = self.scene.robot.radius
        if perturbation is None or not any(perturbation):
            if self.scene.clearance(x, y)[0] < radius:
                raise ValueError(f"start ({x:.3f}, {y:.3f}) overlaps {self.scene.clearance(x, y)[1].describe()}")
            return x, y, float(wrap_angle(yaw))
        dx, dy, dyaw = (abs(float(v)) for v in perturbation)
        for _ in range(MAX_START_DRAWS):
            ox, oy, oyaw = self.rng.uniform(-1.0, 1.0, size=3) * (dx, dy, dyaw)
            if self.scene.clearance(x + ox, y + oy)[0] >= radius:
                return x + ox, y + oy, float(wrap_angle(yaw + oyaw))
        raise ValueError(f"no free start within ±({dx}, {dy}) m of ({x:.3f}, {y:.3f}) in {MAX_START_DRAWS} draws")

    # -- time

    def step(self, cmd: Command, dt_s: float) -> Obstacle | None:
        """Follow ``cmd`` for ``dt_s`` s (in physics substeps); returns what was touched, if anything.

        The first collision is latched in :attr:`collision`; the robot stays
        at the contact with zero speed and later steps may still move it away.
        """
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        touched = None
        t0 = self.time_s
        n = max(1, math.ceil(dt_s * self.physics_hz - 1e-9))
        h = dt_s / n
        for i in range(n):
            before = self.state
            self.state, touched = robot_step(
                self.state, cmd, h, self.scene, drive=self.drive, limits=self.limits, physics_hz=self.physics_hz
            )
            self.path_m += math.hypot(self.state.x_m - before.x_m, self.state.y_m - before.y_m)
            if touched is not None:
                if self.collision is None:
                    self.collision, self.collision_time_s = touched, t0 + (i + 1) * h
                break  # the contact ends the step; the clock still covers all of dt_s
        self.time_s = t0 + dt_s
        return touched

    # -- sensors

    def band(self) -> tuple[np.ndarray, render.BandTruth]:
        """The camera band (H x W x 3 uint8 RGB) at the current pose, and what it shows."""
        return render.render_band(self.scene, self.state.pose, self.band_width, self.band_height)

    def scan(self) -> lidar.LaserScan:
        """One laser scan at the current pose (noise from the world's generator)."""
        return lidar.scan(self.scene, self.state.pose, self.rng, self.laser)

    def odom(self) -> Odometry:
        """Noise-free odometry: the pose relative to the start pose, and the body twist."""
        x0, y0, yaw0 = self.start
        dx, dy = self.state.x_m - x0, self.state.y_m - y0
        c, s = math.cos(yaw0), math.sin(yaw0)
        return Odometry(
            x_m=c * dx + s * dy,
            y_m=-s * dx + c * dy,
            yaw_rad=float(wrap_angle(self.state.yaw_rad - yaw0)),
            linear_x_mps=self.state.v_mps,
            linear_y_mps=self.state.vy_mps,
            angular_z_radps=self.state.w_radps,
        )

    # -- figures

    @property
    def pose(self) -> tuple[float, float, float]:
        """Ground truth: (x m, y m, yaw rad) in the world frame."""
        return self.state.pose

    @property
    def collided(self) -> bool:
        return self.collision is not None

    def distance_to(self, target: Sequence[float]) -> float:
        """Distance (m) from the robot's centre to a point (x, y)."""
        return math.hypot(self.state.x_m - float(target[0]), self.state.y_m - float(target[1]))

    def task_distance(self, index: int) -> float:
        """Distance (m) to the target of ``scene.tasks[index]``."""
        return self.distance_to(self.scene.tasks[index].target)
