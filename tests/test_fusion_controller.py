"""The controller's rules on a fake clock: staleness, fallback, instruction change, e-stop, scan."""

from __future__ import annotations

import asyncio
import dataclasses
import math

import numpy as np
import pytest

from common.bus import MemoryBus, MemoryNetwork, Received
from common.clock import FakeClock
from common.messages import EStop, Instruction, Scores, Velocity
from common.sectors import sector_yaws
from services.fusion import service as fusion
from services.fusion.controller import ControlParams, ReflexController
from tests.test_fusion_logic import fetch_scan, wall_ahead

MS = 1_000_000
Y8 = tuple(sector_yaws(8).tolist())
GO = Instruction(id=1, text="go to the kitchen", stamp_ns=0)


def scores(clock: FakeClock, a, model="clip", ins=GO, seq=1, age_ms=0.0) -> Received[Scores]:
    stamp = clock.time_ns() - int(age_ms * MS)
    msg = Scores(model, seq, stamp, stamp, ins.id, Y8, tuple(0.5 for _ in a), tuple(a), compute_ms=1.0)
    return Received(f"scores/{model}", msg, stamp)


LEFT = [0.1, 0.1, 1.0, 0.5, 0.1, 0.1, 0.1, 0.1]  # best 67.5° left, then 22.5° left
AHEAD = [0.1, 0.1, 0.1, 1.0, 1.0, 0.1, 0.1, 0.1]  # straight ahead
RIGHT = [0.1, 0.1, 0.1, 0.1, 0.5, 1.0, 0.1, 0.1]


@pytest.fixture
def clock():
    return FakeClock()


def fresh_scan(clock: FakeClock, **kw) -> Received:
    return Received("sensors/scan", dataclasses.replace(fetch_scan(**kw), stamp_ns=clock.time_ns()), clock.time_ns())


def step(ctl, clock, ins=GO, clip=None, detic=None, scan="clear", estop=False):
    if scan == "clear":
        scan = fresh_scan(clock)
    return ctl.step(clock.time_ns(), ins, clip, detic, scan, estop)


#: The paper's heading, frame by frame (the project's smoothing off): for tests of the method's own rules.
PAPER_HEADING = ControlParams(heading_smoothing=0.0)


def test_all_mode_multiplies_and_tracks(clock):
    ctl = ReflexController(PAPER_HEADING)
    d = step(ctl, clock, clip=scores(clock, AHEAD), detic=scores(clock, AHEAD, "detic"))
    v = d.velocity
    assert (v.reason, v.mode) == ("track", "all")
    # a tie between 22.5° left and right: the lower index (left) weighs 2, the other 1
    assert v.heading_rad == pytest.approx(math.atan(math.tan(math.pi / 8) / 3))
    assert (v.linear_x_mps, v.angular_z_radps) == pytest.approx((0.3, 0.5 * v.heading_rad))
    # clip says left, detic says right: the product decides
    d = step(ctl, clock, clip=scores(clock, LEFT), detic=scores(clock, [1.0] * 8, "detic"))
    assert d.velocity.heading_rad > 0.6 and d.velocity.linear_x_mps == 0.0 and d.velocity.angular_z_radps > 0


def test_stale_scores_are_ignored_and_fallback_is_reported(clock):
    ctl = ReflexController(ControlParams())
    clip, detic = scores(clock, AHEAD), scores(clock, RIGHT, "detic")
    clock.advance(0.5)
    assert step(ctl, clock, clip=clip, detic=detic).velocity.mode == "all"
    detic_old = scores(clock, RIGHT, "detic", age_ms=1500)
    d = step(ctl, clock, clip=scores(clock, AHEAD), detic=detic_old)
    assert (d.velocity.reason, d.velocity.mode) == ("track", "all:clip")
    assert "detic stale, falling back to clip" in d.note
    clock.advance(1.0)  # now both are older than 1000 ms
    d = step(ctl, clock, clip=clip, detic=detic)
    assert d.velocity.reason == "stale" and d.velocity.is_zero


