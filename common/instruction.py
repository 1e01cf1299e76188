"""The current instruction, as every consumer (clip, detic, fusion, launcher) sees it.

Instructions are latest-only with a monotonic ``id``: a newer id replaces an
older one, a late or repeated older one is ignored. Each holder also answers
queries on ``cmd/instruction``, so a process that starts after the operator
spoke still gets the current instruction from any live holder (and
``reflexnav say`` learns the current id, to hand out a larger one).

Every holder also asks the others again every :data:`REFETCH_S`, so one that
missed an instruction catches up by itself: a GPU box partitioned for longer
than zenoh's lease (its session closed, then reopened) or a message dropped
under congestion would otherwise leave its scorers on the previous id, whose
scores fusion ignores, until the operator speaks again.

Authority (docs/design.md, "Safety rules"): only the operator creates
instructions (the router's access-control list lets no one else publish
them), and only the robot's holders (the router's, fusion) answer late
joiners; a scorer asks and never answers (``serve=False``), so a scorer box
cannot hand the robot an instruction. Ids are the operator's clock in
milliseconds, so an id more than :data:`MAX_ID_LEAD` beyond both the newest
id held and this holder's own clock is refused wherever it comes from: no
id near 2^63 − 1 can be planted to lock the operator's next ``say`` out.
"""

from __future__ import annotations

import logging

from common.bus import Bus, LatestSubscription, Received
from common.clock import Clock
from common.log import RateLimitedLog
from common.messages import Instruction

log = logging.getLogger("reflexnav.instruction")

#: How often a holder asks the other holders for the current instruction (s); a newer one replaces its own.
REFETCH_S = 1.0
#: An id further than this beyond both the newest held and this holder's clock (ms) is refused (60 s of clock).
MAX_ID_LEAD = 60_000


class _Order:
    """The instruction ordering of one holder: newer ids only, none far beyond what is held and the clock."""

    def __init__(self, clock: Clock) -> None:
        self._clock = clock
        self._warn = RateLimitedLog(log)
        #: Instructions refused for an id too far ahead.
        self.refused = 0

    def __call__(self, held: Instruction | None, new: Instruction) -> bool:
        held_id = held.id if held is not None else 0
        if new.id <= held_id:
            return False
        bound = max(held_id, self._clock.time_ns() // 1_000_000) + MAX_ID_LEAD
        if new.id > bound:
            self.refused += 1
            self._warn.warning(
                "id-lead", "instruction refused: its id is far beyond the newest held and this clock",
                id=new.id, bound=bound, refused=self.refused, text=repr(new.text[:60]),
            )  # fmt: skip
            return False
        return True


class CurrentInstruction:
    """Subscribe to and fetch the current instruction on ``bus``; ``serve`` also answers late joiners.

    Only the robot's holders serve (the router's, fusion): a scorer passes
    ``serve=False`` and only asks (see the module docstring).
    """

    def __init__(
        self, bus: Bus, key: str | None = None, *, serve: bool = True, refetch_s: float | None = REFETCH_S
    ) -> None:
        self.key = key or bus.keys.cmd_instruction
        self.order = _Order(bus.clock)
        self.sub: LatestSubscription[Instruction] = bus.subscribe_latest(
            self.key, Instruction.decode, newer=self.order, fetch_current=True
        )
        if serve:
            bus.serve_latest(self.key, self.sub)
        if refetch_s:  # ask the holders again and again (see the module docstring); only a newer id is taken
            bus.every(refetch_s, lambda: bus.fetch_into(self.sub, min(1.0, refetch_s)))

    def held_ids(self) -> dict[str, int]:
        """The id held per key (what a scorer reports in its stats: it answers no instruction query)."""
        return {got.key: got.msg.id for got in self.sub.all_latest()}

    def current(self, key: str | None = None) -> Instruction | None:
        """The newest instruction (on ``key`` when the subscription is a wildcard)."""
        got = self.sub.latest(key)
        return got.msg if got is not None else None

    async def next(self, timeout: float | None = None) -> Received[Instruction]:
        """Wait for the next change of instruction."""
        return await self.sub.next(timeout)


def next_instruction_id(known: list[Instruction], now_ns: int) -> int:
    """An id larger than every known one the holders would take, and than wall-clock milliseconds.

    The clock term keeps ids increasing even when no holder answered (every
    consumer restarted); the ``known`` term keeps them increasing when a
    clock is behind. A known id more than :data:`MAX_ID_LEAD` beyond the
    clock is left out, by the rule every holder applies: an honest holder
    never holds one, so only a careless or hostile answer says it, and
    counting it would hand out an id every holder refuses.
    """
    now_ms = now_ns // 1_000_000
    return max([now_ms] + [i.id + 1 for i in known if i.id <= now_ms + MAX_ID_LEAD])
