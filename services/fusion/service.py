"""Fusion: the reflex loop turning the latest scores into ``cmd/velocity``.

Reads:     ``scores/clip``, ``scores/detic`` (latest), ``cmd/instruction``
           (current), ``cmd/estop`` (latched).
Publishes: ``cmd/velocity`` (Velocity, every period).
Settings:  see ``python -m services.fusion --help``.

This version runs the loop and its safe outcomes only: zero with reason
``idle`` (no or empty instruction), ``estop`` (engaged) or ``stale`` (no
fresh scores). Heading fusion and the obstacle gate are the fusion issue's
work.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from common.bus import Bus, Traffic
from common.clock import ticks
from common.instruction import CurrentInstruction
from common.estop import LatchedEStop
from common.messages import Velocity
from common.settings import Settings as _Base
from common.settings import setting

log = logging.getLogger("fusion")


@dataclass(frozen=True)
class Settings(_Base):
    rate_hz: float = setting(10.0, "control loop rate (paper: 10)", min=0.1, max=1000.0)


async def main(settings: Settings, bus: Bus) -> None:
    instruction = CurrentInstruction(bus)
    estop = LatchedEStop(bus)
    pub = bus.publisher(bus.keys.cmd_velocity, Traffic.CONTROL)
    async for _ in ticks(settings.rate_hz, bus.clock):
        current = instruction.current()
        if estop.engaged:
            reason = "estop"
        elif current is None or current.is_stop:
            reason = "idle"
        else:
            reason = "stale"
        pub.put(Velocity(bus.clock.time_ns(), 0.0, 0.0, 0.0, reason=reason))
