"""Bus overhead: round-trip latency and 3 MB frame throughput, adapter vs raw zenoh, network vs shared memory.

Two processes on one host: this one holds a zenoh router on a free loopback
port, a helper process (this module with ``--role``) is a client of it.
Every figure is measured through raw zenoh and through the reflexnav bus
adapter (typed messages, validation, hand-off to the event loop, on uvloop
as the services run) in the same run, and reported with their ratio.

* Round trip: a ~100-byte message to an echo process and back (raw: bytes
  echoed from zenoh's callback; adapter: a Velocity decoded, handed to the
  loop, re-encoded and published), median over many round trips.
* Decode: a Velocity, a Scores of 8 sectors and a Scan of 662 rays (the
  Fetch's), decoded and validated through ``decode`` (msgspec first) and
  through the checks in Python alone (``decode_checked``), same run.
* Throughput: 2000x500 rgb8 frames (3 MB) published as fast as possible;
  the sink counts what it receives (raw: bytes; adapter: Frame decoded and
  validated in a latest-only subscription, its image viewed); frames/s over
  the receive span. Twice: with shared memory (zenoh's default, and the
  adapter writing frames straight into it) and with it off on both sides
  (``--no-shm``: the network path, TCP over loopback).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

from benchmarks.common import Row, median_time_s
from common.bus import Traffic, ZenohBus
from common.messages import Frame, FrameBuffer, Scan, Scores, Velocity
from common.service import _run as run_loop
from common.zconfig import BusOptions, zenoh_config

PING, PONG, FRAME, RESULT = "bench/ping", "bench/pong", "bench/frame", "bench/result"


def _client_config(endpoint: str, shm: bool = True):
    return zenoh_config(BusOptions(mode="client", connect=(endpoint,), shm=shm))


# -- helper process roles ----------------------------------------------------------------
def role_echo_raw(endpoint: str, shm: bool) -> None:
    import zenoh

    with zenoh.open(_client_config(endpoint, shm)) as s:
        pub = s.declare_publisher(PONG, express=True)
        s.declare_subscriber(PING, lambda sample: pub.put(sample.payload))
        _serve_until_stdin_closes(s, lambda: {})


async def role_echo_bus(endpoint: str, shm: bool) -> None:
    async with ZenohBus(_client_config(endpoint, shm), shm=shm) as bus:
        sub = bus.subscribe_queued(PING, Velocity.decode, depth=16)
        pub = bus.publisher(PONG, Traffic.CONTROL)
        pump = asyncio.create_task(_echo(sub, pub))
        await asyncio.to_thread(sys.stdin.read)
        pump.cancel()


async def _echo(sub, pub) -> None:
    async for got in sub:
        pub.put(got.msg)


class _Counter:
    def __init__(self) -> None:
        self.count, self.first, self.last = 0, None, None
        self.lock = threading.Lock()

    def hit(self) -> None:
        now = time.perf_counter()
        with self.lock:
            self.count += 1
            self.first = now if self.first is None else self.first
            self.last = now

    def take(self) -> dict:
        with self.lock:
            out = {"count": self.count, "first": self.first, "last": self.last}
            self.count, self.first, self.last = 0, None, None
        return out


def role_sink_raw(endpoint: str, shm: bool) -> None:
    import zenoh

    counter = _Counter()
    with zenoh.open(_client_config(endpoint, shm)) as s:
        s.declare_subscriber(FRAME, lambda sample: (sample.payload.to_bytes(), counter.hit()))
        _serve_until_stdin_closes(s, counter.take)


async def role_sink_bus(endpoint: str, shm: bool) -> None:
    counter = _Counter()
    async with ZenohBus(_client_config(endpoint, shm), shm=shm) as bus:

        def decode(payload: bytes) -> Frame:
            frame = Frame.decode(payload)
            counter.hit()
            return frame

        sub = bus.subscribe_latest(FRAME, decode)

        async def consume():
            async for got in sub:
                got.msg.image()  # the consumer touches the pixels

        task = asyncio.create_task(consume())
        bus.serve(RESULT, lambda: [(RESULT, json.dumps(counter.take()).encode())])
        await asyncio.to_thread(sys.stdin.read)
        task.cancel()


def _serve_until_stdin_closes(session, take) -> None:
    session.declare_queryable(RESULT, lambda q: q.reply(RESULT, json.dumps(take()).encode()))
    sys.stdin.read()


ROLES = {
    "echo-raw": role_echo_raw,
    "echo-bus": role_echo_bus,
    "sink-raw": role_sink_raw,
    "sink-bus": role_sink_bus,
}


# -- the measuring side -------------------------------------------------------------------
class _Helper:
    def __init__(self, role: str, endpoint: str, shm: bool = True) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.bench_bus", "--role", role, "--endpoint", endpoint,
             "--shm" if shm else "--no-shm"],
            stdin=subprocess.PIPE,
        )  # fmt: skip

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _wait_matching(pub, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not pub.matching_status.matching:
        if time.monotonic() > deadline:
            raise RuntimeError("helper process never subscribed")
        time.sleep(0.01)


def rtt_raw(session, endpoint: str, n: int) -> list[float]:
    helper = _Helper("echo-raw", endpoint)
    got = threading.Event()
    sub = session.declare_subscriber(PONG, lambda s: got.set())
    pub = session.declare_publisher(PING, express=True)
    try:
        _wait_matching(pub)
        payload = Velocity(1, 0.1, 0.0, 0.2).encode()
        times = []
        for i in range(n + 50):
            got.clear()
            t0 = time.perf_counter()
            pub.put(payload)
            if not got.wait(2.0):
                continue
            if i >= 50:
                times.append(time.perf_counter() - t0)
        return times
    finally:
        pub.undeclare()
        sub.undeclare()
        helper.close()


async def rtt_bus(bus: ZenohBus, endpoint: str, n: int) -> list[float]:
    helper = _Helper("echo-bus", endpoint)
    sub = bus.subscribe_queued(PONG, Velocity.decode, depth=4)
    pub = bus.publisher(PING, Traffic.CONTROL)
    try:
        msg = Velocity(1, 0.1, 0.0, 0.2)
        while True:  # wait for the echo to be up
            pub.put(msg)
            try:
                await sub.next(timeout=0.2)
                break
            except TimeoutError:
                continue
        times = []
        for i in range(n + 50):
            t0 = time.perf_counter()
            pub.put(msg)
            try:
                await sub.next(timeout=2.0)
            except TimeoutError:
                continue
            if i >= 50:
                times.append(time.perf_counter() - t0)
        return times
    finally:
        sub.close()
        pub.close()
        helper.close()


def _wait_answering(query, timeout: float = 20.0) -> None:
    """Until the sink serves its counter: it subscribes before it declares the queryable, so matching is not enough."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            query()
            return
        except RuntimeError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def _throughput(put, query, n: int) -> float:
    for _ in range(n):
        put()
    time.sleep(0.5)  # let the last frames land before asking for the count
    stats = query()
    if stats["count"] < 2:
        return 0.0
    return (stats["count"] - 1) / (stats["last"] - stats["first"])


