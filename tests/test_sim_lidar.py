"""The simulated TIM571 against hand-computed ranges."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.sim.lidar import LaserModel, scan, true_ranges
from services.sim.scene import parse_scene

EXACT = LaserModel(noise_std_m=0.0)


def room_scene(objects=(), room=((-3, -2), (2, -2), (2, 2), (-3, 2))):
    doc = {"room": [list(p) for p in room], "objects": list(objects), "robot": {"x": 0.0, "y": 0.0}}
    return parse_scene(json.dumps(doc), "test.json", json_format=True)


def test_the_model_is_the_fetchs_tim571():
    s = scan(room_scene(), (0.0, 0.0, 0.0), np.random.default_rng(0))
    assert len(s.ranges) == 662 and s.ranges.dtype == np.float32
    assert s.angle_min == pytest.approx(-1.91986) and s.angle_max == pytest.approx(1.91986)
    assert s.angle_min + 661 * s.angle_increment == pytest.approx(s.angle_max)
    assert math.degrees(s.angle_increment) == pytest.approx(0.3328, abs=1e-4)
    assert (s.range_min, s.range_max, s.scan_time, s.frame_id) == (0.05, 25.0, pytest.approx(1 / 15), "laser_link")
    assert not s.ranges.flags.writeable


def test_a_wall_ahead_and_the_side_walls():
    scene = room_scene()  # the wall 2 m ahead of the base centre, side walls 2 m to either side
    r = true_ranges(scene, (0.0, 0.0, 0.0), EXACT)
    angles = EXACT.beam_angles_rad()
    mid = [330, 331]  # 662 beams: the two middle ones are half an increment either side of forward
    assert angles[mid] == pytest.approx([-EXACT.angle_increment_rad / 2, EXACT.angle_increment_rad / 2])
    assert r[mid] == pytest.approx((2.0 - 0.235) / np.cos(angles[mid]), rel=1e-12)
    assert r[mid] == pytest.approx(2.0 - 0.235, abs=1e-5)
    left = int(np.argmin(np.abs(angles - math.pi / 2)))
    right = int(np.argmin(np.abs(angles + math.pi / 2)))
    # from the laser at (0.235, 0) the side walls y = ±2 are 2 / |sin a| along beam a
    assert r[left] == pytest.approx(2.0 / math.sin(angles[left]), rel=1e-12)
    assert r[right] == pytest.approx(2.0 / -math.sin(angles[right]), rel=1e-12)
    assert r[left] == pytest.approx(2.0, abs=1e-6)
    # the first beam looks back-right (−110°) at the wall y = −2
    assert r[0] == pytest.approx(2.0 / math.sin(1.91986), rel=1e-9)


def test_mount_offset_and_robot_pose_are_applied():
    scene = room_scene()
    centred = LaserModel(noise_std_m=0.0, x_m=0.0)
    assert true_ranges(scene, (0.0, 0.0, 0.0), centred)[330] == pytest.approx(2.0, abs=1e-5)
    # turned to face the left wall (y = 2) from (0.5, 0): 2 − 0.235 ahead
    r = true_ranges(scene, (0.5, 0.0, math.pi / 2), EXACT)
    assert r[330] == pytest.approx(2.0 - 0.235, abs=1e-5)
    # behind-right of the laser (−110° from +y is toward +x): the wall x = 2, 1.5 m away
    a = EXACT.beam_angles_rad()[0] + math.pi / 2
    assert r[0] == pytest.approx(1.5 / math.cos(a), rel=1e-9)


def test_objects_and_supports_block_the_beam_in_its_plane():
    chair = {"label": "chair", "center": [1.0, 0.0], "size": [0.2, 0.4, 0.9]}
    r = true_ranges(room_scene([chair]), (0.0, 0.0, 0.0), EXACT)
    assert r[330] == pytest.approx(0.9 - 0.235, abs=1e-5)
    # an elevated object stands on its support, which the laser sees
    oven = {"label": "microwave_oven", "center": [1.0, 0.0], "size": [0.2, 0.4, 0.3], "elevation": 0.9}
    assert true_ranges(room_scene([oven]), (0.0, 0.0, 0.0), EXACT)[330] == pytest.approx(0.665, abs=1e-5)
    # a table top above the laser's plane is still an obstacle (every object is)
    table = {"label": "table", "center": [1.0, 0.0], "size": [0.2, 0.4, 0.75], "elevation": 0.4, "support": False}
    assert true_ranges(room_scene([table]), (0.0, 0.0, 0.0), EXACT)[330] == pytest.approx(0.665, abs=1e-5)


def test_noise_is_gaussian_and_seeded_and_far_walls_give_no_return():
    scene = room_scene()
    truth = true_ranges(scene, (0.0, 0.0, 0.0), EXACT)
    a = scan(scene, (0.0, 0.0, 0.0), np.random.default_rng(7))
    b = scan(scene, (0.0, 0.0, 0.0), np.random.default_rng(7))
    c = scan(scene, (0.0, 0.0, 0.0), np.random.default_rng(8))
    assert np.array_equal(a.ranges, b.ranges) and not np.array_equal(a.ranges, c.ranges)
    err = a.ranges.astype(float) - truth
    assert abs(err.mean()) < 0.003 and err.std() == pytest.approx(0.01, rel=0.15)
    far = room_scene(room=((-40, -40), (40, -40), (40, 40), (-40, 40)))
    r = scan(far, (0.0, 0.0, 0.0), np.random.default_rng(0)).ranges
    assert np.isinf(r).all()  # every wall is beyond 25 m
    short = LaserModel(noise_std_m=0.0, range_min_m=1.8)  # the wall ahead (1.765 m) is nearer than range_min
    r = scan(scene, (0.0, 0.0, 0.0), np.random.default_rng(0), short).ranges
    assert np.isinf(r[330]) and np.isfinite(r[0])  # no return ahead, the side wall (2.13 m) still seen
