"""Simulator: what a frame, a scan and a simulated second cost, on one core.

Figures (medians over repeated runs after warm-up):

* rendering a 2000x500 band of ``basic`` and ``advanced`` with its ground
  truth, and the truth alone (``pixels=False``, what the fast evaluation does
  with the stand-ins), with their ratio in the same run;
* one TIM571 scan (662 beams), and its ROS 1 round trip through rosbags
  (the simulator's encoding, the base bridge's decoding);
* the ground truth as a ``sim/truth`` message: encode + decode + back to a
  BandTruth;
* the fast in-process evaluation: CPU seconds per simulated second, one
  "Look at the microwave oven" step with the stand-ins (Sentence-BERT warm).
"""

from __future__ import annotations

import time

from benchmarks.common import Row, median_time_s
from common.messages import SimTruth
from services.base.ros import Ros1Codec, SensorPose
from services.sim import render, rosio
from services.sim.scene import load_scene
from services.sim.truth import from_message, to_message
from services.sim.world import World


def run(quick: bool) -> list[Row]:
    repeats = 5 if quick else 20
    rows: list[Row] = []
    for name in ("basic", "advanced"):
        scene = load_scene(name)
        r = render.renderer(scene)
        poses = [(scene.robot.x, scene.robot.y, 0.3 * k) for k in range(repeats + 3)]
        it = iter(poses * 4)
        full = median_time_s(lambda: r.render(next(it)), repeats=repeats)
        it = iter(poses * 4)
        truth_only = median_time_s(lambda: r.render(next(it), pixels=False), repeats=repeats)
        rows += [
            Row(f"render {name} 2000x500 + truth", full * 1e3, "ms"),
            Row(f"render {name} truth only", truth_only * 1e3, "ms", "pixels=False"),
            Row(f"render {name}: full / truth only", full / truth_only, "x", "same run"),
        ]
    scene = load_scene("basic")
    world = World(scene)
    codec = Ros1Codec()
    rows.append(Row("laser scan (662 beams)", median_time_s(world.scan, repeats=repeats) * 1e3, "ms"))
    scan = world.scan()

    def round_trip() -> None:
        payload = rosio.encode_scan(codec, scan, seq=1, stamp_ns=time.time_ns())
        codec.decode_scan(payload, now_ns=time.time_ns(), pose=SensorPose(0.235))

    rows.append(
        Row("scan ROS 1 encode + base decode", median_time_s(round_trip, repeats=repeats) * 1e3, "ms", "rosbags")
    )
    _, truth = render.render_band(scene, world.pose)

    def truth_wire() -> None:
        from_message(SimTruth.decode(to_message(truth, frame_seq=1, frame_stamp_ns=1, time_s=0.0).encode()))

    rows.append(Row("sim/truth encode + decode + BandTruth", median_time_s(truth_wire, repeats=repeats) * 1e3, "ms"))

    from services.sim.experiment import plan_runs, system_setup
    from services.sim.fast import FastSystem

    system = FastSystem(system_setup("basic"))
    run_ = [r for r in plan_runs(scene, ["all"], 1, 0) if r.steps[0].task == 1][0]
    system.run(run_)  # warm: Sentence-BERT's cache, the renderer
    t0 = time.process_time()
    (result,) = system.run(run_)
    cpu = time.process_time() - t0
    simulated = result.time_s + 2.0  # the step ends 2 s after the robot came to rest
    rows.append(
        Row(
            "fast eval: CPU s per simulated s",
            cpu / simulated,
            "s/s",
            f"basic microwave step, {simulated:.1f} s simulated",
        )
    )
    return rows


if __name__ == "__main__":
    from benchmarks.common import report

    report("sim", run(quick=True))