def throughput_raw(session, endpoint: str, n: int, repeats: int, shm: bool) -> list[float]:
    import zenoh

    helper = _Helper("sink-raw", endpoint, shm)
    pub = session.declare_publisher(FRAME, congestion_control=zenoh.CongestionControl.DROP)
    payload = np.random.default_rng(0).integers(0, 255, 2000 * 500 * 3, dtype=np.uint8).tobytes()

    def query() -> dict:
        for reply in session.get(RESULT, timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise RuntimeError("sink did not answer")

    try:
        _wait_matching(pub)
        _wait_answering(query)
        return [_throughput(lambda: pub.put(payload), query, n) for _ in range(repeats)]
    finally:
        pub.undeclare()
        helper.close()


async def throughput_bus(bus: ZenohBus, endpoint: str, n: int, repeats: int, shm: bool) -> list[float]:
    helper = _Helper("sink-bus", endpoint, shm)
    pub = bus.publisher(FRAME)
    buffer = FrameBuffer(2000, 500, "rgb8")  # as the camera: the band is written into the payload in place
    buffer.pixels[:] = np.random.default_rng(0).integers(0, 255, (500, 2000, 3), dtype=np.uint8)

    def put() -> None:
        pub.put(buffer.seal(seq=1, stamp_ns=time.time_ns()))

    def query() -> dict:
        for reply in bus.session.get(RESULT, timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise RuntimeError("sink did not answer")

    try:
        await asyncio.to_thread(_wait_answering, query)
        await asyncio.sleep(0.3)
        return [await asyncio.to_thread(_throughput, put, query, n) for _ in range(repeats)]
    finally:
        pub.close()
        helper.close()


async def _throughput_case(endpoint: str, shm: bool, n: int, repeats: int) -> tuple[float, float]:
    """(raw frames/s, adapter frames/s) with shared memory on or off on both sides, same router."""
    router = BusOptions(mode="router", connect=(), listen=(endpoint,), shm=shm)
    async with ZenohBus(zenoh_config(router), shm=shm) as bus:
        raw = await asyncio.to_thread(throughput_raw, bus.session, endpoint, n, repeats, shm)
        adapter = await throughput_bus(bus, endpoint, n, repeats, shm)
    return statistics.median(raw), statistics.median(adapter)


async def _measure(quick: bool) -> list[Row]:
    from tests.helpers import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    n_rtt = 200 if quick else 2000
    n_frames, repeats = (100, 2) if quick else (400, 3)
    router = BusOptions(mode="router", connect=(), listen=(endpoint,))
    async with ZenohBus(zenoh_config(router)) as bus:
        raw_rtt = await asyncio.to_thread(rtt_raw, bus.session, endpoint, n_rtt)
        bus_rtt = await rtt_bus(bus, endpoint, n_rtt)
    shm_raw, shm_bus = await _throughput_case(f"tcp/127.0.0.1:{free_port()}", True, n_frames, repeats)
    net_raw, net_bus = await _throughput_case(f"tcp/127.0.0.1:{free_port()}", False, n_frames, repeats)
    r_raw, r_bus = statistics.median(raw_rtt) * 1e6, statistics.median(bus_rtt) * 1e6
    ratio = lambda a, b: a / b if b else float("nan")  # noqa: E731
    return [
        Row("round trip, raw zenoh", r_raw, "us", f"median of {len(raw_rtt)}"),
        Row("round trip, bus adapter", r_bus, "us", f"median of {len(bus_rtt)}; uvloop, as the services"),
        Row("round trip ratio adapter/raw", r_bus / r_raw, "x", "same run"),
        Row("3 MB frames, raw zenoh, shared memory on", shm_raw, "frames/s", f"zenoh's default; median of {repeats} bursts of {n_frames}"),
        Row("3 MB frames, bus adapter, shared memory on", shm_bus, "frames/s", "frames written into zenoh shm; decode = header + view"),
        Row("3 MB throughput ratio adapter/raw, shm on", ratio(shm_bus, shm_raw), "x", "same run"),
        Row("3 MB frames, raw zenoh, network", net_raw, "frames/s", "shared memory off on both sides"),
        Row("3 MB frames, bus adapter, network (--no-shm)", net_bus, "frames/s", "shared memory off on both sides"),
        Row("3 MB throughput ratio adapter/raw, network", ratio(net_bus, net_raw), "x", "same run"),
        Row("3 MB frames, adapter shm / adapter network", ratio(shm_bus, net_bus), "x", "same run"),
    ]


def _decode_rows(quick: bool) -> list[Row]:
    """Decode + validate of typical payloads: ``decode`` (msgspec first) against the checks alone, same run."""
    import math

    yaws = tuple(math.pi - 2 * math.pi * (i + 0.5) / 8 for i in range(8))
    samples = {
        "Velocity": Velocity(1, 0.3, 0.0, -0.2, -0.4, "all", "track", 7),
        "Scores, 8 sectors": Scores("ViT-B-32", 7, 1, 2, 3, yaws, (0.21,) * 8, (0.5,) * 8, compute_ms=4.2),
        "Scan, 662 rays": Scan(1, -1.92, 0.0058, 0.05, 25.0, tuple(1.0 + (i % 50) / 10 for i in range(661)) + (math.inf,)),
    }
    n = 2000 if quick else 20000
    rows = []
    for name, msg in samples.items():
        payload, cls = msg.encode(), type(msg)
        fast = median_time_s(lambda: [cls.decode(payload) for _ in range(n // 20)], repeats=20) / (n // 20) * 1e6
        checked = median_time_s(lambda: [cls.decode_checked(payload) for _ in range(n // 20)], repeats=20) / (n // 20) * 1e6
        rows += [
            Row(f"decode {name}, msgspec path", fast, "us", f"{len(payload)} bytes; common/messages.py decode"),
            Row(f"decode {name}, the checks alone", checked, "us", "decode_checked: the checks in Python alone"),
            Row(f"decode {name}, checks / msgspec", checked / fast, "x", "same run"),
        ]
    return rows


def run(quick: bool = False) -> list[Row]:
    return _decode_rows(quick) + run_loop(_measure(quick))


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--role", choices=sorted(ROLES), required=True)
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--shm", action=argparse.BooleanOptionalAction, default=True)
    args = parser.parse_args()
    fn = ROLES[args.role]
    if asyncio.iscoroutinefunction(fn):
        run_loop(fn(args.endpoint, args.shm))
    else:
        fn(args.endpoint, args.shm)
