"""Bus overhead: round-trip latency and 3 MB frame throughput, adapter vs raw zenoh.

Two processes on one host: this one holds a zenoh router on a free loopback
port, a helper process (this module with ``--role``) is a client of it.
Every figure is measured through raw zenoh and through the reflexnav bus
adapter (typed messages, validation, hand-off to the event loop) in the same
run, and reported with their ratio.

* Round trip: a ~100-byte message to an echo process and back (raw: bytes
  echoed from zenoh's callback; adapter: a Velocity decoded, handed to the
  loop, re-encoded and published), median over many round trips.
* Throughput: 2000x500 rgb8 frames (3 MB) published as fast as possible;
  the sink counts what it receives (raw: bytes; adapter: Frame decoded and
  validated in a latest-only subscription); frames/s over the receive span.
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

from benchmarks.common import Row
from common.bus import Traffic, ZenohBus
from common.messages import Frame, Velocity
from common.zconfig import BusOptions, zenoh_config

PING, PONG, FRAME, RESULT = "bench/ping", "bench/pong", "bench/frame", "bench/result"


def _client_config(endpoint: str):
    return zenoh_config(BusOptions(mode="client", connect=(endpoint,)))


# -- helper process roles ----------------------------------------------------------------
def role_echo_raw(endpoint: str) -> None:
    import zenoh

    with zenoh.open(_client_config(endpoint)) as s:
        pub = s.declare_publisher(PONG, express=True)
        s.declare_subscriber(PING, lambda sample: pub.put(sample.payload))
        _serve_until_stdin_closes(s, lambda: {})


async def role_echo_bus(endpoint: str) -> None:
    async with ZenohBus(_client_config(endpoint)) as bus:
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


def role_sink_raw(endpoint: str) -> None:
    import zenoh

    counter = _Counter()
    with zenoh.open(_client_config(endpoint)) as s:
        s.declare_subscriber(FRAME, lambda sample: (sample.payload.to_bytes(), counter.hit()))
        _serve_until_stdin_closes(s, counter.take)


async def role_sink_bus(endpoint: str) -> None:
    counter = _Counter()
    async with ZenohBus(_client_config(endpoint)) as bus:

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
    def __init__(self, role: str, endpoint: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.bench_bus", "--role", role, "--endpoint", endpoint],
            stdin=subprocess.PIPE,
        )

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


def _throughput(put, query, n: int) -> float:
    for _ in range(n):
        put()
    time.sleep(0.5)  # let the last frames land before asking for the count
    stats = query()
    if stats["count"] < 2:
        return 0.0
    return (stats["count"] - 1) / (stats["last"] - stats["first"])


def throughput_raw(session, endpoint: str, n: int, repeats: int) -> list[float]:
    import zenoh

    helper = _Helper("sink-raw", endpoint)
    pub = session.declare_publisher(FRAME, congestion_control=zenoh.CongestionControl.DROP)
    payload = np.random.default_rng(0).integers(0, 255, 2000 * 500 * 3, dtype=np.uint8).tobytes()

    def query() -> dict:
        for reply in session.get(RESULT, timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise RuntimeError("sink did not answer")

    try:
        _wait_matching(pub)
        query()
        return [_throughput(lambda: pub.put(payload), query, n) for _ in range(repeats)]
    finally:
        pub.undeclare()
        helper.close()


async def throughput_bus(bus: ZenohBus, endpoint: str, n: int, repeats: int) -> list[float]:
    helper = _Helper("sink-bus", endpoint)
    pub = bus.publisher(FRAME)
    image = np.random.default_rng(0).integers(0, 255, (500, 2000, 3), dtype=np.uint8)

    def put() -> None:
        pub.put(Frame.from_image(image, seq=1, stamp_ns=time.time_ns()))

    def query() -> dict:
        for reply in bus.session.get(RESULT, timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise RuntimeError("sink did not answer")

    try:
        deadline = time.monotonic() + 20
        while True:  # wait until the sink serves its counter
            try:
                await asyncio.to_thread(query)
                break
            except RuntimeError:
                if time.monotonic() > deadline:
                    raise
        await asyncio.sleep(0.3)
        return [await asyncio.to_thread(_throughput, put, query, n) for _ in range(repeats)]
    finally:
        pub.close()
        helper.close()


async def _measure(quick: bool) -> list[Row]:
    from tests.helpers import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    n_rtt = 200 if quick else 2000
    n_frames, repeats = (100, 2) if quick else (400, 3)
    router = BusOptions(mode="router", connect=(), listen=(endpoint,))
    async with ZenohBus(zenoh_config(router)) as bus:
        raw_rtt = await asyncio.to_thread(rtt_raw, bus.session, endpoint, n_rtt)
        bus_rtt = await rtt_bus(bus, endpoint, n_rtt)
        raw_fps = await asyncio.to_thread(throughput_raw, bus.session, endpoint, n_frames, repeats)
        bus_fps = await throughput_bus(bus, endpoint, n_frames, repeats)
    r_raw, r_bus = statistics.median(raw_rtt) * 1e6, statistics.median(bus_rtt) * 1e6
    f_raw, f_bus = statistics.median(raw_fps), statistics.median(bus_fps)
    return [
        Row("round trip, raw zenoh", r_raw, "us", f"median of {len(raw_rtt)}"),
        Row("round trip, bus adapter", r_bus, "us", f"median of {len(bus_rtt)}"),
        Row("round trip ratio adapter/raw", r_bus / r_raw, "x", "same run"),
        Row("3 MB frames, raw zenoh", f_raw, "frames/s", f"median of {repeats} bursts of {n_frames}"),
        Row("3 MB frames, bus adapter", f_bus, "frames/s", "Frame encode + decode/validate + image view"),
        Row("3 MB throughput ratio adapter/raw", f_bus / f_raw if f_raw else float("nan"), "x", "same run"),
    ]


def run(quick: bool = False) -> list[Row]:
    return asyncio.run(_measure(quick))


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--role", choices=sorted(ROLES), required=True)
    parser.add_argument("--endpoint", required=True)
    args = parser.parse_args()
    fn = ROLES[args.role]
    if asyncio.iscoroutinefunction(fn):
        asyncio.run(fn(args.endpoint))
    else:
        fn(args.endpoint)
