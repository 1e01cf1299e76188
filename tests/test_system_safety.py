"""Fusion and the base bridge as subprocesses over real zenoh: the safety chain end to end.

The test process plays the scorers (``scores/clip``, ``scores/detic`` for the
current instruction at 10 Hz), the operator (instruction, e-stop) and the
robot's ``zenoh-bridge-ros1`` (a Fetch-like LaserScan on the ``/base_scan``
key, the ``/cmd_vel`` key read back with rosbags). Fusion is killed and
restarted; the robot must stop within ``cmd_timeout_ms`` + one period and
resume by itself; an e-stop holds it whatever fusion (or anyone) commands.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import time

import numpy as np
import pytest

from common.bus import Traffic
from common.instruction import CurrentInstruction
from common.messages import Instruction, Scores, Velocity
from common.sectors import sector_yaws
from tests.helpers import Proc, RosSide, free_port, router_bus
from tests.test_base_service import SCAN_KEY_AS_THE_BRIDGE_PUBLISHES, TS, TWIST_KEY_AS_THE_BRIDGE_SUBSCRIBES, reflexnav, wait_for_alive

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

CMD_TIMEOUT_S = 0.5
FUSION_PERIOD_S = 0.1
SLACK_S = 0.35  # scheduling slack on a loaded 2-core machine
AHEAD = (0.1, 0.1, 0.1, 1.0, 0.8, 0.1, 0.1, 0.1)
YAWS = tuple(sector_yaws(8).tolist())


def fetch_scan_payload() -> bytes:
    t = TS.types
    now = time.time_ns()
    msg = t["sensor_msgs/msg/LaserScan"](
        header=t["std_msgs/msg/Header"](
            seq=0, stamp=t["builtin_interfaces/msg/Time"](sec=now // 10**9, nanosec=now % 10**9), frame_id="laser_link"
        ),
        angle_min=-1.91986, angle_max=1.91986, angle_increment=2 * 1.91986 / 661, time_increment=0.0, scan_time=1 / 15,
        range_min=0.05, range_max=25.0, ranges=np.full(662, 5.0, dtype=np.float32), intensities=np.zeros(0, dtype=np.float32),
    )  # fmt: skip
    return bytes(TS.serialize_ros1(msg, "sensor_msgs/msg/LaserScan"))


async def play_scorers_and_laser(bus, holder: CurrentInstruction) -> None:
    seq = 0
    while True:
        ins = holder.current()
        now = time.time_ns()
        if ins is not None:
            for model in ("clip", "detic"):
                bus.put(f"scores/{model}", Scores(model, seq, now, now, ins.id, YAWS, AHEAD, AHEAD))
        bus.put(SCAN_KEY_AS_THE_BRIDGE_PUBLISHES, fetch_scan_payload())
        seq += 1
        await asyncio.sleep(0.1)


def fusion_proc(port: int) -> Proc:
    return Proc.service("fusion", port)


async def test_kill_fusion_stops_the_robot_restart_resumes_estop_holds():
    port = free_port()
    ros = RosSide()
    async with router_bus(port) as bus:
        bus.tap(TWIST_KEY_AS_THE_BRIDGE_SUBSCRIBES, ros.on_payload)
        holder = CurrentInstruction(bus)  # also answers the restarted fusion's query
        base = Proc.service(
            "base", port, "--base", "ros1", "--cmd-timeout-ms", str(int(CMD_TIMEOUT_S * 1000)),
            "--max-linear-accel-mps2", "100", "--max-angular-accel-radps2", "100",
        )  # fmt: skip
        fusion = fusion_proc(port)
        player = asyncio.create_task(play_scorers_and_laser(bus, holder))
        figures = {}
        try:
            await wait_for_alive(bus, base)
            bus.put(bus.keys.cmd_instruction, Instruction(id=1, text="go to the kitchen", stamp_ns=time.time_ns()))
            moving = lambda s: s.vx > 0.0
            first = await ros.first(0.0, moving, "fusion's first track command reaches /cmd_vel", timeout=30.0)
            assert first.vx == pytest.approx(0.3)

            # Kill fusion: the base must zero the robot by itself.
            t_kill = time.monotonic()
            fusion.signal(signal.SIGKILL)
            zero = await ros.first(t_kill, lambda s: s.zero, "zero after fusion died", timeout=5.0)
            figures["kill → zero on /cmd_vel (s)"] = zero.t - t_kill
            assert zero.t - t_kill <= CMD_TIMEOUT_S + FUSION_PERIOD_S + SLACK_S
            await asyncio.sleep(0.5)  # observe a window: nothing but that zero (then silence)
            assert all(s.zero for s in ros.since(zero.t - 1e-6))

            # Restart fusion: it finds the current instruction and commands resume.
            t_restart = time.monotonic()
            fusion = fusion_proc(port)
            resumed = await ros.first(t_restart, moving, "commands resume after restart", timeout=30.0)
            figures["restart → moving again (s)"] = resumed.t - t_restart

            # E-stop: held still whatever fusion, or anyone else, commands.
            t_stop = time.monotonic()
            rc, out = await reflexnav(port, "estop", "--reason", "test")
            assert rc == 0, out
            zero = await ros.first(t_stop, lambda s: s.zero, "zero after e-stop", timeout=5.0)
            figures["estop → zero (s)"] = zero.t - t_stop
            for _ in range(10):  # a rogue commander on top of fusion
                bus.put(bus.keys.cmd_velocity, Velocity(time.time_ns(), 0.5, 0.0, 1.0, reason="track"), Traffic.CONTROL)
                await asyncio.sleep(0.05)
            held = ros.since(zero.t)
            assert held and all(s.zero for s in held)

            t_release = time.monotonic()
            rc, out = await reflexnav(port, "estop", "--release")
            assert rc == 0, out
            again = await ros.first(t_release, moving, "moving after release", timeout=10.0)
            figures["release → moving (s)"] = again.t - t_release
            print("\n" + "\n".join(f"{k}: {v:.3f}" for k, v in figures.items()))
        finally:
            player.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await player
            fusion.stop()
            base.stop()
