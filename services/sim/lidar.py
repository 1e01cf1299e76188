"""The simulated laser: a planar scan like the Fetch's SICK TIM571 on ``/base_scan``.

Defaults (:class:`LaserModel`) are the Fetch's: 662 beams from −1.91986 to
+1.91986 rad (0.333° apart), 15 Hz, ranges 0.05–25 m, mounted 0.235 m ahead
of the base centre facing forward (frame ``laser_link``), with Gaussian range
noise σ = 0.01 m drawn from the caller's seeded :class:`numpy.random.Generator`.

Every beam is cast in the laser's plane against the walls and against the
footprint of every object and every support, whatever their heights: a
table top at 0.75 m blocks the beam as its legs would, and an elevated box
stands on a support that does (docs/sim.md). A beam with no return within
``range_max``, or one that comes back nearer than ``range_min``, reads
``inf`` (no return), which is what the base bridge makes of such readings
anyway. All beams are taken at one pose (``time_increment`` 0): the robot
moves less than 2 cm in a 15 Hz sweep.

:class:`LaserScan` carries the fields of ``sensor_msgs/LaserScan`` (minus
the header) so the service wiring can serialise it with rosbags.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from services.sim import geometry as geo
from services.sim.scene import Scene

FETCH_HALF_FOV_RAD = 1.91986
FETCH_BEAMS = 662


@dataclass(frozen=True)
class LaserModel:
    """Where the laser sits and what it measures; defaults are the Fetch's TIM571."""

    beams: int = FETCH_BEAMS
    angle_min_rad: float = -FETCH_HALF_FOV_RAD
    angle_max_rad: float = FETCH_HALF_FOV_RAD
    range_min_m: float = 0.05
    range_max_m: float = 25.0
    noise_std_m: float = 0.01
    rate_hz: float = 15.0
    #: Mount in the base frame: ahead of the centre (m), to the left (m), and yaw (rad).
    x_m: float = 0.235
    y_m: float = 0.0
    yaw_rad: float = 0.0
    frame_id: str = "laser_link"

    def __post_init__(self) -> None:
        if self.beams < 1:
            raise ValueError(f"beams: must be >= 1, got {self.beams}")
        if not self.angle_max_rad >= self.angle_min_rad:
            raise ValueError(f"angle_max_rad {self.angle_max_rad} below angle_min_rad {self.angle_min_rad}")
        if not 0.0 <= self.range_min_m < self.range_max_m:
            raise ValueError(f"need 0 <= range_min_m < range_max_m, got {self.range_min_m}, {self.range_max_m}")
        if not (self.noise_std_m >= 0.0 and self.rate_hz > 0.0):
            raise ValueError(f"noise_std_m must be >= 0 and rate_hz > 0, got {self.noise_std_m}, {self.rate_hz}")

    @property
    def angle_increment_rad(self) -> float:
        """Beams are spread evenly from ``angle_min_rad`` to ``angle_max_rad`` inclusive."""
        return (self.angle_max_rad - self.angle_min_rad) / (self.beams - 1) if self.beams > 1 else 0.0

    def beam_angles_rad(self) -> np.ndarray:
        """Each beam's angle in the laser's frame, ``(beams,)``."""
        return self.angle_min_rad + self.angle_increment_rad * np.arange(self.beams)


@dataclass(frozen=True, eq=False)
class LaserScan:
    """A ``sensor_msgs/LaserScan`` body (ROS names and units: m, rad, s); ``ranges`` is read-only float32."""

    angle_min: float
    angle_max: float
    angle_increment: float
    time_increment: float
    scan_time: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    intensities: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    frame_id: str = "laser_link"


def true_ranges(scene: Scene, pose: Sequence[float], model: LaserModel = LaserModel()) -> np.ndarray:
    """Noise-free distance (m) of every beam to the nearest wall or footprint from ``pose`` = (x, y, yaw); ``inf`` for none."""
    x, y, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    origin = np.array([x + c * model.x_m - s * model.y_m, y + s * model.x_m + c * model.y_m])
    angles = yaw + model.yaw_rad + model.beam_angles_rad()
    dist, _ = geo.cast_rays(origin, angles, scene.obstacle_segments)
    return dist


def scan(scene: Scene, pose: Sequence[float], rng: np.random.Generator, model: LaserModel = LaserModel()) -> LaserScan:
    """One scan from ``pose`` with the model's noise drawn from ``rng``."""
    r = true_ranges(scene, pose, model)
    if model.noise_std_m > 0.0:
        r = r + rng.normal(0.0, model.noise_std_m, size=r.shape)  # inf + noise stays inf
    r = np.where((r >= model.range_min_m) & (r <= model.range_max_m), r, np.inf).astype(np.float32)
    r.setflags(write=False)
    return LaserScan(
        angle_min=model.angle_min_rad,
        angle_max=model.angle_max_rad,
        angle_increment=model.angle_increment_rad,
        time_increment=0.0,
        scan_time=1.0 / model.rate_hz,
        range_min=model.range_min_m,
        range_max=model.range_max_m,
        ranges=r,
        frame_id=model.frame_id,
    )
