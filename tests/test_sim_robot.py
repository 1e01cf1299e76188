"""Kinematics and collisions of the simulated base, and the World around it, on hand-checked cases."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.sim.robot import RobotLimits, RobotState, Twist, step
from services.sim.scene import load_scene, parse_scene
from services.sim.world import World

A_LIN, A_ANG = 0.75, 3.0  # the defaults: Fetch's base controller
DT = 0.02


def open_scene(objects=(), half_m=20.0):
    doc = {
        "room": [[-half_m, -half_m], [half_m, -half_m], [half_m, half_m], [-half_m, half_m]],
        "objects": list(objects),
        "robot": {"x": 0.0, "y": 0.0, "radius": 0.3},
    }
    return parse_scene(json.dumps(doc), "test.json", json_format=True)


def drive(state, cmd, seconds, scene, dt=DT, **kw):
    """``seconds`` of ``cmd`` in steps of ``dt`` (the last one shorter); stops at a collision."""
    n = int(seconds / dt + 1e-9)
    steps = [dt] * n + ([seconds - n * dt] if seconds - n * dt > 1e-12 else [])
    touched = None
    for h in steps:
        state, touched = step(state, cmd, h, scene, **kw)
        if touched is not None:
            break
    return state, touched


@pytest.mark.parametrize("dt", [DT, 0.1, 0.5])
def test_straight_line_after_the_ramp(dt):
    v = 0.5
    ramp_s = v / A_LIN
    t = ramp_s + 1.0  # the ramp, then one second at speed
    state, touched = drive(RobotState(0.0, 0.0, 0.0), Twist(v), t, open_scene(), dt=dt)
    assert touched is None
    assert state.x_m == pytest.approx(v * t - v * v / (2 * A_LIN), abs=1e-12)
    assert state.y_m == 0.0 and state.yaw_rad == 0.0 and state.v_mps == v


def test_pure_rotation():
    w = 1.0
    t = w / A_ANG + 0.5
    state, _ = drive(RobotState(1.0, 2.0, 0.0), Twist(0.0, 0.0, w), t, open_scene())
    assert (state.x_m, state.y_m) == (1.0, 2.0)
    assert state.yaw_rad == pytest.approx(w * t - w * w / (2 * A_ANG), abs=1e-12)
    assert state.w_radps == w and state.v_mps == 0.0


def test_a_constant_twist_follows_the_exact_arc():
    v, w, t = 0.4, 0.8, 1.7
    state, _ = drive(RobotState(0.0, 0.0, 0.0, v, w), Twist(v, 0.0, w), t, open_scene())
    r = v / w
    assert state.x_m == pytest.approx(r * math.sin(w * t), abs=1e-12)
    assert state.y_m == pytest.approx(r * (1 - math.cos(w * t)), abs=1e-12)
    assert state.yaw_rad == pytest.approx(w * t, abs=1e-12)


def test_acceleration_and_speed_limits_are_respected():
    scene = open_scene()
    state = RobotState(0.0, 0.0, 0.0)
    commands = [Twist(5.0, 0.0, 10.0)] * 150 + [Twist(-5.0, 0.0, -10.0)] * 150 + [Twist()] * 100
    vs, ws = [0.0], [0.0]
    for cmd in commands:
        state, _ = step(state, cmd, DT, scene)
        vs.append(state.v_mps)
        ws.append(state.w_radps)
    dv, dw = np.diff(vs), np.diff(ws)
    assert np.abs(dv).max() <= A_LIN * DT + 1e-12 and np.abs(dw).max() <= A_ANG * DT + 1e-12
    assert max(vs) == pytest.approx(1.0) and min(vs) == pytest.approx(-1.0)  # clamped to 1.0 m/s
    assert max(ws) == pytest.approx(1.5) and min(ws) == pytest.approx(-1.5)  # and 1.5 rad/s
    assert vs[-1] == 0.0 and ws[-1] == 0.0
    slow = RobotLimits(max_linear_accel_mps2=0.1)
    state, _ = step(RobotState(0.0, 0.0, 0.0), Twist(1.0), 1.0, scene, limits=slow)
    assert state.v_mps == pytest.approx(0.1) and state.x_m == pytest.approx(0.05)


def test_omnidirectional_moves_sideways_and_differential_does_not():
    scene = open_scene()
    cmd = Twist(0.0, 0.3, 0.0)
    omni, _ = drive(RobotState(0.0, 0.0, 0.0), cmd, 2.0, scene, drive="omni")
    diff, _ = drive(RobotState(0.0, 0.0, 0.0), cmd, 2.0, scene)
    assert omni.y_m == pytest.approx(0.3 * 2.0 - 0.09 / (2 * A_LIN), abs=1e-12) and omni.x_m == 0.0
    assert (diff.x_m, diff.y_m, diff.vy_mps) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="drive"):
        step(RobotState(0.0, 0.0, 0.0), cmd, DT, scene, drive="tank")
    with pytest.raises(ValueError, match="non-finite"):
        step(RobotState(0.0, 0.0, 0.0), Twist(float("nan")), DT, scene)


def test_collision_with_a_wall_stops_at_contact():
    scene = open_scene(half_m=1.0)  # the wall x = 1 ahead
    state, touched = drive(RobotState(0.0, 0.0, 0.0), Twist(0.5), 5.0, scene)
    assert touched is not None and touched.kind == "wall" and touched.index == 1
    assert state.x_m == pytest.approx(1.0 - 0.3, abs=1e-6) and state.x_m <= 0.7
    assert state.v_mps == 0.0
    gap, _ = scene.clearance(state.x_m, state.y_m)
    assert gap >= 0.3  # it never moved into the wall
    # turning in place at the wall is allowed, and so is backing away
    turned, t2 = step(state, Twist(0.0, 0.0, 1.0), 0.5, scene)
    assert t2 is None and turned.yaw_rad > 0.0
    back, t3 = drive(state, Twist(-0.3), 1.0, scene)
    assert t3 is None and back.x_m < state.x_m
    # pushing on keeps it at the wall and keeps reporting it
    pushed, t4 = step(state, Twist(0.5), 0.2, scene)
    assert t4 is not None and pushed.x_m <= 0.7 and scene.clearance(pushed.x_m, 0.0)[0] >= 0.3


def test_collision_with_a_box_and_with_a_support():
    chair = {"label": "chair", "center": [1.5, 0.0], "size": [0.2, 0.6, 0.9]}
    state, touched = drive(RobotState(0.0, 0.0, 0.0), Twist(0.5), 5.0, open_scene([chair]))
    assert (touched.kind, touched.index, touched.label) == ("object", 0, "chair")
    assert state.x_m == pytest.approx(1.4 - 0.3, abs=1e-6)
    # diagonal approach: stops where the circle touches the box's corner
    state, touched = drive(RobotState(0.0, 0.4, 0.0), Twist(0.5), 5.0, open_scene([chair]))
    assert touched.kind == "object"
    assert math.hypot(1.4 - state.x_m, 0.3 - state.y_m) == pytest.approx(0.3, abs=1e-6)
    # an elevated object without a support cannot be driven under: every footprint is an obstacle
    shelf = {"label": "bookcase", "center": [1.5, 0.0], "size": [0.2, 0.6, 0.3], "elevation": 1.5, "support": False}
    _, touched = drive(RobotState(0.0, 0.0, 0.0), Twist(0.5), 5.0, open_scene([shelf]))
    assert touched.kind == "object"


def test_world_keeps_time_path_odometry_and_the_collision():
    scene = open_scene(half_m=2.0)
    world = World(scene, seed=1)
    assert world.pose == (0.0, 0.0, 0.0) and not world.collided and world.time_s == 0.0
    for _ in range(10):  # 1 s at 10 Hz
        world.step(Twist(0.5, 0.0, 0.0), 0.1)
    assert world.time_s == pytest.approx(1.0)
    assert world.pose[0] == pytest.approx(0.5 * 1.0 - 0.25 / (2 * A_LIN), abs=1e-12)
    assert world.path_m == pytest.approx(world.pose[0], abs=1e-12)
    odom = world.odom()
    assert (odom.x_m, odom.y_m, odom.linear_x_mps) == pytest.approx((world.pose[0], 0.0, 0.5))
    assert world.distance_to((world.pose[0] + 3.0, 4.0)) == pytest.approx(5.0)
    while not world.collided and world.time_s < 20:
        world.step(Twist(0.5, 0.0, 0.0), 0.1)
    assert world.collision.kind == "wall" and world.pose[0] == pytest.approx(2.0 - 0.3, abs=1e-6)
    assert world.collision_time_s is not None and world.collision_time_s <= world.time_s


def test_world_start_perturbation_is_seeded_bounded_and_free():
    scene = load_scene("basic")
    a = World(scene, seed=3, start_perturbation=(0.1, 0.1, 0.2))
    b = World(scene, seed=3, start_perturbation=(0.1, 0.1, 0.2))
    c = World(scene, seed=4, start_perturbation=(0.1, 0.1, 0.2))
    assert a.pose == b.pose != c.pose
    x, y, yaw = a.pose
    assert abs(x - scene.robot.x) <= 0.1 and abs(y - scene.robot.y) <= 0.1 and abs(yaw - scene.robot.yaw) <= 0.2
    assert scene.clearance(x, y)[0] >= scene.robot.radius
    # the odometry frame is the (perturbed) start
    assert (a.odom().x_m, a.odom().y_m, a.odom().yaw_rad) == (0.0, 0.0, 0.0)
    rgb, truth = a.band()
    assert rgb.shape == (500, 2000, 3) and truth.pose == a.pose
    s1, s2 = a.scan(), b.scan()
    assert np.array_equal(s1.ranges, s2.ranges)  # same seed, same noise
    with pytest.raises(ValueError, match="overlaps"):
        World(scene, start_pose=(1.5, -0.2, 0.0))  # on the microwave's counter
