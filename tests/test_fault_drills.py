"""Fault drills (issue 12): a moving simulated robot, services as processes, real zenoh on loopback.

The system is the one the real-time evaluation runs (services/sim/realtime.py:
``system_setup`` for the arguments, ``ServiceProcesses`` to start them): the
simulator behind the Fetch's ROS 1 bridge keys, the base bridge (``--base
ros1``), fusion, and both scorers on the simulator's stand-in perception
(``--clip-backend oracle``, ``--detector oracle``), each a zenoh client of a
``reflexnav router`` process; fusion and the base read a zenoh config file, as
on the robot. The scene is a 52 m corridor with a refrigerator in a kitchen
at its far end, and both scorers split the band in 9 sectors, so one sector
looks straight ahead: the robot drives straight toward the kitchen at fusion's
0.3 m/s, in every fusion mode, for as long as every drill needs.

The test process is the observer, a client of the same router as the robot's
ROS bridge would be: it records ``cmd/velocity`` (fusion's stamp and the
arrival), the bridge's ``cmd_vel`` key (what reaches the robot), ``sim/truth``
(the robot's actual speed), the liveliness tokens and the services' logs.
Each drill prints its figures (``pytest -s``) and bounds them: the contract's
figure (``stale_after_ms``, the robot's command timeout, one period) plus
``SLACK_S`` for scheduling on a loaded 2-core host. On a robot the scorers run
on their GPU box and a flood comes from another host; here they share two
cores with fusion and the base, so they run at a lower priority
(``SCORER_NICE``, the flood's sender too) and yield the CPU to the robot's
processes, as separate hosts would. Drills that need no robot (shutdown,
clock skew) run small systems of their own, the test playing the scorers and
the laser.

The measured figures and what they mean: docs/design.md ("Safety rules",
"Fault drills") and docs/fetch.md ("When the router or the network goes down").
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
import pytest_asyncio

from common.bus import Traffic, ZenohBus
from common.instruction import CurrentInstruction
from common.keys import SIM_TRUTH, Keys
from common.messages import FrameBuffer, Instruction, Scan, Scores, SimTruth, Velocity
from common.sectors import sector_yaws
from common.zconfig import MAX_MESSAGE_BYTES, BusOptions, zenoh_config
from services.base.ros import Ros1Codec
from services.fusion.service import Settings as FusionSettings
from services.sim.experiment import SYSTEM, system_setup
from services.sim.realtime import ServiceProcesses
from services.sim.robot import RobotLimits
from services.sim.rosio import bridge_keys
from services.sim.service import Settings as SimSettings
from tests.helpers import (
    REPO,
    LineReader,
    Proc,
    RosSide,
    endpoint,
    free_port,
    processes_with,
    wait_alive,
    wait_for,
)

pytestmark = [pytest.mark.slow, pytest.mark.zenoh, pytest.mark.asyncio(loop_scope="module")]

#: The contract's figures, read from the services' own defaults.
STALE_S = FusionSettings().stale_after_ms / 1000.0  # 1.0
FUSION_PERIOD_S = 1.0 / FusionSettings().rate_hz  # 0.1
FUSION_HZ = FusionSettings().rate_hz
SPEED_MPS = FusionSettings().linear_speed_mps  # 0.3
ROBOT_TIMEOUT_S = SimSettings().cmd_timeout_ms / 1000.0  # 0.25, the Fetch's base controller
ROBOT_DECEL_MPS2 = RobotLimits().max_linear_accel_mps2  # 0.75
#: Allowance for scheduling on a loaded 2-core machine (eight processes and zenoh's threads).
SLACK_S = 0.15
#: Scores lost -> the robot at rest: fusion's zero, then the base's ramp at its limit (0.75 m/s^2), then at most
#: one truth period.
AT_REST_BOUND_S = STALE_S + FUSION_PERIOD_S + SPEED_MPS / ROBOT_DECEL_MPS2 + 0.1 + SLACK_S
#: The robot is "at speed" (tracking) above this, as sim/truth reports its speed.
MOVING_MPS = 0.9 * SPEED_MPS
#: Nine sectors: one looks straight ahead, so the robot drives straight down the corridor.
N_SPLIT = "9"
#: Where the corridor is used up: 10 m before the refrigerator, the robot still sees it in one sector only.
CORRIDOR_END_M = 39.0
INSTRUCTION = "Go to the kitchen"
SCORERS = ("clip", "detic")
#: On a robot the scorers run on their own GPU box; on this host they share two cores with fusion and the
#: base, so they run at a lower priority, as a flood's sender does (it comes from another host too).
SCORER_NICE = 5

CORRIDOR = {
    "name": "corridor",
    "room": [[-2.0, -1.5], [50.0, -1.5], [50.0, 1.5], [-2.0, 1.5]],
    "wall_height_m": 2.4,
    "objects": [{"label": "refrigerator", "center": [49.6, 0.0], "size": [0.7, 2.8, 2.0], "color": [232, 232, 226]}],
    "regions": [{"name": "kitchen", "polygon": [[40.0, -1.0], [50.0, -1.0], [50.0, 1.0], [40.0, 1.0]]}],
    "robot": {"x": 0.0, "y": 0.0, "yaw": 0.0, "radius": 0.3, "camera_height_m": 1.2},
    "tasks": [{"instruction": INSTRUCTION, "target": [48.5, 0.0], "success_radius": 0.5}],
}


def router_command(ep: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "common.cli", "router", "--listen", ep, *extra]


def rss_mb(pid: int) -> float:
    """VmRSS of ``pid`` in MB (0 once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` so far (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.05)
        return s.connect_ex(("127.0.0.1", port)) == 0


def windows_hz(stamps_ns: list[int], start_ns: int, end_ns: int) -> list[int]:
    """Messages per whole 1 s window of [start, end), by their stamps."""
    n = int((end_ns - start_ns) // 1_000_000_000)
    counts = [0] * n
    for s in stamps_ns:
        i = (s - start_ns) // 1_000_000_000
        if 0 <= i < n:
            counts[i] += 1
    return counts


def largest_gap_s(times: list[float]) -> float:
    return max((b - a for a, b in zip(times, times[1:])), default=float("inf"))


def figures_line(title: str, figures: dict[str, Any]) -> str:
    def fmt(v: Any) -> str:
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    return f"\n[{title}] " + "; ".join(f"{k}: {fmt(v)}" for k, v in figures.items())


# -- what the observer records ---------------------------------------------------------------------


class Tape:
    """Decoded messages of one key with their arrival (monotonic s, wall ns), recorded on zenoh's threads."""

    def __init__(self, decode: Callable[[bytes], Any]) -> None:
        self.decode = decode
        self._lock = threading.Lock()
        self.items: list[tuple[float, int, Any]] = []

    def on_payload(self, key: str, payload: bytes) -> None:
        msg = self.decode(payload)
        with self._lock:
            self.items.append((time.monotonic(), time.time_ns(), msg))

    def all(self) -> list[tuple[float, int, Any]]:
        with self._lock:
            return list(self.items)

    def last(self) -> Any | None:
        with self._lock:
            return self.items[-1][2] if self.items else None


def velocities_after(tape: Tape, stamp_ns: int) -> list[Velocity]:
    return [m for _, _, m in tape.all() if m.stamp_ns >= stamp_ns]


def truths_after(tape: Tape, stamp_ns: int) -> list[SimTruth]:
    return [m for _, _, m in tape.all() if m.frame_stamp_ns >= stamp_ns]


async def first(find: Callable[[], Any], timeout: float, what: str, check: Callable[[], None] | None = None) -> Any:
    """The first non-None ``find()``, polled; AssertionError naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        found = find()
        if found is not None:
            return found
        if check is not None:
            check()
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for: {what}")
        await asyncio.sleep(0.01)


def first_of(items: list[Any], pred: Callable[[Any], bool]) -> Any | None:
    return next((m for m in items if pred(m)), None)


# -- the simulated system --------------------------------------------------------------------------


#: Fusion tracking on both scorers.
ALL_TRACKING = lambda v: v.mode == "all" and v.reason == "track"  # noqa: E731
#: Freezes drill 4c may take to see its premise (holders that disagree just after the thaw).
PREMISE_TRIES = 3


class Rig:
    """The router and the simulated system as processes, and the observer's session."""

    def __init__(self, log_dir: Path, scene: Path, client_config: Path) -> None:
        self.port = free_port()
        self.ep = endpoint(self.port)
        self.log_dir = log_dir
        # Fusion and the base read a zenoh config file, as on the robot (deploy/zenoh/robot-*.json5): the
        # project's connect retry must hold for them too, not only for sessions built from flags.
        config = ("--zenoh-config", str(client_config))
        scorer = ("--n-split", N_SPLIT)
        extra = {"clip": scorer, "detic": scorer, "fusion": config, "base": config}
        self.setup = system_setup(str(scene), extra=extra)
        self.setup.check()
        self.procs = ServiceProcesses(self.ep, log_dir)
        self.router: asyncio.subprocess.Process | None = None
        self.bus: ZenohBus | None = None
        self.velocity = Tape(Velocity.decode)
        self.truth = Tape(SimTruth.decode)
        self.ros = RosSide()
        self._ins_id = 0
        self.instruction: Instruction | None = None

    # processes
    async def start_router(self) -> int:
        """Start ``reflexnav router`` on the rig's port; the wall clock (ns) when it listens."""
        with open(self.log_dir / "router.log", "ab") as out:
            self.router = await asyncio.create_subprocess_exec(
                *router_command(self.ep), stdin=asyncio.subprocess.DEVNULL, stdout=out, stderr=asyncio.subprocess.STDOUT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True,
            )  # fmt: skip
        await first(lambda: True if port_open(self.port) else None, 30.0, "the router listens")
        return time.time_ns()

    def kill_router(self, signum: int) -> None:
        assert self.router is not None
        self.router.send_signal(signum)

    async def start(self, name: str) -> None:
        await self.procs.start(name, self.setup.of(name))
        if name in SCORERS:  # they run on the GPU box, not on the robot's CPU: here they yield it to the rest
            os.setpriority(os.PRIO_PROCESS, self.pid(name), SCORER_NICE)

    def pid(self, name: str) -> int:
        return self.procs.children[name].pid

    def signal(self, name: str, signum: int) -> None:
        """Send ``signum`` to a service; one that dies of it is not a failure of the rig."""
        if signum in (signal.SIGKILL, signal.SIGTERM):
            self.procs._stopping.add(name)
        os.kill(self.pid(name), signum)

    def check(self) -> None:
        self.procs.check()
        assert self.router is not None and self.router.returncode is None, "the router died"

    async def first_velocity(
        self, since_ns: int, pred: Callable[[Velocity], bool], timeout: float, what: str, *, check: bool = True
    ) -> Velocity:
        """Fusion's first command stamped after ``since_ns`` that ``pred`` accepts (AssertionError naming ``what``
        after ``timeout`` s); with ``check``, every process is checked alive while waiting."""
        return await first(
            lambda: first_of(velocities_after(self.velocity, since_ns), pred), timeout, what, self.check if check else None
        )

    def log(self, name: str) -> str:
        return self.procs.log_path(name).read_text(errors="replace")

    def pids(self) -> dict[str, int]:
        assert self.router is not None
        return {**{name: p.pid for name, p in self.procs.children.items()}, "router": self.router.pid}

    def rss(self) -> dict[str, float]:
        out = {name: rss_mb(p.pid) for name, p in self.procs.children.items()}
        assert self.router is not None
        out["router"] = rss_mb(self.router.pid)
        return out

    # the observer
    async def open_observer(self) -> None:
        opts = BusOptions(mode="client", connect=(self.ep,))
        self.bus = ZenohBus(zenoh_config(opts), keys=Keys(), open_retry=True, describe=self.ep)
        await self.bus.__aenter__()
        bus = self.bus
        bus.tap(bus.keys.cmd_velocity, self.velocity.on_payload)
        bus.tap(bus.keys.key(SIM_TRUTH), self.truth.on_payload)
        for key in bridge_keys(Ros1Codec()).cmd_vel:
            bus.tap(key, self.ros.on_payload)
        self.tokens = bus.watch_tokens(bus.keys.health_all)

    def live(self) -> set[str]:
        return {t.split("/")[-2] for t in self.tokens.members}

    async def instruct(self, text: str, mode: str = "") -> Instruction:
        """Give an instruction and wait until a holder (the router, fusion, a scorer) answers with it."""
        assert self.bus is not None
        self._ins_id = max(self._ins_id + 1, time.time_ns() // 1_000_000)
        ins = Instruction(id=self._ins_id, text=text, stamp_ns=time.time_ns(), mode=mode)
        self.instruction = ins
        deadline = time.monotonic() + 20.0
        while True:
            self.bus.put(self.bus.keys.cmd_instruction, ins, Traffic.CONTROL)
            held = await self.bus.query(self.bus.keys.cmd_instruction, Instruction.decode, timeout_s=0.5)
            if any(r.msg.id == ins.id for r in held):
                return ins
            assert time.monotonic() < deadline, f"nobody took instruction {ins.id}"
            self.check()

    def moving(self, since_ns: int | None = None) -> SimTruth | None:
        """The first truth (since ``since_ns``) with the robot driving at its tracking speed."""
        since = since_ns if since_ns is not None else time.time_ns() - 300_000_000
        return first_of(truths_after(self.truth, since), lambda t: t.linear_mps >= MOVING_MPS)

    async def ensure_moving(self, timeout: float = 60.0) -> None:
        """Every service up, the current instruction the kitchen, the robot driving in mode all."""
        ins = self.instruction
        if ins is None or ins.text != INSTRUCTION:
            await self.instruct(INSTRUCTION)

        def driving() -> bool | None:
            v = self.velocity.last()
            ok = v is not None and v.mode == "all" and v.reason == "track" and v.linear_x_mps > 0.0
            return True if ok and self.moving() is not None else None

        await first(driving, timeout, "the robot driving in mode all", self.check)
        truth = self.truth.last()
        used_up = truth is None or truth.collided or truth.x_m >= CORRIDOR_END_M
        assert not used_up, f"the corridor is used up: {truth}"

    async def close(self) -> None:
        with contextlib.suppress(Exception):
            if self.bus is not None:
                self.bus.put(
                    self.bus.keys.cmd_instruction, Instruction(self._ins_id + 1, "", time.time_ns()), Traffic.CONTROL
                )
                await asyncio.sleep(0.1)
        await self.procs.stop_all()
        if self.bus is not None:
            await self.bus.close()
        if self.router is not None and self.router.returncode is None:
            self.router.send_signal(signal.SIGTERM)
            try:
                await asyncio.wait_for(self.router.wait(), 5.0)
            except TimeoutError:
                self.router.kill()
                await self.router.wait()


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def rig(tmp_path_factory):
    work = tmp_path_factory.mktemp("drills")
    scene = work / "corridor.json"
    scene.write_text(json.dumps(CORRIDOR))
    client_config = work / "client.json5"
    client_config.write_text('{ mode: "client", scouting: { multicast: { enabled: false } } }\n')
    rig = Rig(work / "logs", scene, client_config)
    t0 = time.monotonic()
    try:
        await rig.start_router()
        await rig.open_observer()
        for name in SYSTEM:
            await rig.start(name)
        await rig.ensure_moving(timeout=120.0)
        print(f"\n[rig] the system is up and driving after {time.monotonic() - t0:.1f} s; logs in {rig.log_dir}")
        yield rig
    finally:
        await rig.close()


# -- 1. CLIP killed: fusion on Detic alone, then mode ALL again ----------------------------------------


async def test_clip_killed_fusion_falls_back_to_detic_and_all_resumes_on_restart(rig: Rig):
    await rig.ensure_moving()
    figures: dict[str, Any] = {}
    log_start = len(rig.log("fusion"))
    t_kill = time.time_ns()
    rig.signal("clip", signal.SIGKILL)
    fallback = await rig.first_velocity(t_kill, lambda v: v.mode != "all", STALE_S + 3.0, "fusion leaves mode all")
    figures["kill -> fallback (s)"] = (fallback.stamp_ns - t_kill) / 1e9
    assert fallback.mode == "all:detic" and fallback.reason == "track", fallback
    assert (fallback.stamp_ns - t_kill) / 1e9 <= STALE_S + FUSION_PERIOD_S + SLACK_S, figures
    # Nothing stale on the way: fusion went straight from both modalities to Detic alone.
    between = [v for v in velocities_after(rig.velocity, t_kill) if v.stamp_ns <= fallback.stamp_ns]
    assert all(v.reason == "track" for v in between), {v.reason for v in between}
    await wait_for(
        lambda: "clip stale, falling back to detic" in rig.log("fusion")[log_start:], 5.0, "fusion logs the fallback"
    )
    # On Detic alone the robot still drives toward the refrigerator it detects.
    await rig.first_velocity(
        fallback.stamp_ns, lambda v: v.mode == "all:detic" and v.linear_x_mps > 0, 5.0, "driving on Detic alone", check=False
    )

    t_restart = time.time_ns()
    await rig.start("clip")
    again = await rig.first_velocity(t_restart, ALL_TRACKING, 90.0, "mode all again after CLIP's restart")
    figures["restart -> mode all (s)"] = (again.stamp_ns - t_restart) / 1e9
    await wait_for(lambda: "clip" in rig.live(), 10.0, "clip's token")
    print(figures_line("drill 1: CLIP killed", figures))


# -- 2. both scorers killed: fusion commands zero --------------------------------------------------


async def test_both_scorers_killed_commands_zero_within_stale_after(rig: Rig):
    await rig.ensure_moving()
    figures: dict[str, Any] = {}
    t_mono, t_kill = time.monotonic(), time.time_ns()
    rig.signal("clip", signal.SIGKILL)
    rig.signal("detic", signal.SIGKILL)
    zero = await rig.first_velocity(t_kill, lambda v: v.is_zero, STALE_S + 3.0, "fusion commands zero")
    figures["kill -> fusion commands zero (s)"] = (zero.stamp_ns - t_kill) / 1e9
    assert zero.reason == "stale", zero
    assert (zero.stamp_ns - t_kill) / 1e9 <= STALE_S + FUSION_PERIOD_S + SLACK_S, figures
    on_robot = await rig.ros.first(t_mono, lambda s: s.zero, "zero on the robot's cmd_vel", timeout=5.0)
    figures["kill -> zero on cmd_vel (s)"] = on_robot.t - t_mono
    rest = await first(
        lambda: first_of(truths_after(rig.truth, t_kill), lambda t: t.linear_mps == 0.0), 5.0, "the robot at rest"
    )
    figures["kill -> robot at rest (s)"] = (rest.frame_stamp_ns - t_kill) / 1e9
    assert figures["kill -> robot at rest (s)"] <= AT_REST_BOUND_S, figures
    # Stays stale while the scorers are gone.
    await asyncio.sleep(1.0)  # a window to observe
    later = velocities_after(rig.velocity, zero.stamp_ns)
    assert later and all(v.is_zero and v.reason == "stale" for v in later)

    t_restart = time.time_ns()
    await rig.start("clip")
    await rig.start("detic")
    await rig.ensure_moving(timeout=90.0)
    moving = rig.moving(t_restart)
    assert moving is not None
    figures["restart -> moving again (s)"] = (moving.frame_stamp_ns - t_restart) / 1e9
    print(figures_line("drill 2: both scorers killed", figures))


# -- 3. the router killed under a moving robot, back after 3 s --------------------------------------


async def test_router_killed_robot_stops_services_reconnect_and_motion_resumes(rig: Rig):
    await rig.ensure_moving()
    figures: dict[str, Any] = {}
    pids = {name: rig.pid(name) for name in SYSTEM}
    before = rig.truth.last()
    assert before is not None and before.linear_mps >= MOVING_MPS
    t_kill = time.time_ns()
    rig.kill_router(signal.SIGKILL)
    await rig.router.wait()
    await asyncio.sleep(3.0)  # the outage itself (the scenario), not a synchronisation
    t_back = await rig.start_router()
    figures["router down (s)"] = (t_back - t_kill) / 1e9

    # Every service reconnects by itself: their tokens are back (as the observer, itself reconnecting, sees them).
    await first(
        lambda: True if set(SYSTEM) <= rig.live() else None, 10.0, f"every token back (live: {rig.live()})", rig.check
    )
    figures["return -> every service's token back (s)"] = (time.time_ns() - t_back) / 1e9
    seen = await first(
        lambda: first_of(truths_after(rig.truth, t_back), lambda t: True), 5.0, "a truth again", rig.check
    )
    figures["return -> first truth seen (s)"] = (seen.frame_stamp_ns - t_back) / 1e9
    resumed = await first(
        lambda: first_of(truths_after(rig.truth, t_back), lambda t: t.linear_mps > 0.0),
        10.0,
        "the robot moving again",
        rig.check,
    )
    figures["return -> robot moving again (s)"] = (resumed.frame_stamp_ns - t_back) / 1e9
    at_speed = await first(lambda: rig.moving(t_back), 10.0, "the robot at speed again", rig.check)
    figures["return -> robot at speed again (s)"] = (at_speed.frame_stamp_ns - t_back) / 1e9
    assert {name: rig.pid(name) for name in SYSTEM} == pids, "a service was restarted"
    assert all(p.returncode is None for p in rig.procs.children.values())

    # While the router was down nothing reached the robot, and its own command timeout stopped it.
    # The observer is cut off too, so the proof is physical: how far the robot went after the router died.
    rest = first_of(truths_after(rig.truth, t_back), lambda t: True)
    at_rest_on_return = rest.linear_mps == 0.0
    v0 = before.linear_mps
    path_at_kill = before.path_m + v0 * (t_kill - before.frame_stamp_ns) / 1e9
    blind_m = rest.path_m - path_at_kill
    ramp_m = v0 * v0 / (2 * ROBOT_DECEL_MPS2)
    kept_speed_s = (blind_m - ramp_m) / v0  # it drove on at v0 this long, then braked at the robot's limit
    figures["driven after the router died (m)"] = blind_m
    figures["kill -> robot's command zeroed (s, from the distance)"] = kept_speed_s
    figures["kill -> robot at rest (s, from the distance)"] = kept_speed_s + v0 / ROBOT_DECEL_MPS2
    print(figures_line("drill 3: router killed", figures))
    assert at_rest_on_return, f"the robot was moving when the router came back: {rest}"
    assert kept_speed_s <= ROBOT_TIMEOUT_S + SLACK_S, figures
    assert figures["return -> robot moving again (s)"] <= 1.0, figures


async def test_the_connect_retry_holds_for_every_service_session_with_or_without_a_config_file(tmp_path):
    """The project's connect retry (common/zconfig.py) is in the config every service opens its session with."""
    from common.service import parse_service_args
    from common.zconfig import CONNECT_RETRY
    from services.sim.experiment import settings_class

    plain = tmp_path / "plain.json5"
    plain.write_text('{ mode: "client" }\n')
    own = tmp_path / "own.json5"
    own.write_text(
        '{ mode: "client", connect: { retry: { period_init_ms: 1000, period_max_ms: 4000, period_increase_factor: 2 } } }\n'
    )
    ours = zenoh_config(BusOptions()).get_json("connect/retry")
    assert json.loads(ours) == json.loads(
        zenoh_config(BusOptions(cfg=(f"connect/retry:{CONNECT_RETRY}",))).get_json("connect/retry")
    )
    for name in SYSTEM:
        for extra, expected in (
            ((), ours),
            (("--zenoh-config", str(plain)), ours),
            (("--zenoh-config", str(own)), None),
        ):
            *_, config, _ = parse_service_args(name, settings_class(name), ["--connect", "tcp/127.0.0.1:7447", *extra])
            retry = json.loads(config.get_json("connect/retry"))
            if expected is None:  # a file that says how to retry is obeyed
                assert retry["period_init_ms"] == 1000, (name, retry)
            else:
                assert retry == json.loads(expected), (name, extra, retry)


# -- 4. scorers frozen (SIGSTOP 3 s), as a partitioned GPU box ------------------------------------------


async def test_one_scorer_frozen_fusion_falls_back_and_all_resumes(rig: Rig):
    await rig.ensure_moving()
    figures: dict[str, Any] = {}
    t_stop = time.time_ns()
    rig.signal("clip", signal.SIGSTOP)
    try:
        fallback = await rig.first_velocity(
            t_stop, lambda v: v.mode != "all", STALE_S + 2.5, "fusion leaves mode all", check=False
        )
        figures["freeze -> fallback (s)"] = (fallback.stamp_ns - t_stop) / 1e9
        assert fallback.mode == "all:detic" and fallback.reason == "track" and fallback.linear_x_mps > 0, fallback
        assert (fallback.stamp_ns - t_stop) / 1e9 <= STALE_S + FUSION_PERIOD_S + SLACK_S, figures
        await asyncio.sleep(max(0.0, 3.0 - (time.time_ns() - t_stop) / 1e9))  # the freeze lasts 3 s
    finally:
        t_cont = time.time_ns()
        rig.signal("clip", signal.SIGCONT)
    again = await rig.first_velocity(t_cont, ALL_TRACKING, 10.0, "mode all again")
    figures["thaw -> mode all (s)"] = (again.stamp_ns - t_cont) / 1e9
    print(figures_line("drill 4a: CLIP frozen 3 s", figures))
    assert figures["thaw -> mode all (s)"] <= 2.0, figures


async def test_both_scorers_frozen_fusion_stops_driving_and_resumes(rig: Rig):
    await rig.ensure_moving()
    figures: dict[str, Any] = {}
    t_stop = time.time_ns()
    rig.signal("clip", signal.SIGSTOP)
    rig.signal("detic", signal.SIGSTOP)
    try:
        zero = await rig.first_velocity(t_stop, lambda v: v.is_zero, STALE_S + 2.5, "fusion commands zero", check=False)
        figures["freeze -> fusion commands zero (s)"] = (zero.stamp_ns - t_stop) / 1e9
        assert zero.reason == "stale", zero
        rest = await first(
            lambda: first_of(truths_after(rig.truth, t_stop), lambda t: t.linear_mps == 0.0), 3.0, "the robot at rest"
        )
        figures["freeze -> robot at rest (s)"] = (rest.frame_stamp_ns - t_stop) / 1e9
        await asyncio.sleep(max(0.0, 3.0 - (time.time_ns() - t_stop) / 1e9))  # the freeze lasts 3 s
        held = velocities_after(rig.velocity, zero.stamp_ns)
        assert held and all(v.is_zero and v.reason == "stale" for v in held), "fusion drove on frozen scorers"
    finally:
        t_cont = time.time_ns()
        rig.signal("clip", signal.SIGCONT)
        rig.signal("detic", signal.SIGCONT)
    track = await rig.first_velocity(t_cont, lambda v: v.reason == "track" and v.linear_x_mps > 0, 10.0, "fusion drives again")
    figures["thaw -> fusion drives (s)"] = (track.stamp_ns - t_cont) / 1e9
    moving = await first(lambda: rig.moving(t_cont), 10.0, "the robot moving again", rig.check)
    figures["thaw -> robot at speed (s)"] = (moving.frame_stamp_ns - t_cont) / 1e9
    print(figures_line("drill 4b: both scorers frozen 3 s", figures))
    assert figures["freeze -> fusion commands zero (s)"] <= STALE_S + FUSION_PERIOD_S + SLACK_S, figures
    assert figures["freeze -> robot at rest (s)"] <= AT_REST_BOUND_S, figures
    assert figures["thaw -> fusion drives (s)"] <= 2.0, figures


async def test_instructions_missed_while_the_scorers_are_frozen_reach_them_after_the_thaw(rig: Rig):
    """Frozen scorers (a GPU box cut off) miss the operator's newest instructions: once back, they catch up by themselves.

    While the scorers are frozen, frames pile up on their links and instructions sent meanwhile are dropped
    on the way (a 2 s burst at 10,000/s makes sure of it), so just after the thaw the holders (fusion, the
    scorers, this test's bus) disagree: each holds the newest that reached it, the scorers an older one,
    whose scores fusion ignores. That is the drill's premise. It does not arise every time: with a core kept
    busy, a thawed scorer sometimes caught up before it answered the probe, or the flood's last ids were
    dropped on every link alike, or no holder answered the probe in time. So the freeze is tried up to
    :data:`PREMISE_TRIES` times, and when the premise never arises the drill is skipped, saying so, rather
    than passed. Every holder asks the others again every second (common/instruction.py), so all of them
    take the newest any of them holds, and mode all resumes.
    """
    figures: dict[str, Any] = {}
    for attempt in range(1, PREMISE_TRIES + 1):
        await rig.ensure_moving()
        t_stop = time.time_ns()
        rig.signal("clip", signal.SIGSTOP)
        rig.signal("detic", signal.SIGSTOP)
        try:
            _, _, report = await run_flooder(
                rig, "--kind", "instructions", "--rate-hz", "10000", "--priority", "real-time", "--seconds", "2",
                "--first-id", str(rig._ins_id + 1),
            )  # fmt: skip
            rig._ins_id = report["last_id"]
            rig.instruction = Instruction(report["last_id"], INSTRUCTION, time.time_ns())
            await asyncio.sleep(max(0.0, 3.0 - (time.time_ns() - t_stop) / 1e9))
        finally:
            t_cont = time.time_ns()
            rig.signal("clip", signal.SIGCONT)
            rig.signal("detic", signal.SIGCONT)
        held = [r.msg.id for r in await rig.bus.query(rig.bus.keys.cmd_instruction, Instruction.decode, timeout_s=2.0)]
        figures[f"try {attempt}: ids held just after the thaw (behind the newest sent)"] = sorted(report["last_id"] - i for i in held)
        if len(set(held)) > 1:
            break
    else:
        pytest.skip(f"drill 4c's premise (holders that disagree just after the thaw) did not arise: {figures}")
    track = await rig.first_velocity(t_cont, ALL_TRACKING, 10.0, "fusion tracks on both scorers again")
    figures["thaw -> mode all (s)"] = (track.stamp_ns - t_cont) / 1e9
    newest, deadline = max(held), time.monotonic() + 10.0
    while True:
        now_held = [r.msg.id for r in await rig.bus.query(rig.bus.keys.cmd_instruction, Instruction.decode, timeout_s=1.0)]
        if len(now_held) >= len(held) and min(now_held) >= newest:
            break
        assert time.monotonic() < deadline, f"holders still behind the newest held ({newest}): {sorted(now_held)}; {figures}"
        await asyncio.sleep(0.1)
    figures["thaw -> every holder on the newest held (s)"] = (time.time_ns() - t_cont) / 1e9
    print(figures_line("drill 4c: instructions missed while the scorers are frozen", figures))


# -- 5. floods at the scorers and fusion ------------------------------------------------------------


@dataclass(frozen=True)
class Flood:
    name: str
    args: tuple[str, ...]
    #: Whether the flood's payloads may reach a subscriber (a frame over the transport's cap may not).
    delivered: bool = True


FLOOD_S = 10.0
#: RSS may grow by this much over its baseline, per process, under any flood (MB); measured peaks: docs/design.md.
RSS_HEADROOM_MB = 300.0
FLOODS = (
    # Instructions at the priority the operator's `reflexnav say` sends them with (zenoh's data priority): a
    # quarter valid and newer, a quarter valid and older (ignored), half garbage.
    Flood("10k instructions/s", ("--kind", "instructions", "--rate-hz", "10000", "--priority", "data")),
    # Over the network (as from the GPU box or a camera elsewhere): refused by the 16 MiB cap.
    Flood(
        "20 MB frames over the network", ("--kind", "frames", "--width", "4096", "--height", "1707", "--no-shm"), False
    ),
    # Under the cap, through shared memory as a camera on this host sends them: the scorers decode every one.
    Flood("12 MB frames", ("--kind", "frames", "--width", "4000", "--height", "1000")),
)


async def run_flooder(rig: Rig, *args: str, timeout: float = 60.0) -> tuple[int, int, dict[str, Any]]:
    """Run the flood process (this module's ``__main__``) to the end; (start ns, end ns, its report)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "tests.test_fault_drills", "--connect", rig.ep, *args, cwd=REPO,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )  # fmt: skip
    out, _ = await asyncio.wait_for(proc.communicate(), timeout)
    text = out.decode(errors="replace")
    assert proc.returncode == 0, text
    report = json.loads(text.strip().splitlines()[-1])
    return report["start_ns"], report["end_ns"], report


@pytest.mark.parametrize("flood", FLOODS, ids=lambda f: f.name.replace(" ", "-"))
async def test_flood_services_stay_alive_rss_bounded_fusion_keeps_10hz(rig: Rig, flood: Flood):
    await rig.ensure_moving()
    watched = ("clip", "detic", "fusion", "base", "sim", "router")
    baseline = rig.rss()
    peak = dict(baseline)
    frames = Tape(len)  # the sizes of what reaches a frames/equirect subscriber
    untap = rig.bus.tap(rig.bus.keys.frames_equirect, frames.on_payload)
    cpu0, t_cpu = {n: cpu_s(pid) for n, pid in rig.pids().items()}, time.monotonic()
    first_id = ("--first-id", str(rig._ins_id + 1)) if "instructions" in flood.args else ()
    flooder = asyncio.create_task(run_flooder(rig, *flood.args, "--seconds", str(FLOOD_S), *first_id))
    try:
        while not flooder.done():
            for name, mb in rig.rss().items():
                peak[name] = max(peak[name], mb)
            rig.check()
            await asyncio.sleep(0.25)
        start_ns, end_ns, report = await flooder
    finally:
        untap()
    cpu = {n: round(100 * (cpu_s(pid) - cpu0[n]) / (time.monotonic() - t_cpu)) for n, pid in rig.pids().items()}
    rig.check()
    await first(lambda: True if set(SYSTEM) <= rig.live() else None, 5.0, f"every service live ({rig.live()})")
    stamps = [v.stamp_ns for v in velocities_after(rig.velocity, start_ns) if v.stamp_ns < end_ns]
    per_s = windows_hz(stamps, start_ns, end_ns)
    biggest = max((m for _, _, m in frames.all()), default=0)
    figures: dict[str, Any] = {
        "sent/s": round(report["sent"] / report["seconds"]),
        "fusion's cmd/velocity per 1 s window": per_s,
        "largest gap in cmd/velocity (s)": largest_gap_s([s / 1e9 for s in stamps]),
        "RSS baseline -> peak (MB)": {n: f"{baseline[n]:.0f}->{peak[n]:.0f}" for n in watched},
        "CPU % during the flood": cpu,
        "largest frames/equirect payload delivered (MB)": round(biggest / 1e6, 1),
    }
    if "instructions" in flood.args:  # the flood's last valid instruction is the current one now
        rig._ins_id = report["last_id"]
        rig.instruction = Instruction(report["last_id"], INSTRUCTION, time.time_ns())
    t_end = time.time_ns()
    await rig.ensure_moving(timeout=30.0)
    figures["flood end -> moving again (s)"] = (time.time_ns() - t_end) / 1e9
    print(figures_line(f"drill 5: {flood.name} for {FLOOD_S:.0f} s", figures))
    # The rate over the flood within 10 %, and no hole: one 1 s window may lose a command to the 2-core host's
    # scheduling (8 in a window, a 0.22 s gap, measured) but the loop never stalls for three periods.
    assert len(per_s) >= FLOOD_S - 1, figures
    assert 0.9 * FUSION_HZ <= sum(per_s) / len(per_s) <= 1.1 * FUSION_HZ, figures
    assert figures["largest gap in cmd/velocity (s)"] < 3 * FUSION_PERIOD_S, figures
    for name in watched:
        assert peak[name] <= baseline[name] + RSS_HEADROOM_MB, (name, figures)
    assert report["sent"] > 0
    if flood.delivered:
        assert "instructions" in flood.args or biggest > 10_000_000, "the flood's frames never arrived"
    else:
        assert biggest <= MAX_MESSAGE_BYTES, f"a payload of {biggest} B, over the cap, was delivered"


# -- 6. a 200 MB payload --------------------------------------------------------------------------


#: The bounds of drill 6: fusion's loop never two periods apart (no command lost or skipped), the base's stream
#: to the robot (20 Hz) never 150 ms apart (the robot's own timeout is 250 ms).
LOOP_GAP_S = 2 * FUSION_PERIOD_S
CMD_VEL_GAP_S = 0.15


def stream_gaps(rig: Rig, lo: float, hi: float) -> tuple[float, float]:
    """Largest gaps over [lo, hi] (monotonic s): in fusion's cmd/velocity stamps, and in the robot's cmd_vel arrivals."""
    wall = time.time_ns() / 1e9 - time.monotonic()
    stamps = [m.stamp_ns / 1e9 - wall for _, _, m in rig.velocity.all() if lo <= m.stamp_ns / 1e9 - wall <= hi]
    return largest_gap_s(stamps), largest_gap_s([s.t for s in rig.ros.since(lo) if s.t <= hi])


async def test_a_200_mb_payload_is_refused_and_the_command_streams_keep_their_period(rig: Rig):
    """Three 200 MB puts on frames/equirect: none is delivered, and no command is lost meanwhile.

    With the defaults a session accepts at most 16 MiB (common/zconfig.py, ``MAX_MESSAGE_BYTES``, set on
    every session: the router's and each subscriber's). The flooder sends with congestion control BLOCK,
    so every put leaves it whole and reaches the router: the cap is what refuses it (with the cap lifted
    all three are delivered, measured; sent with DROP none would arrive either way, since zenoh drops a
    200 MB put in the sender's own queue, and the drill would not test the cap).

    Each attempt is compared with the 3 s just before it: on a host busy with other work the streams can
    hiccup without any payload, and such a control window says nothing. An attempt counts once its control
    window keeps the bounds (at most three tries); then the payload's window must keep them too.
    """
    for attempt in range(3):
        await rig.ensure_moving()
        t_control = time.monotonic()
        await asyncio.sleep(3.0)  # the control window
        frames = Tape(len)
        untap = rig.bus.tap(rig.bus.keys.frames_equirect, frames.on_payload)
        t0, cpu0 = time.monotonic(), cpu_s(rig.router.pid)
        try:
            _, _, report = await run_flooder(
                rig, "--kind", "payload", "--bytes", str(200_000_000), "--count", "3", "--seconds", "10"
            )
            await asyncio.sleep(1.0)  # and a window after it
        finally:
            untap()
        t1 = time.monotonic()
        rig.check()
        router_cpu = cpu_s(rig.router.pid) - cpu0
        before, during = stream_gaps(rig, t_control, t0), stream_gaps(rig, t0, t1)
        biggest = max((m for _, _, m in frames.all()), default=0)
        figures = {
            "attempt": attempt + 1,
            "puts": report["sent"],
            "over (s)": t1 - t0,
            "the router's CPU (s)": router_cpu,
            "largest gap in fusion's cmd/velocity (s)": during[0],
            "largest gap in the robot's cmd_vel (s)": during[1],
            "the same over the 3 s before": f"{before[0]:.3f}, {before[1]:.3f}",
            "largest frames/equirect payload delivered (MB)": round(biggest / 1e6, 1),
        }
        print(figures_line("drill 6: 200 MB payloads on frames/equirect", figures))
        assert report["sent"] == 3
        assert biggest <= MAX_MESSAGE_BYTES, figures
        if before[0] < LOOP_GAP_S and before[1] <= CMD_VEL_GAP_S:
            assert during[0] < LOOP_GAP_S and during[1] <= CMD_VEL_GAP_S, figures
            break
    else:
        pytest.fail("the host was too busy to measure: every control window broke the bounds without any payload")
    await rig.ensure_moving(timeout=10.0)


# -- 7. router, fusion and base stopped at the same instant ---------------------------------------------

SHUTDOWN_RUNS = 10
#: How long a service's process may outlive its liveliness token (interpreter teardown after the last put).
TEARDOWN_S = 0.02


def exited(pid: int) -> Callable[[], bool]:
    """Whether ``pid`` has exited (a zombie has)."""

    def check() -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
        except OSError:
            return True

    return check


async def _driving_then_stopped(
    ep: str, stop: Callable[[], None], procs: dict[str, Callable[[], bool]]
) -> tuple[Any, dict[str, Any]]:
    """Play the scorers, the laser and the robot's bridge on ``ep`` until the robot drives; then ``stop()``.

    Returns the last command on the robot's ``cmd_vel`` and the figures, with when each of ``procs``
    (name -> has it exited) exited after the signal.
    """
    from tests.test_system_safety import play_scorers_and_laser

    ros = RosSide()
    bus = ZenohBus(zenoh_config(BusOptions(mode="client", connect=(ep,))), keys=Keys(), open_retry=True, describe=ep)
    exits: dict[str, float] = {}
    async with bus:
        for key in bridge_keys(Ros1Codec()).cmd_vel:
            bus.tap(key, ros.on_payload)
        tokens = bus.watch_tokens(bus.keys.health_all)
        holder = CurrentInstruction(bus, refetch_s=None)
        player = asyncio.create_task(play_scorers_and_laser(bus, holder))
        try:
            await first(
                lambda: True if {"fusion", "base"} <= {t.split("/")[-2] for t in tokens.members} else None,
                30.0,
                "fusion and base up",
            )
            bus.put(
                bus.keys.cmd_instruction,
                Instruction(time.time_ns() // 1_000_000, INSTRUCTION, time.time_ns()),
                Traffic.CONTROL,
            )
            await ros.first(0.0, lambda s: s.vx > 0.0, "the robot driving", timeout=30.0)
            t_stop = time.monotonic()
            stop()
            deadline = t_stop + 10.0
            while len(exits) < len(procs) and time.monotonic() < deadline:  # when each process exits
                now = time.monotonic() - t_stop  # one instant per look: processes seen gone in one look tie
                for name, done in procs.items():
                    if name not in exits and done():
                        exits[name] = now
                await asyncio.sleep(0.001)
            assert len(exits) == len(procs), f"still running 10 s after the signal: {set(procs) - set(exits)}"
            await asyncio.sleep(0.1)  # anything still in flight lands
        finally:
            player.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await player
    last = ros.since(0.0)[-1]
    return last, {
        "last command": "zero" if last.zero else f"vx={last.vx:.2f} wz={last.wz:.2f}",
        "commands after the signal": len(ros.since(t_stop)),
        "exited at (s)": {k: round(v, 3) for k, v in exits.items()},
    }


async def test_router_fusion_and_base_stopped_at_once_the_last_command_is_zero():
    """SIGTERM to ``reflexnav router``, fusion and base together, as a service manager stops them."""
    results = []
    for _ in range(SHUTDOWN_RUNS):
        port = free_port()
        ep = endpoint(port)
        router = subprocess.Popen(router_command(ep), cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
        procs = {"router": router}
        try:
            await first(lambda: True if port_open(port) else None, 30.0, "the router listens")
            procs["fusion"] = Proc.service("fusion", port).popen
            procs["base"] = Proc.service("base", port, "--base", "ros1").popen
            stop = lambda: [p.send_signal(signal.SIGTERM) for p in procs.values()]
            last, figures = await _driving_then_stopped(
                ep, stop, {n: (lambda p=p: p.poll() is not None) for n, p in procs.items()}
            )
            figures["exit codes"] = [p.returncode for p in procs.values()]
            results.append((last.zero, figures))
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                p.wait(5)
    zeros = sum(ok for ok, _ in results)
    print(f"\n[drill 7: router, fusion, base SIGTERM at once] last command zero in {zeros} of {len(results)} runs")
    for ok, figures in results:
        print("   ", figures)
    assert zeros == len(results), results
    for _, figures in results:
        assert figures["exit codes"] == [0, 0, 0], figures
        at = figures["exited at (s)"]
        # The router waits until no service's liveliness token is left (common/launcher.py, _drain); a service
        # undeclares its token after its last put, then its interpreter still tears down for a few ms.
        assert at["router"] >= max(at["fusion"], at["base"]) - TEARDOWN_S, f"the router stopped before a service: {figures}"


async def test_reflexnav_up_stopped_by_a_service_manager_stops_the_router_last_and_the_last_command_is_zero():
    """``reflexnav up`` (fusion and base) stopped as a service manager does: SIGTERM to the launcher, or to all of it.

    The launcher's children run in their own sessions (it stops them in order on Ctrl-C), so a manager that
    signals every process of the service (systemd's control group) reaches each child twice: once itself,
    once through the launcher. Either way the base's zero is the last command and the router goes last.
    """
    results = []
    for signal_children in (False, True, True):
        port = free_port()
        ep = endpoint(port)
        up = subprocess.Popen(
            [sys.executable, "-m", "common.cli", "up", "--listen", ep, "--services", "fusion,base", "--args", "base=--base ros1"],
            cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        try:
            await first(lambda: True if port_open(port) else None, 30.0, "the router listens")
            await first(
                lambda: True if len(processes_with(f"--connect {ep}")) == 2 else None, 30.0, "both children started"
            )
            children = {("base" if b"services.base" in Path(f"/proc/{pid}/cmdline").read_bytes() else "fusion"): pid
                        for pid in processes_with(f"--connect {ep}")}  # fmt: skip

            def stop() -> None:
                up.send_signal(signal.SIGTERM)
                for pid in children.values() if signal_children else ():
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGTERM)

            watch = {"launcher": lambda: up.poll() is not None, **{n: exited(pid) for n, pid in children.items()}}
            last, figures = await _driving_then_stopped(ep, stop, watch)
            figures["children signalled too"] = signal_children
            figures["exit code"] = up.returncode
            results.append((last, figures))
        finally:
            if up.poll() is None:
                up.kill()
            up.wait(5)
            for pid in processes_with(ep):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
    print("\n[drill 7b: reflexnav up stopped as a service manager does]")
    for _, figures in results:
        print("   ", figures)
    for last, figures in results:
        assert last.zero, figures
        assert figures["exit code"] == 0, figures
        at = figures["exited at (s)"]
        assert at["launcher"] >= max(at["fusion"], at["base"]), f"the router stopped before a service: {figures}"


# -- 8. clock skew over zenoh ------------------------------------------------------------------------


async def test_scores_and_scans_stamped_10_s_off_are_not_fresh_and_fusion_says_so(rig: Rig):
    """A fusion of its own (namespace ``skew``) on the rig's router; the test plays the scorers and the laser."""
    ns = "skew"
    keys = Keys(ns)
    fusion = Proc.service("fusion", rig.port, "--namespace", ns)
    out = LineReader(fusion)
    tape = Tape(Velocity.decode)
    bus = rig.bus
    bus.tap(keys.cmd_velocity, tape.on_payload)
    yaws = tuple(sector_yaws(int(N_SPLIT)).tolist())
    ahead = tuple(1.0 if abs(y) < 1e-9 else 0.1 for y in yaws)  # the sector straight ahead: heading 0, no turn
    skew = {"scores": 0, "scan": 0}
    figures: dict[str, Any] = {}

    async def play() -> None:
        seq = 0
        while True:
            now = time.time_ns()
            st = now + skew["scores"]
            for model in ("clip", "detic"):
                bus.put(keys.key(f"scores/{model}"), Scores(model, seq, st, st, ins.id, yaws, ahead, ahead))
            bus.put(
                keys.sensors_scan,
                Scan(now + skew["scan"], -1.91986, 2 * 1.91986 / 661, 0.05, 25.0, (5.0,) * 662, 0.235),
            )
            seq += 1
            await asyncio.sleep(0.1)

    def warnings(key: str) -> list[str]:
        return [line for line in list(out.lines) if "clock skew" in line and f"key={key} " in line]

    async def phase(
        what: str, scores_ns: int, scan_ns: int, expect: Callable[[Velocity], bool], key: str | None
    ) -> None:
        skew["scores"], skew["scan"] = scores_ns, scan_ns
        t0 = time.time_ns()
        got = await first(lambda: first_of(velocities_after(tape, t0), expect), STALE_S + 3.0, what, lambda: None)
        figures[f"{what} (s)"] = (got.stamp_ns - t0) / 1e9
        if key is not None:
            offset = f"skew_s={(scores_ns or scan_ns) / 1e9:.1f}"
            # rate-limited to one line per key per 5 s: the second sign of one key's skew may wait for it
            await wait_for(
                lambda: any(offset in line for line in warnings(key)), 7.0, f"a warning naming {key} and {offset}"
            )

    track = lambda v: v.reason == "track" and v.linear_x_mps > 0
    player: asyncio.Task | None = None
    try:
        await wait_alive(bus, "fusion", fusion)  # any fusion: the rig's is alive too; the token check is a start
        await first(lambda: True if out.has("started") else None, 30.0, "the skew fusion started")
        ins = Instruction(1, INSTRUCTION, time.time_ns())
        holder = CurrentInstruction(bus, keys.cmd_instruction, refetch_s=None)  # the operator's side: served to fusion
        bus.put(keys.cmd_instruction, ins, Traffic.CONTROL)
        await first(lambda: holder.current(), 5.0, "the instruction held")
        player = asyncio.create_task(play())
        ahead_s, behind_s = 10 * 10**9, -10 * 10**9
        stale = lambda v: v.is_zero and v.reason == "stale"
        blocked = lambda v: v.is_zero and v.reason == "blocked"
        for what, scores_ns, scan_ns, expect, key in (
            ("true stamps -> track", 0, 0, track, None),
            ("scores 10 s ahead -> zero, stale", ahead_s, 0, stale, keys.scores_clip),
            ("true stamps again -> track", 0, 0, track, None),
            ("scan 10 s behind -> zero, blocked", 0, behind_s, blocked, keys.sensors_scan),
            ("scores 10 s behind -> zero, stale", behind_s, 0, stale, keys.scores_clip),
            ("scan 10 s ahead -> zero, blocked", 0, ahead_s, blocked, keys.sensors_scan),
            ("true stamps at last -> track", 0, 0, track, None),
        ):
            await phase(what, scores_ns, scan_ns, expect, key)
        lines = {key: len(warnings(key)) for key in (keys.scores_clip, keys.scores_detic, keys.sensors_scan)}
        figures["clock skew warnings per key"] = lines
        print(figures_line("drill 8: clock skew 10 s", figures))
        print("\n".join(line for line in out.lines if "clock skew" in line))
        for what, value in figures.items():
            if what.endswith("(s)"):
                assert value <= STALE_S + FUSION_PERIOD_S + SLACK_S, figures
        assert all(1 <= n <= 3 for n in lines.values()), lines  # rate-limited, not one line per message
    finally:
        if player is not None:
            player.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await player
        fusion.stop()


# -- the flood process ------------------------------------------------------------------------------


def flood_main(argv: list[str]) -> int:
    """``python -m tests.test_fault_drills --connect EP --kind ...``: what the flood drills send, from their own process."""
    p = argparse.ArgumentParser(prog="flood")
    p.add_argument("--connect", required=True)
    p.add_argument("--kind", choices=("instructions", "frames", "payload"), required=True)
    p.add_argument("--seconds", type=float, default=FLOOD_S)
    p.add_argument("--rate-hz", type=float, default=0.0, help="0: as fast as it goes")
    p.add_argument("--first-id", type=int, default=1)
    p.add_argument("--width", type=int, default=4000)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--bytes", type=int, default=200_000_000)
    p.add_argument("--count", type=int, default=0, help="stop after this many (0: run for --seconds)")
    p.add_argument("--no-shm", action="store_true")
    p.add_argument(
        "--priority",
        choices=("data", "real-time"),
        default="data",
        help="instructions: data (as reflexnav say sends them) or real-time (as the e-stop goes)",
    )
    args = p.parse_args(argv)
    return asyncio.run(_flood(args))


async def _flood(args: argparse.Namespace) -> int:
    import zenoh

    # A flood comes from another host (an operator's laptop, a GPU box): here it shares the services' two
    # cores, so it yields the CPU to them, and what the drill measures is the services' handling of it.
    os.nice(10)
    opts = BusOptions(mode="client", connect=(args.connect,), shm=not args.no_shm)
    bus = ZenohBus(zenoh_config(opts), keys=Keys(), describe=args.connect, shm=opts.shm)
    rng = np.random.default_rng(0)
    async with bus:
        if args.kind == "instructions":
            key = bus.keys.cmd_instruction
            garbage = [rng.bytes(int(n)) for n in rng.integers(1, 200, 64)]
            garbage += [b"", b"\x81\xa1v\x01", b"\x85\xa1v\x01\xa2id\xff\xa4text\xc0\xa8stamp_ns\x00\xa4mode\xa1x"]
            old = Instruction(max(1, args.first_id - 1), INSTRUCTION, time.time_ns()).encode()
            traffic = Traffic.CONTROL if args.priority == "real-time" else Traffic.DATA
            pub = lambda payload: bus.put(key, payload, traffic)
        elif args.kind == "frames":
            frame = FrameBuffer(args.width, args.height)
            frame.pixels[...] = rng.integers(0, 255, (1, args.width, 3), dtype=np.uint8)
            key = bus.keys.frames_equirect
        else:
            blob = bytes(args.bytes)
            key = bus.keys.frames_equirect
        # Until this session knows a subscriber of the key: the router has told it the routes (a put before
        # that goes nowhere).
        matching = bus.session.declare_publisher(key)
        await wait_for(lambda: matching.matching_status.matching, 10.0, f"a subscriber of {key}")
        matching.undeclare()
        sent, next_id, start = 0, args.first_id, time.monotonic()
        flush = bus.flush
        start_ns = time.time_ns()
        while True:
            elapsed = time.monotonic() - start
            if elapsed >= args.seconds or (args.count and sent >= args.count):
                break
            if args.kind == "instructions":
                due = int(elapsed * args.rate_hz) + 1
                while sent < due:
                    kind = sent % 4
                    if kind == 0:  # a valid, newer instruction
                        pub(Instruction(next_id, INSTRUCTION, time.time_ns()).encode())
                        next_id += 1
                    elif kind == 2:  # a valid, older one (ignored)
                        pub(old)
                    else:  # garbage
                        pub(garbage[sent % len(garbage)])
                    sent += 1
                await asyncio.sleep(0.001)
            elif args.kind == "frames":
                bus.put(key, frame.seal(seq=sent, stamp_ns=time.time_ns(), source="flood"))
                sent += 1
            else:  # BLOCK: the whole payload leaves this session (see drill 6)
                await asyncio.to_thread(bus.session.put, key, blob, congestion_control=zenoh.CongestionControl.BLOCK)
                sent += 1
                await asyncio.sleep(0.2)
        end_ns = time.time_ns()
        seconds = time.monotonic() - start
        await flush(1.0)  # what was put has left before the session closes
    print(json.dumps({"sent": sent, "seconds": seconds, "start_ns": start_ns, "end_ns": end_ns, "last_id": next_id - 1,
                      "shm": bus.shm.sent if bus.shm else 0}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(flood_main(sys.argv[1:]))
