"""The loop both scorers share: newest frame, current instruction, own rate.

A scorer takes the newest ``frames/equirect`` as soon as it is free, at most
``max_rate_hz`` times a second, and never queues: frames that arrived while
it was busy are skipped. An empty instruction means stop: nothing is scored
for it.
"""

from __future__ import annotations

import logging
from typing import Awaitable, Callable

from common.bus import Bus
from common.instruction import CurrentInstruction
from common.messages import Frame, Instruction

ScoreFn = Callable[[Frame, Instruction], Awaitable[None]]


async def run_scorer_loop(bus: Bus, max_rate_hz: float, score: ScoreFn | None, log: logging.Logger) -> None:
    """Call ``score(frame, instruction)`` on the newest frame at up to ``max_rate_hz``."""
    frames = bus.subscribe_latest(bus.keys.frames_equirect, Frame.decode)
    instruction = CurrentInstruction(bus)
    min_period_ns = int(1e9 / max_rate_hz)
    last_ns = None
    skipped_no_model = 0
    while True:
        got = await frames.next()
        now = bus.clock.monotonic_ns()
        if last_ns is not None and now - last_ns < min_period_ns:
            await bus.clock.sleep((min_period_ns - (now - last_ns)) / 1e9)
            got = frames.latest() or got  # the newest after the wait, never an old one
        last_ns = bus.clock.monotonic_ns()
        current = instruction.current()
        if current is None or current.is_stop:
            continue
        if score is None:
            skipped_no_model += 1
            if skipped_no_model == 1:
                log.warning("no scoring backend in this version: frames are consumed, no scores published")
            continue
        await score(got.msg, current)
