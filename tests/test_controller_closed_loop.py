"""The controller's rules in the closed loop, in-process (the fast evaluation's system on a simulated clock).

The project's rules beside the paper's law (docs/design.md, "Where the
method differs from the paper"), each where it matters:

* braking that scales with speed: at the paper's 1.0 m/s (the base's clamp
  raised to match) no collision on either shipped scene;
* the rest state: "Go to the kitchen" ends ``arrived``, at rest;
* the heading filter: CLIP alone on the kitchen task drives to it, where the
  paper's heading turns back and forth on the spot;
* the reachability extension (opt-in): "Check the microwave oven" behind the
  advanced scene's partition is reached.

One trial each, stand-in perception; the figures of the full evaluation are
in docs/eval.md.
"""

from __future__ import annotations

import pytest

from services.sim.experiment import plan_runs, system_setup
from services.sim.fast import FastSystem, Perception
from services.sim.scene import load_scene

pytestmark = [pytest.mark.slow, pytest.mark.models]

pytest.importorskip("sentence_transformers")


@pytest.fixture(scope="module")
def perception():
    """The stand-ins and Sentence-BERT, loaded once for every system of this module."""
    return Perception(system_setup("basic"))


def run(perception, scene: str, mode: str = "all", tasks=None, **extra):
    setup = system_setup(scene, extra={k: tuple(v) for k, v in extra.items()})
    system = FastSystem(setup, perception=perception)
    runs = plan_runs(load_scene(scene), [mode], 1, 0, tasks=tasks)
    return system.run_all(runs)


FAST = {"fusion": ["--linear-speed-mps", "1.0"], "base": ["--max-linear-mps", "1.0"]}


@pytest.mark.parametrize("scene", ["basic", "advanced"])
def test_no_collision_at_one_metre_per_second(perception, scene):
    results = run(perception, scene, **FAST)
    assert results and not any(r.collided for r in results), [(r.instruction, r.end, r.final_error_m) for r in results]
    assert all(r.end in ("arrived", "stopped", "timeout") for r in results)


def test_the_kitchen_task_ends_at_rest_arrived(perception):
    (kitchen,) = run(perception, "basic", tasks=[0])
    assert kitchen.instruction == "Go to the kitchen"
    assert kitchen.end == "arrived" and kitchen.success and kitchen.time_s < 10.0, kitchen.to_json()


def test_the_heading_filter_moves_clip_alone_forward_on_the_kitchen_task(perception):
    (smooth,) = run(perception, "basic", "clip", tasks=[0])
    (paper,) = run(perception, "basic", "clip", tasks=[0], fusion=["--heading-smoothing", "0"])
    assert smooth.success and smooth.path_m > 0.5, smooth.to_json()
    assert paper.path_m < 0.3 and not paper.success, paper.to_json()  # the paper's heading turns on the spot


def test_the_reachability_extension_gets_around_the_partition(perception):
    default = run(perception, "advanced")
    extended = run(perception, "advanced", fusion=["--reach"])
    assert default[2].instruction == "Check the microwave oven" and not default[2].success  # the reflex stops short
    assert [r.success for r in extended] == [True, True, True], [r.to_json() for r in extended]
    assert not any(r.collided for r in extended)
