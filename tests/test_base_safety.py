"""The base bridge's safety gate on a fake clock: watchdog, clamps, acceleration, e-stop.

Pure logic: no bus, no real time. Each tick advances the fake clock by one
publish period, as the service's ``ticks(publish_hz)`` loop would.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.clock import FakeClock
from common.messages import Velocity
from common.settings import SettingsError
from services.base.safety import ZERO, CommandGate, Limits, Outcome, State, Twist
from services.base.configuration_links import Ros1Config, Ros2Config
from services.base.service import Settings

PERIOD_S = 0.05  # 20 Hz
DEFAULTS = Settings()


def gate(**changes) -> CommandGate:
    return CommandGate(DEFAULTS.replace(**changes).limits())


def vel(vx: float = 0.0, wz: float = 0.0, vy: float = 0.0) -> Velocity:
    return Velocity(stamp_ns=1, linear_x_mps=vx, linear_y_mps=vy, angular_z_radps=wz, reason="track")


class Driver:
    """A gate on a fake clock, ticked once per publish period."""

    def __init__(self, g: CommandGate) -> None:
        self.g = g
        self.clock = FakeClock()

    @property
    def now(self) -> int:
        return self.clock.monotonic_ns()

    def command(self, cmd) -> Outcome:
        return self.g.on_command(cmd, self.now)

    def tick(self, periods: int = 1) -> Twist | None:
        self.clock.advance(PERIOD_S * periods)
        return self.g.tick(self.now)

    def ticks(self, n: int) -> list[Twist | None]:
        return [self.tick() for _ in range(n)]


def test_defaults_are_the_issue_and_fetch_figures():
    s = Settings()
    assert (s.cmd_timeout_ms, s.publish_hz, s.max_linear_mps, s.max_angular_radps) == (500, 20.0, 0.5, 1.5)
    assert s.max_linear_accel_mps2 == 0.75  # Fetch base
    assert 1.0 / s.publish_hz < 0.25  # faster than the Fetch controller's timeout
    assert s.base == "none"  # a bare `reflexnav up` never drives a robot


@pytest.mark.parametrize(
    "changes,field",
    [
        ({"cmd_timeout_ms": 10}, "cmd_timeout_ms"),
        ({"publish_hz": 4.0}, "publish_hz"),  # slower than the Fetch controller's 0.25 s timeout
        ({"max_linear_mps": -0.1}, "max_linear_mps"),
        ({"max_linear_mps": float("nan")}, "max_linear_mps"),
        ({"max_linear_accel_mps2": 0.0}, "max_linear_accel_mps2"),
        ({"cmd_timeout_ms": 60, "publish_hz": 10.0}, "cmd_timeout_ms"),  # shorter than one period
        ({"base": "ros3"}, "base"),
        ({"base": "ros2", "base_config": Ros1Config()}, "base_config"),
    ],
)
def test_bad_settings_name_the_field(changes, field):
    with pytest.raises(SettingsError, match=field):
        Settings(**changes)


@pytest.mark.parametrize(
    "config, changes, field",
    [
        (Ros1Config, {"cmd_vel_topic": "cmd vel"}, "cmd_vel_topic"),
        (Ros1Config, {"bridge_namespace": "a/b"}, "bridge_namespace"),
        (Ros1Config, {"cmd_namespace": "*"}, "cmd_namespace"),
        (Ros2Config, {"namespace": "fetch 1"}, "namespace"),
        (Ros2Config, {"scan_topic": "/9scan"}, "scan_topic"),
    ],
)
def test_bad_link_settings_name_the_field(config, changes, field):
    with pytest.raises(SettingsError, match=field):
        config(**changes)


def test_forwards_a_fresh_command_every_tick_and_ramps_at_the_accel_limit():
    d = Driver(gate(max_linear_accel_mps2=0.75, max_angular_accel_radps2=3.0))
    assert d.tick() is None  # nothing ever commanded: send nothing
    assert d.command(vel(0.3, 0.5)) is Outcome.ACCEPTED
    outs = d.ticks(9)
    step_v, step_w = 0.75 * PERIOD_S, 3.0 * PERIOD_S
    assert outs[0] == Twist(pytest.approx(step_v), 0.0, pytest.approx(step_w))
    for prev, cur in zip(outs, outs[1:]):
        assert cur.linear_x_mps - prev.linear_x_mps <= step_v + 1e-12
        assert cur.angular_z_radps - prev.angular_z_radps <= step_w + 1e-12
    assert outs[-1].linear_x_mps == pytest.approx(min(0.3, 9 * step_v))  # 0.3 reached after 8 ticks
    assert outs[-1].angular_z_radps == pytest.approx(0.5)  # reached after 4 ticks
    assert d.g.state is State.FORWARDING


def test_clamps_to_the_speed_limits_per_axis():
    d = Driver(gate(max_linear_accel_mps2=100.0, max_angular_accel_radps2=100.0))
    d.command(vel(5.0, -9.0, vy=-3.0))
    out = d.tick()
    assert out == Twist(0.5, -0.5, -1.5)


def test_deceleration_and_reversal_are_rate_limited_too():
    d = Driver(gate(max_linear_accel_mps2=1.0, cmd_timeout_ms=10_000))
    d.command(vel(0.5))
    d.ticks(20)
    assert d.g.output.linear_x_mps == pytest.approx(0.5)
    d.command(vel(-0.5))
    outs = [o.linear_x_mps for o in d.ticks(25)]
    assert outs[0] == pytest.approx(0.45)
    assert all(a - b <= 0.05 + 1e-12 for a, b in zip([0.5] + outs, outs))
    assert outs[-1] == pytest.approx(-0.5)


def test_stale_command_gives_zero_once_at_once_then_silence():
    d = Driver(gate(cmd_timeout_ms=500))
    d.command(vel(0.4, 0.2))
    outs = d.ticks(10)  # 0.5 s: still fresh at exactly the timeout
    assert all(o is not None and not o.is_zero for o in outs)
    assert d.tick() == ZERO  # 0.55 s: stale, and zero immediately (no ramp-down)
    assert d.g.state is State.IDLE
    assert d.ticks(20) == [None] * 20


def test_stale_detection_within_timeout_plus_one_period():
    d = Driver(gate(cmd_timeout_ms=500))
    d.command(vel(0.2))
    first_zero = next(i for i, out in enumerate(d.ticks(40), start=1) if out is not None and out.is_zero)
    assert 0.5 < first_zero * PERIOD_S <= 0.5 + PERIOD_S + 1e-9


def test_commands_resume_after_staleness_ramping_from_zero():
    d = Driver(gate(max_linear_accel_mps2=0.75))
    d.command(vel(0.5))
    d.ticks(30)
    assert d.tick() is None and d.g.output == ZERO
    d.command(vel(0.5))
    assert d.tick().linear_x_mps == pytest.approx(0.75 * PERIOD_S)  # from zero, not from the old 0.5


def test_a_stream_of_commands_keeps_it_fresh():
    d = Driver(gate(cmd_timeout_ms=300))
    for _ in range(40):  # fusion at 10 Hz: a command every second tick
        d.command(vel(0.2))
        assert d.tick() is not None
        assert d.tick() is not None
    assert d.g.output.linear_x_mps == pytest.approx(0.2)


def test_estop_zeroes_at_once_and_holds_whatever_commands_say():
    d = Driver(gate())
    d.command(vel(0.5, 1.0))
    d.ticks(8)  # 0.4 s: still fresh
    assert not d.g.output.is_zero
    assert d.g.on_estop(True, d.now) is True
    assert d.g.output == ZERO  # immediate, before any tick
    for _ in range(30):
        assert d.command(vel(0.5, 1.0)) is Outcome.IGNORED_ESTOP
        assert d.tick() == ZERO  # every tick while engaged, never ramped
    assert d.g.state is State.ESTOP
    assert d.g.on_estop(True, d.now) is False  # latched: repeating changes nothing


def test_estop_release_resumes_only_on_a_new_command():
    d = Driver(gate(cmd_timeout_ms=10_000))
    d.command(vel(0.3))
    d.tick()
    d.g.on_estop(True, d.now)
    d.tick()
    assert d.g.on_estop(False, d.now) is True
    assert d.ticks(5) == [None] * 5  # the command held before the e-stop is forgotten
    d.command(vel(0.3))
    out = d.tick()
    assert out is not None and 0.0 < out.linear_x_mps <= 0.75 * PERIOD_S + 1e-12


def test_non_finite_commands_are_rejected_and_never_forwarded():
    d = Driver(gate())
    for bad in (float("nan"), float("inf"), -float("inf")):
        assert d.command(SimpleNamespace(linear_x_mps=bad, linear_y_mps=0.0, angular_z_radps=0.0)) is (
            Outcome.REJECTED_NON_FINITE
        )
        assert d.command(SimpleNamespace(linear_x_mps=0.1, linear_y_mps=0.0, angular_z_radps=bad)) is (
            Outcome.REJECTED_NON_FINITE
        )
    assert d.command(SimpleNamespace(linear_x_mps="x", linear_y_mps=0.0, angular_z_radps=0.0)) is (
        Outcome.REJECTED_NON_FINITE
    )
    assert d.g.rejected == 7
    assert d.ticks(5) == [None] * 5
    # A bad command does not replace a good one either.
    d.command(vel(0.2))
    d.command(SimpleNamespace(linear_x_mps=float("nan"), linear_y_mps=0.0, angular_z_radps=0.0))
    assert d.tick().linear_x_mps > 0


def test_a_stalled_loop_steps_by_at_most_two_periods():
    d = Driver(gate(max_linear_accel_mps2=0.75, cmd_timeout_ms=10_000))
    d.command(vel(0.5))
    d.tick()
    out = d.tick(periods=10)  # the loop stalled for half a second
    assert out.linear_x_mps == pytest.approx(0.75 * PERIOD_S * 3)


def test_limits_reject_nonsense():
    with pytest.raises(ValueError, match="cmd_timeout_ns"):
        Limits(0, 1.0, 1.0, 1.0, 1.0, 1)
    with pytest.raises(ValueError, match="max_linear_mps"):
        Limits(1, math.nan, 1.0, 1.0, 1.0, 1)


events = st.lists(
    st.one_of(
        st.tuples(
            st.just("cmd"),
            st.floats(-20, 20, allow_nan=False),
            st.floats(-20, 20, allow_nan=False),
            st.floats(-50, 50, allow_nan=False),
        ),
        st.tuples(st.just("nan"), st.sampled_from([math.nan, math.inf, -math.inf])),
        st.tuples(st.just("estop"), st.booleans()),
        st.tuples(st.just("tick"), st.integers(1, 20)),
    ),
    max_size=60,
)


@settings(max_examples=150, deadline=None)
@given(events)
def test_any_input_sequence_stays_finite_within_limits_and_rate_limited(seq):
    s = DEFAULTS
    d = Driver(gate())
    step_v = s.max_linear_accel_mps2 * 2 * PERIOD_S  # a late tick steps by at most two periods
    step_w = s.max_angular_accel_radps2 * 2 * PERIOD_S
    prev = ZERO
    for event in seq:
        kind = event[0]
        if kind == "cmd":
            d.command(vel(event[1], event[3], vy=event[2]))
        elif kind == "nan":
            d.command(SimpleNamespace(linear_x_mps=event[1], linear_y_mps=0.0, angular_z_radps=0.0))
        elif kind == "estop":
            d.g.on_estop(event[1], d.now)
            if event[1]:
                prev = ZERO
        else:
            out = d.tick(periods=event[1])
            if out is None:
                prev = ZERO
                continue
            assert out.is_finite
            assert abs(out.linear_x_mps) <= s.max_linear_mps and abs(out.linear_y_mps) <= s.max_linear_mps
            assert abs(out.angular_z_radps) <= s.max_angular_radps
            if d.g.estop:
                assert out == ZERO
            elif not out.is_zero or d.g.state is State.FORWARDING:
                # Only stale/e-stop may jump (to zero); forwarding is rate-limited per axis.
                assert abs(out.linear_x_mps - prev.linear_x_mps) <= step_v + 1e-9
                assert abs(out.linear_y_mps - prev.linear_y_mps) <= step_v + 1e-9
                assert abs(out.angular_z_radps - prev.angular_z_radps) <= step_w + 1e-9
            prev = out