def test_receive_time_also_bounds_age(clock):
    """A remote clock stamping in the future cannot keep an old score alive."""
    ctl = ReflexController(ControlParams())
    ahead_ns = int(1.5e9)  # the camera's clock is 1.5 s ahead of ours (within max_clock_skew_ms)
    msg = scores(clock, AHEAD).msg
    msg = dataclasses.replace(msg, frame_stamp_ns=msg.frame_stamp_ns + ahead_ns, stamp_ns=msg.stamp_ns + ahead_ns)
    future = Received("scores/clip", msg, clock.time_ns())  # arrived now, stamped 1.5 s from now
    assert step(ctl, clock, clip=future).velocity.reason == "track"  # fresh while it just arrived ...
    clock.advance(0.9)
    assert step(ctl, clock, clip=future).velocity.reason == "track"
    clock.advance(0.2)  # ... stale 1 s after it arrived, however far ahead its stamp is
    assert step(ctl, clock, clip=future).velocity.reason == "stale"


def test_frame_stamp_also_bounds_age(clock):
    """A score computed now for an old frame is as old as the frame."""
    ctl = ReflexController(ControlParams())
    msg = scores(clock, AHEAD, age_ms=1200).msg
    assert step(ctl, clock, clip=Received("scores/clip", msg, clock.time_ns())).velocity.reason == "stale"


def test_a_stale_scan_does_not_keep_the_corridor_clear(clock):
    ctl = ReflexController(ControlParams(scan_timeout_ms=500.0))
    scan = fresh_scan(clock)
    clock.advance(0.45)
    ahead = dict(clip=scores(clock, AHEAD), detic=scores(clock, AHEAD, "detic"))
    assert step(ctl, clock, scan=scan, **ahead).velocity.reason == "track"
    clock.advance(0.1)  # 550 ms old: no longer fresh, so no forward motion
    ahead = dict(clip=scores(clock, AHEAD), detic=scores(clock, AHEAD, "detic"))
    d = step(ctl, clock, scan=scan, **ahead)
    assert d.velocity.reason == "blocked" and d.velocity.linear_x_mps == 0.0 and "no fresh scan" in d.note


def test_turn_threshold_is_strict_at_its_boundary(clock):
    one = [0.1] * 8
    one[3] = 1.0  # heading exactly ψ_3 = π/8
    at = ReflexController(ControlParams(fusion_mode="clip", turn_threshold_rad=math.pi / 8, require_scan=False))
    above = ReflexController(ControlParams(fusion_mode="clip", turn_threshold_rad=math.pi / 8 + 1e-9, require_scan=False))
    assert step(at, clock, clip=scores(clock, one), scan=None).velocity.linear_x_mps == 0.0  # |θ| < threshold, not <=
    assert step(above, clock, clip=scores(clock, one), scan=None).velocity.linear_x_mps == 0.3


def test_instruction_change_invalidates_old_scores(clock):
    ctl = ReflexController(ControlParams())
    clip = scores(clock, AHEAD)
    new = Instruction(id=2, text="go to the door", stamp_ns=1)
    d = step(ctl, clock, ins=new, clip=clip, detic=scores(clock, AHEAD, "detic"))
    assert d.velocity.reason == "stale" and d.velocity.is_zero
    d = step(ctl, clock, ins=new, clip=scores(clock, LEFT, ins=new), detic=None)
    assert d.velocity.reason == "track" and d.velocity.mode == "all:clip"


def test_idle_without_or_with_empty_instruction(clock):
    ctl = ReflexController(ControlParams())
    assert step(ctl, clock, ins=None, clip=scores(clock, AHEAD)).velocity.reason == "idle"
    stop = Instruction(id=3, text="  ", stamp_ns=2)
    assert step(ctl, clock, ins=stop, clip=scores(clock, AHEAD, ins=stop)).velocity.reason == "idle"


def test_estop_wins_over_everything(clock):
    ctl = ReflexController(ControlParams())
    d = step(ctl, clock, clip=scores(clock, AHEAD), detic=scores(clock, AHEAD, "detic"), estop=True)
    assert d.velocity.reason == "estop" and d.velocity.is_zero


