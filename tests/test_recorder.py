"""reflexnav record and replay over real zenoh: MCAP channels per key, schemas per type, the same messages at the same pace."""

from __future__ import annotations

import asyncio
import collections
import sys
import threading
import time

import numpy as np
import pytest

from common.messages import EStop, Frame, Scores, Velocity
from services.base.ros import TWIST, Ros1Codec
from services.base.safety import Twist
from services.recorder.mcapio import read, summary
from tests.helpers import endpoint, free_port, router_bus

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

TWIST_KEY = Ros1Codec().topic_key(TWIST, "/cmd_vel")


async def cli(*args: str, timeout: float = 60.0) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "common.cli", *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout)
    return proc.returncode, out.decode(), err.decode()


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


async def test_a_recording_round_trip_same_keys_counts_and_pace(tmp_path):
    port = free_port()
    out = tmp_path / "run.mcap"
    async with router_bus(port) as bus:
        stop = asyncio.Event()
        recorder = asyncio.create_task(cli("record", "--out", str(out), "--duration-s", "3", "--connect", endpoint(port)))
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
        rc, text, err = await cli("replay", str(out), "--connect", endpoint(port2))
        await asyncio.sleep(0.3)
    assert rc == 0, err
    by_key = collections.Counter(key for _, key in arrivals)
    recorded_counts = collections.Counter(r.key for r in recorded)
    assert by_key == recorded_counts
    span_recorded = (recorded[-1].log_time_ns - recorded[0].log_time_ns) / 1e9
    span_replayed = arrivals[-1][0] - arrivals[0][0]
    assert abs(span_replayed - span_recorded) <= 0.1 * span_recorded, (span_recorded, span_replayed)
