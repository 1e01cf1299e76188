"""Injectable clocks (the real one and a fake one for tests), and pacing on them.

Code that stamps, waits or measures age takes a :class:`Clock` so that tests
can drive time by hand. ``time_ns`` is wall time (the ``stamp_ns`` of
messages), ``monotonic_ns`` is for intervals and rates. :func:`ticks` is a
fixed-rate loop (fusion, the base), :class:`RateCap` an upper bound on the
rate of a loop driven by its input (the camera, the scorers), and
:class:`Backoff` the delays between retries (the bus, the camera device).
"""

from __future__ import annotations

import asyncio
import time
from typing import AsyncIterator, Protocol


class Clock(Protocol):
    def time_ns(self) -> int: ...

    def monotonic_ns(self) -> int: ...

    async def sleep(self, seconds: float) -> None: ...


class SystemClock:
    """The process's real clocks."""

    def time_ns(self) -> int:
        return time.time_ns()

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds))


class FakeClock:
    """A clock that moves only when told to (``advance``) or when slept on.

    ``sleep`` advances time by the requested amount at once and yields to the
    event loop, so a periodic loop runs its iterations back to back.
    """

    def __init__(self, start_ns: int = 1_700_000_000_000_000_000) -> None:
        self._wall_ns = start_ns
        self._mono_ns = 0

    def time_ns(self) -> int:
        return self._wall_ns

    def monotonic_ns(self) -> int:
        return self._mono_ns

    def advance(self, seconds: float) -> None:
        step = int(round(seconds * 1e9))
        if step < 0:
            raise ValueError("a clock does not go backwards")
        self._wall_ns += step
        self._mono_ns += step

    async def sleep(self, seconds: float) -> None:
        self.advance(max(0.0, seconds))
        await asyncio.sleep(0)


async def ticks(rate_hz: float, clock: Clock) -> AsyncIterator[int]:
    """Yield the tick index at ``rate_hz`` on ``clock``, without drift.

    Ticks are scheduled on a fixed grid from the first one; when the body
    overruns, the missed ticks are skipped (never bunched up), so a slow
    iteration delays the loop but never makes it race to catch up.
    """
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    period_ns = int(1e9 / rate_hz)
    start = clock.monotonic_ns()
    index = 0
    while True:
        yield index
        now = clock.monotonic_ns()
        index = max(index + 1, (now - start) // period_ns + 1)
        await clock.sleep((start + index * period_ns - now) / 1e9)


class Backoff:
    """Retry delays: ``initial_s``, doubling up to ``max_s``; ``reset`` after a success."""

    def __init__(self, initial_s: float = 0.25, max_s: float = 5.0) -> None:
        self.initial_s, self.max_s = min(initial_s, max_s), max_s
        self._next = self.initial_s

    def next(self) -> float:
        delay = self._next
        self._next = min(self._next * 2, self.max_s)
        return delay

    def reset(self) -> None:
        self._next = self.initial_s


class RateCap:
    """At most ``rate_hz`` passes a second: :meth:`wait` sleeps out the rest of the period.

    Unlike :func:`ticks` it never waits for a tick when the caller is already
    late (the caller waits on its own input first, a frame or a score), so a
    pass starts at once when the last one began a period or more ago.
    """

    def __init__(self, rate_hz: float, clock: Clock) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.clock = clock
        self.period_ns = int(1e9 / rate_hz)
        self._last_ns: int | None = None

    async def wait(self) -> None:
        """Return when the period since the previous :meth:`wait` returned is over; marks this pass's start."""
        now = self.clock.monotonic_ns()
        if self._last_ns is not None and now - self._last_ns < self.period_ns:
            await self.clock.sleep((self.period_ns - (now - self._last_ns)) / 1e9)
        self._last_ns = self.clock.monotonic_ns()