def test_single_modality_modes_and_instruction_override(clock):
    clip, detic = scores(clock, LEFT), scores(clock, RIGHT, "detic")
    only_clip = ReflexController(dataclasses.replace(PAPER_HEADING, fusion_mode="clip"))
    assert step(only_clip, clock, clip=clip, detic=detic).velocity.heading_rad > 0
    assert step(only_clip, clock, clip=None, detic=detic).velocity.reason == "stale"
    ins = Instruction(id=1, text="go", stamp_ns=0, mode="detic")
    v = step(only_clip, clock, ins=ins, clip=clip, detic=detic).velocity
    assert v.mode == "detic" and v.heading_rad < 0


def test_obstacle_blocks_linear_but_not_rotation(clock):
    """The paper's gate (no rest rule): linear zeroed, rotation kept."""
    ctl = ReflexController(ControlParams(arrive=False))
    wall = fresh_scan(clock, walls=[wall_ahead(0.6)])
    near_ahead = [0.1, 0.1, 0.1, 1.0, 0.6, 0.1, 0.1, 0.1]  # slightly left of forward
    d = step(ctl, clock, clip=scores(clock, near_ahead), detic=scores(clock, near_ahead, "detic"), scan=wall)
    assert d.velocity.reason == "blocked" and d.velocity.linear_x_mps == 0.0
    assert d.velocity.angular_z_radps > 0.0
    assert "obstacle" in d.note


def test_require_scan(clock):
    strict = ReflexController(ControlParams())
    d = step(strict, clock, clip=scores(clock, AHEAD), detic=scores(clock, AHEAD, "detic"), scan=None)
    assert d.velocity.reason == "blocked" and "no fresh scan" in d.note
    lax = ReflexController(ControlParams(require_scan=False))
    d = step(lax, clock, clip=scores(clock, AHEAD), detic=scores(clock, AHEAD, "detic"), scan=None)
    assert d.velocity.reason == "track" and d.velocity.linear_x_mps == pytest.approx(0.3)


def test_omni_base_translates_along_heading(clock):
    ctl = ReflexController(ControlParams(drive="omni", require_scan=False))
    v = step(ctl, clock, clip=scores(clock, LEFT), detic=scores(clock, LEFT, "detic"), scan=None).velocity
    assert math.hypot(v.linear_x_mps, v.linear_y_mps) == pytest.approx(0.3)
    assert math.atan2(v.linear_y_mps, v.linear_x_mps) == pytest.approx(v.heading_rad)
    assert v.angular_z_radps == 0.0


def test_ema_smoothing_averages_over_frames(clock):
    ctl = ReflexController(ControlParams(fusion_mode="clip", ema_alpha=0.5, require_scan=False))
    h1 = step(ctl, clock, clip=scores(clock, LEFT, seq=1), scan=None).velocity.heading_rad
    same = step(ctl, clock, clip=scores(clock, LEFT, seq=1), scan=None).velocity.heading_rad
    h2 = step(ctl, clock, clip=scores(clock, RIGHT, seq=2), scan=None).velocity.heading_rad
    raw = step(ReflexController(ControlParams(fusion_mode="clip", require_scan=False)), clock,
               clip=scores(clock, RIGHT, seq=2), scan=None).velocity.heading_rad
    assert same == h1  # a repeated frame does not move the average
    assert raw < h2 < h1  # the average lags between left and right


