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
"""

from __future__ import annotations

from common.bus import Bus, LatestSubscription, Received
from common.messages import Instruction

#: How often a holder asks the other holders for the current instruction (s); a newer one replaces its own.
REFETCH_S = 1.0


def _newer(old: Instruction, new: Instruction) -> bool:
    return new.id > old.id


class CurrentInstruction:
    """Subscribe to, fetch and serve the current instruction on ``bus``."""

    def __init__(
        self, bus: Bus, key: str | None = None, *, serve: bool = True, refetch_s: float | None = REFETCH_S
    ) -> None:
        self.key = key or bus.keys.cmd_instruction
        self.sub: LatestSubscription[Instruction] = bus.subscribe_latest(
            self.key, Instruction.decode, newer=_newer, fetch_current=True
        )
        if serve:
            bus.serve_latest(self.key, self.sub)
        if refetch_s:  # ask the holders again and again (see the module docstring); only a newer id is taken
            bus.every(refetch_s, lambda: bus.fetch_into(self.sub, min(1.0, refetch_s)))

    def current(self, key: str | None = None) -> Instruction | None:
        """The newest instruction (on ``key`` when the subscription is a wildcard)."""
        got = self.sub.latest(key)
        return got.msg if got is not None else None

    async def next(self, timeout: float | None = None) -> Received[Instruction]:
        """Wait for the next change of instruction."""
        return await self.sub.next(timeout)


def next_instruction_id(known: list[Instruction], now_ns: int) -> int:
    """An id larger than every known one, and than wall-clock milliseconds.

    The clock term keeps ids increasing even when no holder answered (every
    consumer restarted); the ``known`` term keeps them increasing when a
    clock is behind.
    """
    return max([now_ns // 1_000_000] + [i.id + 1 for i in known])
