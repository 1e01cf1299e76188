"""Base bridge: ``cmd/velocity`` to the robot, the robot's sensors to the bus.

Reads:     ``cmd/velocity`` (Velocity, queued), ``cmd/estop`` (EStop, latched;
           also served to late joiners); with ``--base ros1|ros2`` the
           bridge's ``/base_scan`` and ``/odom`` keys.
Publishes: with ``--base ros1|ros2`` ``geometry_msgs/Twist`` on the bridge's
           ``/cmd_vel`` key every ``1/publish_hz`` while a command is fresh,
           zero once when it goes stale, zero every period while the e-stop
           is engaged, zero on shutdown; ``sensors/scan`` (Scan) and
           ``state/odom`` (Odom) converted from the robot's messages.
Backends:  ``--base none`` (dry run: logs what it would send, the default),
           ``ros1`` (zenoh-bridge-ros1: ROS 1 serialisation under
           ``{hex(type)}/{md5}[/{bridge ns}]/{topic}``), ``ros2``
           (zenoh-bridge-ros2dds: CDR under ``[<ns>/]<topic>``); each
           backend's own flags (``--ros1-*``, ``--ros2-*``) are in
           :mod:`services.base.configuration_links`.
Settings:  ``cmd_timeout_ms`` (500), ``publish_hz`` (20), ``max_linear_mps``
           (0.5), ``max_angular_radps`` (1.5), ``max_linear_accel_mps2``
           (0.75, Fetch), ``max_angular_accel_radps2`` (3.0), the laser pose
           in the base frame (Fetch ``laser_link``: x 0.235 m), ``stamp_from``;
           per backend the topic names (``/cmd_vel``, ``/base_scan``,
           ``/odom``) and the bridge namespace; ``estop_state`` (where the
           latch is kept across restarts); ``python -m services.base
           --help`` lists them all.
Answers:   ``held/base/<id>/estop``: the e-stop it obeys (what
           ``reflexnav estop`` confirms from); ``cmd/estop`` for late joiners.

The e-stop survives a restart of the whole robot: the latch is written to
``--estop-state`` on every change, and the bridge starts engaged when that
file says engaged or cannot be read (common.estop.EStopFile).

The safety rules live in :mod:`services.base.safety` (pure, tested on a fake
clock); this module only wires them to the bus: commands and e-stop changes
go into the gate as they arrive, a ``ticks(publish_hz)`` loop sends what the
gate says, and an engaging e-stop is sent at once rather than on the next
tick. Bad input never crashes the bridge and never moves the robot: invalid
payloads are dropped by the bus (counted and logged), non-finite commands by
the gate.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Any

from common.bus import Bus, QueuedSubscription
from common.clock import Clock, ticks
from common.cliparse import EXIT_USAGE
from common.estop import EStopFile, EStopStateError, LatchedEStop, default_state_path
from common.log import RateLimitedLog
from common.messages import EStop, Velocity
from common.service import instance_id
from common.settings import Settings as _Base
from common.settings import SettingsError, backend, backend_config, setting
from services.base.links import LINKS, Link, SensorOptions
from services.base.safety import ZERO, CommandGate, Limits, Outcome, State, Twist

log = logging.getLogger("base")

@dataclass(frozen=True)
class Settings(_Base):
    base: str = backend(LINKS, "none", "robot backend: none (dry run), ros1 (zenoh-bridge-ros1), ros2 (zenoh-bridge-ros2dds)")
    base_config: Any = backend_config("base")
    cmd_timeout_ms: int = setting(500, "a command older than this is stale: zero once, then silence", min=50, max=10_000)
    publish_hz: float = setting(
        20.0, "rate the current command is republished to the robot (Fetch zeroes after 0.25 s)", min=10.0, max=200.0
    )
    max_linear_mps: float = setting(0.5, "clamp on |linear x| and |linear y| (Fetch base: 1.0)", min=0.0, max=5.0)
    max_angular_radps: float = setting(1.5, "clamp on |angular z|", min=0.0, max=10.0)
    max_linear_accel_mps2: float = setting(
        0.75, "per-axis limit on the change of linear speed (Fetch: 0.75)", min=0.01, max=100.0
    )
    max_angular_accel_radps2: float = setting(3.0, "limit on the change of angular speed", min=0.01, max=100.0)
    laser_x_m: float = setting(0.235, "laser position x in the base frame (Fetch laser_link: 0.235)", min=-10.0, max=10.0)
    laser_y_m: float = setting(0.0, "laser position y in the base frame", min=-10.0, max=10.0)
    laser_yaw_rad: float = setting(0.0, "laser yaw in the base frame", min=-6.3, max=6.3)
    stamp_from: str = setting(
        "header", "stamp_ns of scan/odom: the ROS header stamp (receive time when unset), or the receive time",
        choices=("header", "receive"),
    )
    estop_state: str = setting(
        "", "file the e-stop latch is kept in across restarts; it starts engaged when the file says so or cannot be "
        "read (default: $XDG_STATE_HOME/reflexnav/estop.json, ~/.local/state when unset; estop-<namespace>.json "
        "under a namespace)",
    )  # fmt: skip

    def check(self) -> None:
        period_ms = 1000.0 / self.publish_hz
        if self.cmd_timeout_ms < period_ms:
            raise SettingsError(
                f"cmd_timeout_ms: {self.cmd_timeout_ms} is shorter than one publish period ({period_ms:.1f} ms)"
            )

    def estop_file(self, namespace: str) -> EStopFile:
        return EStopFile(self.estop_state or default_state_path(namespace))

    def check_places(self, namespace: str) -> None:
        try:
            self.estop_file(namespace).check_writable()
        except EStopStateError as exc:  # a base that could not keep its latch must not drive
            raise SettingsError(f"estop_state: {exc}") from None

    def sensors(self) -> SensorOptions:
        return SensorOptions(self.laser_x_m, self.laser_y_m, self.laser_yaw_rad, self.stamp_from)

    def limits(self) -> Limits:
        return Limits(
            cmd_timeout_ns=self.cmd_timeout_ms * 1_000_000,
            max_linear_mps=self.max_linear_mps,
            max_angular_radps=self.max_angular_radps,
            max_linear_accel_mps2=self.max_linear_accel_mps2,
            max_angular_accel_radps2=self.max_angular_accel_radps2,
            period_ns=int(1e9 / self.publish_hz),
        )


def open_link(settings: Settings, bus: Bus) -> Link:
    """Build the configured backend (raises with an install hint when rosbags is missing)."""
    return LINKS.build(settings.base, settings.base_config, bus, settings.sensors())


class Bridge:
    """The thin handler: bus events into the gate, the gate's output to the link."""

    def __init__(self, settings: Settings, link: Link, clock: Clock, state_file: EStopFile | None = None) -> None:
        self.settings = settings
        self.gate = CommandGate(settings.limits())
        self.link = link
        self.clock = clock
        self.state_file = state_file
        self.sent = 0
        self._state = self.gate.state
        self._warn = RateLimitedLog(log)
        self._clamp_noted = False

    def send(self, twist: Twist) -> None:
        try:
            self.link.send(twist)
            self.sent += 1
        except Exception as exc:  # a backend failure must not take the loop down; the robot times out by itself
            self._warn.warning("send", "could not send to the robot", reason=f"{type(exc).__name__}: {exc}")

    def _note_state(self, why: str = "") -> None:
        state = self.gate.state
        if state is not self._state:
            fields = {"from": self._state.value, "to": state.value}
            if why:
                fields["why"] = why
            log.info("state changed", extra={"fields": fields})
            self._state = state

    async def take_commands(self, commands: QueuedSubscription[Velocity]) -> None:
        async for got in commands:
            outcome = self.gate.on_command(got.msg, self.clock.monotonic_ns())
            if outcome is Outcome.REJECTED_NON_FINITE:
                self._warn.warning("nonfinite", "rejected a non-finite command", key=got.key, rejected=self.gate.rejected)
            elif outcome is Outcome.ACCEPTED and not self._clamp_noted:
                self._note_clamp(got.msg)

    def _note_clamp(self, cmd: Velocity) -> None:
        """Say once, naming both limits, when commands ask for more than this base allows."""
        asked = max(abs(cmd.linear_x_mps), abs(cmd.linear_y_mps))
        if asked > self.settings.max_linear_mps:
            self._clamp_noted = True
            log.warning(
                "commanded speed is above this base's limit: clamped (raise --max-linear-mps to allow more; Fetch: up to 1.0)",
                extra={"fields": {"commanded_mps": round(asked, 3), "max_linear_mps": self.settings.max_linear_mps}},
            )

    def apply_estop(self, estop: LatchedEStop) -> None:
        """Mirror the latched state into the gate; an engaging e-stop is sent at once."""
        if self.gate.on_estop(estop.engaged, self.clock.monotonic_ns()):
            state = estop.state
            reason = state.reason if state is not None else ""
            if self.state_file is not None and state is not None:
                try:
                    self.state_file.save(state)
                except OSError as exc:  # the latch in memory holds; only a restart would forget it
                    log.error("cannot keep the e-stop state", extra={"fields": {"file": self.state_file.path, "reason": str(exc)}})
            if self.gate.estop:
                log.warning("e-stop engaged: holding zero", extra={"fields": {"reason": repr(reason)}})
                self.send(ZERO)
            else:
                log.info("e-stop released", extra={"fields": {"reason": repr(reason)}})
            self._note_state()

    async def watch_estop(self, estop: LatchedEStop) -> None:
        async for _ in estop.sub:
            self.apply_estop(estop)

    async def publish(self, estop: LatchedEStop) -> None:
        async for _ in ticks(self.settings.publish_hz, self.clock):
            self.apply_estop(estop)  # idempotent; covers a change the watcher has not run for yet
            out = self.gate.tick(self.clock.monotonic_ns())
            if out is not None:
                self.send(out)
            # Here forwarding can only end by staleness (e-stop changes are noted in apply_estop).
            self._note_state("stale: no fresh command" if self.gate.state is State.IDLE else "")


