"""The controller's rules, before and after: the paper's law against the project's, in the fast evaluation.

``python -m benchmarks controller`` (by name only: about 15 minutes on two
cores; ``--quick``: one trial, about 4). Each configuration runs every task
of ``basic`` and ``advanced`` in every fusion mode, 5 trials from perturbed
starts (seed 0), stand-in perception:

* ``paper``: ``--preset paper`` at the project's speed (0.3 m/s): the
  paper's gate (fixed 0.7 m), no rest, the paper's heading;
* ``project``: the defaults (braking from speed, the rest state, the
  heading filter);
* ``project+reach``: the defaults and the reachability extension
  (``--reach``, opt-in);
* ``paper@1.0`` and ``project@1.0``: both at the paper's 1.0 m/s, the base's
  clamp raised to match (``--max-linear-mps 1.0``).

One row per configuration, scene and mode: the success rate as the value;
final error, time to rest, path and collisions in the note (means over the
steps that ran). A benchmark, not a test: nothing is asserted.
"""

from __future__ import annotations

import statistics

from benchmarks.common import Row
from services.sim.experiment import MODES, plan_runs, system_setup
from services.sim.fast import FastSystem, Perception
from services.sim.scene import load_scene

IN_DEFAULT_RUN = False

PAPER_AT_03 = ("--preset", "paper", "--linear-speed-mps", "0.3")
CONFIGS: dict[str, dict[str, tuple[str, ...]]] = {
    "paper": {"fusion": PAPER_AT_03},
    "project": {},
    "project+reach": {"fusion": ("--reach",)},
    "paper@1.0": {"fusion": ("--preset", "paper"), "base": ("--max-linear-mps", "1.0")},
    "project@1.0": {"fusion": ("--linear-speed-mps", "1.0"), "base": ("--max-linear-mps", "1.0")},
}
SCENES = ("basic", "advanced")


def _mean(values: list[float]) -> float:
    return statistics.fmean(values) if values else float("nan")


def run(quick: bool) -> list[Row]:
    trials = 1 if quick else 5
    perception = Perception(system_setup("basic"))
    rows: list[Row] = []
    for config, extra in CONFIGS.items():
        for scene_name in SCENES:
            system = FastSystem(system_setup(scene_name, extra=extra), perception=perception)
            results = system.run_all(plan_runs(load_scene(scene_name), MODES, trials, 0))
            for mode in MODES:
                rs = [r for r in results if r.mode == mode]
                ran = [r for r in rs if r.end != "not-run"]
                note = (
                    f"error {_mean([r.final_error_m for r in rs]):.2f} m, "
                    f"rest {_mean([r.time_s for r in ran]):.1f} s, path {_mean([r.path_m for r in ran]):.2f} m, "
                    f"{sum(r.collided for r in rs)} collisions, {sum(r.end == 'arrived' for r in rs)} arrived, "
                    f"{len(rs)} steps"
                )
                rows.append(Row(f"{config} {scene_name} {mode}: success", sum(r.success for r in rs) / len(rs), "rate", note))
    return rows
