"""The e-stop against skewed and extreme stamps: engaging always holds the robot still; the operator can always release.

Stamps a careless or hostile peer may send: an hour ahead, 60 s ahead, 0,
2^63 − 1, and the stamps in between. On the bus contract (memory and real
zenoh) and through the base service to the robot's /cmd_vel.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

import pytest

from common.bus import MemoryBus, MemoryNetwork
from common.clock import FakeClock
from common.estop import MAX_SKEW_NS, LatchedEStop
from common.messages import MAX_STAMP_NS, EStop, Velocity
from services.base.safety import Twist
from services.base.service import Settings, main
from tests.helpers import memory_pair, put_until, reflexnav_cli, wait_for

def stamp(offset_ns: int = 0) -> int:
    return max(0, min(MAX_STAMP_NS, time.time_ns() + offset_ns))


#: Stamps a careless or hostile peer may send, computed when used (the clock moves on between tests).
WILD = [
    lambda: stamp(60 * 10**9),
    lambda: MAX_STAMP_NS,
    lambda: 0,
    lambda: stamp(-3600 * 10**9),
    lambda: stamp(MAX_SKEW_NS + 10**9),
]


async def holds(latch: LatchedEStop, state: EStop, timeout: float = 5.0) -> None:
    await wait_for(lambda: latch.state == state, timeout, f"the holder holding {state}")


@pytest.mark.parametrize("wild", WILD, ids=["60s-ahead", "max", "zero", "hour-behind", "just-past-skew"])
async def test_a_wild_release_never_frees_and_the_operator_still_can(bus_pair, wild):
    a, b = bus_pair
    latch = LatchedEStop(b)
    engage = EStop(stamp(), True, "operator")
    # zenoh routes the subscription asynchronously: engage (again) until it is held
    await put_until(lambda: a.put(a.keys.cmd_estop, engage), lambda: holds(latch, engage))
    a.put(a.keys.cmd_estop, EStop(wild(), False, "rogue"))
    await wait_for(lambda: latch.refused >= 1, 5.0, "the wild release refused")
    assert latch.engaged
    release = EStop(stamp(), False, "operator")  # stamped by a sane clock: works at once
    a.put(a.keys.cmd_estop, release)
    await holds(latch, release)
    assert not latch.engaged


@pytest.mark.parametrize("wild", WILD, ids=["60s-ahead", "max", "zero", "hour-behind", "just-past-skew"])
async def test_an_engage_with_any_stamp_holds_even_after_a_future_release(bus_pair, wild):
    a, b = bus_pair
    latch = LatchedEStop(b)
    # The old rule ("newest stamp wins") let a release stamped ahead outrank every later engage.
    ahead = EStop(stamp(4 * 10**9), False, "early release")  # within the skew bound: taken
    await put_until(lambda: a.put(a.keys.cmd_estop, ahead), lambda: holds(latch, ahead))  # once the route is up
    engage = EStop(wild(), True, "operator")
    a.put(a.keys.cmd_estop, engage)
    await holds(latch, engage)  # honoured at once, whatever its stamp
    release = EStop(stamp(), False, "operator")
    a.put(a.keys.cmd_estop, release)
    await holds(latch, release)  # and the operator can always release it


async def test_a_late_joiner_takes_an_engaged_answer_over_a_released_one():
    net = MemoryNetwork()
    async with MemoryBus(net) as a, MemoryBus(net) as b, MemoryBus(net) as c:
        released_holder = LatchedEStop(a)  # a holder that saw a release ...
        a.put(a.keys.cmd_estop, EStop(stamp(), False, "released"))
        await wait_for(lambda: released_holder.state is not None, 5.0, "first holder")
        engaged_holder = LatchedEStop(b)  # ... and one that holds an engage (it missed the release)
        engaged_holder.sub.offer(b.keys.cmd_estop, EStop(stamp(), True, "engaged").encode())
        late = LatchedEStop(c)  # asks both
        # Both answers are offered in one pass once the query returns: the first one held means all were.
        await wait_for(lambda: late.state is not None, 5.0, "late joiner fetched")
        assert late.engaged  # the safe side wins


@contextlib.asynccontextmanager
async def base_running():
    settings = Settings(base="none", max_linear_accel_mps2=100.0, cmd_timeout_ms=5000, publish_hz=50.0)
    async with memory_pair() as (operator, base_bus):
        sent: list[Twist] = []
        task = asyncio.create_task(main(settings, base_bus))
        await wait_for(lambda: bool(base_bus.network.subscribers), 5.0, "base up")
        from services.base import links

        # Watch what the dry-run link is told (its send), as the robot would see it.
        original = links.DryRunLink.send
        links.DryRunLink.send = lambda self, twist: (sent.append(twist), original(self, twist))[1]  # type: ignore[method-assign]
        try:
            yield operator, sent
        finally:
            links.DryRunLink.send = original  # type: ignore[method-assign]
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


@pytest.mark.parametrize("engage_stamp", WILD[:3], ids=["60s-ahead", "max", "zero"])
async def test_the_base_holds_the_robot_still_whatever_the_engage_says(engage_stamp):
    async with base_running() as (operator, sent):
        go = Velocity(stamp(), 0.3, 0.0, 0.0, reason="track")

        async def drive_until(pred, what: str, timeout: float = 5.0) -> None:
            deadline = time.monotonic() + timeout
            while not pred():
                assert time.monotonic() < deadline, what
                operator.put(operator.keys.cmd_velocity, go)
                await asyncio.sleep(0.02)

        await drive_until(lambda: sent and sent[-1].linear_x_mps > 0, "moving")
        operator.put(operator.keys.cmd_estop, EStop(stamp(5 * 10**9), False, "rogue, ahead"))
        operator.put(operator.keys.cmd_estop, EStop(engage_stamp(), True, "operator"))
        await drive_until(lambda: sent[-1].is_zero, "held still")
        n = len(sent)
        for _ in range(20):  # fusion, or a rogue, keeps commanding
            operator.put(operator.keys.cmd_velocity, go)
            operator.put(operator.keys.cmd_estop, EStop(MAX_STAMP_NS, False, "rogue"))
            await asyncio.sleep(0.01)
        assert len(sent) > n and all(t.is_zero for t in sent[n:])
        operator.put(operator.keys.cmd_estop, EStop(stamp(), False, "operator"))
        await drive_until(lambda: sent[-1].linear_x_mps > 0, "moving after the operator's release")


@pytest.mark.zenoh
async def test_say_and_estop_survive_hostile_holders():
    """A peer answering with an instruction id of 2^63 − 1 and a release stamped 2^63 − 1 locks neither command out."""
    from common.instruction import CurrentInstruction
    from common.messages import MAX_SEQ, Instruction
    from tests.helpers import endpoint, free_port, router_bus

    port = free_port()
    async with router_bus(port) as bus:
        hostile = [
            (bus.keys.cmd_instruction, Instruction(MAX_SEQ, "hijacked", MAX_STAMP_NS).encode()),
            (bus.keys.cmd_estop, EStop(MAX_STAMP_NS, False, "hostile").encode()),
        ]
        bus.serve(bus.keys.cmd_instruction, lambda: hostile[:1])
        bus.serve(bus.keys.cmd_estop, lambda: hostile[1:])
        honest = LatchedEStop(bus)  # as the base holds it, and confirms it
        bus.serve_held(bus.keys.held("base", "test-1", "estop"), honest.sub)
        driven = CurrentInstruction(bus)  # as fusion holds it, and confirms it
        bus.serve_held(bus.keys.held("fusion", "test-1", "instruction"), driven.sub)

        async def cli(*args: str):
            return await reflexnav_cli(*args, "--connect", endpoint(port))

        for words in (["Go to the kitchen"], ["--stop"]):  # the operator's next say, and say --stop, take effect
            rc, out, err = await cli("say", *words)
            assert rc == 0 and "Traceback" not in err and "(held by fusion test-1)" in out, (out, err)
            said = int(out.split()[1].rstrip(":"))
            assert driven.current() is not None and driven.current().id == said < MAX_SEQ
        assert driven.current().is_stop
        rc, out, err = await cli("estop", "--reason", "test")
        assert rc == 0 and "Traceback" not in err and "engaged (held by base test-1)" in out, (out, err)
        assert honest.engaged
        rc, out, err = await cli("estop", "--release")
        assert rc == 0 and "released" in out, (out, err)
        assert not honest.engaged


async def test_an_answered_release_never_replaces_an_engage_held_since_the_question():
    """A holder's answer may predate what reached this one while it asked: its release must not free the robot."""
    net = MemoryNetwork()
    async with MemoryBus(net) as a, MemoryBus(net) as b:
        fetched = asyncio.Event()
        spawn = b.spawn

        def tracked(coro) -> None:  # the start-up fetch is the one task LatchedEStop spawns: know when it is done
            async def run() -> None:
                try:
                    await coro
                finally:
                    fetched.set()

            spawn(run())

        b.spawn = tracked  # type: ignore[method-assign]
        late = LatchedEStop(b)  # starts (serving, as the base and fusion do) and asks the live holders
        engage = EStop(stamp(), True, "operator")
        release = EStop(stamp(), False, "an older release")

        def stale_holder() -> list[tuple[str, bytes]]:
            # Asked after the late joiner's own answer was taken: the operator's engage reaches it now,
            # while this holder still answers with the release it held before.
            a.put(a.keys.cmd_estop, engage)
            return [(a.keys.cmd_estop, release.encode())]

        a.serve(a.keys.cmd_estop, stale_holder)
        await asyncio.wait_for(fetched.wait(), 5.0)
        assert late.state == engage and late.engaged


async def test_the_release_skew_bound_is_five_seconds():
    """docs/design.md and common/estop.py document 5 s: a release 5 s off is taken, 5 s and 1 ns off is refused."""
    clock = FakeClock()
    net = MemoryNetwork()
    async with MemoryBus(net, clock=clock) as a, MemoryBus(net, clock=clock) as b:
        latch = LatchedEStop(b)  # the default bound
        key = a.keys.cmd_estop
        now = clock.time_ns()
        a.put(key, EStop(now, True, "operator"))  # the memory bus delivers at once, on this thread
        assert latch.engaged
        a.put(key, EStop(now + 5_000_000_001, False, "just ahead of the bound"))
        a.put(key, EStop(now - 5_000_000_001, False, "just behind the bound"))
        a.put(key, EStop(now + 50_000_000_000, False, "50 s ahead"))
        assert latch.refused == 3 and latch.engaged
        a.put(key, EStop(now + 5_000_000_000, False, "5 s ahead"))
        assert latch.refused == 3 and not latch.engaged
        a.put(key, EStop(now, True, "operator"))
        a.put(key, EStop(now - 5_000_000_000, False, "5 s behind"))
        assert latch.refused == 3 and not latch.engaged
    assert MAX_SKEW_NS == 5_000_000_000
