"""Who may set the robot's instruction and e-stop, whatever key expression or id a peer uses.

On the bus contract (the in-memory fake and real zenoh peers on loopback):

* a sample put on a key expression with wildcards (``**/cmd/estop``,
  ``cmd/*``, ``*/estop``) is refused by every safety subscriber, so it
  cannot open a fresh ordering slot: an hour-old release put that way never
  frees an engaged e-stop (it did, through ``**/cmd/estop``);
* an instruction id far beyond the newest held and the holder's clock
  (2^63 − 1) is refused, first or later, by subscription or by a late
  joiner's fetch, and ``next_instruction_id`` never counts one;
* a scorer asks for the instruction and never answers for it.
"""

from __future__ import annotations

import asyncio
import logging
import time

import numpy as np
import pytest

from common.bus import MemoryBus, MemoryNetwork
from common.estop import LatchedEStop
from common.instruction import MAX_ID_LEAD, CurrentInstruction, next_instruction_id
from common.keys import is_concrete
from common.messages import MAX_SEQ, EStop, Frame, Instruction, Velocity
from common.scorer import SectorResult, run_scorer
from tests.helpers import put_until, wait_for

WILDCARD_FORMS = ("**/cmd/estop", "cmd/*", "*/estop", "cmd/**", "**")


def now_ms() -> int:
    return time.time_ns() // 1_000_000


def test_documented_lead_and_concrete_keys():
    assert MAX_ID_LEAD == 60_000  # 60 s of the operator's clock in ms (docs/design.md)
    assert is_concrete("cmd/estop") and is_concrete("fetch1/cmd/estop")
    assert not any(is_concrete(k) for k in WILDCARD_FORMS + ("cmd/$*stop",))


@pytest.mark.parametrize("form", WILDCARD_FORMS)
async def test_a_release_under_a_wildcard_expression_never_frees_the_estop(bus_pair, form):
    a, b = bus_pair
    latch = LatchedEStop(b)
    engage = EStop(time.time_ns(), True, "operator")
    await put_until(lambda: a.put(a.keys.cmd_estop, engage), lambda: wait_for(lambda: latch.engaged, 0.5, "engaged"))
    hour_old = EStop(time.time_ns() - 3600 * 10**9, False, "replayed")
    fresh = EStop(time.time_ns(), False, "not the operator")  # a sane stamp under a wildcard: refused all the same
    a.put(form, hour_old)
    a.put(form, fresh)
    await wait_for(lambda: b.dropped[form] >= 2, 5.0, f"both samples under {form!r} refused")
    assert latch.engaged and latch.state == engage
    release = EStop(time.time_ns(), False, "operator")  # the operator's own release, on the key itself
    a.put(a.keys.cmd_estop, release)
    await wait_for(lambda: latch.state == release, 5.0, "the operator's release")


async def test_an_instruction_under_a_wildcard_expression_is_refused(bus_pair):
    a, b = bus_pair
    held = CurrentInstruction(b, refetch_s=None)
    first = Instruction(now_ms(), "go to the kitchen", time.time_ns())
    await put_until(lambda: a.put(a.keys.cmd_instruction, first), lambda: wait_for(lambda: held.current() == first, 0.5, "held"))
    a.put("**/cmd/instruction", Instruction(first.id + 1, "go outside", time.time_ns()))
    await wait_for(lambda: b.dropped["**/cmd/instruction"] >= 1, 5.0, "the wildcard sample refused")
    assert held.current() == first


async def test_velocity_under_a_wildcard_expression_is_refused(bus_pair):
    a, b = bus_pair
    commands = b.subscribe_queued(b.keys.cmd_velocity, Velocity.decode, depth=4)
    ok = Velocity(time.time_ns(), 0.1, 0.0, 0.0, reason="track")
    await put_until(lambda: a.put(a.keys.cmd_velocity, ok), lambda: commands.next(0.5))
    a.put("cmd/*", Velocity(time.time_ns(), 2.0, 0.0, 0.0, reason="track"))
    await wait_for(lambda: b.dropped["cmd/*"] >= 1, 5.0, "the wildcard command refused")
    while True:  # whatever of the first command's repeats is still queued, never the wildcard one
        try:
            got = await commands.next(0.2)
        except TimeoutError:
            break
        assert got.msg.linear_x_mps == 0.1