def restore_estop(settings: Settings, bus: Bus, estop: LatchedEStop) -> EStopFile:
    """The latch kept across restarts: engaged again when the file says so or cannot be read; exit 2 when its
    place cannot be written (a base that could not keep its latch must not drive)."""
    state_file = settings.estop_file(bus.keys.namespace)
    try:
        state_file.check_writable()
    except EStopStateError as exc:  # checked while parsing too; the folder may have gone since
        log.error(str(exc))
        raise SystemExit(EXIT_USAGE) from None
    restored, why = state_file.restore(bus.clock.time_ns())
    if restored is not None:
        estop.sub.offer(bus.keys.cmd_estop, restored.encode())  # before any holder's answer: theirs never release it
        log.warning(f"{why}: `reflexnav estop --release` to drive", extra={"fields": {"file": state_file.path}})
    else:
        # Held as released from the start, so that `reflexnav status` can say so; an engage a live holder
        # answers with still wins (LatchedEStop's start-up rule), an answered release changes nothing.
        released = EStop(bus.clock.time_ns(), False, "released at start")
        estop.sub.offer(bus.keys.cmd_estop, released.encode())
        log.info(why, extra={"fields": {"file": state_file.path}})
        if not state_file.path.exists():
            state_file.save(released)
    return state_file


