"""The base bridge as a subprocess over real zenoh, against an in-test router.

The test process stands in for both fusion (it publishes ``cmd/velocity``
and ``cmd/estop``) and the robot's ``zenoh-bridge-ros1`` (it subscribes the
``/cmd_vel`` key the way the bridge does, with the bridge namespace ``*``,
and publishes a LaserScan on the ``/base_scan`` key). One base process goes
through the whole life: commands forwarded, the watchdog's zero, resuming,
the e-stop over the bus and through ``reflexnav estop``, and SIGTERM.

Timings are printed (``pytest -s``) for the record; the assertions only
bound them loosely, as the machine may be loaded.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
import signal
import sys
import time

import numpy as np
import pytest

from common.bus import Traffic
from common.messages import EStop, Scan, Velocity
from tests.helpers import Proc, RosSide, Sample, endpoint, free_port, put_until, ros1_typestore, router_bus, wait_alive

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

TS = ros1_typestore()
TWIST_KEY_AS_THE_BRIDGE_SUBSCRIBES = "67656f6d657472795f6d7367732f5477697374/9f195f881246fdfa2798d1d3eebca84a/*/cmd_vel"
SCAN_KEY_AS_THE_BRIDGE_PUBLISHES = (
    b"sensor_msgs/LaserScan".hex() + "/" + TS.generate_msgdef("sensor_msgs/msg/LaserScan")[1] + "/*/base_scan"
)
CMD_TIMEOUT_S = 0.4
PUBLISH_HZ = 20.0
PERIOD_S = 1.0 / PUBLISH_HZ
#: Scheduling slack on a loaded 2-core machine (two processes, zenoh threads).
SLACK_S = 0.35


class Commander:
    """Stands in for fusion: publishes one command at 10 Hz while running."""

    def __init__(self, bus, cmd: Velocity) -> None:
        self.bus, self.cmd = bus, cmd
        self.last_put = 0.0
        self._task: asyncio.Task | None = None

    def put(self) -> None:
        self.bus.put(self.bus.keys.cmd_velocity, self.cmd, Traffic.CONTROL)
        self.last_put = time.monotonic()

    async def _run(self) -> None:
        while True:
            self.put()
            await asyncio.sleep(0.1)

    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> float:
        """Stop publishing; returns the time of the last command."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        return self.last_put


async def reflexnav(port: int, *args: str) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "common.cli", *args, "--connect", endpoint(port),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
    )
    out, _ = await asyncio.wait_for(proc.communicate(), 30.0)
    return proc.returncode, out.decode(errors="replace")


async def observe(ros: RosSide, seconds: float, after: float) -> list[Sample]:
    """Samples over the next ``seconds`` (a window to observe, not a wait for an event)."""
    await asyncio.sleep(seconds)
    return ros.since(after)


