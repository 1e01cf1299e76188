"""ROS payloads of the base bridge: keys, md5s, Twist out, LaserScan and Odometry in.

What the base publishes is decoded here with rosbags directly (not through
the bridge's own codec) and must be the commanded Twist on the exact key the
zenoh ROS bridge uses; ROS payloads published the way the bridges publish
them must come out as ``sensors/scan`` / ``state/odom`` with the same
values, and malformed ones must be dropped with a log line. The service runs
in-process on the in-memory bus here; tests/test_base_service.py runs it as
a subprocess over real zenoh.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import subprocess
import sys

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from common.messages import EStop, MessageError, Odom, Scan, Velocity
from services.base import ros
from services.base.ros import LASER_SCAN, ODOMETRY, TWIST, Ros1Codec, Ros2Codec, RosUnavailable
from services.base.safety import Twist
from services.base.configuration_links import Ros1Config, Ros2Config
from services.base.service import Settings, main
from tests.helpers import REPO, memory_pair, put_until, wait_for

TS1 = get_typestore(Stores.ROS1_NOETIC)
TS2 = get_typestore(Stores.ROS2_HUMBLE)

TWIST_HEX = "67656f6d657472795f6d7367732f5477697374"  # "geometry_msgs/Twist"
TWIST_MD5 = "9f195f881246fdfa2798d1d3eebca84a"  # rosmsg md5 geometry_msgs/Twist


# -- keys and hashes ---------------------------------------------------------------------
def test_twist_md5_and_key_are_the_bridges():
    codec = Ros1Codec()
    assert codec.md5(TWIST) == TWIST_MD5
    # zenoh-bridge-ros1's make_zenoh_key (topic_utilities.rs) has two formats:
    # ros_mapping_format "${data_type:*}/${md5:*}/${topic:**}" ...
    assert codec.topic_key(TWIST, "/cmd_vel", "") == f"{TWIST_HEX}/{TWIST_MD5}/cmd_vel"
    assert codec.topic_key(TWIST, "/cmd_vel") == f"{TWIST_HEX}/{TWIST_MD5}/cmd_vel"
    # ... and namespaced_ros_mapping_format "${data_type:*}/${md5:*}/${bridge_ns:*}/${topic:**}".
    assert codec.topic_key(TWIST, "/cmd_vel", "*") == f"{TWIST_HEX}/{TWIST_MD5}/*/cmd_vel"
    assert codec.topic_key(TWIST, "/cmd_vel", "fetch1") == f"{TWIST_HEX}/{TWIST_MD5}/fetch1/cmd_vel"
    # The other two, against the md5sums `rosmsg md5` prints on Noetic.
    assert codec.md5(LASER_SCAN) == "90c7ef2dc6895d81024acba2ac42f369"
    assert codec.md5(ODOMETRY) == "cd5e73d190d741a2f92e81eda573aca7"
    assert codec.topic_key(LASER_SCAN, "/base_scan", "*").startswith(b"sensor_msgs/LaserScan".hex() + "/")


def test_ros2_keys_are_the_ros_names_without_leading_slash():
    assert Ros2Codec.topic_key("/cmd_vel") == "cmd_vel"
    assert Ros2Codec.topic_key("scan", "/fetch1") == "fetch1/scan"
    assert Ros2Codec.topic_key("/odom", "fetch1/") == "fetch1/odom"


def test_ros2_key_with_a_bridge_namespace_follows_the_bridges_rule():
    """zenoh-bridge-ros2dds's ros2_name_to_key_expr (ros2_utils.rs): with ``-n /fetch1`` the key is
    ``config.namespace[1..] / ros2_name[1..]``, the bridge's namespace *added* in front of the ROS name."""

    def ros2_name_to_key_expr(ros2_name: str, namespace: str) -> str:  # the bridge's rule, transcribed
        return ros2_name[1:] if namespace == "/" else f"{namespace[1:]}/{ros2_name[1:]}"

    config = Ros2Config(namespace="/fetch1")
    for topic in ("/cmd_vel", "/base_scan", "/odom"):
        assert Ros2Codec.topic_key(topic, config.namespace) == ros2_name_to_key_expr(topic, "/fetch1")
    assert Ros2Codec.topic_key("/cmd_vel", Ros2Config().namespace) == ros2_name_to_key_expr("/cmd_vel", "/")