@pytest.mark.parametrize("ahead", [MAX_SEQ, "lead+1"])
async def test_an_id_far_ahead_is_refused_first_or_later(ahead):
    net = MemoryNetwork()
    async with MemoryBus(net) as a, MemoryBus(net) as b:
        held = CurrentInstruction(b, refetch_s=None)
        far = MAX_SEQ if ahead == MAX_SEQ else now_ms() + MAX_ID_LEAD + 1000
        a.put(a.keys.cmd_instruction, Instruction(far, "hijacked", time.time_ns()))  # nothing held yet
        await wait_for(lambda: held.order.refused == 1, 2.0, "the first, far-ahead id refused")
        assert held.current() is None
        ok = Instruction(now_ms(), "go to the kitchen", time.time_ns())
        a.put(a.keys.cmd_instruction, ok)
        await wait_for(lambda: held.current() == ok, 2.0, "a sane id taken")
        a.put(a.keys.cmd_instruction, Instruction(far, "hijacked", time.time_ns()))
        await wait_for(lambda: held.order.refused == 2, 2.0, "the later far-ahead id refused")
        assert held.current() == ok
        step = Instruction(ok.id + MAX_ID_LEAD, "the operator's next one", time.time_ns())  # within the lead: taken
        a.put(a.keys.cmd_instruction, step)
        await wait_for(lambda: held.current() == step, 2.0, "an id within the lead taken")


async def test_a_late_joiner_refuses_a_far_ahead_answer():
    net = MemoryNetwork()
    async with MemoryBus(net) as a, MemoryBus(net) as b:
        hostile = Instruction(MAX_SEQ, "hijacked", time.time_ns()).encode()
        a.serve(a.keys.cmd_instruction, lambda: [(a.keys.cmd_instruction, hostile)])
        late = CurrentInstruction(b, refetch_s=None)  # asks the holders at start
        await wait_for(lambda: late.order.refused >= 1, 2.0, "the answered id refused")
        assert late.current() is None


def test_next_instruction_id_leaves_out_ids_no_holder_would_take():
    now = time.time_ns()
    ms = now // 1_000_000
    honest = Instruction(ms + 5, "held", now)
    assert next_instruction_id([honest], now) == ms + 6
    assert next_instruction_id([honest, Instruction(MAX_SEQ, "x", now)], now) == ms + 6
    assert next_instruction_id([Instruction(ms + MAX_ID_LEAD + 1, "x", now)], now) == ms
    assert next_instruction_id([], now) == ms


class _Model:
    name = "probe"

    def prepare(self, text: str) -> None:
        pass

    def score(self, bands):
        return [SectorResult(np.linspace(0.0, 1.0, 8)) for _ in bands]


async def test_a_scorer_asks_for_the_instruction_and_never_answers_for_it():
    net = MemoryNetwork()
    async with MemoryBus(net) as operator, MemoryBus(net) as scorer_bus, MemoryBus(net) as late:
        task = asyncio.create_task(
            run_scorer(scorer_bus, _Model(), scores_key="scores/clip", n_split=8, max_rate_hz=50.0,
                       log=logging.getLogger("test"))
        )  # fmt: skip
        scores = operator.subscribe_latest(operator.keys.scores_clip, lambda p: p)
        try:
            ins = Instruction(now_ms(), "go to the kitchen", time.time_ns())
            band = np.zeros((40, 160, 3), np.uint8)

            def put() -> None:
                operator.put(operator.keys.cmd_instruction, ins)
                operator.put(operator.keys.frames_equirect, Frame.from_image(band, seq=1, stamp_ns=time.time_ns()))

            await put_until(put, lambda: scores.next(0.5))  # the scorer holds the instruction: it scored under it
            assert await late.query_raw(late.keys.cmd_instruction, 0.5) == []  # and answers nobody with it
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
