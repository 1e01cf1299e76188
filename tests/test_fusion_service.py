"""Fusion as a subprocess over real zenoh: the revised method end to end, and its last word on shutdown."""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import time

import pytest

from common.messages import Instruction, Scan, Scores, Velocity
from common.sectors import sector_yaws
from tests.helpers import LineReader, Proc, free_port, hold_instruction, router_bus, wait_alive, wait_for

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

YAWS = tuple(sector_yaws(8).tolist())
ONE_OBJECT_IN_SECTOR_3 = (0.1, 0.1, 0.1, 1.0, 0.1, 0.1, 0.1, 0.1)


def clear_scan() -> Scan:
    """A Fetch-like scan with nothing within 5 m."""
    n = 662
    return Scan(time.time_ns(), -1.91986, 2 * 1.91986 / (n - 1), 0.05, 25.0, (5.0,) * n, sensor_x_m=0.235)


async def play(bus, instruction_id: int, detic: tuple[float, ...]) -> None:
    """Detic scores and scans at 10 Hz, always fresh; no CLIP at all."""
    seq = 0
    while True:
        now = time.time_ns()
        bus.put(bus.keys.scores_detic, Scores("detic-test", seq, now, now, instruction_id, YAWS, detic, detic))
        bus.put(bus.keys.sensors_scan, clear_scan())
        seq += 1
        await asyncio.sleep(0.1)


@contextlib.asynccontextmanager
async def fusion_running(*args: str):
    port = free_port()
    async with router_bus(port) as bus:
        commands = bus.subscribe_queued(bus.keys.cmd_velocity, Velocity.decode, depth=64)
        proc = Proc.service("fusion", port, *args)
        try:
            await wait_alive(bus, "fusion", proc)
            yield bus, commands, proc
        finally:
            proc.stop()


async def test_detic_only_with_one_object_drives_toward_its_sector():
    async with fusion_running("--fusion-mode", "detic") as (bus, commands, proc):
        await hold_instruction(bus, Instruction(id=1, text="Check the microwave oven", stamp_ns=time.time_ns()), "fusion")
        player = asyncio.create_task(play(bus, 1, ONE_OBJECT_IN_SECTOR_3))
        try:
            async with asyncio.timeout(30.0):
                while True:
                    v = (await commands.next()).msg
                    if v.reason == "track":
                        break
        finally:
            player.cancel()
    # The old extraction took sector 0 second (a tie at the minimum): θ = 51°, v = 0, turning on the spot.
    assert v.mode == "detic"
    assert v.heading_rad == pytest.approx(YAWS[3]) and v.heading_rad == pytest.approx(math.pi / 8)
    assert v.linear_x_mps > 0.0 and v.angular_z_radps == pytest.approx(0.5 * math.pi / 8)


async def test_every_sector_tied_commands_zero_and_says_so():
    async with fusion_running("--fusion-mode", "detic") as (bus, commands, proc):
        await hold_instruction(bus, Instruction(id=1, text="Check the microwave oven", stamp_ns=time.time_ns()), "fusion")
        player = asyncio.create_task(play(bus, 1, (1.0,) * 8))  # every sector empty: no preference
        out = LineReader(proc)
        try:
            await wait_for(lambda: out.has("no preferred direction"), 30.0, "fusion saying there is no preferred direction")
            tracked = []
            while len(tracked) < 5:  # past the idle and stale commands queued before the instruction and its first scores
                v = (await commands.next(timeout=2.0)).msg
                if v.reason not in ("stale", "idle"):
                    tracked.append(v)
        finally:
            player.cancel()
    assert all(v.is_zero and v.reason == "track" and v.mode == "detic" for v in tracked), [(v.reason, v.mode, v.is_zero) for v in tracked]


async def test_shutdown_ends_with_a_zero_that_says_idle_not_estop():
    async with fusion_running() as (bus, commands, proc):
        await hold_instruction(bus, Instruction(id=1, text="go", stamp_ns=time.time_ns()), "fusion")
        await commands.next(timeout=30.0)  # it runs
        proc.signal(signal.SIGTERM)
        assert proc.wait(10.0) == 0
        got: list[Velocity] = []
        with contextlib.suppress(TimeoutError):
            while True:
                got.append((await commands.next(timeout=1.0)).msg)
    last = got[-1]
    assert last.is_zero and last.reason == "idle"  # an e-stop zero would say "estop"


def test_a_flapping_decision_is_logged_once_per_interval(caplog):
    """At an obstacle's edge the decision flips track/blocked at the control rate: a few lines, not one per flip."""
    from services.fusion.controller import Decision
    from services.fusion.service import DecisionLog

    changes = DecisionLog(interval_s=60.0)
    track = Decision(Velocity(1, 0.3, 0.0, 0.0, reason="track"))
    blocked = Decision(Velocity(1, 0.0, 0.0, 0.1, reason="blocked"), note="obstacle ahead: linear speed zeroed")
    with caplog.at_level("INFO", logger="fusion"):
        for _ in range(100):  # 10 s of flapping at 10 Hz
            changes.note(blocked)
            changes.note(blocked)  # the same decision again: no change, no line
            changes.note(track)
    warnings = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "obstacle ahead" in warnings[0].getMessage()
    assert len(caplog.records) == 2  # the first of each kind
    fallback = Decision(Velocity(1, 0.3, 0.0, 0.0, mode="all:detic", reason="track"), note="clip stale, falling back to detic")
    estop = Decision(Velocity(1, 0.0, 0.0, 0.0, reason="estop"), note="e-stop engaged")
    with caplog.at_level("INFO", logger="fusion"):
        for _ in range(3):  # every other change is logged each time, however often
            changes.note(fallback)
            changes.note(estop)
    assert [r.getMessage() for r in caplog.records[2:]] == ["clip stale, falling back to detic", "e-stop engaged"] * 3