async def main(settings: Settings, bus: Bus) -> None:
    link = open_link(settings, bus)
    estop = LatchedEStop(bus)
    bridge = Bridge(settings, link, bus.clock, restore_estop(settings, bus, estop))
    # The e-stop the base obeys, confirmed under its own identity (`reflexnav estop` counts only this answer).
    bus.serve_held(bus.keys.held("base", instance_id(), "estop"), estop.sub)
    commands = bus.subscribe_queued(bus.keys.cmd_velocity, Velocity.decode, depth=4)
    log.info(
        "bridging",
        extra={
            "fields": {
                "base": settings.base,
                "to": link.target,
                "cmd_timeout_ms": settings.cmd_timeout_ms,
                "publish_hz": settings.publish_hz,
                "max_linear_mps": settings.max_linear_mps,
                "max_angular_radps": settings.max_angular_radps,
            }
        },
    )
    try:
        async with asyncio.TaskGroup() as tasks:
            tasks.create_task(bridge.take_commands(commands))
            tasks.create_task(bridge.watch_estop(estop))
            tasks.create_task(bridge.publish(estop))
            for relay in link.relays():
                tasks.create_task(relay)
    finally:
        # Whatever ends the bridge (SIGINT/SIGTERM cancel it), the robot is last told zero, and that zero
        # has left this process before the session closes (a service manager stops everything at once).
        bridge.send(ZERO)
        await asyncio.shield(bus.flush())
        log.info("sent zero on shutdown", extra={"fields": {"to": link.target}})
