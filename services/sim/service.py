"""Simulator: a simulated Fetch with its 360° camera, behind the keys of the real robot's bridge.

Reads:     ``geometry_msgs/Twist`` on the ROS 1 bridge's ``cmd_vel`` key
           (``{hex}/{md5}/cmd_vel``, and under any namespace chunk), as the
           base bridge (``--base ros1``) sends it.
Publishes: ``frames/equirect`` (Frame, the rendered 2000 x 500 band at
           ``frame_rate_hz``); ``sensor_msgs/LaserScan`` on ``base_scan`` and
           ``nav_msgs/Odometry`` on ``odom`` in ROS 1 serialisation, on the
           keys zenoh-bridge-ros1 uses for a Fetch (the base bridge relays
           them to ``sensors/scan`` and ``state/odom``); ``sim/truth``
           (SimTruth: the pose, and what each frame shows, stamped with the
           frame's seq), published just before its frame.
Settings:  ``scene`` (basic | advanced | a file), ``seed``, ``drive``, the
           start's perturbation, the rates (frames 10 Hz, laser 15 Hz,
           odometry 20 Hz, physics 50 Hz), the band's size and encoding, the
           robot's command timeout (Fetch: 0.25 s), the bridge's key form
           and topic names; ``python -m services.sim --help`` lists them.

The world is :class:`services.sim.world.World` stepped on this process's
monotonic clock: the same physics, renderer and laser the fast in-process
evaluation steps on a simulated clock. Like the Fetch's base controller, the
robot stops when no command has come for ``cmd_timeout_ms``. Touching a wall
or an object ends the run: the robot stays where it touched (unless
``--no-freeze-on-collision``) and ``sim/truth`` reports the collision. A
payload on ``cmd_vel`` that is not a finite Twist is dropped and counted,
never followed. Conventions and figures: docs/sim.md.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass

from common.bus import Bus, Traffic
from common.clock import ticks
from common.keys import SIM_TRUTH
from common.messages import ENCODINGS, Frame, FrameBuffer
from common.settings import Settings as _Base
from common.settings import SettingsError, setting
from services.base.safety import ZERO, Twist
from services.fusion.logic import DRIVES
from services.sim import render
from services.sim.lidar import LaserModel
from services.sim.scene import Scene, SceneError, load_scene
from services.sim.world import World

log = logging.getLogger("sim")

#: Longest physics step taken at once (s): a stalled loop does not teleport the robot.
MAX_STEP_S = 0.1


@dataclass(frozen=True)
class Settings(_Base):
    scene: str = setting("basic", "scene: a shipped name (basic, advanced) or a YAML/JSON file")
    seed: int = setting(0, "seed of the start's perturbation and the laser noise", min=0, max=2**32 - 1)
    drive: str = setting("diff", "diff: differential drive (Fetch), omni: omnidirectional", choices=DRIVES)
    start_jitter_m: float = setting(
        0.0, "start drawn within ± this of the scene's start, in x and in y", min=0.0, max=5.0
    )
    start_jitter_rad: float = setting(0.0, "start heading drawn within ± this of the scene's", min=0.0, max=math.pi)
    frame_rate_hz: float = setting(10.0, "camera frames per second", min=0.1, max=60.0)
    band_width: int = setting(2000, "band width W in pixels", min=8, max=16384)
    band_height: int = setting(500, "band height H in pixels (at most W/2)", min=2, max=8192)
    encoding: str = setting("rgb8", "frame encoding: rgb8 on one host, jpeg across hosts", choices=ENCODINGS)
    jpeg_quality: int = setting(90, "JPEG quality", min=1, max=100)
    scan_rate_hz: float = setting(15.0, "laser scans per second (TIM571: 15)", min=0.1, max=100.0)
    laser_noise_m: float = setting(0.01, "Gaussian range noise of the laser (sigma)", min=0.0, max=1.0)
    odom_rate_hz: float = setting(20.0, "odometry messages per second", min=0.1, max=200.0)
    physics_hz: float = setting(50.0, "physics steps per second", min=10.0, max=1000.0)
    cmd_timeout_ms: float = setting(
        250.0, "the robot stops when no command came for this long (Fetch: 250)", min=10.0, max=10_000.0
    )
    freeze_on_collision: bool = setting(True, "a collision ends the run: the robot stays where it touched")
    # The ROS 1 bridge's keys, spelt as the base spells them (--ros1-bridge-namespace, --ros1-cmd-vel-topic, ...).
    ros1_bridge_namespace: str = setting(
        "", "zenoh-bridge-ros1's namespace chunk of the sensor keys ('' = none); the command is read in both forms"
    )
    ros1_cmd_vel_topic: str = setting("/cmd_vel", "ROS topic of the base command")
    ros1_scan_topic: str = setting("/base_scan", "ROS topic of the laser")
    ros1_odom_topic: str = setting("/odom", "ROS topic of the odometry")

    def check(self) -> None:
        if self.band_height > self.band_width // 2:
            raise SettingsError(f"band_height: {self.band_height} is above band_width/2 ({self.band_width // 2})")
        try:
            load_scene(self.scene)
        except SceneError as exc:
            raise SettingsError(f"scene: {exc}") from None

    @property
    def start_perturbation(self) -> tuple[float, float, float] | None:
        j, r = self.start_jitter_m, self.start_jitter_rad
        return (j, j, r) if (j or r) else None

    def laser(self) -> LaserModel:
        return LaserModel(noise_std_m=self.laser_noise_m, rate_hz=self.scan_rate_hz)

    def world(self, scene: Scene | None = None, seed: int | None = None) -> World:
        """A fresh :class:`World` of these settings: what the service and the fast evaluation both run.

        ``scene`` (this setting's scene, already loaded) and ``seed`` serve a caller
        that makes one world per run: the file is parsed once, and the renderer
        cache (keyed by the scene) keeps its renderer.
        """
        return World(
            scene if scene is not None else load_scene(self.scene),
            seed=self.seed if seed is None else seed,
            drive=self.drive,
            start_perturbation=self.start_perturbation,
            laser=self.laser(),
            band_width=self.band_width,
            band_height=self.band_height,
            physics_hz=self.physics_hz,
        )


class Simulator:
    """The world on the bus: command in, sensors and truth out (see the module docstring)."""

    def __init__(self, settings: Settings, world: World, bus: Bus) -> None:
        from services.base.ros import Ros1Codec
        from services.sim import rosio

        self.settings, self.world, self.bus = settings, world, bus
        self.codec = Ros1Codec()
        self.keys = rosio.bridge_keys(
            self.codec,
            settings.ros1_bridge_namespace,
            cmd_vel_topic=settings.ros1_cmd_vel_topic,
            scan_topic=settings.ros1_scan_topic,
            odom_topic=settings.ros1_odom_topic,
        )
        self.renderer = render.renderer(world.scene, world.band_width, world.band_height)
        #: rgb8 (the default) is rendered straight into the payload that travels; jpeg and bgr8 are built from a render
        self._frame_buffer = (
            FrameBuffer(world.band_width, world.band_height, "rgb8") if settings.encoding == "rgb8" else None
        )
        decode = self.codec.decode_twist  # runs on zenoh's threads
        self.commands = [bus.subscribe_latest(k, decode) for k in self.keys.cmd_vel]
        self.frames = bus.publisher(bus.keys.frames_equirect, Traffic.DATA)
        self.truth = bus.publisher(bus.keys.key(SIM_TRUTH), Traffic.DATA)
        self.scan_out = bus.publisher(self.keys.scan, Traffic.DATA)
        self.odom_out = bus.publisher(self.keys.odom, Traffic.DATA)
        self.frame_seq = 0
        self.scan_seq = 0
        self.odom_seq = 0
        self._collision_logged = False

    # -- the robot
    def command(self) -> Twist:
        """The newest command, or zero when none came for ``cmd_timeout_ms`` (the robot's own timeout)."""
        if self.world.collided and self.settings.freeze_on_collision:
            return ZERO
        got = [c.latest() for c in self.commands]
        newest = max((g for g in got if g is not None), key=lambda g: g.received_ns, default=None)
        if newest is None or self.bus.clock.time_ns() - newest.received_ns > self.settings.cmd_timeout_ms * 1e6:
            return ZERO
        return newest.msg

    async def physics(self) -> None:
        clock = self.bus.clock
        last = clock.monotonic_ns()
        async for _ in ticks(self.settings.physics_hz, clock):
            now = clock.monotonic_ns()
            dt = min(max(now - last, 0) / 1e9, MAX_STEP_S)
            last = now
            touched = self.world.step(self.command(), dt)
            if touched is not None and not self._collision_logged:
                self._collision_logged = True
                x, y, yaw = self.world.pose
                log.warning(
                    "collision: the run ends here",
                    extra={"fields": {"with": touched.describe(), "x_m": round(x, 3), "y_m": round(y, 3),
                                      "time_s": round(self.world.time_s, 2)}},
                )  # fmt: skip

    # -- sensors
    async def camera(self) -> None:
        from services.sim.truth import to_message

        s, world, clock = self.settings, self.world, self.bus.clock
        async for _ in ticks(s.frame_rate_hz, clock):
            stamp = clock.time_ns()
            pose, state = world.pose, world.state
            speeds = (state.v_mps, state.w_radps)
            time_s, path_m = world.time_s, world.path_m
            collision = world.collision.describe() if world.collision is not None else None
            buffer = self._frame_buffer
            rgb, truth = await asyncio.to_thread(
                self.renderer.render, pose, out=buffer.pixels if buffer is not None else None
            )
            seq = self.frame_seq
            self.frame_seq += 1
            msg = to_message(
                truth,
                frame_seq=seq,
                frame_stamp_ns=stamp,
                time_s=time_s,
                speeds=speeds,
                path_m=path_m,
                collision=collision,
            )
            source = f"sim:{world.scene.name}"
            if buffer is not None:
                frame: Frame | bytearray = buffer.seal(seq=seq, stamp_ns=stamp, source=source)
            else:
                frame = await asyncio.to_thread(
                    Frame.from_image, rgb, seq=seq, stamp_ns=stamp, encoding=s.encoding, jpeg_quality=s.jpeg_quality,
                    source=source,
                )  # fmt: skip
            self.truth.put(msg)  # before the frame: a stand-in scoring the frame finds its truth waiting
            self.frames.put(frame)  # a put copies the payload (or writes it into shared memory): the buffer is free again

    async def laser(self) -> None:
        from services.sim.rosio import encode_scan

        clock = self.bus.clock
        async for _ in ticks(self.settings.scan_rate_hz, clock):
            payload = encode_scan(self.codec, self.world.scan(), seq=self.scan_seq, stamp_ns=clock.time_ns())
            self.scan_seq += 1
            self.scan_out.put(payload)

    async def odometry(self) -> None:
        from services.sim.rosio import encode_odom

        clock = self.bus.clock
        async for _ in ticks(self.settings.odom_rate_hz, clock):
            payload = encode_odom(self.codec, self.world.odom(), seq=self.odom_seq, stamp_ns=clock.time_ns())
            self.odom_seq += 1
            self.odom_out.put(payload)

    async def run(self) -> None:
        async with asyncio.TaskGroup() as tasks:
            for loop in (self.physics, self.camera, self.laser, self.odometry):
                tasks.create_task(loop())


async def main(settings: Settings, bus: Bus) -> None:
    world = settings.world()
    sim = Simulator(settings, world, bus)
    x, y, yaw = world.pose
    log.info(
        "simulating",
        extra={"fields": {"scene": world.scene.name, "seed": settings.seed, "start": f"({x:.3f}, {y:.3f}, {yaw:.3f})",
                          "cmd_vel": sim.keys.cmd_vel[0], "base_scan": sim.keys.scan, "odom": sim.keys.odom}},
    )  # fmt: skip
    await sim.run()
