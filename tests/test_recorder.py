"""reflexnav record and replay over real zenoh: MCAP channels per key, schemas per type, the same messages at the same pace;
``replay --restamp``."""

from __future__ import annotations

import asyncio
import collections
import threading
import time

import numpy as np
import pytest

from common.messages import EStop, Frame, Scores, Velocity
from services.base.ros import TWIST, Ros1Codec
from services.base.safety import Twist
from services.recorder.mcapio import read, summary
from tests.helpers import endpoint, free_port, reflexnav_cli, router_bus


TWIST_KEY = Ros1Codec().topic_key(TWIST, "/cmd_vel")


async def play(bus, stop: asyncio.Event) -> collections.Counter:
    """A run's traffic: frames at 10 Hz, scores at 5 Hz, commands and a ROS Twist at 20 Hz."""
    sent: collections.Counter = collections.Counter()
    image = np.random.default_rng(0).integers(0, 255, (50, 200, 3), dtype=np.uint8)
    codec, i = Ros1Codec(), 0
    while not stop.is_set():
        now = time.time_ns()
        if i % 2 == 0:
            bus.put(bus.keys.frames_equirect, Frame.from_image(image, seq=i, stamp_ns=now))
            sent[bus.keys.frames_equirect] += 1
        if i % 4 == 0:
            bus.put(bus.keys.scores_clip, Scores("m", i, now, now, 1, (1.0, -1.0), (0.1, 0.2), (0.1, 1.0)))
            sent[bus.keys.scores_clip] += 1
        bus.put(bus.keys.cmd_velocity, Velocity(now, 0.1, 0.0, 0.0, reason="track"))
        bus.put(TWIST_KEY, codec.encode_twist(Twist(0.1, 0.0, 0.0)))
        sent[bus.keys.cmd_velocity] += 1
        sent[TWIST_KEY] += 1
        i += 1
        await asyncio.sleep(0.05)
    return sent


@pytest.mark.zenoh
@pytest.mark.slow
async def test_a_recording_round_trip_same_keys_counts_and_pace(tmp_path):
    port = free_port()
    out = tmp_path / "run.mcap"
    async with router_bus(port) as bus:
        stop = asyncio.Event()
        recorder = asyncio.create_task(reflexnav_cli("record", "--out", str(out), "--duration-s", "3", "--connect", endpoint(port)))
        await asyncio.sleep(1.0)  # the recorder's session is up and subscribed
        player = asyncio.create_task(play(bus, stop))
        await asyncio.sleep(1.5)
        stop.set()
        await player
        rc, text, err = await recorder
        bus.put(bus.keys.cmd_estop, EStop(1, True))  # after the recording ended: not in it
    assert rc == 0, err
    assert "dropped 0" in text
    got = summary(out)
    assert bus.keys.cmd_estop not in got, "a message put after the recording ended is in it"
    assert got[bus.keys.frames_equirect][0] == "reflexnav.Frame"
    assert got[bus.keys.scores_clip][0] == "reflexnav.Scores"
    assert got[bus.keys.cmd_velocity][0] == "reflexnav.Velocity"
    assert got[TWIST_KEY][0] == "geometry_msgs/Twist"  # a ROS 1 channel, with its definition
    recorded = list(read(out))
    frame = Frame.decode(next(r.payload for r in recorded if r.key == bus.keys.frames_equirect))
    assert frame.image().shape == (50, 200, 3)  # payloads as published

    # Replay into a fresh router: the same keys, the same counts, at the recorded pace.
    port2 = free_port()
    arrivals: list[tuple[float, str]] = []
    lock = threading.Lock()
    async with router_bus(port2) as bus2:
        bus2.tap("**", lambda key, payload: (lock.acquire(), arrivals.append((time.monotonic(), key)), lock.release()))
        rc, text, err = await reflexnav_cli("replay", str(out), "--connect", endpoint(port2))
        await asyncio.sleep(0.3)
    assert rc == 0, err
    by_key = collections.Counter(key for _, key in arrivals)
    recorded_counts = collections.Counter(r.key for r in recorded)
    assert by_key == recorded_counts
    span_recorded = (recorded[-1].log_time_ns - recorded[0].log_time_ns) / 1e9
    span_replayed = arrivals[-1][0] - arrivals[0][0]
    assert abs(span_replayed - span_recorded) <= 0.1 * span_recorded, (span_recorded, span_replayed)


