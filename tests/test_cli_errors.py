"""A user's mistake, as a subprocess: one line on stderr naming the flag or variable, exit status 2, no traceback.

Each case is a wrong flag, environment value or file a new user hits; the
process must refuse it before it joins the bus (so none of these waits for
a router), in one line that names what was wrong and what is accepted.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from tests.helpers import REPO, free_port

PY = sys.executable
CLI = [PY, "-m", "common.cli"]


def run(argv: list[str], env: dict[str, str] | None = None, timeout: float = 60.0) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if not k.startswith("REFLEXNAV_")}
    full_env.update(env or {})
    return subprocess.run(argv, cwd=REPO, env=full_env, capture_output=True, text=True, timeout=timeout)


def refused(proc: subprocess.CompletedProcess, *names: str) -> None:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert len(lines) == 1, proc.stderr
    for name in names:
        assert name in lines[0], (name, lines[0])


# (argv, environment, what the one line must name)
CASES = {
    "env bool": ([PY, "-m", "services.fusion"], {"REFLEXNAV_FUSION_REQUIRE_SCAN": "maybe"}, ["REFLEXNAV_FUSION_REQUIRE_SCAN", "true or false"]),
    "env float": ([PY, "-m", "services.fusion"], {"REFLEXNAV_FUSION_RATE_HZ": "fast"}, ["REFLEXNAV_FUSION_RATE_HZ", "a number"]),
    "log level flag": ([PY, "-m", "services.fusion", "--log-level", "verbose"], {}, ["--log-level", "DEBUG", "CRITICAL"]),
    "log level env": ([PY, "-m", "services.base"], {"REFLEXNAV_LOG_LEVEL": "verbose"}, ["REFLEXNAV_LOG_LEVEL", "INFO"]),
    "zenoh config file": ([PY, "-m", "services.fusion", "--zenoh-config", "/nothere.json5"], {}, ["--zenoh-config", "/nothere.json5"]),
    "zenoh cfg": ([PY, "-m", "services.base", "--cfg", 'mode:"bogus"'], {}, ["--cfg", "bogus", "router"]),
    "up services": (CLI + ["up", "--services", "camera,foo"], {}, ["--services", "foo", "camera, clip, detic, fusion, base"]),
    "up args": (CLI + ["up", "--args", "nonsense"], {}, ["--args", "SERVICE=ARGS"]),
    "up listen": (CLI + ["up", "--listen", "localhost:7447"], {}, ["--listen", "PROTOCOL/ADDRESS"]),
    "status namespace": (CLI + ["status", "--namespace", "a b"], {}, ["--namespace", "'a b'"]),
    "camera source": ([PY, "-m", "services.camera", "--source", "/nonexistent.mp4"], {}, ["source", "/nonexistent.mp4", "no such file"]),
    "say zenoh config": (CLI + ["say", "--zenoh-config", "/nothere.json5", "hello"], {}, ["--zenoh-config"]),
    "detic backend flag": ([PY, "-m", "services.detic", "--detic-weights", "x.pth"], {}, ["--detic-weights", "--detector detic"]),
    "fusion drive": ([PY, "-m", "services.fusion", "--drive", "tank"], {}, ["--drive", "diff", "omni"]),
    "clip n-split 0": ([PY, "-m", "services.clip", "--n-split", "0"], {}, ["--n-split", "'auto'"]),
    "clip n-split env 0": ([PY, "-m", "services.clip"], {"REFLEXNAV_CLIP_N_SPLIT": "0"}, ["REFLEXNAV_CLIP_N_SPLIT", "'auto'"]),
    "replay rate": (CLI + ["replay", "run.mcap", "--rate", "5000"], {}, ["--rate", "1000", "recorded pace"]),
    "clip onnxruntime on cuda": (
        [PY, "-m", "services.clip", "--runtime", "onnxruntime", "--device", "cuda"], {}, ["runtime", "onnxruntime", "CPU"]
    ),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_a_wrong_input_is_one_line_and_exit_2(case):
    argv, env, names = CASES[case]
    refused(run(argv, env), *names)


def test_up_on_a_port_in_use_says_the_port_is_in_use():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = run(CLI + ["router", "--listen", f"tcp/127.0.0.1:{port}"])
    refused(proc, f"tcp/127.0.0.1:{port} is in use")
    assert "reflexnav up` running" not in proc.stderr


def test_nothing_listening_is_one_line_and_exit_2():
    proc = run(CLI + ["say", "--connect", f"tcp/127.0.0.1:{free_port()}", "hello"])
    refused(proc, "cannot reach zenoh", "reflexnav up")
    assert " at /" not in proc.stderr  # zenoh's Rust source location is not part of the message


@pytest.mark.parametrize(
    "argv",
    [CLI, CLI + ["say"], CLI + ["calibrate"]] + [[PY, "-m", f"services.{s}"] for s in ("camera", "clip", "detic", "fusion", "base")],
    ids=["reflexnav", "say", "calibrate", "camera", "clip", "detic", "fusion", "base"],
)
def test_version_on_every_command(argv):
    proc = run(argv + ["--version"])
    assert proc.returncode == 0 and proc.stdout.split()[-1][0].isdigit(), proc.stdout + proc.stderr
