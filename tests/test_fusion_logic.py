"""The reflex method's math against hand-worked examples, properties, and the obstacle gate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.messages import Scan
from common.sectors import sector_yaws
from services.fusion.logic import corridor, diff_drive, fuse, omni_drive, scan_covers, top_heading

Y8 = sector_yaws(8)


def test_fuse_modes():
    a_c, a_d = np.array([0.1, 1.0, 0.5]), np.array([1.0, 0.1, 0.5])
    assert np.allclose(fuse(a_c, a_d, "all"), [0.1, 0.1, 0.25])
    assert np.allclose(fuse(a_c, None, "clip"), a_c)
    assert np.allclose(fuse(None, a_d, "detic"), a_d)
    with pytest.raises(ValueError):
        fuse(a_c, None, "all")
    with pytest.raises(ValueError, match="differ"):
        fuse(a_c, a_d[:2], "all")


def test_two_best_sectors_either_side_of_forward():
    # e peaks at sector 3 (22.5° left) then sector 4 (22.5° right): weights 2 and 1.
    e = np.array([0.1, 0.1, 0.2, 1.0, 0.5, 0.1, 0.1, 0.1])
    h = top_heading(e, Y8, 2)
    assert h.sectors == (3, 4)
    b = (2 * np.array([math.cos(math.pi / 8), math.sin(math.pi / 8)]) + np.array([math.cos(-math.pi / 8), math.sin(-math.pi / 8)])) / 3
    assert h.b == pytest.approx(tuple(b))
    assert h.theta_rad == pytest.approx(math.atan(math.tan(math.pi / 8) / 3))  # = 0.137204
    v, w = diff_drive(h.theta_rad, 0.3, 0.6, 0.5)
    assert (v, w) == pytest.approx((0.3, 0.068602), abs=1e-6)


def test_ties_above_the_minimum_go_to_the_lower_index():
    e = np.array([0.1, 0.5, 0.9, 0.9, 0.1, 0.9, 0.1, 0.1])
    assert top_heading(e, Y8, 2).sectors == (2, 3)
    assert top_heading(np.array([0.5, 0.9, 0.9, 0.2]), sector_yaws(4), 1).sectors == (1,)
    assert top_heading(np.array([0.5, 0.9, 0.9, 0.2]), sector_yaws(4), 3).sectors == (1, 2, 0)


def test_sectors_at_the_minimum_are_not_extracted():
    # The revised rule's own example (Detic only, one object in sector 3): the old lower-index tie took
    # sector 0 (behind-left) second and turned the heading to 51°; now the heading is sector 3's, 22.5°.
    e = np.array([0.1, 0.1, 0.1, 1.0, 0.1, 0.1, 0.1, 0.1])
    h = top_heading(e, Y8, 2)
    assert h.sectors == (3,)
    assert h.theta_rad == pytest.approx(math.pi / 8)  # ψ_3 = π − 2π·3.5/8 = 22.5°
    v, w = diff_drive(h.theta_rad, 0.3, 0.6, 0.5)
    assert v == 0.3 and w == pytest.approx(0.5 * math.pi / 8)  # drives at it
    # Within 1e-9 of the minimum counts as the minimum.
    assert top_heading(e + np.array([0, 1e-12, 0, 0, 0, 0, 0, 0]), Y8, 2).sectors == (3,)
    assert top_heading(e + np.array([0, 1e-6, 0, 0, 0, 0, 0, 0]), Y8, 2).sectors == (3, 1)


def test_every_sector_tied_is_no_preferred_direction():
    for e in (np.ones(8), np.full(8, 0.1), np.full(4, 0.37)):
        h = top_heading(e, sector_yaws(e.size), 2)
        assert h.sectors == () and not h.defined


def test_n_extract_one_and_three():
    e = np.array([0.1, 0.3, 0.9, 0.1, 0.1, 0.1, 0.6, 0.1])
    assert top_heading(e, Y8, 1).theta_rad == pytest.approx(Y8[2])
    h = top_heading(e, Y8, 3)
    assert h.sectors == (2, 6, 1)
    vec = lambda y: np.array([math.cos(y), math.sin(y)])
    b = (3 * vec(Y8[2]) + 2 * vec(Y8[6]) + 1 * vec(Y8[1])) / 6
    assert h.theta_rad == pytest.approx(math.atan2(b[1], b[0]))
    # More sectors asked than stand above the minimum: those that do, weights still n_extract + 1 − j.
    h = top_heading(np.array([1.0, 0.5, 0.1]), sector_yaws(3), 5)
    assert h.sectors == (0, 1)
    b = (5 * vec(sector_yaws(3)[0]) + 4 * vec(sector_yaws(3)[1])) / 9
    assert h.b == pytest.approx(tuple(b))


def test_opposite_directions_the_heavier_wins():
    y3 = np.array([math.pi / 2, -math.pi / 2, 0.0])  # left, right, and a no-evidence sector
    h = top_heading(np.array([1.0, 0.5, 0.1]), y3, 2)
    assert h.b == pytest.approx((0.0, 1 / 3), abs=1e-12)
    assert h.theta_rad == pytest.approx(math.pi / 2)


def test_theta_is_plus_pi_never_minus_pi():
    assert top_heading(np.array([1.0, 0.0]), np.array([math.pi, 0.0]), 1).theta_rad == pytest.approx(math.pi)
    h = top_heading(np.array([1.0, 0.1]), np.array([-math.pi, 0.0]), 1)
    assert h.theta_rad == pytest.approx(math.pi) and h.theta_rad > 0
    # straight behind, with b_y = -0.0 from rounding: still +π
    h = top_heading(np.array([1.0, 1.0, 0.1]), np.array([math.pi, -math.pi, 0.0]), 2)
    assert h.theta_rad == pytest.approx(math.pi)


def test_cancelling_vectors_have_no_direction():
    # weights 2 and 1 never cancel for two sectors, but three can: 3·b0 + 2·b1 + 1·b2 = 0
    yaws = np.array([0.0, math.pi, math.pi, 0.5])
    h = top_heading(np.array([1.0, 0.9, 0.8, 0.1]), yaws, 3)
    assert h.sectors == (0, 1, 2) and not h.defined


def test_omni_mapping():
    assert omni_drive(0.0, 0.3) == pytest.approx((0.3, 0.0))
    assert omni_drive(math.pi / 2, 0.3) == pytest.approx((0.0, 0.3), abs=1e-12)
    assert omni_drive(-math.pi / 2, 0.3) == pytest.approx((0.0, -0.3), abs=1e-12)
    assert omni_drive(math.pi, 0.3) == pytest.approx((-0.3, 0.0), abs=1e-12)


@settings(max_examples=300, deadline=None)
@given(
    n=st.integers(1, 32),
    n_extract=st.integers(1, 40),
    seed=st.integers(0, 2**32 - 1),
    speed=st.floats(0.0, 2.0),
    k=st.floats(0.0, 3.0),
    threshold=st.floats(0.0, 3.2),
)
def test_properties_theta_range_omega_bound_speed_limit(n, n_extract, seed, speed, k, threshold):
    rng = np.random.default_rng(seed)
    e = rng.choice([0.1, 0.5, 1.0], size=n) if seed % 2 else rng.uniform(0.01, 1.0, size=n)
    h = top_heading(e, sector_yaws(n), n_extract)
    assert -math.pi < h.theta_rad <= math.pi
    v, w = diff_drive(h.theta_rad, speed, threshold, k)
    assert abs(w) <= k * math.pi + 1e-12
    assert 0.0 <= v <= speed
    vx, vy = omni_drive(h.theta_rad, speed)
    assert math.hypot(vx, vy) <= speed + 1e-12


# -- obstacle gate --------------------------------------------------------------------------
FETCH_MIN, FETCH_MAX = -1.91986, 1.91986
N_RAYS = 662
INC = (FETCH_MAX - FETCH_MIN) / (N_RAYS - 1)
LASER_X = 0.235


def fetch_scan(points: list[tuple[float, float]] = (), walls: list = ()) -> Scan:
    """A Fetch-like scan (±110°, laser 0.235 m ahead of the base centre) seeing ``points`` in the base frame."""
    angles = FETCH_MIN + INC * np.arange(N_RAYS)
    ranges = np.full(N_RAYS, np.inf)
    for x, y in points:
        a = math.atan2(y, x - LASER_X)
        i = int(round((a - FETCH_MIN) / INC))
        if 0 <= i < N_RAYS:
            ranges[i] = min(ranges[i], math.hypot(x - LASER_X, y))
    for wall in walls:  # wall(angle) -> range or inf
        ranges = np.minimum(ranges, wall(angles))
    return Scan(1, FETCH_MIN, INC, 0.05, 25.0, ranges, sensor_x_m=LASER_X)


def wall_ahead(x_m: float):
    return lambda a: np.where(np.cos(a) > 0.05, (x_m - LASER_X) / np.maximum(np.cos(a), 1e-9), np.inf)


def wall_left(y_m: float):
    return lambda a: np.where(np.sin(a) > 0.05, y_m / np.maximum(np.sin(a), 1e-9), np.inf)


HALF = 0.35  # Fetch 0.3 m + 0.05 m margin


def test_wall_ahead_blocks():
    gate = corridor(fetch_scan(walls=[wall_ahead(0.6)]), 0.0, HALF, 0.7)
    assert not gate.clear and gate.nearest_m == pytest.approx(0.6, abs=0.01)
    assert corridor(fetch_scan(walls=[wall_ahead(1.5)]), 0.0, HALF, 0.7).clear


def test_wall_to_the_side_does_not_block_forward_but_blocks_sideways():
    scan = fetch_scan(walls=[wall_left(0.5)])
    assert corridor(scan, 0.0, HALF, 0.7).clear
    assert not corridor(scan, math.pi / 2, HALF, 0.7).clear  # an omni base moving left would hit it


def test_narrow_gap():
    posts_tight = fetch_scan(points=[(0.5, 0.3), (0.5, -0.3)])
    assert not corridor(posts_tight, 0.0, HALF, 0.7).clear  # 0.6 m gap, robot needs 0.7 m
    posts_wide = fetch_scan(points=[(0.5, 0.45), (0.5, -0.45)])
    assert corridor(posts_wide, 0.0, HALF, 0.7).clear
    far_tight = fetch_scan(points=[(1.5, 0.3), (1.5, -0.3)])
    assert corridor(far_tight, 0.0, HALF, 0.7).clear  # beyond the stop distance: keep going for now


def test_no_scan_or_blind_direction_is_never_clear():
    assert not corridor(None, 0.0, HALF, 0.7).clear
    scan = fetch_scan()
    assert corridor(scan, 0.0, HALF, 0.7).clear
    assert not scan_covers(scan, math.pi)  # the Fetch laser does not see behind
    assert "field of view" in corridor(scan, math.pi, HALF, 0.7).why


def test_invalid_readings_are_ignored():
    ranges = np.full(N_RAYS, 0.01)  # below range_min: invalid, not an obstacle
    scan = Scan(1, FETCH_MIN, INC, 0.05, 25.0, ranges, sensor_x_m=LASER_X)
    assert corridor(scan, 0.0, HALF, 0.7).clear


def test_stop_distance_is_strict_at_its_boundary():
    # One return straight ahead at exactly 0.8 m from the base origin (0.565 m from the laser).
    scan = Scan(1, 0.0, 0.0, 0.05, 25.0, (0.8 - LASER_X,), sensor_x_m=LASER_X)
    assert corridor(scan, 0.0, HALF, 0.8).clear  # nearer than stop_distance_m blocks; at it does not
    assert not corridor(scan, 0.0, HALF, 0.8 + 1e-9).clear
    # and the corridor's edge: a return at exactly the half-width is inside
    edge = fetch_scan(points=[(0.5, HALF)])
    assert not corridor(edge, 0.0, HALF + 1e-6, 0.7).clear
    assert corridor(edge, 0.0, HALF - 1e-3, 0.7).clear


def test_the_turn_threshold_bounds_the_heading_on_both_sides():
    """|θ| < threshold: a target far to the right is as far off as one far to the left."""
    assert diff_drive(-0.61, 0.3, 0.6, 0.5) == pytest.approx((0.0, -0.305))
    assert diff_drive(0.61, 0.3, 0.6, 0.5) == pytest.approx((0.0, 0.305))
    assert diff_drive(-0.59, 0.3, 0.6, 0.5) == pytest.approx((0.3, -0.295))
    assert diff_drive(-math.pi, 0.3, 0.6, 0.5)[0] == 0.0  # straight behind


def test_what_lies_behind_the_travel_direction_does_not_block():
    """The corridor runs ahead of the robot only: an omni base moving left is not stopped by a post on its right."""
    scan = fetch_scan(points=[(0.1, -0.5)])  # 0.5 m to the right, 0.1 m ahead of the base centre
    assert corridor(scan, 0.0, HALF, 0.7).clear
    assert corridor(scan, math.pi / 2, HALF, 0.7).clear  # moving left: it is 0.5 m behind the travel direction
    gate = corridor(scan, -math.pi / 2, HALF, 0.7)  # moving right: it is 0.5 m ahead
    assert not gate.clear and gate.nearest_m == pytest.approx(0.5, abs=0.01)