def test_ros1_config_picks_the_key_form():
    assert (Ros1Config().cmd_chunk, Ros1Config().sensor_chunks) == ("reflexnav", ("", "*"))  # both forms read
    bare = Ros1Config(bridge_namespace="")
    assert (bare.cmd_chunk, bare.sensor_chunks) == ("", ("", "*"))
    named = Ros1Config(bridge_namespace="fetch1")
    assert (named.cmd_chunk, named.sensor_chunks) == ("fetch1", ("fetch1",))


def test_codec_refuses_a_non_finite_twist():
    with pytest.raises(ValueError, match="non-finite"):
        Ros1Codec().encode_twist(Twist(math.nan, 0.0, 0.0))


def test_yaw_from_quaternion():
    for yaw in (0.0, 0.7, -2.5, math.pi - 1e-9):
        assert ros.yaw_of(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)) == pytest.approx(yaw)
    # Not normalised, and with roll: yaw still comes out.
    assert ros.yaw_of(0.0, 0.0, 2 * math.sin(0.3), 2 * math.cos(0.3)) == pytest.approx(0.6)


# -- the two serialisations, as the bridges carry them ----------------------------------------
class Ros1Side:
    """What zenoh-bridge-ros1 in the form without a namespace chunk puts on and expects on zenoh."""

    name = "ros1"
    config = Ros1Config(bridge_namespace="")
    cmd_key = f"{TWIST_HEX}/{TWIST_MD5}/cmd_vel"
    scan_key = Ros1Codec().topic_key(LASER_SCAN, "/base_scan")
    odom_key = Ros1Codec().topic_key(ODOMETRY, "/odom")
    ts = TS1

    def header(self, sec: int, nsec: int):
        t = self.ts.types
        return t["std_msgs/msg/Header"](seq=3, stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="laser_link")

    def serialize(self, msg, typename) -> bytes:
        return bytes(self.ts.serialize_ros1(msg, typename))

    def deserialize(self, payload, typename):
        return self.ts.deserialize_ros1(payload, typename)


class Ros1StarSide(Ros1Side):
    """A zenoh 1.x zenoh-bridge-ros1 on its default bridge namespace '*': keys with the chunk '*' (the default)."""

    name = "ros1"
    config = Ros1Config()
    cmd_key = f"{TWIST_HEX}/{TWIST_MD5}/reflexnav/cmd_vel"  # concrete: the base publishes, the bridge matches '*'
    scan_key = Ros1Codec().topic_key(LASER_SCAN, "/base_scan", "*")
    odom_key = Ros1Codec().topic_key(ODOMETRY, "/odom", "*")


class Ros2Side(Ros1Side):
    """What zenoh-bridge-ros2dds would put on and expect on zenoh (bridge namespace /fetch1)."""

    name = "ros2"
    config = Ros2Config(namespace="/fetch1")
    cmd_key = "fetch1/cmd_vel"
    scan_key = "fetch1/base_scan"
    odom_key = "fetch1/odom"
    ts = TS2

    def header(self, sec: int, nsec: int):
        t = self.ts.types
        return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="laser_link")

    def serialize(self, msg, typename) -> bytes:
        return bytes(self.ts.serialize_cdr(msg, typename))

    def deserialize(self, payload, typename):
        return self.ts.deserialize_cdr(payload, typename)


@pytest.fixture(params=[Ros1Side, Ros1StarSide, Ros2Side], ids=["ros1", "ros1-star", "ros2"])
def side(request):
    return request.param()


def laser_scan(side, ranges, *, range_min=0.05, range_max=25.0, sec=1_700_000_000, nsec=123):
    t = side.ts.types
    return side.serialize(
        t[LASER_SCAN](
            header=side.header(sec, nsec),
            angle_min=-1.91986,
            angle_max=1.91986,
            angle_increment=0.5,
            time_increment=0.0,
            scan_time=1 / 15,
            range_min=range_min,
            range_max=range_max,
            ranges=np.asarray(ranges, dtype=np.float32),
            intensities=np.zeros(0, dtype=np.float32),
        ),
        LASER_SCAN,
    )


