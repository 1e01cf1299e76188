"""The simulator as a service: frames, truth, and the Fetch's ROS 1 topics on the bridge's keys, over real zenoh."""

from __future__ import annotations

import asyncio
import time

import pytest

from common.messages import Frame, SimTruth
from common.keys import SIM_TRUTH
from services.base.ros import Ros1Codec, SensorPose
from services.base.safety import Twist
from services.sim.rosio import bridge_keys
from tests.helpers import LineReader, Proc, free_port, router_bus, stop_and_check

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


async def test_sim_service_speaks_the_bridges_keys():
    port = free_port()
    codec = Ros1Codec()
    keys = bridge_keys(codec)
    async with router_bus(port) as bus:
        frames = bus.subscribe_latest(bus.keys.frames_equirect, Frame.decode)
        truths = bus.subscribe_queued(bus.keys.key(SIM_TRUTH), SimTruth.decode, depth=256)
        scans = bus.subscribe_latest(
            keys.scan, lambda p: codec.decode_scan(p, now_ns=time.time_ns(), pose=SensorPose(0.235))
        )
        odoms = bus.subscribe_latest(keys.odom, lambda p: codec.decode_odom(p, now_ns=time.time_ns()))
        proc = Proc.service("sim", port, "--scene", "basic", "--frame-rate-hz", "5")
        out = LineReader(proc)
        try:
            frame = await asyncio.wait_for(frames.next(), 30.0)
            assert (frame.msg.width, frame.msg.height, frame.msg.encoding) == (2000, 500, "rgb8")
            assert frame.msg.source == "sim:basic"
            # the truth of that very frame came too (published just before it), same seq and stamp
            truth = await asyncio.wait_for(_truth_of(truths, frame.msg.seq), 10.0)
            assert truth.frame_stamp_ns == frame.msg.stamp_ns and (truth.x_m, truth.y_m, truth.yaw_rad) == (
                0.0,
                0.0,
                0.0,
            )
            assert "microwave oven" in truth.labels and not truth.collided

            scan = (await asyncio.wait_for(scans.next(), 10.0)).msg
            assert len(scan.ranges_m) == 662 and scan.angle_min_rad == pytest.approx(-1.91986)
            ahead = scan.ranges_m[
                331
            ]  # straight ahead, just past the counter: the east wall at x 2.0 m, laser at 0.235 m
            assert ahead == pytest.approx(2.0 - 0.235, abs=0.05)
            odom = (await asyncio.wait_for(odoms.next(), 10.0)).msg
            assert (odom.x_m, odom.y_m, odom.yaw_rad) == (0.0, 0.0, 0.0)

            # garbage on cmd_vel is dropped; a Twist turns the robot, and it stops when commands stop
            bus.put(keys.cmd_vel[0], b"\x00garbage")
            turn = codec.encode_twist(Twist(0.0, 0.0, 0.8))
            deadline = time.monotonic() + 15.0
            while (odoms.latest().msg.yaw_rad < 0.3) and time.monotonic() < deadline:
                bus.put(keys.cmd_vel[1].replace("*", "ns1"), turn)  # a bridge on a namespace: read too
                await asyncio.sleep(0.05)
            assert odoms.latest().msg.yaw_rad >= 0.3
            await asyncio.sleep(1.0)  # no command for 0.25 s: the robot's own timeout stops it
            yaw = odoms.latest().msg.yaw_rad
            await asyncio.sleep(0.5)
            assert odoms.latest().msg.yaw_rad == pytest.approx(yaw, abs=1e-6)
            assert odoms.latest().msg.angular_radps == 0.0
            assert proc.alive()
        finally:
            await stop_and_check(proc, out)
    assert "simulating" in out.text()


async def _truth_of(truths, seq: int) -> SimTruth:
    while True:
        got = await truths.next()
        if got.msg.frame_seq == seq:
            return got.msg
