"""The closed loop in-process: stand-in perception, fusion, the base's gate and the simulated robot together."""

from __future__ import annotations

import json

import pytest

from services.sim.experiment import EndRule, Run, Step, StepWatch, plan_runs, system_setup
from services.sim.fast import FastSystem, Perception
from services.sim.scene import load_scene

pytestmark = pytest.mark.slow

JITTER = ("--start-jitter-m", "0.05", "--start-jitter-rad", "0.1")


@pytest.fixture(scope="module")
def stand_ins():
    """The default stand-ins (Sentence-BERT loads once for the module)."""
    return Perception(system_setup("basic"))


def test_basic_mode_all_every_task_ends_nearer_without_collision(stand_ins):
    scene = load_scene("basic")
    system = FastSystem(system_setup("basic", extra={"sim": JITTER}), perception=stand_ins)
    assert system.perception.stand_ins == ["clip", "detic"]
    for run in plan_runs(scene, ["all"], 1, seed=3):
        (result,) = system.run(run)
        assert not result.collided, result
        assert result.final_error_m < result.start_error_m - 0.3, result
        assert result.end == "arrived" and result.path_m > 0.3  # at rest before its goal (the rest rule)


def one_object_scene(tmp_path) -> str:
    """An empty room with a single microwave oven on a counter, behind and to the left of the start."""
    doc = {
        "name": "single",
        "room": [[-2.5, -2.0], [2.5, -2.0], [2.5, 2.0], [-2.5, 2.0]],
        "objects": [{"label": "microwave_oven", "center": [-1.6, 1.7], "size": [0.5, 0.4, 0.32], "elevation": 0.9}],
        "robot": {"x": 0.0, "y": 0.0, "yaw": 0.0},
        "tasks": [{"instruction": "Look at the microwave oven", "target": [-1.2, 1.1], "success_radius": 0.5}],
    }
    path = tmp_path / "single.json"
    path.write_text(json.dumps(doc))
    return str(path)


def test_detic_only_with_a_single_visible_object_drives_to_it(tmp_path, stand_ins):
    """One sector has detections, the rest sit at the floor: the revised rules turn and drive toward it."""
    scene_file = one_object_scene(tmp_path)
    scene = load_scene(scene_file)
    system = FastSystem(system_setup(scene_file), perception=stand_ins)
    (run,) = plan_runs(scene, ["detic"], 1, seed=0)
    (result,) = system.run(run)
    assert not result.collided
    assert result.start_error_m > 1.5 and result.final_error_m < 0.5, result
    assert result.success and result.end == "arrived"
    # the object stands about 130° to the left of the start heading: the path goes up and to the left
    xs, ys = [p[1] for p in result.trajectory], [p[2] for p in result.trajectory]
    assert xs[-1] < -0.8 and ys[-1] > 0.6


def test_a_collision_ends_the_run_and_the_steps_after_it(stand_ins):
    """Without the obstacle gate (stop distance 0) the robot drives into the counter: reported, run over."""
    scene = load_scene("basic")
    system = FastSystem(system_setup("basic", extra={"fusion": ("--stop-distance-m", "0")}), perception=stand_ins)
    step = Step("Look at the microwave oven", scene.tasks[1].target, 0.5, 1)
    results = system.run(Run("all", 0, 0, (step, step)))
    assert results[0].collided and results[0].end == "collision" and not results[0].success
    assert results[1].end == "not-run" and results[1].collided and not results[1].success


def test_step_watch_rules():
    rule = EndRule(max_time_s=10.0, still_s=2.0)
    w = StepWatch(rule, 0.0)
    assert w.update(1.0, (0, 0, 0), False) == ""  # still, but the system has not answered yet
    w.engage(1.5)
    assert w.update(3.0, (0.005, 0, 0.01), False) == ""  # dithering within the box is not moving
    assert w.update(3.6, (0.005, 0, 0.01), False) == "stopped" and w.time_s == 1.5
    w = StepWatch(rule, 0.0)
    w.engage(0.1)
    for k in range(100):  # turning in place is moving
        assert w.update(0.1 * k, (0, 0, 0.1 * k), False) == ""
    assert w.update(10.0, (0, 0, 10.0), False) == "timeout" and w.time_s == 10.0
    w = StepWatch(rule, 5.0)
    assert w.update(6.0, (0, 0, 0), True, 5.8) == "collision" and w.time_s == pytest.approx(0.8)
