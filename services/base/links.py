"""The base bridge's backends: how a Twist reaches a robot and its sensors come back.

A backend is a :class:`Link`, registered in :data:`LINKS` under its
``--base`` name with its configuration class
(:mod:`services.base.configuration_links`) and its factory
``factory(config, bus, sensors) -> Link``. The ROS factories import rosbags
(via :mod:`services.base.ros`) only when called, so the dry run and
``--help`` never need it.

* ``none``: dry run; logs what it would send, no sensors.
* ``ros1``: ``zenoh-bridge-ros1`` keys, ROS 1 serialisation.
* ``ros2``: ``zenoh-bridge-ros2dds`` keys, CDR.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Coroutine, Protocol

from common.bus import Bus, LatestSubscription, Publisher, Traffic
from common.log import RateLimitedLog
from common.messages import Message
from common.registry import Registry
from services.base.configuration_links import DryRunConfig, Ros1Config, Ros2Config
from services.base.safety import Twist

if TYPE_CHECKING:
    from services.base.ros import RosCodec

log = logging.getLogger("base")


@dataclass(frozen=True)
class SensorOptions:
    """What the service tells every link about the robot's sensors."""

    #: Laser pose in the base frame (a LaserScan does not carry it).
    laser_x_m: float = 0.235
    laser_y_m: float = 0.0
    laser_yaw_rad: float = 0.0
    #: ``header`` (the ROS stamp, receive time when unset) or ``receive``.
    stamp_from: str = "header"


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
    """A Twist publisher and the scan/odom relays on one bridge's keys.

    ``scan_keys`` and ``odom_keys`` may hold several key expressions (the
    ROS 1 bridge's two key forms); every one feeds the same bus key.
    """

    def __init__(
        self,
        bus: Bus,
        codec: RosCodec,
        sensors: SensorOptions,
        *,
        cmd_key: str,
        scan_keys: tuple[str, ...],
        odom_keys: tuple[str, ...],
    ) -> None:
        from services.base.ros import SensorPose

        self.codec = codec
        self.target = cmd_key
        self.cmd_key, self.scan_keys, self.odom_keys = cmd_key, scan_keys, odom_keys
        pose = SensorPose(sensors.laser_x_m, sensors.laser_y_m, sensors.laser_yaw_rad)
        clock, stamp_from = bus.clock, sensors.stamp_from
        self._cmd = bus.publisher(cmd_key, Traffic.CONTROL)
        scan_out = bus.publisher(bus.keys.sensors_scan, Traffic.DATA)
        odom_out = bus.publisher(bus.keys.state_odom, Traffic.DATA)
        # The decoders run on zenoh's threads; a failure is counted, logged and dropped by the bus. The bridge's
        # own keys may carry a literal `*` chunk (zenoh-bridge-ros1 on its default namespace): taken as they are.
        self._feeds = [
            (bus.subscribe_latest(k, lambda p: codec.decode_scan(p, now_ns=clock.time_ns(), pose=pose, stamp_from=stamp_from),
                                  concrete_only=False), scan_out)
            for k in scan_keys
        ] + [
            (bus.subscribe_latest(k, lambda p: codec.decode_odom(p, now_ns=clock.time_ns(), stamp_from=stamp_from),
                                  concrete_only=False), odom_out)
            for k in odom_keys
        ]  # fmt: skip

    def send(self, twist: Twist) -> None:
        self._cmd.put(self.codec.encode_twist(twist))

    def relays(self) -> list[Coroutine[Any, Any, None]]:
        return [_relay(sub, out) for sub, out in self._feeds]


def ros1_link(config: Ros1Config, bus: Bus, sensors: SensorOptions) -> RosLink:
    from services.base.ros import LASER_SCAN, ODOMETRY, TWIST, Ros1Codec

    codec = Ros1Codec()
    return RosLink(
        bus,
        codec,
        sensors,
        cmd_key=codec.topic_key(TWIST, config.cmd_vel_topic, config.cmd_chunk),
        scan_keys=tuple(codec.topic_key(LASER_SCAN, config.scan_topic, c) for c in config.sensor_chunks),
        odom_keys=tuple(codec.topic_key(ODOMETRY, config.odom_topic, c) for c in config.sensor_chunks),
    )


def ros2_link(config: Ros2Config, bus: Bus, sensors: SensorOptions) -> RosLink:
    from services.base.ros import Ros2Codec

    ns = config.namespace
    return RosLink(
        bus,
        Ros2Codec(),
        sensors,
        cmd_key=Ros2Codec.topic_key(config.cmd_vel_topic, ns),
        scan_keys=(Ros2Codec.topic_key(config.scan_topic, ns),),
        odom_keys=(Ros2Codec.topic_key(config.odom_topic, ns),),
    )


def dry_run_link(config: DryRunConfig, bus: Bus, sensors: SensorOptions) -> DryRunLink:
    return DryRunLink()


#: ``--base`` name → backend; built as ``LINKS.build(name, config, bus, sensors)``.
LINKS = Registry("base backend")
LINKS.add("none", DryRunConfig, "services.base.links:dry_run_link", "dry run: log what would be sent")
LINKS.add("ros1", Ros1Config, "services.base.links:ros1_link", "zenoh-bridge-ros1, ROS 1 serialisation")
LINKS.add("ros2", Ros2Config, "services.base.links:ros2_link", "zenoh-bridge-ros2dds, CDR")
