"""Whole system as subprocesses: ``reflexnav up``, ``say``, ``status``, garbage on every key."""

from __future__ import annotations

import asyncio
import math
import os
import re
import signal
import subprocess
import sys
import time

import msgpack
import pytest

from common import keys
from common.messages import ANSWER_REASONS, MESSAGE_FOR_KEY, Scores, Velocity
from tests.helpers import LineReader, Proc, client_bus, endpoint, free_port, processes_with, wait_for

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

SERVICES = ["base", "camera", "clip", "detic", "fusion"]


def reflexnav(*args: str) -> list[str]:
    return [sys.executable, "-m", "common.cli", *args]


@pytest.fixture(scope="module")
def model_args(tiny_clip, tiny_owlvit) -> list[str]:
    """``reflexnav up --args`` giving each scorer a tiny random model saved to disk (no hub here)."""
    clip = tiny_clip
    clip_args = f"--clip-model {clip.name} --clip-model-config {clip.config} --clip-pretrained {clip.checkpoint}"
    detic_args = f"--owlvit-model {tiny_owlvit}"
    return ["--args", f"clip={clip_args} --threads 1 --max-rate-hz 5", "--args", f"detic={detic_args} --max-rate-hz 2"]


@pytest.fixture
def system(model_args):
    port = free_port()
    proc = Proc(reflexnav("up", "--listen", endpoint(port), *model_args))
    yield proc, port
    proc.stop()
    for pid in processes_with(endpoint(port)):
        os.kill(pid, signal.SIGKILL)


async def live_services(port: int) -> list[str]:
    async with client_bus(port) as bus:
        tokens = await bus.alive("health/**")
    return sorted(t.split("/")[1] for t in tokens)


async def wait_all_live(port: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            live = await live_services(port)
        except ConnectionError:
            live = []
        if set(SERVICES) <= set(live):
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"services live after {timeout} s: {live}")
        await asyncio.sleep(0.2)


async def test_up_starts_everything_and_ctrl_c_stops_all(system):
    proc, port = system
    await wait_all_live(port)
    marker = endpoint(port)
    children = processes_with(f"--connect {marker}")
    assert len(children) == len(SERVICES)
    t0 = time.monotonic()
    proc.signal(signal.SIGINT)
    assert proc.wait(timeout=5.0) == 0
    assert time.monotonic() - t0 < 5.0
    await wait_for(lambda: not processes_with(marker), 2.0, "no orphan process")
    out = proc.output()
    for name in SERVICES:
        assert f"{name:<7}| " in out  # each service's log, prefixed


async def test_a_dying_service_stops_the_launcher_with_an_error(system):
    proc, port = system
    await wait_all_live(port)
    victim = [p for p in processes_with(f"--connect {endpoint(port)}") if b"services.detic" in open(f"/proc/{p}/cmdline", "rb").read()]
    os.kill(victim[0], signal.SIGKILL)
    assert proc.wait(timeout=10.0) == 1
    await wait_for(lambda: not processes_with(endpoint(port)), 5.0, "the other services stopped")


async def test_say_is_confirmed_and_status_lists_services(system):
    _, port = system
    await wait_all_live(port)
    ep = endpoint(port)
    said = subprocess.run(reflexnav("say", "--connect", ep, "Go", "to", "the", "kitchen"), capture_output=True, text=True, timeout=30)
    assert said.returncode == 0, said.stderr
    assert "'Go to the kitchen'" in said.stdout and "(held by fusion " in said.stdout
    status = subprocess.run(reflexnav("status", "--connect", ep, "--duration-s", "1"), capture_output=True, text=True, timeout=30)
    assert status.returncode == 0, status.stderr
    for name in SERVICES + ["launcher"]:
        assert f"\n  {name}" in status.stdout
    assert "frames/equirect" in status.stdout and "cmd/velocity" in status.stdout
    # Shared memory on one host, by default: the camera writes its frames into it, and the scorers, once their
    # models are loaded and they subscribe, read them there (status's shared-memory column says so).
    deadline = time.monotonic() + 60.0
    while not ((shm := shm_counts(status.stdout))["clip"][2] > 0 and shm["detic"][2] > 0):
        assert time.monotonic() < deadline, status.stdout
        status = subprocess.run(reflexnav("status", "--connect", ep, "--duration-s", "0.5"), capture_output=True, text=True, timeout=30)
    assert shm["camera"][0] > 0, status.stdout


def shm_counts(status: str) -> dict[str, tuple[int, int, int]]:
    """``reflexnav status``'s shared-memory column: service -> (written, fallen back to the network, received)."""
    line = re.compile(r"\n  (?P<service>\w+) +\S+ +(?:ready|starting) +out (?P<out>\d+), fallback (?P<net>\d+), in (?P<got>\d+)")
    return {m["service"]: (int(m["out"]), int(m["net"]), int(m["got"])) for m in line.finditer(status)}


