"""``reflexnav eval`` and ``reflexnav demo``: files, the two ways agreeing, and the demo as a user runs it."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from services.sim import evaluate
from services.sim.demo import summary_line
from services.sim.experiment import StepResult
from tests.helpers import REPO, endpoint, free_port

SCHEMA = {
    "instruction",
    "mode",
    "trial",
    "step",
    "start_error_m",
    "final_error_m",
    "success",
    "collided",
    "time_s",
    "path_m",
    "end",
}
#: In-process and real time may differ by this much in final error on the same experiment (m): the real-time
#: loops run at their own phases and the stand-ins' delays vary by some 10 ms, so the robot stops a little
#: earlier or later in front of the same obstacle.
AGREEMENT_M = 0.15


def run_eval(capsys, *args: str) -> tuple[int, str]:
    code = evaluate.main(list(args), "reflexnav eval")
    return code, capsys.readouterr().out


@pytest.mark.parametrize(
    "args, field",
    [
        (["--scene", "nowhere"], "--scene: nowhere"),
        (["--fusion-mode", "all,walk"], "--fusion-mode: walk"),
        (["--n-split", "4,zero"], "--n-split"),
        (["--tasks", "9"], "--tasks"),
        (["--args", "camera=--x"], "--args: unknown service"),
        (["--args", "fusion=--n-extract 0"], "fusion"),
        (["--perception", "models", "--miss-rate", "0.2"], "--miss-rate"),
    ],
)
def test_eval_mistakes_are_one_line_and_status_2(capsys, args, field):
    with pytest.raises(SystemExit) as exc:
        evaluate.main(args, "reflexnav eval")
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("reflexnav eval: ") and field in err and "\n" not in err


@pytest.mark.slow
def test_eval_writes_results_json_markdown_and_plots(capsys, tmp_path):
    code, out = run_eval(
        capsys, "--scene", "basic", "--fusion-mode", "all,detic", "--trials", "1", "--tasks", "2", "--out", str(tmp_path)
    )
    assert code == 0, out
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["scene"] == "basic" and len(data["runs"]) == 2
    for run in data["runs"]:
        assert set(run) == SCHEMA
        assert run["instruction"] == "Look at the microwave oven" and run["step"] == 0 and not run["collided"]
        assert run["final_error_m"] < run["start_error_m"]
    md = (tmp_path / "results.md").read_text()
    assert "| Look at the microwave oven | all | 1 |" in md and "| Look at the microwave oven | detic | 1 |" in md
    png = tmp_path / "basic-2-look-at-the-microwave-oven.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "[2/2] detic trial 0 step 1: 'Look at the microwave oven'" in out


@pytest.mark.slow
def test_eval_sweep_writes_one_set_per_setting_and_a_comparison(capsys, tmp_path):
    code, out = run_eval(
        capsys,
        "--scene",
        "basic",
        "--fusion-mode",
        "detic",
        "--trials",
        "1",
        "--tasks",
        "2",
        "--n-extract",
        "1,3",
        "--out",
        str(tmp_path),
    )
    assert code == 0, out
    for label in ("n_extract=1", "n_extract=3"):
        assert json.loads((tmp_path / label / "results.json").read_text())["runs"]
    sweep = (tmp_path / "sweep.md").read_text()
    assert "`n_extract=1`" in sweep and "`n_extract=3`" in sweep
    assert [s["setting"] for s in json.loads((tmp_path / "sweep.json").read_text())["settings"]] == [
        {"n_extract": 1},
        {"n_extract": 3},
    ]


@pytest.mark.slow
def test_sector_profile_prints_mean_a_per_sector_at_n_split_4(capsys, tmp_path):
    code, out = run_eval(capsys, "--scene", "basic", "--sector-profile", "--out", str(tmp_path))
    assert code == 0
    profile = json.loads((tmp_path / "sector-profile.json").read_text())
    assert profile["n_split"] == 4 and profile["frames"] == 10 and len(profile["instructions"]) == 3
    kitchen = profile["instructions"]["Go to the kitchen"]
    # at the start the kitchen is ahead: sector 1 (+45°) or 2 (-45°) of four is the best one, in every modality
    for name in ("clip", "detic", "all"):
        assert max(range(4), key=lambda i: kitchen[name][i]) in (1, 2), (name, kitchen[name])
    assert "N_split = 4" in out and "'Go to the desk'" in out


@pytest.mark.slow
@pytest.mark.zenoh
def test_in_process_and_realtime_agree_on_a_short_experiment(capsys, tmp_path):
    """The same experiment both ways: every service as its own process over zenoh, and in one process."""
    common = ["--scene", "basic", "--fusion-mode", "all", "--trials", "1", "--tasks", "2,3"]
    code, out = run_eval(capsys, *common, "--out", str(tmp_path / "fast"))
    assert code == 0, out
    code, out = run_eval(
        capsys, *common, "--realtime", "--listen", endpoint(free_port()), "--out", str(tmp_path / "rt")
    )
    assert code == 0, out
    fast = json.loads((tmp_path / "fast" / "results.json").read_text())["runs"]
    rt = json.loads((tmp_path / "rt" / "results.json").read_text())["runs"]
    assert len(fast) == len(rt) == 2
    for f, r in zip(fast, rt):
        assert (f["instruction"], f["trial"]) == (r["instruction"], r["trial"])
        assert f["start_error_m"] == pytest.approx(r["start_error_m"], abs=1e-3), "the same perturbed start"
        assert f["success"] == r["success"] and f["collided"] == r["collided"] is False
        assert abs(f["final_error_m"] - r["final_error_m"]) <= AGREEMENT_M, (f, r)
    logs = tmp_path / "rt" / "logs"
    assert {p.stem for p in logs.glob("*.log")} == {"sim", "clip", "detic", "fusion", "base"}
    assert "bridging base=ros1" in (logs / "base.log").read_text()


def demo(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "common.cli", "demo", "--headless", "--listen", endpoint(free_port()), *args],
        cwd=REPO, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def _result(end: str, trajectory: list[tuple[float, float, float, float]]) -> StepResult:
    return StepResult("Go to the kitchen", "all", 0, 0, 3.0, 0.38, True, False, 60.0, 3.2, end, trajectory=trajectory)


def test_demo_summary_says_how_the_step_ended():
    stopped = _result("stopped", [(0.0, 0.0, 0.0, 0.0), (16.0, 0.67, 0.24, 1.0)])
    assert summary_line(stopped) == (
        "demo: 'Go to the kitchen': stopped at (0.67, 0.24) m, 0.38 m from the target (within its 0.5 m radius), "
        "after 60.0 s, no collision"
    )
    # blocked at the goal and still turning (0.07 rad/s) for the last 2 s: not at rest, but not travelling either
    turning = [(0.0, 0.0, 0.0, 0.0)] + [(50.0 + 0.1 * k, 0.67, 0.24, 1.0 + 0.007 * k) for k in range(101)]
    assert "stopped at" not in summary_line(_result("timeout", turning))
    assert ": at (0.67, 0.24) m, turning in place, when time ran out, 0.38 m" in summary_line(_result("timeout", turning))
    driving = [(0.0, 0.0, 0.0, 0.0)] + [(50.0 + 0.1 * k, 0.3 * 0.1 * k, 0.24, 1.0) for k in range(101)]
    assert ": at (3.00, 0.24) m when time ran out, 0.38 m" in summary_line(_result("timeout", driving))
    # never engaged (no yaw change, no travel): no claim about turning
    still = [(0.0, 0.0, 0.0, 0.0), (58.0, 0.67, 0.24, 1.0), (60.0, 0.67, 0.24, 1.0)]
    assert ": at (0.67, 0.24) m when time ran out" in summary_line(_result("timeout", still))


RERUN = shutil.which("rerun", path=str(Path(sys.executable).parent))
#: What the demo's Rerun view must hold: the band with its overlays, the bars, the decision, the room from above.
DEMO_ENTITIES = ("/band", "/band/sectors", "/band/detections", "/sectors/a_clip", "/sectors/a_detic", "/sectors/e",
                 "/robot/heading", "/plots/linear_mps", "/log/instruction", "/world/room", "/world/robot",
                 "/world/trajectory")  # fmt: skip


@pytest.mark.slow
@pytest.mark.zenoh
def test_demo_headless_on_the_shipped_scene(tmp_path):
    done = demo("--out", str(tmp_path))  # conftest sets HF_HUB_OFFLINE: no weights here, so the stand-ins
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.strip().splitlines()
    assert lines[0].startswith("demo: perception: the simulation stand-ins") and "HF_HUB_OFFLINE" in lines[0]
    last = lines[-1]
    # Blocked in front of the kitchen with the kitchen ahead, the robot rests: the step ends arrived (the paper's
    # law turned in place until the time limit). Where it stops depends on the machine's load (the fast,
    # deterministic runs in test_controller_closed_loop judge the method).
    assert last.startswith("demo: 'Go to the kitchen': arrived at ("), last
    assert "m from the target (" in last, last
    assert last.endswith("no collision") and " after " in last
    assert (tmp_path / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --headless: the Rerun view (reflexnav view, its own process) saved beside the PNG, and rerun loads it back
    rrd = tmp_path / "demo.rrd"
    assert f"demo: wrote {rrd} (" in done.stdout, done.stdout
    assert rrd.stat().st_size > 0
    if RERUN is None:
        pytest.skip("the rerun CLI is not installed (pip install 'reflexnav[view]'): demo.rrd written, not loaded back")
    env = {"RERUN_ANALYTICS": "0", "HOME": str(tmp_path)}
    verify = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60, env=env)
    assert verify.returncode == 0 and "verified without error" in verify.stdout + verify.stderr, verify.stderr
    printed = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60, env=env)
    assert printed.returncode == 0, printed.stderr
    for entity in DEMO_ENTITIES:
        assert f" {entity} " in printed.stdout, entity


@pytest.mark.slow
@pytest.mark.zenoh
def test_demo_fails_when_a_service_fails(tmp_path):
    """Real models asked for on a machine without their weights: the scorer exits, the demo says so, status 1."""
    done = demo("--perception", "models", "--out", str(tmp_path), timeout=180.0)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "a service failed: service " in done.stderr and ("clip" in done.stderr or "detic" in done.stderr)


@pytest.mark.slow
@pytest.mark.models
def test_eval_runs_the_real_model_code_on_rendered_bands(capsys, tmp_path, tiny_clip, tiny_owlvit):
    """``--perception models`` in-process: the scorers' real loaders and models (tiny random ones) on the pixels."""
    clip = f"clip=--clip-model {tiny_clip.name} --clip-model-config {tiny_clip.config} --clip-pretrained {tiny_clip.checkpoint}"
    code, out = run_eval(
        capsys, "--scene", "basic", "--perception", "models", "--args", clip, "--args", f"detic=--owlvit-model {tiny_owlvit}",
        "--fusion-mode", "all", "--trials", "1", "--tasks", "2", "--time-limit-s", "2", "--out", str(tmp_path),
    )  # fmt: skip
    assert code == 0, out
    (run,) = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert set(run) == SCHEMA and run["time_s"] <= 2.0 + 1e-6
    assert "the real models" in (tmp_path / "results.md").read_text()
