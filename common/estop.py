"""The latched e-stop state, as the base, fusion and the launcher hold it.

``cmd/estop`` is latched: an engaged e-stop holds until a release with a
later stamp. Every holder answers queries on the key, so a process that
(re)starts while the e-stop is engaged learns it at once.
"""

from __future__ import annotations

from common.bus import Bus, LatestSubscription
from common.messages import EStop


def _newer(old: EStop, new: EStop) -> bool:
    return new.stamp_ns >= old.stamp_ns


class LatchedEStop:
    def __init__(self, bus: Bus, *, serve: bool = True) -> None:
        self.sub: LatestSubscription[EStop] = bus.subscribe_latest(
            bus.keys.cmd_estop, EStop.decode, newer=_newer, fetch_current=True
        )
        if serve:
            bus.serve_latest(bus.keys.cmd_estop, self.sub)

    @property
    def state(self) -> EStop | None:
        got = self.sub.latest()
        return got.msg if got is not None else None

    @property
    def engaged(self) -> bool:
        state = self.state
        return state is not None and state.engaged
