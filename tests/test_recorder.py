"""reflexnav record and replay over real zenoh: MCAP channels per key, schemas per type, the same messages at the same pace;
``replay --restamp``; what a replay leaves out (the control keys unless named, wildcard and empty topics) and
what it never restamps (an e-stop release)."""

from __future__ import annotations

import asyncio
import collections
import threading
import time

import numpy as np
import pytest

from common.messages import EStop, Frame, Instruction, Scores, Velocity
from services.base.ros import TWIST, Ros1Codec
from services.base.safety import Twist
from services.recorder.mcapio import is_control, read, summary
from tests.helpers import endpoint, free_port, reflexnav_cli, router_bus, wait_for, write_recording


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
        # the recorder's subscription (every key) has reached the router: what is put from now on is recorded
        assert await bus.publisher(bus.keys.frames_equirect).wait_matched(30.0), "the recorder never subscribed"
        player = asyncio.create_task(play(bus, stop))
        await asyncio.sleep(1.5)  # the length of the run played, not a wait on anything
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

    # Replay into a fresh router: the same keys but the control ones, the same counts, at the recorded pace.
    port2 = free_port()
    arrivals: list[tuple[float, str]] = []
    lock = threading.Lock()
    recorded = [r for r in recorded if not is_control(r.key)]  # cmd/velocity and the Twist are left out unless named
    recorded_counts = collections.Counter(r.key for r in recorded)
    async with router_bus(port2) as bus2:
        bus2.tap("**", lambda key, payload: (lock.acquire(), arrivals.append((time.monotonic(), key)), lock.release()))
        rc, text, err = await reflexnav_cli("replay", str(out), "--connect", endpoint(port2))
        await wait_for(lambda: len(arrivals) >= len(recorded), 10.0, "every replayed message arrived")
    assert rc == 0, err
    assert "left out" in text and "control key" in err, (text, err)
    by_key = collections.Counter(key for _, key in arrivals)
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

    recorded = [r for r in recorded if not is_control(r.key)]  # the base's Twists are left out unless named
    recorded_counts = collections.Counter(r.key for r in recorded)
    async with router_bus(port2) as bus2:
        bus2.tap("**", on_sample)
        rc, text, err = await reflexnav_cli("replay", str(out), "--connect", endpoint(port2))
        await wait_for(lambda: len(arrivals) >= len(recorded), 10.0, "every replayed message arrived")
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


def test_restamp_never_makes_an_estop_release_fresh():
    """An hour-old release restamped would count as a new one and lift a latch engaged since: it keeps its stamp."""
    from services.recorder.mcapio import restamp

    def later(stamp: int) -> int:
        return stamp + 3600 * 10**9

    release = EStop(123, False, "recorded").encode()
    assert restamp("cmd/estop", release, later) == release
    assert restamp("robot1/cmd/estop", release, later) == release
    assert EStop.decode(restamp("cmd/estop", EStop(123, True).encode(), later)).stamp_ns == 123 + 3600 * 10**9
    assert restamp("cmd/estop", b"\x81\xa1v\x01", later) == b"\x81\xa1v\x01"  # says nothing of engaging: kept as it is


def small_frame(seq: int) -> bytes:
    image = np.random.default_rng(seq).integers(0, 255, (8, 32, 3), dtype=np.uint8)
    return Frame.from_image(image, seq=seq, stamp_ns=time.time_ns()).encode()


async def replay_into_router(recording, *args: str) -> tuple[int, str, str, collections.Counter, int]:
    """``reflexnav replay recording ARGS`` into a fresh router that taps every key; (status, out, err, keys heard, port)."""
    heard: collections.Counter = collections.Counter()
    lock = threading.Lock()

    def on_sample(key: str, payload: bytes) -> None:
        with lock:
            heard[key] += 1

    port = free_port()
    async with router_bus(port) as bus:
        bus.tap("**", on_sample)
        rc, out, err = await reflexnav_cli("replay", str(recording), "--connect", endpoint(port), *args)
        if rc == 0:  # what it says it replayed has arrived: then nothing else is on its way
            replayed = int(out.split("replayed ")[1].split()[0])
            await wait_for(lambda: sum(heard.values()) >= replayed, 10.0, f"the {replayed} replayed messages")
    return rc, out, err, heard, port


