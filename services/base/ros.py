"""ROS messages on the zenoh bridges' keys, serialised with ``rosbags``.

``zenoh-bridge-ros1`` carries raw ROS 1 serialised bytes under
``{hex(type name)}/{md5}[/{bridge namespace}]/{topic without leading /}``
(with or without the namespace chunk, by version and setting);
``zenoh-bridge-ros2dds`` carries CDR (with its 4-byte encapsulation header)
under the ROS name without the leading slash, prefixed by the bridge's own
namespace when it has one: ``[<ns>/]<topic>``. The type
hex and the md5 come from rosbags' message definitions, never from a table.

``rosbags`` is imported only when a codec is built (so ``--help`` and the
dry-run backend do not need it); without it :class:`RosUnavailable` says how
to install it.

Decoding turns a ROS payload into a bus message or raises
:class:`common.messages.MessageError` with the reason; the bus counts, logs
and drops it. Conversions:

* ``sensor_msgs/LaserScan`` → :class:`common.messages.Scan`: NaN, negative,
  infinite and out-of-``[range_min, range_max]`` readings become ``+inf``
  (no return); the sensor pose in the base frame comes from settings (a
  LaserScan does not carry it).
* ``nav_msgs/Odometry`` → :class:`common.messages.Odom`: yaw from the
  orientation quaternion, linear.x and angular.z of the twist.
* ``stamp_ns`` is the header stamp (ROS time of capture) when
  ``stamp_from == "header"`` and the stamp is set, else the receive time.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.messages import MAX_STAMP_NS, MessageError, Odom, Scan
from services.base.safety import Twist

TWIST = "geometry_msgs/msg/Twist"
VECTOR3 = "geometry_msgs/msg/Vector3"
LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"

#: Largest ROS payload decoded (a 16384-ray scan with intensities is ~131 kB).
MAX_ROS_PAYLOAD_BYTES = 1 << 20

INSTALL_HINT = "the ros1/ros2 base backends need the rosbags library: pip install 'reflexnav[ros]'"


class RosUnavailable(RuntimeError):
    """rosbags is not installed."""


@functools.cache
def typestore(store: str) -> Any:
    """The rosbags typestore named ``store`` (a ``rosbags.typesys.Stores`` member name)."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise RosUnavailable(f"{INSTALL_HINT} ({exc})") from None
    return get_typestore(Stores[store])


def ros1_type_name(typename: str) -> str:
    """``geometry_msgs/msg/Twist`` (rosbags) → ``geometry_msgs/Twist`` (ROS 1)."""
    pkg, _, name = typename.rpartition("/")
    pkg = pkg.removesuffix("/msg")
    return f"{pkg}/{name}"


def ros_name_key(name: str) -> str:
    """A ROS name as a key: no leading or trailing slash (``/cmd_vel`` → ``cmd_vel``)."""
    return name.strip("/")


@dataclass(frozen=True)
class SensorPose:
    """Where the laser sits in the base frame (a LaserScan does not say)."""

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0


def _stamp_ns(header: Any, now_ns: int, stamp_from: str) -> int:
    if stamp_from == "header":
        sec, nsec = int(header.stamp.sec), int(header.stamp.nanosec)
        stamp = sec * 1_000_000_000 + nsec
        if 0 < stamp <= MAX_STAMP_NS:
            return stamp
    return now_ns


def _finite(name: str, value: Any) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise MessageError(f"{name}: not finite ({value})")
    return value


