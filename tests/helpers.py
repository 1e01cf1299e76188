"""Shared test helpers: free loopback ports, buses, service subprocesses, the robot's side of the ROS bridge."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, AsyncIterator, Awaitable, Callable, Sequence

import numpy as np

from common.bus import Bus, MemoryBus, MemoryNetwork, Traffic, ZenohBus
from common.keys import Keys
from common.messages import Frame, Instruction, Scores
from common.zconfig import BusOptions, loopback_options, zenoh_config

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def zenoh_bus(options: BusOptions, namespace: str = "", **kw) -> ZenohBus:
    return ZenohBus(zenoh_config(options), keys=Keys(namespace), describe=str(options.connect or options.listen), **kw)


def router_bus(port: int, namespace: str = "") -> ZenohBus:
    """A router session listening on loopback ``port``, as ``reflexnav up`` holds."""
    return zenoh_bus(loopback_options(port, mode="router", listen=True), namespace)


def client_bus(port: int, namespace: str = "") -> ZenohBus:
    return zenoh_bus(BusOptions(mode="client", connect=(endpoint(port),)), namespace)


@contextlib.asynccontextmanager
async def memory_pair(namespace: str = "") -> AsyncIterator[tuple[MemoryBus, MemoryBus]]:
    net = MemoryNetwork()
    async with MemoryBus(net, keys=Keys(namespace)) as a, MemoryBus(net, keys=Keys(namespace)) as b:
        yield a, b


@contextlib.asynccontextmanager
async def zenoh_peer_pair(namespace: str = "") -> AsyncIterator[tuple[ZenohBus, ZenohBus]]:
    """Two real zenoh peers on loopback, multicast scouting off, b connected to a."""
    port = free_port()
    a = zenoh_bus(loopback_options(port, mode="peer", listen=True), namespace)
    b = zenoh_bus(loopback_options(0, mode="peer", connect_ports=(port,)), namespace)
    async with a, b:
        await wait_for(lambda: bool(list(a.session.info.peers_zid())), 10.0, "peers connected")
        yield a, b


async def reflexnav_cli(*args: str, timeout: float = 60.0) -> tuple[int, str, str]:
    """``reflexnav ARGS`` as a subprocess: (exit status, stdout, stderr)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "common.cli", *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout)
    return proc.returncode, out.decode(), err.decode()