async def test_service_loop_on_memory_bus_with_fake_clock():
    """The wiring: scores and e-stop in over the bus, velocities out, at the loop's rate."""
    clock = FakeClock()
    net = MemoryNetwork()
    async with MemoryBus(net, clock=clock) as bus, MemoryBus(net, clock=clock) as test:
        out = test.subscribe_queued("cmd/velocity", Velocity.decode, depth=1000)
        settings = fusion.Settings(require_scan=False)
        task = asyncio.create_task(fusion.main(settings, bus))
        await asyncio.sleep(0)
        test.put("cmd/instruction", GO)
        for model in ("clip", "detic"):
            test.put(f"scores/{model}", scores(clock, AHEAD, model).msg)
        got = [(await out.next(timeout=2)).msg for _ in range(3)]
        assert got[-1].reason == "track" and got[-1].linear_x_mps == pytest.approx(0.3)
        assert np.diff([v.stamp_ns for v in got]).tolist() == [100 * MS, 100 * MS]  # 10 Hz on the fake clock
        test.put("cmd/estop", EStop(clock.time_ns(), True, "test"))
        for _ in range(3):
            last = (await out.next(timeout=2)).msg
        assert last.reason == "estop" and last.is_zero
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        # leaving the loop sends a final zero
        while True:
            try:
                final = (await out.next(timeout=0.1)).msg
            except TimeoutError:
                break
        assert final.is_zero


@pytest.mark.parametrize("skew_s", [10.0, -10.0], ids=["10 s ahead", "10 s behind"])
def test_scores_and_scans_from_a_skewed_clock_are_not_fresh_and_are_reported(clock, skew_s):
    ctl = ReflexController(ControlParams())
    skew_ns = int(skew_s * 1e9)
    msg = scores(clock, AHEAD).msg
    msg = dataclasses.replace(msg, frame_stamp_ns=msg.frame_stamp_ns + skew_ns, stamp_ns=msg.stamp_ns + skew_ns)
    skewed = Received("scores/clip", msg, clock.time_ns())  # it arrived just now
    d = step(ctl, clock, clip=skewed, detic=None)
    assert d.velocity.reason == "stale"
    assert ctl.skew_ns == {"scores/clip": skew_ns}  # what the service logs, naming the key and the skew
    ctl.skew_ns.clear()
    good = dict(clip=scores(clock, AHEAD), detic=scores(clock, AHEAD, "detic"))
    scan = fresh_scan(clock)
    scan = Received(scan.key, dataclasses.replace(scan.msg, stamp_ns=scan.msg.stamp_ns + skew_ns), scan.received_ns)
    d = step(ctl, clock, scan=scan, **good)
    assert d.velocity.reason == "blocked" and "no fresh scan" in d.note and "sensors/scan" in ctl.skew_ns


def test_a_target_far_to_the_right_turns_in_place(clock):
    """The paper's gate is |θ| < turn_threshold_rad: far right (θ < −0.6) turns without driving forward."""
    ctl = ReflexController(ControlParams())
    v = step(ctl, clock, clip=scores(clock, RIGHT), detic=scores(clock, RIGHT, "detic")).velocity
    assert v.reason == "track" and v.heading_rad < -0.6
    assert v.linear_x_mps == 0.0 and v.angular_z_radps == pytest.approx(0.5 * v.heading_rad)


def test_the_corridor_is_the_half_width_plus_the_margin(clock):
    """A post 0.33 m to the side of the path: clear of the 0.3 m half-width, inside the 0.05 m margin."""
    post = [(0.5, 0.33)]
    ahead = dict(clip=scores(clock, AHEAD), detic=scores(clock, AHEAD, "detic"))
    d = step(ReflexController(ControlParams(arrive=False)), clock, scan=fresh_scan(clock, points=post), **ahead)
    assert d.velocity.reason == "blocked" and d.velocity.linear_x_mps == 0.0 and "obstacle" in d.note
    no_margin = ReflexController(ControlParams(margin_m=0.0, arrive=False))
    assert step(no_margin, clock, scan=fresh_scan(clock, points=post), **ahead).velocity.reason == "track"
    wider = ReflexController(ControlParams(robot_half_width_m=0.25, margin_m=0.1, arrive=False))  # the sum is what counts
    assert step(wider, clock, scan=fresh_scan(clock, points=post), **ahead).velocity.reason == "blocked"