CONTROL = {
    "cmd/velocity": Velocity(1, 0.3, 0.0, 0.0, reason="track").encode(),
    "robot1/cmd/velocity": Velocity(1, 0.3, 0.0, 0.0, reason="track").encode(),
    "cmd/estop": EStop(1, False).encode(),
    "cmd/instruction": Instruction(1, "Go to the kitchen", 1).encode(),
    TWIST_KEY: Ros1Codec().encode_twist(Twist(0.3, 0.0, 0.0)),  # the ROS 1 bridge's form without a chunk
    Ros1Codec().topic_key(TWIST, "/cmd_vel", "reflexnav"): Ros1Codec().encode_twist(Twist(0.3, 0.0, 0.0)),  # with one
    "cmd_vel": b"\x00\x01\x00\x00" + bytes(48),  # the ROS 2 bridge's (CDR)
    "fetch1/cmd_vel": b"\x00\x01\x00\x00" + bytes(48),
}


@pytest.mark.zenoh
async def test_replay_leaves_the_control_keys_out_unless_named_exactly(tmp_path):
    """By default a replay would drive the robot past fusion and the base's gate: the control keys stay out."""
    messages = [(key, payload) for key, payload in CONTROL.items()] + [("frames/equirect", small_frame(i)) for i in range(3)]
    recording = write_recording(tmp_path / "run.mcap", messages)
    rc, out, err, heard, _ = await replay_into_router(recording)
    assert rc == 0, err
    assert heard == {"frames/equirect": 3}, heard
    assert f"left out {len(CONTROL)} messages on {len(CONTROL)} keys" in out, out
    assert all(f"key={key!r}" in err for key in CONTROL), err  # one logged reason per key

    rc, out, err, heard, _ = await replay_into_router(recording, "--keys", "cmd/estop", "--restamp")  # named: replayed
    assert rc == 0, err
    assert heard == {"cmd/estop": 1}, heard
    assert "not the 1 e-stop release(s)" in out, out

    rc, out, err, heard, _ = await replay_into_router(recording, "--keys", "cmd/*")  # a wildcard names none
    assert rc == 2 and "nothing to replay" in err and "control key" in err, (rc, err)
    assert not heard


@pytest.mark.zenoh
async def test_replay_publishes_only_concrete_keys(tmp_path):
    """A ``**`` topic would fan out to cmd/estop, cmd/velocity and sensors/scan; an empty one is no key (zenoh refuses it)."""
    bad = ("**", "sensors/*", "robot$*/cmd/estop", "")
    messages = [(key, EStop(1, False).encode()) for key in bad] + [("frames/equirect", small_frame(i)) for i in range(3)]
    recording = write_recording(tmp_path / "odd.mcap", messages)
    rc, out, err, heard, _ = await replay_into_router(recording)
    assert rc == 0 and "Traceback" not in err, err
    assert heard == {"frames/equirect": 3}, heard
    assert f"left out {len(bad)} messages on {len(bad)} keys" in out, out
    for key in bad:
        assert f"key={key!r}" in err, (key, err)
    assert err.count("a wildcard, not one key") == 3 and "an empty topic is not a key" in err, err


@pytest.mark.zenoh
async def test_replay_says_when_a_recording_has_no_crcs(tmp_path):
    recording = write_recording(tmp_path / "plain.mcap", [("frames/equirect", small_frame(i)) for i in range(3)], crcs=False)
    rc, out, err, heard, _ = await replay_into_router(recording)
    assert rc == 0, err
    assert [line for line in err.splitlines() if "CRC" in line] == [
        f"reflexnav replay: {recording} carries no CRCs: a corrupt message in it cannot be detected"
    ], err
    assert heard == {"frames/equirect": 3}