async def wait_for(predicate: Callable[[], bool], timeout: float, what: str, interval: float = 0.02) -> None:
    """Poll ``predicate`` until true; fail the test with ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for: {what}")
        await asyncio.sleep(interval)


async def put_until(put: Callable[[], None], received: Callable[[], Awaitable[object]], timeout: float = 10.0):
    """Publish repeatedly until ``received()`` returns; zenoh routes declarations asynchronously.

    ``received`` is retried every 0.1 s: a wait inside it that gives up with
    AssertionError (``wait_for``) counts as "not yet", like a timeout.
    """
    deadline = time.monotonic() + timeout
    while True:
        put()
        try:
            return await asyncio.wait_for(received(), 0.1)
        except (TimeoutError, asyncio.TimeoutError, AssertionError):
            if time.monotonic() > deadline:
                raise AssertionError(f"nothing received within {timeout} s") from None


def write_recording(path: Path, messages: Sequence[tuple[str, bytes]], *, crcs: bool = True, step_ns: int = 10_000_000) -> Path:
    """An MCAP file of ``(key, payload)`` messages ``step_ns`` apart, as ``reflexnav record`` writes it.

    ``crcs=False``: the same messages through mcap's writer with every CRC off, as a writer that computes none.
    """
    from mcap.writer import CompressionType, Writer

    from services.recorder.mcapio import McapRecorder

    t0 = time.time_ns()
    with open(path, "wb") as f:
        if crcs:
            recorder = McapRecorder(f)
            for i, (key, payload) in enumerate(messages):
                recorder.add(key, t0 + i * step_ns, payload)
            recorder.finish()
            return path
        writer = Writer(f, compression=CompressionType.NONE, enable_crcs=False, enable_data_crcs=False)
        writer.start(profile="reflexnav", library="test")
        channels: dict[str, int] = {}
        for i, (key, payload) in enumerate(messages):
            if key not in channels:
                channels[key] = writer.register_channel(topic=key, message_encoding="raw", schema_id=0)
            writer.add_message(channels[key], log_time=t0 + i * step_ns, data=payload, publish_time=t0 + i * step_ns)
        writer.finish()
    return path


class Proc:
    """A subprocess (a service or ``reflexnav up``) that is always reaped."""

    def __init__(self, args: Sequence[str], env: dict[str, str] | None = None) -> None:
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.args = list(args)
        self.popen = subprocess.Popen(
            self.args,
            cwd=REPO,
            env=full_env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        self._out: list[bytes] = []

    @classmethod
    def service(cls, name: str, port: int, *extra: str, env: dict[str, str] | None = None) -> Proc:
        return cls([sys.executable, "-m", f"services.{name}", "--connect", endpoint(port), *extra], env)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def signal(self, signum: int = signal.SIGTERM) -> None:
        if self.alive():
            self.popen.send_signal(signum)

    def wait(self, timeout: float) -> int:
        return self.popen.wait(timeout)

    def output(self) -> str:
        """Everything printed so far (only once the process has ended)."""
        if self.popen.stdout is not None and not self.alive():
            self._out.append(self.popen.stdout.read())
            self.popen.stdout.close()
            self.popen.stdout = None
        return b"".join(self._out).decode(errors="replace")

    def stop(self, timeout: float = 5.0) -> None:
        if self.alive():
            self.signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        self.output()



class LineReader:
    """A running process's output lines as they come (``Proc.output()`` only reads once it has ended)."""

    def __init__(self, proc: Proc) -> None:
        self.lines: list[str] = []
        self._stream = proc.popen.stdout
        proc.popen.stdout = None  # this reader owns the pipe now
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for raw in iter(self._stream.readline, b""):
            self.lines.append(raw.decode(errors="replace").rstrip())

    def has(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def text(self) -> str:
        return "\n".join(self.lines)


def processes_with(marker: str) -> list[int]:
    """Pids of live processes whose command line contains ``marker``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().split()[2]
        except OSError:
            continue
        if marker in cmdline and state != "Z":
            pids.append(int(entry.name))
    return pids


# -- scorer tests (CLIP and Detic) -----------------------------------------------------------


def band_frame(seq: int, width: int = 2000, height: int = 500, encoding: str = "rgb8") -> Frame:
    """A band of random pixels (seeded by ``seq``), as the camera would publish it."""
    image = np.random.default_rng(seq).integers(0, 255, (height, width, 3), dtype=np.uint8)
    return Frame.from_image(image, seq=seq, stamp_ns=time.time_ns(), encoding=encoding, source="test")


async def score_from(scores: Any, wanted_seq: int) -> Scores:
    """The next score for a frame at or after ``wanted_seq`` (earlier ones are skipped)."""
    while True:
        got = await scores.next()
        if got.msg.frame_seq >= wanted_seq:
            return got.msg


async def hold_instruction(bus: Bus, instruction: Instruction, service: str, timeout: float = 20.0) -> None:
    """Send ``instruction`` until ``service`` holds it: fusion says so on ``held/fusion/*/instruction``, a scorer
    (which answers no instruction query) in its ``stats/<service>/<id>`` report."""
    import msgpack

    key = bus.keys.cmd_instruction
    deadline = time.monotonic() + timeout
    while True:
        bus.put(key, instruction, Traffic.CONTROL)
        if service == "fusion":
            held = [r.msg.id for r in await bus.query(bus.keys.held_by("fusion", "instruction"), Instruction.decode, 1.0)]
        else:
            held = []
            for _, payload in await bus.query_raw(bus.keys.key(f"stats/{service}/*"), 1.0):
                report = msgpack.unpackb(payload).get("instruction") or {}
                held += [i for i in report.values() if isinstance(i, int)]
        if instruction.id in held:
            return
        assert time.monotonic() < deadline, f"{service} never took instruction {instruction.id}"
        await asyncio.sleep(0.05)


async def wait_alive(bus: Bus, name: str, proc: "Proc", timeout: float = 30.0) -> None:
    """Until service ``name``'s liveliness token is on ``bus``; fails at once if ``proc`` exits first."""
    deadline = time.monotonic() + timeout
    while not await bus.alive(bus.keys.key(f"health/{name}/*"), timeout_s=0.5):
        if not proc.alive():
            raise AssertionError(f"{name} exited early:\n{proc.output()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"{name} never came up")
        await asyncio.sleep(0.05)


async def stop_and_check(proc: "Proc", out: "LineReader") -> None:
    """Stop a service and check it exited cleanly; its log is printed (pytest shows it on failure)."""
    proc.stop()
    await wait_for(lambda: not proc.alive(), 10.0, "the service stopped")
    print(out.text()[-5000:])
    assert proc.popen.returncode == 0, out.text()[-3000:]


@contextlib.asynccontextmanager
async def scorer_loop(
    model: Any, scores_key: str, *, n_split: int = 8, namespace: str = "", max_rate_hz: float = 1000.0, depth: int = 64
) -> AsyncIterator[tuple[MemoryBus, Any, Any]]:
    """``run_scorer`` on an in-memory bus, and a second bus for the test; yields (bus, scores, stats)."""
    from common.scorer import ScorerStats, run_scorer

    net = MemoryNetwork()
    async with MemoryBus(net, keys=Keys(namespace)) as service_bus, MemoryBus(net, keys=Keys(namespace)) as bus:
        stats = ScorerStats()
        scores = bus.subscribe_queued(bus.keys.key(scores_key), Scores.decode, depth=depth)
        task = asyncio.create_task(
            run_scorer(service_bus, model, scores_key=scores_key, n_split=n_split, max_rate_hz=max_rate_hz,
                       log=logging.getLogger("test.scorer"), stats=stats)
        )  # fmt: skip
        await asyncio.sleep(0)  # one yield, so that the task runs its first step
        try:
            yield bus, scores, stats
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task  # a loop that crashed raises here and fails the test


# -- the robot's side of the ROS 1 bridge ---------------------------------------------------------------


@dataclass(frozen=True)
class Sample:
    """One Twist that reached the robot's /cmd_vel key."""

    t: float  # time.monotonic() at arrival
    key: str
    vx: float
    wz: float

    @property
    def zero(self) -> bool:
        return self.vx == 0.0 and self.wz == 0.0


@functools.cache
def ros1_typestore() -> Any:
    """rosbags' ROS 1 (Noetic) types, built once: the tests' own decoder, independent of the base's codec."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC)


class RosSide:
    """Collects what arrives on the bridge's /cmd_vel key (on zenoh's threads), decoded by rosbags, not the base's codec.

    ``strict``: every Twist must leave the axes a planar base does not use at zero, as the base's own do; off for
    a test where a hostile peer's Twists, which may set every field, reach the robot too.
    """

    def __init__(self, strict: bool = True) -> None:
        self._typestore = ros1_typestore()
        self._strict = strict
        self._lock = threading.Lock()
        self._samples: list[Sample] = []

    def on_payload(self, key: str, payload: bytes) -> None:
        msg = self._typestore.deserialize_ros1(payload, "geometry_msgs/msg/Twist")
        if self._strict:
            assert msg.linear.y == msg.linear.z == msg.angular.x == msg.angular.y == 0.0
        with self._lock:
            self._samples.append(Sample(time.monotonic(), key, float(msg.linear.x), float(msg.angular.z)))

    def since(self, t: float) -> list[Sample]:
        with self._lock:
            return [s for s in self._samples if s.t > t]

    async def first(self, after: float, pred, what: str, timeout: float = 5.0) -> Sample:
        """The first sample after ``after`` matching ``pred``; TimeoutError (naming ``what``) if none comes."""
        deadline = time.monotonic() + timeout
        while True:
            found = [s for s in self.since(after) if pred(s)]
            if found:
                return found[0]
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing on the ROS key within {timeout} s: {what}")
            await asyncio.sleep(0.005)
