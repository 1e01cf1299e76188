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

from tests.helpers import REPO, free_port, write_recording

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
    # An output that cannot be written: refused before the run (eval used to fail after the whole run), and before
    # connecting (record opened the file first).
    "eval out /proc": (CLI + ["eval", "--out", "/proc/x", "--trials", "1", "--tasks", "2"], {}, ["--out /proc/x", "cannot write in /proc"]),
    "demo out /proc": (CLI + ["demo", "--out", "/proc/demo"], {}, ["--out /proc/demo", "cannot write in /proc"]),
    "record out /proc": (CLI + ["record", "--out", "/proc/x"], {}, ["--out /proc/x", "cannot write in /proc"]),
    "record out /sys": (CLI + ["record", "--out", "/sys/x"], {}, ["--out /sys/x", "cannot write in /sys"]),
    "record out /dev/full": (CLI + ["record", "--out", "/dev/full"], {}, ["--out /dev/full", "not a regular file"]),
    "view out /proc": (CLI + ["view", "--out", "/proc/x"], {}, ["--out /proc/x", "cannot write in /proc"]),
    "view out /dev/full": (CLI + ["view", "--out", "/dev/full"], {}, ["--out /dev/full", "not a regular file"]),
    # The names of 0.3 (README, "Flags renamed in 0.3"): the new ones are read, the old ones refused. Each old name
    # comes with a mistake the command would report instead, were the old name still read.
    "demo fusion-mode": (CLI + ["demo", "--fusion-mode", "walk"], {}, ["--fusion-mode", "invalid choice", "all"]),
    "demo time-limit-s": (CLI + ["demo", "--time-limit-s", "0"], {}, ["--time-limit-s", "not positive"]),
    "eval fusion-mode": (CLI + ["eval", "--fusion-mode", "all,walk"], {}, ["--fusion-mode: walk", "clip"]),
    "eval time-limit-s": (CLI + ["eval", "--time-limit-s", "0"], {}, ["--time-limit-s and --still-s must be positive"]),
    "sim ros1-cmd-vel-topic": (
        [PY, "-m", "services.sim", "--ros1-cmd-vel-topic", "/x", "--zenoh-config", "/nothere.json5"], {}, ["--zenoh-config", "no such file"]
    ),
    "demo --mode gone": (CLI + ["demo", "--mode", "clip", "--listen", "bogus"], {}, ["unrecognized arguments: --mode"]),
    "demo --timeout-s gone": (CLI + ["demo", "--timeout-s", "5", "--listen", "bogus"], {}, ["unrecognized arguments: --timeout-s"]),
    "eval --modes gone": (CLI + ["eval", "--modes", "all", "--trials", "0"], {}, ["unrecognized arguments: --modes"]),
    "eval --max-time-s gone": (CLI + ["eval", "--max-time-s", "5", "--trials", "0"], {}, ["unrecognized arguments: --max-time-s"]),
    "view --save gone": (CLI + ["view", "--save", "x.rrd", "--zenoh-config", "/nothere.json5"], {}, ["unrecognized arguments: --save"]),
    "sim --cmd-vel-topic gone": (
        [PY, "-m", "services.sim", "--cmd-vel-topic", "/x", "--zenoh-config", "/nothere.json5"], {}, ["unrecognized arguments: --cmd-vel-topic"]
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


def _laughs() -> str:
    """A billion laughs in one field: nine references a level, ten levels (3.5e9 "lol"s from 500 bytes of aliases)."""
    levels = "abcdefghij"
    parts = ["&a [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    parts += [f"&{c} [" + ", ".join([f"*{p}"] * 9) + "]" for p, c in zip(levels, levels[1:])]
    return "room: [[-2, -1.5], [2, -1.5], [2, 1.5], [-2, 1.5]]\nrobot: {x: 0, y: 0}\nname: [" + ", ".join(parts) + "]\n"


def _many_objects(n: int) -> str:
    rows = [f"  - {{label: chair, center: [{-9 + (i % 300) * 0.06:.2f}, {-9 + (i // 300) * 0.04:.2f}], size: [0.01, 0.01, 0.5]}}"
            for i in range(n)]  # fmt: skip
    return "room: [[-10, -10], [10, -10], [10, 10], [-10, 10]]\nrobot: {x: 0, y: 0}\nobjects:\n" + "\n".join(rows) + "\n"


#: Scene files that crashed or hung the loader: (file name, contents, what the one line must say).
SCENES = {
    "unhashable key": ("key.yaml", "? [1, 2]\n: 3\nroom: []\n", "a key must be a plain value, not a list"),
    "100 000 deep, YAML": ("deep.yaml", "room: " + "[" * 100_000 + "]" * 100_000 + "\n", "larger than 64 KiB"),
    "30 000 deep, YAML": ("deep30k.yaml", "room: " + "[" * 30_000 + "]" * 30_000 + "\n", "nested deeper than 16 levels"),
    "30 000 deep, JSON": ("deep30k.json", '{"room": ' + "[" * 30_000 + "]" * 30_000 + "}", "nested deeper than 16 levels"),
    "billion laughs": ("laughs.yaml", _laughs(), "anchors and aliases"),
    "140 000 objects": ("big.yaml", _many_objects(140_000), "larger than 64 KiB"),
    "101 objects": ("crowd.yaml", _many_objects(101), "at most 100"),
}


@pytest.mark.parametrize("case", list(SCENES), ids=list(SCENES))
def test_a_scene_that_hung_or_crashed_the_loader_is_one_short_line(tmp_path, case):
    name, text, what = SCENES[case]
    path = tmp_path / name
    path.write_text(text)
    proc = run(CLI + ["eval", "--scene", str(path)], timeout=30.0)
    refused(proc, "--scene", str(path), what)
    assert len(proc.stderr) < 300, proc.stderr  # nothing of the file's contents quoted at length


@pytest.mark.parametrize("command, bus", [("demo", "--listen"), ("view", "--connect")])
def test_demo_and_view_refuse_the_same_scenes(tmp_path, command, bus):
    path = tmp_path / "laughs.yaml"
    path.write_text(_laughs())
    refused(run(CLI + [command, "--scene", str(path), bus, f"tcp/127.0.0.1:{free_port()}"], timeout=30.0),
            "--scene", "anchors and aliases")  # fmt: skip


def _frames(n: int) -> list[tuple[str, bytes]]:
    import numpy as np

    from common.messages import Frame

    rng = np.random.default_rng(0)
    return [("frames/equirect", Frame.from_image(rng.integers(0, 255, (16, 64, 3), dtype=np.uint8), seq=i, stamp_ns=i + 1).encode())
            for i in range(n)]  # fmt: skip


def test_record_replay_and_view_without_a_router_are_one_line_and_leave_no_file(tmp_path):
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    recording = write_recording(tmp_path / "run.mcap", _frames(3))
    refused(run(CLI + ["record", "--out", str(tmp_path / "new.mcap"), "--connect", nowhere]), "cannot reach zenoh", "reflexnav up")
    refused(run(CLI + ["replay", str(recording), "--connect", nowhere]), "cannot reach zenoh", "reflexnav up")
    refused(run(CLI + ["view", "--headless", "--out", str(tmp_path / "new.rrd"), "--connect", nowhere]), "cannot reach zenoh")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]


def test_replay_refuses_a_corrupt_recording(tmp_path):
    """4 KB of flipped bytes inside a chunk: its CRC fails, nothing is replayed (it replayed 292 messages before)."""
    recording = write_recording(tmp_path / "run.mcap", _frames(300))
    data = bytearray(recording.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 4096] = bytes(b ^ 0xFF for b in data[middle : middle + 4096])
    recording.write_bytes(bytes(data))
    refused(run(CLI + ["replay", str(recording), "--connect", f"tcp/127.0.0.1:{free_port()}"]), str(recording), "corrupt", "crc")


def test_replay_of_a_recording_with_nothing_replayable_is_one_line(tmp_path):
    """An empty topic is no zenoh key (replaying it was a zenoh.ZError traceback)."""
    recording = write_recording(tmp_path / "empty.mcap", [("", b"x")])
    refused(run(CLI + ["replay", str(recording), "--connect", f"tcp/127.0.0.1:{free_port()}"]), "nothing to replay", "empty topic")