def test_an_omni_base_is_not_blocked_by_what_lies_behind_its_travel(clock):
    """Only sector 2 stands out: the omni base translates along ψ_2 = 67.5°; a post behind that line stays behind."""
    one = [0.1] * 8
    one[2] = 1.0
    ctl = ReflexController(ControlParams(drive="omni"))
    psi = 3 * math.pi / 8
    d, n = np.array([math.cos(psi), math.sin(psi)]), np.array([math.sin(psi), -math.cos(psi)])
    behind = tuple(-0.1 * d + 0.3 * n)  # 0.1 m behind the travel line's start, 0.3 m to its side
    ahead = tuple(0.5 * d + 0.3 * n)  # the same, 0.5 m along it
    both = dict(clip=scores(clock, one), detic=scores(clock, one, "detic"))
    v = step(ctl, clock, scan=fresh_scan(clock, points=[behind]), **both).velocity
    assert v.reason == "track" and v.heading_rad == pytest.approx(psi)
    assert math.hypot(v.linear_x_mps, v.linear_y_mps) == pytest.approx(0.3)
    assert step(ctl, clock, scan=fresh_scan(clock, points=[ahead]), **both).velocity.reason == "blocked"


def test_scores_over_different_sectors_are_not_fused(clock):
    """Clip and Detic scoring different sectors (a scorer with another n_split or yaws) stop, saying why."""
    ctl = ReflexController(ControlParams())
    turned = tuple(float(y) for y in sector_yaws(8) - math.pi / 8)  # the same count, each half a sector off
    detic = scores(clock, AHEAD, "detic")
    detic = Received(detic.key, dataclasses.replace(detic.msg, sector_yaw_rad=turned), detic.received_ns)
    d = step(ctl, clock, clip=scores(clock, AHEAD), detic=detic)
    assert d.velocity.reason == "stale" and d.velocity.is_zero and "n_split" in d.note


def test_scores_over_different_sector_counts_are_not_fused(clock):
    """8 sectors against 6 (clip --n-split auto beside detic's 8): stop and say so, never raise out of the loop."""
    ctl = ReflexController(ControlParams())
    six = Scores("detic", 1, clock.time_ns(), clock.time_ns(), GO.id, tuple(sector_yaws(6).tolist()),
                 (0.5,) * 6, (0.1, 0.1, 1.0, 1.0, 0.1, 0.1), compute_ms=1.0)  # fmt: skip
    d = step(ctl, clock, clip=scores(clock, AHEAD), detic=Received("scores/detic", six, clock.time_ns()))
    assert d.velocity.reason == "stale" and d.velocity.is_zero and "n_split" in d.note


# -- the project's rules beside the paper's law (docs/design.md, "Where the method differs") ----------------


def heading_scores(clock: FakeClock, theta: float, model="clip", ins=GO) -> Received[Scores]:
    """Scores whose one best sector (n_extract 1) lies at ``theta``: the heading is exactly ``theta``."""
    yaws = (theta,) + tuple(theta + (k + 1) * 2 * math.pi / 8 for k in range(7))
    yaws = tuple(math.remainder(y, math.tau) for y in yaws)
    a = (1.0,) + (0.1,) * 7
    stamp = clock.time_ns()
    msg = Scores(model, 1, stamp, stamp, ins.id, yaws, (0.5,) * 8, a, compute_ms=1.0)
    return Received(f"scores/{model}", msg, stamp)


REST = ControlParams(fusion_mode="clip", n_extract=1, heading_smoothing=0.0)


def test_blocked_with_the_goal_ahead_rests_and_turning_resumes_at_the_threshold(clock):
    ctl = ReflexController(REST)
    wall = fresh_scan(clock, walls=[wall_ahead(0.4)])
    below = REST.turn_threshold_rad - 1e-3
    d = step(ctl, clock, clip=heading_scores(clock, below), scan=wall)
    assert d.velocity.reason == "arrived" and d.velocity.is_zero and d.velocity.heading_rad == pytest.approx(below)
    clock.advance(0.1)
    d = step(ctl, clock, clip=heading_scores(clock, -below), scan=wall)  # still ahead, on the other side: at rest
    assert d.velocity.reason == "arrived" and d.velocity.is_zero
    clock.advance(0.1)
    above = REST.turn_threshold_rad + 1e-3
    d = step(ctl, clock, clip=heading_scores(clock, above), scan=wall)  # no longer ahead: turning resumes
    assert d.velocity.reason == "track" and d.velocity.linear_x_mps == 0.0
    assert d.velocity.angular_z_radps == pytest.approx(REST.k_turn * above)
    paper = ReflexController(dataclasses.replace(REST, arrive=False))  # the paper's law turns for good
    d = step(paper, clock, clip=heading_scores(clock, below), scan=wall)
    assert d.velocity.reason == "blocked" and d.velocity.angular_z_radps == pytest.approx(REST.k_turn * below)


