"""The base bridge's safety gate: what may reach the wheels, and when.

Pure logic, no bus and no clock of its own: the handler feeds it commands
(:meth:`CommandGate.on_command`) and e-stop changes (:meth:`CommandGate.on_estop`)
as they arrive and asks it every publish period what to send
(:meth:`CommandGate.tick`), passing a monotonic ``now_ns`` each time. Tests
drive it with :class:`common.clock.FakeClock`.

Rules (design, "Safety rules"; units in names):

* A command is *fresh* for ``cmd_timeout_ns`` after it arrived. Freshness is
  measured from arrival on this host's monotonic clock, not from the
  command's ``stamp_ns``, so clock skew between machines can neither keep a
  dead command alive nor kill a live one.
* While a command is fresh, every tick returns it clamped per axis to
  ``max_linear_mps`` / ``max_angular_radps`` and rate-limited per axis to
  ``max_linear_accel_mps2`` / ``max_angular_accel_radps2`` (both when
  speeding up and when slowing down), so the robot gets a new message every
  period even when the commander publishes more slowly.
* When the command goes stale, the next tick returns zero *at once* (no
  ramp-down) and later ticks return ``None`` (send nothing) until a fresh
  command arrives; the output then ramps up from zero again. Sending nothing
  leaves ``/cmd_vel`` to other sources (a joystick) and lets the robot's own
  controller timeout (Fetch: 0.25 s) act as a second line of defence.
  Why no ramp-down on staleness: a stale command means the brain is gone
  (crash, network cut), so every further metre is driven blind; the robot's
  base controller already limits deceleration physically (Fetch: 0.75 m/s²),
  so a zero is executed as the shortest safe stop rather than a jolt.
* An engaged e-stop zeroes the output at once (never ramped) and every tick
  while engaged returns zero, whatever commands say; commands arriving while
  it is engaged are dropped, and the command held when it engaged is
  forgotten, so a release resumes only on a command received *after* it.
* A command with a non-finite field is rejected (counted, never stored), and
  every output is checked finite before it leaves: a non-finite result
  (which the arithmetic above cannot produce) becomes zero.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Protocol


class Command(Protocol):
    """What the gate reads from a command (``common.messages.Velocity`` fits)."""

    linear_x_mps: float
    linear_y_mps: float
    angular_z_radps: float


@dataclass(frozen=True)
class Twist:
    """A planar velocity for the base, in the robot frame (REP-103)."""

    linear_x_mps: float = 0.0
    linear_y_mps: float = 0.0
    angular_z_radps: float = 0.0

    @property
    def is_zero(self) -> bool:
        return self.linear_x_mps == 0.0 and self.linear_y_mps == 0.0 and self.angular_z_radps == 0.0

    @property
    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.linear_x_mps, self.linear_y_mps, self.angular_z_radps))


ZERO = Twist()


@dataclass(frozen=True)
class Limits:
    """The gate's limits; the service builds them from its settings."""

    cmd_timeout_ns: int
    max_linear_mps: float
    max_angular_radps: float
    max_linear_accel_mps2: float
    max_angular_accel_radps2: float
    #: The nominal tick period; a tick later than two periods after the
    #: previous one (a stalled loop) still only steps by two periods' worth.
    period_ns: int

    def __post_init__(self) -> None:
        for name in ("cmd_timeout_ns", "period_ns"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_linear_mps", "max_angular_radps", "max_linear_accel_mps2", "max_angular_accel_radps2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")


class State(enum.Enum):
    """What the gate is doing, for logs and tests."""

    IDLE = "idle"  # no fresh command, zero already sent (or nothing ever sent)
    FORWARDING = "forwarding"
    ESTOP = "estop"


class Outcome(enum.Enum):
    """What became of a command handed to :meth:`CommandGate.on_command`."""

    ACCEPTED = "accepted"
    REJECTED_NON_FINITE = "rejected_non_finite"
    IGNORED_ESTOP = "ignored_estop"


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def _step(current: float, target: float, max_step: float) -> float:
    """Move ``current`` toward ``target`` by at most ``max_step``."""
    delta = target - current
    if abs(delta) <= max_step:
        return target
    return current + math.copysign(max_step, delta)


class CommandGate:
    """Watchdog, clamp, acceleration limit and e-stop latch (see module docstring)."""

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self._target: Twist | None = None
        self._target_ns = 0
        self._output = ZERO  # what the robot was last told (or zero)
        self._last_tick_ns: int | None = None
        self._estop = False
        #: True once something was sent that a stale zero must follow.
        self._owe_zero = False
        #: Commands rejected because a field was not finite.
        self.rejected = 0

    # -- inputs ---------------------------------------------------------------------
    def on_command(self, cmd: Command, now_ns: int) -> Outcome:
        """A command arrived at monotonic ``now_ns``."""
        values = (cmd.linear_x_mps, cmd.linear_y_mps, cmd.angular_z_radps)
        try:
            finite = all(math.isfinite(float(v)) for v in values)
        except (TypeError, ValueError):
            finite = False
        if not finite:
            self.rejected += 1
            return Outcome.REJECTED_NON_FINITE
        if self._estop:
            return Outcome.IGNORED_ESTOP
        lim = self.limits
        self._target = Twist(
            _clamp(float(values[0]), lim.max_linear_mps),
            _clamp(float(values[1]), lim.max_linear_mps),
            _clamp(float(values[2]), lim.max_angular_radps),
        )
        self._target_ns = now_ns
        return Outcome.ACCEPTED

    def on_estop(self, engaged: bool, now_ns: int) -> bool:
        """Set the latched e-stop state; True when it changed.

        Engaging zeroes the output and forgets the held command at once;
        releasing only lifts the latch (the next fresh command resumes).
        """
        engaged = bool(engaged)
        if engaged == self._estop:
            return False
        self._estop = engaged
        if engaged:
            self._target = None
            self._output = ZERO
        return True

    # -- output ---------------------------------------------------------------------
    @property
    def estop(self) -> bool:
        return self._estop

    @property
    def state(self) -> State:
        if self._estop:
            return State.ESTOP
        return State.FORWARDING if self._owe_zero else State.IDLE

    @property
    def output(self) -> Twist:
        """What the robot was last told (zero before anything was sent)."""
        return self._output

    def fresh(self, now_ns: int) -> bool:
        """Whether a command is held and younger than the timeout at ``now_ns``."""
        return self._target is not None and now_ns - self._target_ns <= self.limits.cmd_timeout_ns

    def tick(self, now_ns: int) -> Twist | None:
        """What to send to the robot now, or None to send nothing."""
        lim = self.limits
        dt_ns = lim.period_ns if self._last_tick_ns is None else now_ns - self._last_tick_ns
        dt_s = max(0, min(dt_ns, 2 * lim.period_ns)) / 1e9
        self._last_tick_ns = now_ns

        if self._estop:
            self._output = ZERO
            self._owe_zero = False  # zero is being sent every tick anyway
            return ZERO
        if not self.fresh(now_ns):
            self._target = None
            self._output = ZERO
            if self._owe_zero:
                self._owe_zero = False
                return ZERO
            return None

        assert self._target is not None
        cur, tgt = self._output, self._target
        out = Twist(
            _step(cur.linear_x_mps, tgt.linear_x_mps, lim.max_linear_accel_mps2 * dt_s),
            _step(cur.linear_y_mps, tgt.linear_y_mps, lim.max_linear_accel_mps2 * dt_s),
            _step(cur.angular_z_radps, tgt.angular_z_radps, lim.max_angular_accel_radps2 * dt_s),
        )
        if not out.is_finite:  # unreachable with finite inputs; the last guard before the wheels
            out = ZERO
        self._output = out
        self._owe_zero = True
        return out