def odometry(side, x, y, yaw, v, w, sec=1_700_000_001, nsec=5):
    t = side.ts.types
    vec, pt = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Point"]
    quat = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    return side.serialize(
        t[ODOMETRY](
            header=side.header(sec, nsec),
            child_frame_id="base_link",
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](position=pt(x=x, y=y, z=0.0), orientation=quat),
                covariance=np.zeros(36, dtype=np.float64),
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t[TWIST](linear=vec(x=v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=w)),
                covariance=np.zeros(36, dtype=np.float64),
            ),
        ),
        ODOMETRY,
    )


def test_decoders_say_why_they_drop(side):
    codec = Ros1Codec() if side.name == "ros1" else Ros2Codec()
    now, pose = 1, ros.SensorPose()
    cases = [
        (codec.decode_scan, b"\x00\x01garbage", "does not deserialise"),
        (codec.decode_scan, laser_scan(side, [1.0], range_max=float("nan")), "range_max"),
        (codec.decode_scan, laser_scan(side, [1.0], range_min=3.0, range_max=2.0), "range_max"),
        (codec.decode_scan, b"\x00" * (ros.MAX_ROS_PAYLOAD_BYTES + 1), "exceeds"),
        (codec.decode_odom, odometry(side, float("inf"), 0.0, 0.0, 0.0, 0.0), "position.x"),
        (codec.decode_odom, odometry(side, 0.0, 0.0, 0.0, float("nan"), 0.0), "twist.linear.x"),
    ]
    for decode, payload, why in cases:
        kwargs = {"now_ns": now, "pose": pose} if decode == codec.decode_scan else {"now_ns": now}
        with pytest.raises(MessageError, match=why):
            decode(payload, **kwargs)


@contextlib.asynccontextmanager
async def running_base(side, **changes):
    """The base service in-process on a memory bus; yields (test bus, ROS payloads received)."""
    settings = Settings(
        base=side.name, base_config=side.config, publish_hz=50.0, max_linear_accel_mps2=100.0, max_angular_accel_radps2=100.0
    )
    settings = settings.replace(**changes)
    async with memory_pair() as (robot_side, base_bus):
        received: list[tuple[str, bytes]] = []
        robot_side.tap(side.cmd_key, lambda key, payload: received.append((key, payload)))
        task = asyncio.create_task(main(settings, base_bus))
        try:
            yield robot_side, received, base_bus
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


def subscribed(bus, *keys: str) -> bool:
    """Whether someone on ``bus``'s memory network subscribes to each of ``keys``."""
    patterns = {pattern for pattern, _ in bus.network.subscribers}
    return all(key in patterns for key in keys)


async def command_until(bus, cmd: Velocity, predicate, what: str) -> None:
    """Publish ``cmd`` every 0.1 s until ``predicate()`` (the base may not be subscribed yet)."""

    async def holds() -> None:
        while not predicate():  # put_until bounds this with its own 0.1 s timeout, then publishes again
            await asyncio.sleep(0.005)

    await put_until(lambda: bus.put(bus.keys.cmd_velocity, cmd), holds, timeout=10.0)


def twists(side, received) -> list[tuple[float, ...]]:
    out = []
    for _, payload in received:
        msg = side.deserialize(payload, TWIST)
        out.append((msg.linear.x, msg.linear.y, msg.linear.z, msg.angular.x, msg.angular.y, msg.angular.z))
    return out


async def test_command_reaches_the_exact_bridge_key_as_the_commanded_twist(side):
    async with running_base(side) as (bus, received, _):
        cmd = Velocity(stamp_ns=1, linear_x_mps=0.3, linear_y_mps=0.0, angular_z_radps=-0.4, reason="track")
        await command_until(bus, cmd, lambda: (0.3, 0.0, 0.0, 0.0, 0.0, -0.4) in twists(side, received), "the twist")
        assert {key for key, _ in received} == {side.cmd_key}
        # Beyond the limits: clamped to max_linear_mps / max_angular_radps.
        bus.put(bus.keys.cmd_velocity, Velocity(stamp_ns=2, linear_x_mps=3.0, linear_y_mps=0.0, angular_z_radps=9.0))
        await wait_for(lambda: (0.5, 0.0, 0.0, 0.0, 0.0, 1.5) in twists(side, received), 5.0, "the clamped twist")
        n = len(received)
    # Cancelled (as SIGTERM does): the last word is zero.
    assert len(received) > n
    assert twists(side, received)[-1] == (0.0,) * 6


