"""reflexnav view --headless --out: a file Rerun itself loads back, with the entities a run gives."""

from __future__ import annotations

import asyncio
import math
import shutil
import sys
import time

import numpy as np
import pytest

from common.messages import Detections, Frame, Instruction, Scores, SimTruth, Velocity
from common.sectors import sector_yaws
from tests.helpers import endpoint, free_port, router_bus

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]
RERUN = shutil.which("rerun", path=str(sys.executable).rsplit("/", 1)[0])


def rerun_cli(*args: str) -> str:
    import subprocess

    out = subprocess.run([RERUN, *args], capture_output=True, text=True, timeout=60, env={"RERUN_ANALYTICS": "0", "HOME": "/tmp"})
    assert out.returncode == 0, out.stderr
    return out.stdout + out.stderr


@pytest.mark.skipif(RERUN is None, reason="the rerun CLI is not installed (pip install 'reflexnav[view]')")
async def test_view_headless_saves_a_recording_rerun_loads(tmp_path):
    port = free_port()
    out = tmp_path / "run.rrd"
    yaws = tuple(sector_yaws(8).tolist())
    async with router_bus(port) as bus:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "common.cli", "view", "--headless", "--out", str(out), "--scene", "basic",
            "--duration-s", "4", "--connect", endpoint(port),
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        keys = bus.keys
        pubs = {k: bus.publisher(k) for k in (keys.cmd_instruction, keys.frames_equirect, keys.scores_clip, keys.scores_detic,
                                              keys.detections_detic, keys.cmd_velocity, "sim/truth")}  # fmt: skip
        # the viewer's subscriptions have reached the router: what is published from now on reaches it
        matched = await asyncio.gather(*(pub.wait_matched(60.0) for pub in pubs.values()))
        assert all(matched), [k for k, m in zip(pubs, matched) if not m]
        image = np.random.default_rng(0).integers(0, 255, (500, 2000, 3), dtype=np.uint8)
        pubs[keys.cmd_instruction].put(Instruction(1, "Go to the kitchen", time.time_ns()))
        for i in range(10):
            now = time.time_ns()
            a = tuple(1.0 if j == 3 else 0.1 for j in range(8))
            pubs[keys.frames_equirect].put(Frame.from_image(image, seq=i, stamp_ns=now))
            pubs[keys.scores_clip].put(Scores("m", i, now, now, 1, yaws, (0.2,) * 8, a))
            pubs[keys.scores_detic].put(Scores("m", i, now, now, 1, yaws, (0.2,) * 8, a))
            pubs[keys.detections_detic].put(Detections(i, now, ("microwave oven",), ((800.0, 100.0, 900.0, 300.0),), (0.9,)))
            pubs[keys.cmd_velocity].put(Velocity(now, 0.3, 0.0, 0.2, math.pi / 8, "all", "track", i))
            pubs["sim/truth"].put(SimTruth(i, now, 0.1 * i, 0.05 * i, 0.0, 0.0, 0.3, 0.0, 0.05 * i, False, 2000, 500))
            await asyncio.sleep(0.1)  # a camera's pace, not a wait on anything
        stdout, stderr = await asyncio.wait_for(proc.communicate(), 60.0)
    assert proc.returncode == 0, stderr.decode()
    assert out.stat().st_size > 0
    assert "verified without error" in rerun_cli("rrd", "verify", str(out))
    printed = rerun_cli("rrd", "print", str(out))
    for entity in ("/band", "/band/sectors", "/band/detections", "/sectors/a_clip", "/sectors/e", "/robot/heading",
                   "/plots/linear_mps", "/log/instruction", "/world/room", "/world/trajectory"):  # fmt: skip
        assert f" {entity} " in printed, entity


def test_a_long_trajectory_is_logged_in_stretches_each_point_a_bounded_number_of_times():
    """An hour at 10 Hz must not re-log the whole path at every pose: the size would grow with its square."""
    rr = pytest.importorskip("rerun")
    from services.view import viewer

    rec = rr.RecordingStream("reflexnav-test")
    view = viewer.ViewLogger(rec)
    logged: list[tuple[str, int]] = []
    real_log = view.log

    def counting(path, entity, *, static=False):
        if path.startswith("world/trajectory"):
            logged.append((path, sum(len(strip) for strip in entity.strips.as_arrow_array().to_pylist())))
        real_log(path, entity, static=static)

    view.log = counting
    n = 2000
    for i in range(n):  # 0.03 m a step along a spiral; then as long standing still
        r = 0.5 + 0.0005 * i
        pose = (r * math.cos(i * 0.06), r * math.sin(i * 0.06))
        view.truth(SimTruth(i, i * 100_000_000, 0.1 * i, *pose, 0.0, 0.3, 0.0, 0.03 * i, False, 2000, 500))
    moving = len(logged)
    for i in range(n, n + 500):
        view.truth(SimTruth(i, i * 100_000_000, 0.1 * i, *pose, 0.0, 0.0, 0.0, 0.03 * n, False, 2000, 500))
    assert len(logged) == moving, "standing still logs no trajectory"
    live = [points for path, points in logged if path == "world/trajectory"]
    stretches = sorted({path for path, _ in logged if path != "world/trajectory"})
    assert max(live) <= viewer.TRAJECTORY_STRETCH and len(live) == n
    assert stretches == [f"world/trajectory/{k}" for k in range(len(stretches))] and len(stretches) >= n // viewer.TRAJECTORY_STRETCH
    assert sum(points for _, points in logged) < viewer.TRAJECTORY_STRETCH * n  # before: n (n + 1) / 2 = 2 001 000