def yaw_of(x: float, y: float, z: float, w: float) -> float:
    """Yaw (rotation about z) of the quaternion (x, y, z, w), in (-π, π]."""
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not norm > 1e-9:
        raise MessageError(f"orientation: quaternion of norm {norm} has no yaw")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class RosCodec(ABC):
    """Twist out, LaserScan and Odometry in, for one ROS serialisation."""

    #: The rosbags typestore this codec uses.
    STORE: str

    def __init__(self) -> None:
        self.types = typestore(self.STORE)

    @abstractmethod
    def serialize(self, msg: Any, typename: str) -> bytes: ...

    @abstractmethod
    def deserialize(self, payload: bytes, typename: str) -> Any: ...

    # -- out ----------------------------------------------------------------------
    def encode_twist(self, twist: Twist) -> bytes:
        """A ``geometry_msgs/Twist``; only linear.x/y and angular.z are set."""
        if not twist.is_finite:
            raise ValueError(f"refusing to serialise a non-finite twist {twist}")
        vec = self.types.types[VECTOR3]
        msg = self.types.types[TWIST](
            linear=vec(x=float(twist.linear_x_mps), y=float(twist.linear_y_mps), z=0.0),
            angular=vec(x=0.0, y=0.0, z=float(twist.angular_z_radps)),
        )
        return self.serialize(msg, TWIST)

    # -- in -----------------------------------------------------------------------
    def _parse(self, payload: bytes, typename: str) -> Any:
        if len(payload) > MAX_ROS_PAYLOAD_BYTES:
            raise MessageError(f"{typename}: payload of {len(payload)} bytes exceeds {MAX_ROS_PAYLOAD_BYTES}")
        try:
            return self.deserialize(payload, typename)
        except Exception as exc:  # rosbags raises SerdeError, struct and index errors: all "not this message"
            raise MessageError(f"{typename}: does not deserialise ({type(exc).__name__}: {exc})") from None

    def decode_scan(self, payload: bytes, *, now_ns: int, pose: SensorPose, stamp_from: str = "header") -> Scan:
        msg = self._parse(payload, LASER_SCAN)
        range_min = _finite("range_min", msg.range_min)
        range_max = _finite("range_max", msg.range_max)
        ranges = np.asarray(msg.ranges, dtype=np.float64)
        if ranges.ndim != 1:
            raise MessageError(f"ranges: expected a 1-D array, got shape {ranges.shape}")
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(ranges) & (ranges >= range_min) & (ranges <= range_max)
        ranges = np.where(valid, ranges, np.inf)
        try:
            return Scan(
                stamp_ns=_stamp_ns(msg.header, now_ns, stamp_from),
                angle_min_rad=_finite("angle_min", msg.angle_min),
                angle_increment_rad=_finite("angle_increment", msg.angle_increment),
                range_min_m=range_min,
                range_max_m=range_max,
                ranges_m=ranges,
                sensor_x_m=pose.x_m,
                sensor_y_m=pose.y_m,
                sensor_yaw_rad=pose.yaw_rad,
            )
        except MessageError as exc:
            raise MessageError(f"{LASER_SCAN} as Scan: {exc}") from None

    def decode_odom(self, payload: bytes, *, now_ns: int, stamp_from: str = "header") -> Odom:
        msg = self._parse(payload, ODOMETRY)
        pos, q = msg.pose.pose.position, msg.pose.pose.orientation
        qx, qy, qz, qw = (_finite(f"orientation.{n}", v) for n, v in zip("xyzw", (q.x, q.y, q.z, q.w)))
        try:
            return Odom(
                stamp_ns=_stamp_ns(msg.header, now_ns, stamp_from),
                x_m=_finite("position.x", pos.x),
                y_m=_finite("position.y", pos.y),
                yaw_rad=yaw_of(qx, qy, qz, qw),
                linear_mps=_finite("twist.linear.x", msg.twist.twist.linear.x),
                angular_radps=_finite("twist.angular.z", msg.twist.twist.angular.z),
            )
        except MessageError as exc:
            raise MessageError(f"{ODOMETRY} as Odom: {exc}") from None


class Ros1Codec(RosCodec):
    """ROS 1 serialisation, keys of ``zenoh-bridge-ros1``."""

    STORE = "ROS1_NOETIC"

    def serialize(self, msg: Any, typename: str) -> bytes:
        return bytes(self.types.serialize_ros1(msg, typename))

    def deserialize(self, payload: bytes, typename: str) -> Any:
        return self.types.deserialize_ros1(payload, typename)

    def decode_twist(self, payload: bytes) -> Twist:
        """The planar part of a ``geometry_msgs/Twist`` (linear x, y and angular z), as the robot side reads the
        base's command (the simulator); MessageError if it is not a finite Twist."""
        if len(payload) != 48:  # six float64: a Twist has no other size in ROS 1
            raise MessageError(f"{TWIST}: {len(payload)} bytes, a Twist is 48")
        msg = self._parse(payload, TWIST)
        twist = Twist(float(msg.linear.x), float(msg.linear.y), float(msg.angular.z))
        if not twist.is_finite:
            raise MessageError(f"{TWIST}: not finite {(twist.linear_x_mps, twist.linear_y_mps, twist.angular_z_radps)}")
        return twist

    def md5(self, typename: str) -> str:
        """The ROS 1 md5sum of ``typename``'s definition, computed by rosbags."""
        return self.types.generate_msgdef(typename)[1]

    def topic_key(self, typename: str, topic: str, bridge_namespace: str = "") -> str:
        """The bridge's key for ``topic``: ``{hex(type)}/{md5}[/{bridge namespace}]/{topic}``.

        zenoh-bridge-ros1's two forms (``make_zenoh_key`` in its
        ``topic_utilities.rs``): an empty ``bridge_namespace`` gives the form
        without the chunk (``ros_mapping_format``), anything else the form
        with it (``namespaced_ros_mapping_format``).
        """
        type_hex = ros1_type_name(typename).encode().hex()
        chunk = f"{bridge_namespace}/" if bridge_namespace else ""
        return f"{type_hex}/{self.md5(typename)}/{chunk}{ros_name_key(topic)}"


class Ros2Codec(RosCodec):
    """CDR serialisation, keys of ``zenoh-bridge-ros2dds``."""

    STORE = "ROS2_HUMBLE"

    def serialize(self, msg: Any, typename: str) -> bytes:
        return bytes(self.types.serialize_cdr(msg, typename))

    def deserialize(self, payload: bytes, typename: str) -> Any:
        return self.types.deserialize_cdr(payload, typename)

    @staticmethod
    def topic_key(topic: str, namespace: str = "") -> str:
        """``[<ns>/]<topic>``, the bridge's key for ``topic``."""
        ns, name = ros_name_key(namespace), ros_name_key(topic)
        return f"{ns}/{name}" if ns else name
