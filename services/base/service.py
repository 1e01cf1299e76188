"""Base bridge: ``cmd/velocity`` to the robot, the robot's sensors to the bus.

Reads:     ``cmd/velocity`` (queued), ``cmd/estop`` (latched).
Publishes: to the robot; ``sensors/scan`` and ``state/odom`` from it.
Settings:  see ``python -m services.base --help``.

This version has the dry-run backend ``none`` only, which logs what it would
send; the ROS 1/ROS 2 bridges and the watchdog are the base bridge issue's
work.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from common.bus import Bus
from common.log import RateLimitedLog
from common.messages import Velocity
from common.settings import Settings as _Base
from common.settings import setting

log = logging.getLogger("base")


@dataclass(frozen=True)
class Settings(_Base):
    base: str = setting("none", "robot backend", choices=("none",))


async def main(settings: Settings, bus: Bus) -> None:
    commands = bus.subscribe_queued(bus.keys.cmd_velocity, Velocity.decode, depth=4)
    say = RateLimitedLog(log, interval_s=2.0)
    async for got in commands:
        cmd = got.msg
        say.info(
            "cmd",
            "dry run: would send",
            linear_x_mps=cmd.linear_x_mps,
            angular_z_radps=cmd.angular_z_radps,
            reason=cmd.reason,
        )