async def test_an_instruction_flows_from_the_camera_through_both_scorers_to_a_command(system):
    _, port = system
    await wait_all_live(port)
    async with client_bus(port) as bus:
        clip = bus.subscribe_latest(bus.keys.scores_clip, Scores.decode)
        detic = bus.subscribe_latest(bus.keys.scores_detic, Scores.decode)
        velocities = bus.subscribe_latest(bus.keys.cmd_velocity, Velocity.decode)
        said = await asyncio.to_thread(
            subprocess.run, reflexnav("say", "--connect", endpoint(port), "Go to the kitchen"), capture_output=True, text=True, timeout=30
        )
        assert said.returncode == 0, said.stderr
        ins_id = int(said.stdout.split()[1].rstrip(":"))
        for scores in (clip, detic):
            got = await scores.next(timeout=60.0)
            assert got.msg.instruction_id == ins_id and len(got.msg.normalized) == 8
        # Fusion tracks the best sectors; without a laser scan it turns in place (require_scan).
        deadline = time.monotonic() + 30.0
        while (got := await velocities.next(timeout=5.0)).msg.reason not in ANSWER_REASONS:
            assert time.monotonic() < deadline, f"fusion still says {got.msg.reason!r}"
        assert got.msg.linear_x_mps == 0.0


def test_cli_without_router_fails_clearly():
    port = free_port()
    said = subprocess.run(reflexnav("say", "--connect", endpoint(port), "hello"), capture_output=True, text=True, timeout=30)
    assert said.returncode == 2
    assert "cannot reach zenoh" in said.stderr and "reflexnav up" in said.stderr


def garbage_for(name: str) -> list[bytes]:
    """Malformed payloads of every kind for the message of ``name``."""
    cls = MESSAGE_FOR_KEY[name]
    junk = [b"", b"\xff" * 7, os.urandom(64), msgpack.packb([1, 2]), msgpack.packb({"v": 1}), msgpack.packb({"v": 99})]
    if cls.__name__ == "Frame":
        junk.append(msgpack.packb({"v": 1, "seq": 1, "stamp_ns": 1, "width": 10**5, "height": 10**4, "encoding": "rgb8", "data": b"x"}))
        junk.append(msgpack.packb({"v": 1, "seq": 1, "stamp_ns": 1, "width": 2000, "height": 500, "encoding": "jpeg", "data": b"\xff\xd8garbage"}))
        junk.append(msgpack.packb({"v": 1, "seq": 1, "stamp_ns": 1, "width": 64, "height": 16, "encoding": "rgb8", "data": b"\0" * 64 * 16 * 3}))
    if cls is Velocity:
        junk.append(msgpack.packb({"v": 1, "stamp_ns": 1, "linear_x_mps": math.nan, "linear_y_mps": 0.0, "angular_z_radps": math.inf}))
    return junk


async def test_garbage_on_every_key_never_kills_a_service(system):
    proc, port = system
    await wait_all_live(port)
    async with client_bus(port) as bus:
        velocities = bus.subscribe_latest(bus.keys.cmd_velocity, Velocity.decode)
        for _ in range(5):
            for name in keys.ALL_KEYS:
                for junk in garbage_for(name):
                    bus.put(name, junk)
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.0)
        assert proc.alive()
        assert set(SERVICES) <= set(await live_services(port))
        # Fusion is still ticking and never commanded motion from garbage.
        got = await velocities.next(timeout=5.0)
        assert got.msg.is_zero
    # Every service is still there (a service's passing child, forked but not yet exec'd, may show a moment).
    await wait_for(lambda: len(processes_with(f"--connect {endpoint(port)}")) == len(SERVICES), 5.0, "the five services")
    # ... and reflexnav status shows what each service dropped.
    status = subprocess.run(reflexnav("status", "--connect", endpoint(port), "--duration-s", "0.5"),
                            capture_output=True, text=True, timeout=30)  # fmt: skip
    fusion = next(line for line in status.stdout.splitlines() if line.strip().startswith("fusion "))
    dropped = re.search(r"(?:off|in \d+) +(\d+)", fusion)  # after the shared-memory column
    assert dropped and int(dropped[1]) > 0 and "cmd/estop" in fusion, status.stdout


async def wait_line(out: LineReader, text: str, proc: Proc, timeout: float) -> None:
    await wait_for(lambda: out.has(text) or not proc.alive(), timeout, f"{text!r} in the launcher's output")
    assert out.has(text), out.text()


async def test_up_says_when_the_system_is_ready_and_status_shows_readiness(model_args):
    port = free_port()
    proc = Proc(reflexnav("up", "--listen", endpoint(port), *model_args))
    out = LineReader(proc)
    try:
        await wait_line(out, "system ready: camera, clip, detic, fusion, base", proc, 120.0)
        ep = endpoint(port)
        status = subprocess.run(reflexnav("status", "--connect", ep, "--duration-s", "0.5", "--require", "clip,detic,fusion,base,camera"),
                                capture_output=True, text=True, timeout=30)  # fmt: skip
        assert status.returncode == 0, status.stdout + status.stderr
        assert status.stdout.count(" ready ") >= 6, status.stdout  # five services and the launcher
        assert "e-stop:      released" in status.stdout and "instruction: none yet" in status.stdout, status.stdout
        said = subprocess.run(reflexnav("say", "--connect", ep, "go"), capture_output=True, text=True, timeout=30)
        assert said.returncode == 0, said.stderr
        status = subprocess.run(reflexnav("status", "--connect", ep, "--duration-s", "0.5"), capture_output=True, text=True, timeout=30)
        assert re.search(r"instruction: \d+: 'go'", status.stdout) and re.search(r"fusion: +\w+", status.stdout), status.stdout
        assert "\x1b[" not in out.text()  # no colour codes in the prefixed output
    finally:
        proc.stop()
        for pid in processes_with(endpoint(port)):
            os.kill(pid, signal.SIGKILL)