async def test_estop_on_the_bus_zeroes_at_once_and_holds(side):
    async with running_base(side, cmd_timeout_ms=5000) as (bus, received, _):
        cmd = Velocity(stamp_ns=1, linear_x_mps=0.3, linear_y_mps=0.0, angular_z_radps=0.0)
        await command_until(bus, cmd, lambda: received and twists(side, received)[-1][0] == 0.3, "moving")
        now = bus.clock.time_ns
        bus.put(bus.keys.cmd_estop, EStop(stamp_ns=10, engaged=True, reason="test"))  # any stamp engages
        await wait_for(lambda: twists(side, received)[-1] == (0.0,) * 6, 1.0, "zero after e-stop")
        n = len(received)
        for i in range(10):
            bus.put(bus.keys.cmd_velocity, cmd)
            await asyncio.sleep(0.02)  # let the 50 Hz loop run between commands
        await wait_for(lambda: len(received) >= n + 5, 2.0, "zeros keep coming while engaged")
        assert all(t == (0.0,) * 6 for t in twists(side, received)[n:])
        # A release stamped far from the base's clock (a replay, a broken clock): refused, still latched.
        bus.put(bus.keys.cmd_estop, EStop(stamp_ns=now() + 60 * 10**9, engaged=False))
        held = await bus.query(bus.keys.cmd_estop, EStop.decode)
        assert held and all(r.msg.engaged for r in held), held  # the base still holds the engage
        bus.put(bus.keys.cmd_velocity, cmd)
        m = len(received)
        await wait_for(lambda: len(received) >= m + 5, 2.0, "five ticks after the command")  # it had its chance
        assert all(t == (0.0,) * 6 for t in twists(side, received)[n:])
        bus.put(bus.keys.cmd_estop, EStop(stamp_ns=now(), engaged=False))  # a sane clock's release
        await command_until(bus, cmd, lambda: twists(side, received)[-1][0] == 0.3, "resumed")


async def test_scan_and_odom_payloads_come_out_with_the_same_values(side):
    async with running_base(side) as (bus, _, _base):
        scans = bus.subscribe_latest(bus.keys.sensors_scan, Scan.decode)
        odoms = bus.subscribe_latest(bus.keys.state_odom, Odom.decode)
        ranges = [1.0, float("nan"), float("inf"), 30.0, 0.01, 2.5, -1.0, 25.0]
        await wait_for(lambda: subscribed(_base, side.scan_key, side.odom_key), 2.0, "base subscribed")
        bus.put(side.scan_key, laser_scan(side, ranges))
        got = (await scans.next(timeout=2.0)).msg
        assert got.ranges_m == (1.0, math.inf, math.inf, math.inf, math.inf, 2.5, math.inf, 25.0)
        assert got.angle_min_rad == pytest.approx(-1.91986, abs=1e-6)  # float32 in the message
        assert got.angle_increment_rad == 0.5
        assert (got.range_min_m, got.range_max_m) == (pytest.approx(0.05), 25.0)
        assert (got.sensor_x_m, got.sensor_y_m, got.sensor_yaw_rad) == (0.235, 0.0, 0.0)  # Fetch laser_link
        assert got.stamp_ns == 1_700_000_000_000_000_123  # the header stamp

        bus.put(side.odom_key, odometry(side, 1.5, -2.0, 0.7, 0.25, -0.1))
        odom = (await odoms.next(timeout=2.0)).msg
        assert (odom.x_m, odom.y_m, odom.linear_mps, odom.angular_radps) == (1.5, -2.0, 0.25, -0.1)
        assert odom.yaw_rad == pytest.approx(0.7)
        assert odom.stamp_ns == 1_700_000_001_000_000_005


