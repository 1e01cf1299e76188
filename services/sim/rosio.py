"""The simulated robot's ROS 1 side: what zenoh-bridge-ros1 would carry for a Fetch.

The simulator stands where the robot and its bridge stand (docs/design.md,
"Fetch, ROS and the bridges"): it reads ``geometry_msgs/Twist`` on the
bridge's ``cmd_vel`` key and writes ``sensor_msgs/LaserScan`` on
``base_scan`` and ``nav_msgs/Odometry`` on ``odom``, ROS 1 serialised with
rosbags (:class:`services.base.ros.Ros1Codec`, the base bridge's own codec),
under the same keys (:meth:`~services.base.ros.Ros1Codec.topic_key`). The fast
in-process evaluation sends its scans through the same encoding and the
base's decoder, so both ways of running see one conversion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.base.ros import LASER_SCAN, ODOMETRY, TWIST, Ros1Codec
from services.sim.lidar import LaserScan
from services.sim.world import Odometry


@dataclass(frozen=True)
class BridgeKeys:
    """The bridge keys of the three topics, in zenoh-bridge-ros1's form for ``bridge_namespace``."""

    cmd_vel: tuple[str, ...]
    scan: str
    odom: str


def bridge_keys(
    codec: Ros1Codec,
    bridge_namespace: str = "",
    *,
    cmd_vel_topic: str = "/cmd_vel",
    scan_topic: str = "/base_scan",
    odom_topic: str = "/odom",
) -> BridgeKeys:
    """Sensors go out under ``bridge_namespace``'s form; the command is read in both forms for ''.

    ``''`` is the form without a namespace chunk; the command is then also
    read under any chunk, as a bridge on its default namespace ``*`` carries
    it (the base's ``--ros1-bridge-namespace`` default). The base reads the
    sensors in both forms, so either of its settings drives the simulator.
    """
    cmd = [codec.topic_key(TWIST, cmd_vel_topic, bridge_namespace)]
    if not bridge_namespace:
        cmd.append(codec.topic_key(TWIST, cmd_vel_topic, "*"))
    return BridgeKeys(
        cmd_vel=tuple(cmd),
        scan=codec.topic_key(LASER_SCAN, scan_topic, bridge_namespace),
        odom=codec.topic_key(ODOMETRY, odom_topic, bridge_namespace),
    )


def _header(codec: Ros1Codec, seq: int, stamp_ns: int, frame_id: str):  # noqa: ANN202 (a rosbags Header)
    types = codec.types.types
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    return types["std_msgs/msg/Header"](seq=seq & 0xFFFFFFFF, stamp=stamp, frame_id=frame_id)


def encode_scan(codec: Ros1Codec, scan: LaserScan, *, seq: int, stamp_ns: int) -> bytes:
    """A ``sensor_msgs/LaserScan`` (no intensities); ``inf`` stays ``inf``, as a SICK driver sends no return."""
    msg = codec.types.types[LASER_SCAN](
        header=_header(codec, seq, stamp_ns, scan.frame_id),
        angle_min=float(scan.angle_min),
        angle_max=float(scan.angle_max),
        angle_increment=float(scan.angle_increment),
        time_increment=float(scan.time_increment),
        scan_time=float(scan.scan_time),
        range_min=float(scan.range_min),
        range_max=float(scan.range_max),
        ranges=np.asarray(scan.ranges, dtype=np.float32),
        intensities=np.asarray(scan.intensities, dtype=np.float32),
    )
    return codec.serialize(msg, LASER_SCAN)


def encode_odom(
    codec: Ros1Codec,
    odom: Odometry,
    *,
    seq: int,
    stamp_ns: int,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
) -> bytes:
    """A ``nav_msgs/Odometry``: planar pose (yaw as a quaternion about z) and body twist; covariances zero."""
    t = codec.types.types
    half = 0.5 * odom.yaw_rad
    pose = t["geometry_msgs/msg/PoseWithCovariance"](
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(odom.x_m), y=float(odom.y_m), z=0.0),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(half), w=math.cos(half)),
        ),
        covariance=np.zeros(36, dtype=np.float64),
    )
    vec = t["geometry_msgs/msg/Vector3"]
    twist = t["geometry_msgs/msg/TwistWithCovariance"](
        twist=t["geometry_msgs/msg/Twist"](
            linear=vec(x=float(odom.linear_x_mps), y=float(odom.linear_y_mps), z=0.0),
            angular=vec(x=0.0, y=0.0, z=float(odom.angular_z_radps)),
        ),
        covariance=np.zeros(36, dtype=np.float64),
    )
    msg = t[ODOMETRY](
        header=_header(codec, seq, stamp_ns, frame_id), child_frame_id=child_frame_id, pose=pose, twist=twist
    )
    return codec.serialize(msg, ODOMETRY)

