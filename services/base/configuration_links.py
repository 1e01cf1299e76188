"""Settings of the base bridge's backends (``--base none|ros1|ros2``), beside the backends.

Light on purpose: no rosbags, no bus. Each class is the whole configuration
of one backend; the service's ``--base`` picks one and its flags are
``--<backend>-<field>`` (``--ros1-bridge-namespace``, ``--ros2-namespace``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from common.settings import Settings, SettingsError, setting

_ROS_NAME = re.compile(r"^/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")
_KEY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass(frozen=True)
class DryRunConfig(Settings):
    """``--base none``: nothing to configure."""


@dataclass(frozen=True)
class RosTopicsConfig(Settings):
    """The robot's three topics, shared by both ROS backends."""

    cmd_vel_topic: str = setting("/cmd_vel", "ROS topic of the base command (geometry_msgs/Twist)")
    scan_topic: str = setting("/base_scan", "ROS topic of the laser (sensor_msgs/LaserScan); ROS 2 robots often use /scan")
    odom_topic: str = setting("/odom", "ROS topic of the odometry (nav_msgs/Odometry)")

    def check(self) -> None:
        for name in ("cmd_vel_topic", "scan_topic", "odom_topic"):
            if not _ROS_NAME.match(getattr(self, name)):
                raise SettingsError(f"{name}: {getattr(self, name)!r} is not a ROS topic name like /cmd_vel")


@dataclass(frozen=True)
class Ros1Config(RosTopicsConfig):
    """``--base ros1``: zenoh-bridge-ros1's keys, ``{hex(type)}/{md5}[/{bridge ns}]/{topic}``.

    zenoh-bridge-ros1 builds its keys in two forms (``make_zenoh_key`` in its
    ``topic_utilities.rs``): with a namespace chunk (the builds on zenoh 1.x,
    on their default bridge namespace ``*``, literally) and without one
    (those builds given a namespace of their own, and the older builds on
    zenoh 0.x, such as release 1.0.0-rc.1, which cannot join a zenoh 1.x
    router anyway). ``bridge_namespace`` says which: ``*`` (the default) any
    chunk (the command goes under ``cmd_namespace``, which the bridge's ``*``
    matches), ``""`` the form without the chunk, anything else that exact
    chunk. The sensors are read in both forms unless a concrete chunk is given.
    """

    bridge_namespace: str = setting(
        "*",
        "the bridge's namespace chunk: '*' = a zenoh 1.x bridge on its default namespace (keys .../*/topic), "
        "'' = keys without one (a bridge given a namespace of its own), or a chunk your bridge's keys carry",
    )
    cmd_namespace: str = setting(
        "reflexnav", "with bridge_namespace '*': the concrete chunk the command is published under (the bridge's '*' matches it)"
    )

    def check(self) -> None:
        super().check()
        if self.bridge_namespace not in ("", "*") and not _KEY_CHUNK.match(self.bridge_namespace):
            raise SettingsError(
                f"bridge_namespace: {self.bridge_namespace!r} must be '', '*' or one chunk of letters, digits, '_.-'"
            )
        if not _KEY_CHUNK.match(self.cmd_namespace):
            raise SettingsError(f"cmd_namespace: {self.cmd_namespace!r} must be one chunk of letters, digits, '_.-'")

    @property
    def cmd_chunk(self) -> str:
        """The namespace chunk of the command key ('' for the form without one)."""
        return self.cmd_namespace if self.bridge_namespace == "*" else self.bridge_namespace

    @property
    def sensor_chunks(self) -> tuple[str, ...]:
        """The chunks the sensors are read under: both forms unless one is named."""
        return ("", "*") if self.bridge_namespace in ("", "*") else (self.bridge_namespace,)


@dataclass(frozen=True)
class Ros2Config(RosTopicsConfig):
    """``--base ros2``: zenoh-bridge-ros2dds's keys, ``[<ns>/]<topic>``.

    The bridge *adds* its own namespace (``-n /fetch1``) in front of every
    ROS name (``ros2_name_to_key_expr``), so ``namespace`` must be the
    bridge's ``-n`` value (or the robot's namespace when the bridge has none
    and the topics live under one).
    """

    namespace: str = setting("", "the bridge's --namespace (e.g. /fetch1): prefixed to every topic key; '' = none")

    def check(self) -> None:
        super().check()
        if self.namespace.strip("/") and not _ROS_NAME.match(self.namespace):
            raise SettingsError(f"namespace: {self.namespace!r} is not a ROS namespace like /fetch1")