async def test_malformed_ros_payloads_are_dropped_with_a_log_line(side, caplog):
    caplog.set_level(logging.WARNING, logger="reflexnav.bus")
    async with running_base(side) as (bus, received, base_bus):
        scans = bus.subscribe_latest(bus.keys.sensors_scan, Scan.decode)
        odoms = bus.subscribe_latest(bus.keys.state_odom, Odom.decode)
        await wait_for(lambda: subscribed(base_bus, side.scan_key, side.odom_key), 2.0, "base subscribed")
        bus.put(side.scan_key, b"\x00\x01garbage")
        bus.put(side.odom_key, b"")
        await wait_for(lambda: base_bus.dropped[side.scan_key] == 1 and base_bus.dropped[side.odom_key] == 1, 2.0, "drops")
        lines = [r.getMessage() + str(getattr(r, "fields", "")) for r in caplog.records]
        assert any("dropped invalid payload" in line and side.scan_key in line for line in lines)
        assert any("dropped invalid payload" in line and side.odom_key in line for line in lines)
        # Well-formed ROS but not a valid Scan/Odom: dropped too (the repeat's log line is rate-limited).
        bus.put(side.scan_key, laser_scan(side, [1.0], range_max=float("nan")))
        bus.put(side.odom_key, odometry(side, float("inf"), 0.0, 0.0, 0.0, 0.0))
        await wait_for(lambda: base_bus.dropped[side.scan_key] == 2 and base_bus.dropped[side.odom_key] == 2, 2.0, "drops")
        with pytest.raises(TimeoutError):
            await scans.next(timeout=0.05)
        # The bridge is still alive and relays the next good one; nothing was sent to the robot.
        bus.put(side.scan_key, laser_scan(side, [1.0, 2.0]))
        assert (await scans.next(timeout=2.0)).msg.ranges_m == (1.0, 2.0)
        bus.put(side.odom_key, odometry(side, 1.0, 0.0, 0.0, 0.0, 0.0))
        assert (await odoms.next(timeout=2.0)).msg.x_m == 1.0
        assert received == []


async def test_stamp_from_receive_ignores_the_header(side):
    async with running_base(side, stamp_from="receive") as (bus, _, base_bus):
        scans = bus.subscribe_latest(bus.keys.sensors_scan, Scan.decode)
        await wait_for(lambda: subscribed(base_bus, side.scan_key, side.odom_key), 2.0, "base subscribed")
        before = base_bus.clock.time_ns()
        bus.put(side.scan_key, laser_scan(side, [1.0], sec=5))
        got = (await scans.next(timeout=2.0)).msg
        assert got.stamp_ns >= before


async def test_dry_run_logs_what_it_would_send(caplog):
    caplog.set_level(logging.INFO, logger="base")
    async with memory_pair() as (bus, base_bus):
        task = asyncio.create_task(main(Settings(base="none", max_linear_accel_mps2=100.0), base_bus))
        cmd = Velocity(stamp_ns=1, linear_x_mps=0.2, linear_y_mps=0.0, angular_z_radps=0.0)
        await command_until(bus, cmd, lambda: any("would send" in r.getMessage() for r in caplog.records), "dry-run log")
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    assert any(r.getMessage() == "sent zero on shutdown" for r in caplog.records)


async def test_missing_rosbags_fails_with_an_install_hint(monkeypatch):
    ros.typestore.cache_clear()
    monkeypatch.setitem(sys.modules, "rosbags.typesys", None)  # `import rosbags.typesys` now raises ImportError
    try:
        async with memory_pair() as (_, base_bus):
            with pytest.raises(RosUnavailable, match=r"pip install 'reflexnav\[ros\]'"):
                await main(Settings(base="ros1"), base_bus)
    finally:
        ros.typestore.cache_clear()


def test_help_and_dry_run_do_not_import_rosbags():
    probe = "import sys, services.base.service, services.base.links; print('rosbags' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.stdout.strip() == "False", out.stderr


async def test_default_ros1_config_reads_the_sensors_in_both_key_forms():
    side = Ros1Side()  # commands without the chunk, sensors in both forms (as with the default '*')
    async with running_base(side) as (bus, _, base_bus):
        scans = bus.subscribe_latest(bus.keys.sensors_scan, Scan.decode)
        star = Ros1StarSide()
        await wait_for(lambda: subscribed(base_bus, side.scan_key, star.scan_key), 2.0, "base subscribed to both forms")
        bus.put(star.scan_key, laser_scan(side, [1.5]))
        assert (await scans.next(timeout=2.0)).msg.ranges_m == (1.5,)
        bus.put(side.scan_key, laser_scan(side, [2.5]))
        assert (await scans.next(timeout=2.0)).msg.ranges_m == (2.5,)
