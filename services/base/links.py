"""The base bridge's backends: how a Twist reaches a robot and its sensors come back.

A backend is a :class:`Link`, built by the factory registered under its
``--base`` name in :data:`BACKENDS`. The ROS factories import rosbags (via
:mod:`services.base.ros`) only when called, so the dry run and ``--help``
never need it.

* ``none``: dry run; logs what it would send, no sensors.
* ``ros1``: ``zenoh-bridge-ros1`` keys, ROS 1 serialisation.
* ``ros2``: ``zenoh-bridge-ros2dds`` keys, CDR.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any, Callable, Coroutine, Protocol

from common.bus import Bus, LatestSubscription, Publisher, Traffic
from common.log import RateLimitedLog
from common.messages import Message
from services.base.safety import Twist

if TYPE_CHECKING:
    from services.base.ros import RosCodec
    from services.base.service import Settings

log = logging.getLogger("base")


class Link(Protocol):
    """What the service needs from a backend."""

    #: Where commands go, for logs ("dry run" for none).
    target: str

    def send(self, twist: Twist) -> None:
        """Hand one command to the robot (never raises for a finite twist)."""

    def relays(self) -> list[Coroutine[Any, Any, None]]:
        """Coroutines that carry the robot's sensors to the bus until cancelled."""


class DryRunLink:
    """``--base none``: log what would be sent (rate-limited); the first zero after motion always."""

    target = "dry run"

    def __init__(self) -> None:
        self._say = RateLimitedLog(log, interval_s=2.0)
        self._last: Twist | None = None

    def send(self, twist: Twist) -> None:
        fields = {"linear_x_mps": round(twist.linear_x_mps, 4), "angular_z_radps": round(twist.angular_z_radps, 4)}
        if twist.is_zero and (self._last is None or not self._last.is_zero):
            log.info("dry run: would send zero", extra={"fields": fields})
        elif not twist.is_zero:
            self._say.info("send", "dry run: would send", **fields)
        self._last = twist

    def relays(self) -> list[Coroutine[Any, Any, None]]:
        return []


async def _relay(sub: LatestSubscription[Message], out: Publisher) -> None:
    """Republish every new sensor message (latest-only: a slow loop skips, never lags)."""
    async for got in sub:
        out.put(got.msg)


class RosLink:
    """A Twist publisher and the scan/odom relays on one bridge's keys."""

    def __init__(self, bus: Bus, codec: RosCodec, settings: Settings, *, cmd_key: str, scan_key: str, odom_key: str) -> None:
        from services.base.ros import SensorPose

        self.codec = codec
        self.target = cmd_key
        self.cmd_key, self.scan_key, self.odom_key = cmd_key, scan_key, odom_key
        pose = SensorPose(settings.laser_x_m, settings.laser_y_m, settings.laser_yaw_rad)
        clock, stamp_from = bus.clock, settings.stamp_from
        self._cmd = bus.publisher(cmd_key, Traffic.CONTROL)
        # The decoders run on zenoh's threads; a failure is counted, logged and dropped by the bus.
        scan_sub = bus.subscribe_latest(
            scan_key, lambda p: codec.decode_scan(p, now_ns=clock.time_ns(), pose=pose, stamp_from=stamp_from)
        )
        odom_sub = bus.subscribe_latest(
            odom_key, lambda p: codec.decode_odom(p, now_ns=clock.time_ns(), stamp_from=stamp_from)
        )
        self._feeds = [
            (scan_sub, bus.publisher(bus.keys.sensors_scan, Traffic.DATA)),
            (odom_sub, bus.publisher(bus.keys.state_odom, Traffic.DATA)),
        ]

    def send(self, twist: Twist) -> None:
        self._cmd.put(self.codec.encode_twist(twist))

    def relays(self) -> list[Coroutine[Any, Any, None]]:
        return [_relay(sub, out) for sub, out in self._feeds]


def _ros1(settings: Settings, bus: Bus) -> RosLink:
    from services.base.ros import LASER_SCAN, ODOMETRY, TWIST, Ros1Codec

    codec = Ros1Codec()
    ns_in, ns_out = settings.ros1_bridge_namespace, settings.ros1_cmd_namespace_resolved
    return RosLink(
        bus,
        codec,
        settings,
        cmd_key=codec.topic_key(TWIST, settings.cmd_vel_topic, ns_out),
        scan_key=codec.topic_key(LASER_SCAN, settings.scan_topic, ns_in),
        odom_key=codec.topic_key(ODOMETRY, settings.odom_topic, ns_in),
    )


def _ros2(settings: Settings, bus: Bus) -> RosLink:
    from services.base.ros import Ros2Codec

    ns = settings.ros2_namespace
    return RosLink(
        bus,
        Ros2Codec(),
        settings,
        cmd_key=Ros2Codec.topic_key(settings.cmd_vel_topic, ns),
        scan_key=Ros2Codec.topic_key(settings.scan_topic, ns),
        odom_key=Ros2Codec.topic_key(settings.odom_topic, ns),
    )


def _none(settings: Settings, bus: Bus) -> DryRunLink:
    return DryRunLink()


#: ``--base`` name → factory(settings, bus) → Link.
BACKENDS: dict[str, Callable[[Settings, Bus], Link]] = {"none": _none, "ros1": _ros1, "ros2": _ros2}