def test_a_new_instruction_releases_the_rest(clock):
    ctl = ReflexController(REST)
    wall = fresh_scan(clock, walls=[wall_ahead(0.4)])
    assert step(ctl, clock, clip=heading_scores(clock, 0.2), scan=wall).velocity.reason == "arrived"
    clock.advance(0.1)
    # The wall is gone, but not for arrive_release_s yet: the robot stays at its goal ...
    assert step(ctl, clock, clip=heading_scores(clock, 0.2)).velocity.reason == "arrived"
    clock.advance(0.1)
    nxt = Instruction(id=2, text="go to the desk", stamp_ns=0)
    d = step(ctl, clock, ins=nxt, clip=heading_scores(clock, 0.2, ins=nxt))  # ... until the next instruction
    assert d.velocity.reason == "track" and d.velocity.linear_x_mps == pytest.approx(REST.linear_speed_mps)


def test_a_rest_ends_once_the_corridor_stays_clear(clock):
    ctl = ReflexController(REST)
    wall = fresh_scan(clock, walls=[wall_ahead(0.4)])
    assert step(ctl, clock, clip=heading_scores(clock, 0.2), scan=wall).velocity.reason == "arrived"
    t0 = clock.time_ns()
    reasons = []
    while clock.time_ns() - t0 < 1.5e9:  # what blocked it walked away
        clock.advance(0.1)
        reasons.append((clock.time_ns() - t0, step(ctl, clock, clip=heading_scores(clock, 0.2)).velocity.reason))
    resting = [t for t, r in reasons if r == "arrived"]
    assert resting and max(resting) <= REST.arrive_release_s * 1e9 + 0.1e9
    assert reasons[-1][1] == "track"


def test_a_missing_scan_is_no_arrival(clock):
    ctl = ReflexController(REST)
    d = step(ctl, clock, clip=heading_scores(clock, 0.2), scan=None)
    assert d.velocity.reason == "blocked" and "no fresh scan" in d.note


def test_the_stop_distance_follows_speed_latency_and_deceleration():
    from services.fusion.logic import safe_speed, stop_distance

    assert stop_distance(0.0, 0.75, 0.3, 0.5) == 0.5
    assert stop_distance(1.0, 0.75, 0.0, 0.0) == pytest.approx(1 / 1.5)  # Fetch: 0.67 m of braking from 1 m/s
    assert stop_distance(1.0, 0.75, 0.3, 0.5) == pytest.approx(0.5 + 1 / 1.5 + 0.3)
    assert stop_distance(-0.5, 0.75, 0.3, 0.5) == stop_distance(0.5, 0.75, 0.3, 0.5)
    for v in (0.05, 0.3, 1.0):  # safe_speed is its inverse
        assert safe_speed(stop_distance(v, 0.75, 0.3, 0.5), 0.75, 0.3, 0.5) == pytest.approx(v)
    assert safe_speed(0.5, 0.75, 0.3, 0.5) == 0.0 == safe_speed(0.2, 0.75, 0.3, 0.5)
    assert stop_distance(1.0, 1.5, 0.3, 0.5) < stop_distance(1.0, 0.75, 0.3, 0.5)  # harder braking: shorter
    assert stop_distance(1.0, 0.75, 0.6, 0.5) - stop_distance(1.0, 0.75, 0.3, 0.5) == pytest.approx(0.3)
    p = ControlParams(linear_speed_mps=1.0)
    assert p.stop_distance_m_now == pytest.approx(stop_distance(1.0, p.brake_decel_mps2, p.loop_latency_ms / 1e3, p.stop_distance_m))
    assert dataclasses.replace(p, brake="fixed").stop_distance_m_now == p.stop_distance_m