def test_status_require_waits_for_readiness_not_liveness():
    """A live service that is still starting (a scorer loading its model) is not ready: --require says which."""
    port = free_port()

    async def scenario() -> tuple[int, str]:
        from tests.helpers import router_bus

        async with router_bus(port) as bus:
            bus.declare_token(bus.keys.health("clip", "box-1"))  # live, model still loading: no ready token
            proc = await asyncio.create_subprocess_exec(
                *reflexnav("status", "--connect", endpoint(port), "--duration-s", "0.1", "--require", "clip"),
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
            )  # fmt: skip
            text, _ = await asyncio.wait_for(proc.communicate(), 30.0)
            return proc.returncode, text.decode()

    rc, text = asyncio.run(scenario())
    assert rc == 1 and "not ready: clip (live, still starting)" in text, text


def test_up_ignores_the_client_commands_connect_variable(monkeypatch):
    """REFLEXNAV_CONNECT, exported for say/status, must not make up's own router dial (itself)."""
    from common.cli import build_parser

    monkeypatch.setenv("REFLEXNAV_CONNECT", "tcp/127.0.0.1:7447")
    for command in (["up"], ["router"], ["up", "--listen", "tcp/127.0.0.1:7447"]):
        args = build_parser().parse_args(command)
        args.prepare(args)
        assert args.router_options.connect == (), command
    args = build_parser().parse_args(["status"])  # the client commands still take it
    from common.zconfig import bus_options_from_args

    assert bus_options_from_args(args).connect == ("tcp/127.0.0.1:7447",)


def test_up_profile_sim_is_the_simulated_system():
    from common.cli import build_parser
    from services.sim.experiment import SYSTEM, system_setup

    args = build_parser().parse_args(["up", "--profile", "sim", "--args", "sim=--scene advanced"])
    args.prepare(args)
    assert args.plan.services == SYSTEM
    expected = system_setup("basic").args
    for name in SYSTEM:
        extra = ("--scene", "advanced") if name == "sim" else ()
        assert args.plan.extra_args.get(name, ()) == expected[name] + extra, name
    args = build_parser().parse_args(["up", "--profile", "sim", "--services", "sim,fusion,base"])
    args.prepare(args)
    assert args.plan.services == ("sim", "fusion", "base")


async def test_up_profile_sim_drives_on_the_operators_instruction():
    port = free_port()
    proc = Proc(reflexnav("up", "--profile", "sim", "--listen", endpoint(port)))
    out = LineReader(proc)
    try:
        await wait_line(out, "system ready: sim, clip, detic, fusion, base", proc, 120.0)
        async with client_bus(port) as bus:
            velocities = bus.subscribe_latest(bus.keys.cmd_velocity, Velocity.decode)
            said = await asyncio.to_thread(subprocess.run, reflexnav("say", "--connect", endpoint(port), "Go to the kitchen"),
                                           capture_output=True, text=True, timeout=30)  # fmt: skip
            assert said.returncode == 0 and "(held by fusion " in said.stdout, said.stdout + said.stderr
            deadline = time.monotonic() + 30.0
            while not (got := await velocities.next(timeout=5.0)).msg.linear_x_mps > 0:
                assert time.monotonic() < deadline, f"fusion never drove: {got.msg}"
    finally:
        proc.stop()
        for pid in processes_with(endpoint(port)):
            os.kill(pid, signal.SIGKILL)


def test_up_prints_every_scorers_hint_before_stopping(tmp_path):
    """Offline, both scorers' weights (named by hub name) missing from the cache: each says how to provide them
    once it finds out, whichever finds out first, then up stops (exit 1)."""
    port = free_port()
    proc = Proc(reflexnav("up", "--listen", endpoint(port), "--services", "clip,detic,fusion"),
                env={"HF_HOME": str(tmp_path / "hf"), "HF_HUB_OFFLINE": "1"})  # fmt: skip
    try:
        assert proc.wait(120.0) == 1
    finally:
        proc.stop()
    out = proc.output()
    assert "clip   | " in out and "detic  | " in out, out
    clip_lines = [line for line in out.splitlines() if line.startswith("clip ") and "cannot load the CLIP model" in line]
    detic_lines = [line for line in out.splitlines() if line.startswith("detic ") and "cannot start" in line]
    assert clip_lines and detic_lines, out
    assert "Traceback" not in out, out