async def test_base_subprocess_watchdog_estop_and_sigterm():
    port = free_port()
    figures: dict[str, float] = {}
    ros = RosSide()
    async with router_bus(port) as bus:
        bus.tap(TWIST_KEY_AS_THE_BRIDGE_SUBSCRIBES, ros.on_payload)
        scans = bus.subscribe_latest(bus.keys.sensors_scan, Scan.decode)
        base = Proc.service(
            "base", port, "--base", "ros1",
            "--cmd-timeout-ms", str(int(CMD_TIMEOUT_S * 1000)), "--publish-hz", str(PUBLISH_HZ),
            "--max-linear-accel-mps2", "100", "--max-angular-accel-radps2", "100",
        )  # fmt: skip
        fusion = Commander(bus, Velocity(stamp_ns=1, linear_x_mps=0.3, linear_y_mps=0.0, angular_z_radps=0.2))
        try:
            await wait_for_alive(bus, base)

            # The robot's laser comes out as sensors/scan.
            scan = TS.types["sensor_msgs/msg/LaserScan"](
                header=TS.types["std_msgs/msg/Header"](
                    seq=0, stamp=TS.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="laser_link"
                ),
                angle_min=-1.91986, angle_max=1.91986, angle_increment=1.91986, time_increment=0.0, scan_time=1 / 15,
                range_min=0.05, range_max=25.0, ranges=np.array([1.0, np.nan, 3.0], dtype=np.float32),
                intensities=np.zeros(0, dtype=np.float32),
            )  # fmt: skip
            payload = bytes(TS.serialize_ros1(scan, "sensor_msgs/msg/LaserScan"))
            got = await put_until(lambda: bus.put(SCAN_KEY_AS_THE_BRIDGE_PUBLISHES, payload), scans.next)
            assert got.msg.ranges_m == (1.0, math.inf, 3.0)

            # Commands are forwarded on the bridge's key, republished at publish_hz while fresh.
            t0 = time.monotonic()
            await put_until(fusion.put, lambda: ros.first(t0, lambda s: not s.zero, "a command", timeout=0.09))
            moving = ros.since(t0)[-1]
            assert (moving.vx, moving.wz) == (0.3, 0.2)
            assert moving.key.endswith("/reflexnav/cmd_vel")
            figures["first command to ROS key, s"] = moving.t - t0

            # The commander stops: zero within cmd_timeout_ms + one period, once, then silence.
            fusion.start()
            await ros.first(time.monotonic() + 0.3, lambda s: not s.zero, "commands flowing")
            t_last = await fusion.stop()
            zero = await ros.first(t_last, lambda s: s.zero, "zero after the commander stopped")
            figures["last command to zero, s"] = zero.t - t_last
            assert CMD_TIMEOUT_S < zero.t - t_last < CMD_TIMEOUT_S + PERIOD_S + SLACK_S
            between = [s for s in ros.since(t_last) if s.t < zero.t]
            assert between and all(not s.zero for s in between)  # forwarded while fresh
            assert len(between) >= CMD_TIMEOUT_S * PUBLISH_HZ / 2  # republished, not only on arrival
            after_zero = await observe(ros, 6 * PERIOD_S, zero.t)
            assert after_zero == []  # zero once, then nothing

            # The commander comes back: commands resume.
            t1 = time.monotonic()
            await put_until(fusion.put, lambda: ros.first(t1, lambda s: not s.zero, "resumed", timeout=0.09))
            fusion.start()

            # E-stop on cmd/estop: zero at once, held whatever cmd/velocity says, until released.
            t_estop = time.monotonic()
            bus.put(bus.keys.cmd_estop, EStop(stamp_ns=time.time_ns(), engaged=True, reason="test"), Traffic.CONTROL)
            first = await ros.first(t_estop, lambda s: s.zero, "zero after the e-stop")
            figures["e-stop to zero, s"] = first.t - t_estop
            held = await observe(ros, 0.5, first.t)
            assert len(held) >= 5 and all(s.zero for s in held)  # zero every period, commands notwithstanding
            t_release = time.monotonic()
            bus.put(bus.keys.cmd_estop, EStop(stamp_ns=time.time_ns(), engaged=False), Traffic.CONTROL)
            resumed = await ros.first(t_release, lambda s: not s.zero, "moving after release")
            figures["release to moving, s"] = resumed.t - t_release

            # The same through `reflexnav estop`, which confirms with the holders (the base).
            t_cli = time.monotonic()
            rc, out = await reflexnav(port, "estop", "--reason", "from the test")
            assert rc == 0 and re.search(r"e-stop engaged \(held by base \S+\)", out), out
            first = await ros.first(t_cli, lambda s: s.zero, "zero after reflexnav estop")
            held = await observe(ros, 0.5, first.t)
            assert len(held) >= 5 and all(s.zero for s in held)
            t_cli = time.monotonic()
            rc, out = await reflexnav(port, "estop", "--release")
            assert rc == 0 and re.search(r"e-stop released \(held by base \S+\)", out), out
            await ros.first(t_cli, lambda s: not s.zero, "moving after reflexnav estop --release")

            # SIGTERM while commands flow: the last word on the ROS key is zero.
            t_term = time.monotonic()
            base.signal(signal.SIGTERM)
            assert await asyncio.to_thread(base.wait, 10.0) == 0
            await fusion.stop()
            final = await ros.first(t_term, lambda s: s.zero, "zero on shutdown", timeout=2.0)
            assert ros.since(final.t - 1e-9)[-1].zero
            figures["SIGTERM to final zero, s"] = final.t - t_term
        finally:
            await fusion.stop()
            base.stop()
    print("\nbase bridge timings (subprocess over zenoh):", {k: round(v, 3) for k, v in figures.items()})
    out = base.output()
    assert "Traceback" not in out, out


async def wait_for_alive(bus, base: Proc, timeout: float = 30.0) -> None:
    await wait_alive(bus, "base", base, timeout)


async def test_reflexnav_estop_says_so_when_the_base_does_not_confirm():
    port = free_port()
    async with router_bus(port):  # a router, but no base, fusion or launcher holding the e-stop
        rc, out = await reflexnav(port, "estop", "--timeout-s", "0.3")
    assert rc == 1 and "the base did not confirm it" in out, out


async def test_reflexnav_estop_and_say_confirm_only_from_the_acting_service():
    """Another holder of cmd/estop or cmd/instruction (the router's own, any peer) is no confirmation."""
    from common.estop import LatchedEStop
    from common.instruction import CurrentInstruction

    port = free_port()
    async with router_bus(port) as router:
        LatchedEStop(router)  # the holders `reflexnav up` keeps for late joiners: they confirm nothing
        CurrentInstruction(router)
        rc, out = await reflexnav(port, "estop", "--timeout-s", "0.5")
        assert rc == 1 and "the base did not confirm it" in out, out
        rc, out = await reflexnav(port, "say", "--timeout-s", "0.5", "go")
        assert rc == 1 and "fusion did not confirm it" in out, out


def test_reflexnav_estop_flags(capsys):
    from common.cli import build_parser

    args = build_parser().parse_args(["estop", "--release", "--reason", "done", "--connect", "tcp/127.0.0.1:1"])
    assert (args.release, args.reason, args.connect) == (True, "done", ["tcp/127.0.0.1:1"])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["estop", "--reason", "x" * 300])  # longer than an EStop reason may be
    assert "at most 256 characters" in capsys.readouterr().err