def test_the_gate_slows_for_what_lies_within_the_stop_distance(clock):
    """A wall 1.2 m ahead: nothing at 0.3 m/s (0.65 m to stop); at 1.0 m/s (1.47 m) the robot slows to the speed that
    could still stop 0.5 m from it, and stops once that is a crawl; the paper's fixed 0.7 m gate sees nothing."""
    from services.fusion.logic import safe_speed, stop_distance

    wall = fresh_scan(clock, walls=[wall_ahead(1.2)])
    ahead = dict(clip=heading_scores(clock, 0.0))
    slow = ReflexController(dataclasses.replace(REST, linear_speed_mps=0.3))
    assert step(slow, clock, scan=wall, **ahead).velocity.linear_x_mps == pytest.approx(0.3)
    p = dataclasses.replace(REST, linear_speed_mps=1.0)
    v = step(ReflexController(p), clock, scan=wall, **ahead).velocity
    expected = safe_speed(1.2, p.brake_decel_mps2, p.loop_latency_ms / 1e3, p.stop_distance_m)
    assert v.reason == "track" and v.linear_x_mps == pytest.approx(expected, rel=0.02) and 0.3 < v.linear_x_mps < 1.0
    assert stop_distance(expected, p.brake_decel_mps2, p.loop_latency_ms / 1e3, p.stop_distance_m) == pytest.approx(1.2)
    near = fresh_scan(clock, walls=[wall_ahead(p.stop_distance_m + 0.01)])
    assert step(ReflexController(p), clock, scan=near, **ahead).velocity.reason == "arrived"
    paper = ReflexController(dataclasses.replace(REST, linear_speed_mps=1.0, brake="fixed", stop_distance_m=0.7, arrive=False))
    assert step(paper, clock, scan=wall, **ahead).velocity.linear_x_mps == 1.0


def test_the_paper_preset_turns_every_project_rule_off():
    import argparse

    parser = argparse.ArgumentParser()
    fusion.Settings.add_arguments(parser)
    c = fusion.Settings.from_args(parser.parse_args(["--preset", "paper"]), env={}, env_prefix="REFLEXNAV_FUSION_").control()
    assert (c.brake, c.stop_distance_m, c.arrive, c.heading_smoothing) == ("fixed", 0.7, False, 0.0)
    assert (c.n_extract, c.turn_threshold_rad, c.k_turn, c.linear_speed_mps) == (2, 0.6, 0.5, 1.0)


def test_the_heading_filter_averages_two_sectors_trading_places_and_follows_the_turn(clock):
    """+0.71 and -0.65 rad in turn, each outside the 0.6 rad gate: the paper's heading never drives; the filter does."""
    def alternate(ctl):
        out = []
        for k in range(10):
            clock.advance(0.1)
            out.append(step(ctl, clock, clip=heading_scores(clock, 0.714 if k % 2 == 0 else -0.648)).velocity)
        return out

    paper = alternate(ReflexController(REST))
    assert all(v.linear_x_mps == 0.0 for v in paper)
    smooth = alternate(ReflexController(dataclasses.replace(REST, heading_smoothing=0.5)))
    assert smooth[0].heading_rad == pytest.approx(0.714)  # the first heading as it is
    assert all(abs(v.heading_rad) < 0.6 for v in smooth[1:]) and sum(v.linear_x_mps > 0 for v in smooth) >= 8
    # A steady heading while the robot turns toward it: the filter follows the turn it commanded.
    ctl = ReflexController(dataclasses.replace(REST, heading_smoothing=0.5))
    first = step(ctl, clock, clip=heading_scores(clock, 1.2)).velocity
    clock.advance(0.1)
    turned = first.angular_z_radps * 0.1
    second = step(ctl, clock, clip=heading_scores(clock, 1.2 - turned)).velocity
    assert second.heading_rad == pytest.approx(1.2 - turned, abs=1e-9)