@pytest.mark.zenoh
@pytest.mark.slow
async def test_a_simulator_run_round_trip_same_keys_counts_and_timing(tmp_path):
    """The issue's check on a real run: the simulator behind the base bridge, recorded, replayed into a fresh router.

    Same keys, same message count per key, and the timing within 10 %: the
    whole span, and per key (at least 10 messages) its span and its median
    gap between messages.
    """
    from tests.helpers import LineReader, Proc

    port, port2 = free_port(), free_port()
    out = tmp_path / "sim.mcap"
    procs = []
    try:
        async with router_bus(port) as bus:
            odom = bus.subscribe_latest(bus.keys.state_odom, lambda payload: payload)
            procs = [Proc.service("sim", port, "--scene", "basic", "--encoding", "jpeg"), Proc.service("base", port, "--base", "ros1")]
            readers = [LineReader(p) for p in procs]
            deadline = time.monotonic() + 60.0
            while odom.latest() is None:  # the simulator's odometry through the base bridge: both are up
                assert all(p.alive() for p in procs), [r.text() for r in readers]
                assert time.monotonic() < deadline, "no state/odom from the simulator through the base bridge"
                await asyncio.sleep(0.1)
            rc, text, err = await reflexnav_cli("record", "--out", str(out), "--duration-s", "4", "--connect", endpoint(port))
    finally:
        for p in procs:
            p.stop()
    assert rc == 0, err
    assert "dropped 0" in text, text
    recorded = list(read(out))
    recorded_counts = collections.Counter(r.key for r in recorded)
    for key in ("frames/equirect", "sim/truth", "sensors/scan", "state/odom"):
        assert recorded_counts[key] >= 10, recorded_counts

    arrivals: list[tuple[float, str]] = []
    lock = threading.Lock()

    def on_sample(key: str, payload: bytes) -> None:
        with lock:
            arrivals.append((time.monotonic(), key))

    async with router_bus(port2) as bus2:
        bus2.tap("**", on_sample)
        rc, text, err = await reflexnav_cli("replay", str(out), "--connect", endpoint(port2))
        await asyncio.sleep(0.3)
    assert rc == 0, err
    assert collections.Counter(key for _, key in arrivals) == recorded_counts

    def within(replayed: float, original: float, what: str) -> None:
        assert abs(replayed - original) <= 0.1 * original, (what, original, replayed)

    within(arrivals[-1][0] - arrivals[0][0], (recorded[-1].log_time_ns - recorded[0].log_time_ns) / 1e9, "the whole span")
    for key, n in recorded_counts.items():
        if n < 10:
            continue
        was = [r.log_time_ns / 1e9 for r in recorded if r.key == key]
        now = [t for t, k in arrivals if k == key]
        within(now[-1] - now[0], was[-1] - was[0], f"{key}: span")
        within(float(np.median(np.diff(now))), float(np.median(np.diff(was))), f"{key}: median gap")


def test_restamp_moves_the_stamps_and_keeps_everything_else():
    """``replay --restamp``: frames keep their pixels and header fields, messages their other fields, ROS payloads all."""
    from common.messages import FrameBuffer
    from services.recorder.mcapio import restamp

    def later(stamp: int) -> int:
        return stamp + 10**18

    image = np.random.default_rng(1).integers(0, 255, (50, 200, 3), dtype=np.uint8)
    encoded = Frame.from_image(image, seq=7, stamp_ns=123, source="sim")  # header packed tight: rebuilt
    buffer = FrameBuffer(200, 50)
    buffer.pixels[:] = image
    sealed = bytes(buffer.seal(seq=8, stamp_ns=456, source="camera"))  # header space to spare: in place
    for payload, seq, stamp, source in ((encoded.encode(), 7, 123, "sim"), (sealed, 8, 456, "camera")):
        frame = Frame.decode(restamp("robot1/frames/equirect", payload, later))
        assert (frame.seq, frame.stamp_ns, frame.source) == (seq, stamp + 10**18, source)
        assert np.array_equal(frame.image(), image)
    scores = Scores("m", 3, 100, 200, 1, (1.0, -1.0), (0.1, 0.2), (0.1, 1.0))
    assert Scores.decode(restamp("scores/clip", scores.encode(), later)) == Scores(
        "m", 3, 100 + 10**18, 200 + 10**18, 1, (1.0, -1.0), (0.1, 0.2), (0.1, 1.0)
    )
    velocity = Velocity(0, 0.1, 0.0, 0.0, reason="track")  # an unset stamp stays unset
    assert Velocity.decode(restamp("cmd/velocity", velocity.encode(), later)) == velocity
    twist = Ros1Codec().encode_twist(Twist(0.1, 0.0, 0.0))
    assert restamp(TWIST_KEY, twist, later) == twist
