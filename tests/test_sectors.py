"""Sector geometry and normalisation on synthetic bands."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.sectors import column_yaw, crop_sectors, normalize, sector_columns, sector_vectors, sector_yaws, wrap_angle, yaw_column


def test_sector_yaws_follow_the_design_formula():
    n = 8
    expected = [math.pi - 2 * math.pi * (i + 0.5) / n for i in range(n)]
    assert np.allclose(sector_yaws(n), expected)
    assert sector_yaws(8)[3] == pytest.approx(math.pi / 8)  # just left of forward
    assert sector_yaws(8)[4] == pytest.approx(-math.pi / 8)  # just right of forward
    assert np.allclose(np.linalg.norm(sector_vectors(8), axis=1), 1.0)
    assert sector_yaws(1)[0] == pytest.approx(0.0)  # one sector looks forward


def test_column_yaw_convention_and_inverse():
    w = 2000
    assert column_yaw(999.5, w) == pytest.approx(0.0)  # centre faces forward
    assert column_yaw(499.5, w) == pytest.approx(math.pi / 2)  # left quarter faces left
    assert column_yaw(1499.5, w) == pytest.approx(-math.pi / 2)  # right
    assert abs(column_yaw(-0.5, w)) == pytest.approx(math.pi)  # the edge faces behind
    for yaw in np.linspace(-3.1, 3.1, 13):
        assert column_yaw(yaw_column(yaw, w), w) == pytest.approx(yaw)


def test_crops_hold_exactly_the_expected_columns_with_wraparound():
    w, h, n = 2000, 4, 8
    band = np.broadcast_to(np.arange(w, dtype=np.int32)[None, :, None], (h, w, 1))
    crops = crop_sectors(band, n, overlap=0.25)
    assert len(crops) == n
    # sector 0 spans [0, 250) widened by 62.5 each side: wraps around the left edge
    assert crops[0][0, :, 0].tolist() == list(range(1938, 2000)) + list(range(0, 313))
    assert crops[3][0, :, 0].tolist() == list(range(688, 1063))
    assert crops[7][0, :, 0].tolist() == list(range(1688, 2000)) + list(range(0, 63))
    for c in crops:
        assert c.shape[0] == h and c.flags["C_CONTIGUOUS"]
    # without overlap the sectors tile the band exactly
    tiles = sector_columns(w, n, overlap=0.0)
    assert np.array_equal(np.concatenate(tiles), np.arange(w))
    # each crop's centre column faces its sector's yaw
    for cols, psi in zip(sector_columns(w, n, 0.25), sector_yaws(n)):
        mid = cols[len(cols) // 2]
        assert abs(wrap_angle(column_yaw(mid, w) - psi)) < 2 * math.pi / w * 2


def test_normalize_edge_cases():
    assert np.allclose(normalize([0.2, 0.4, 0.3]), [0.1, 1.0, 0.55])
    assert np.array_equal(normalize([0.3, 0.3, 0.3 + 1e-7]), [1.0, 1.0, 1.0])  # flat → no preference
    assert np.array_equal(normalize([0.7]), [1.0])  # one sector
    with pytest.raises(ValueError, match="non-finite"):
        normalize([0.1, float("nan"), 0.2])
    with pytest.raises(ValueError, match="non-finite"):
        normalize([0.1, float("inf")])
    with pytest.raises(ValueError):
        normalize([])


def test_wrap_angle_range():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


@settings(max_examples=500, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=2, max_size=64),
    st.floats(1e-5, 1.0),
)
def test_normalize_is_exactly_point_one_to_one(values, scale):
    """The lowest sector gets exactly 0.1 and the highest exactly 1.0, whatever the rounding."""
    s = np.asarray(values) * scale
    a = normalize(s)
    if s.max() - s.min() < 1e-6:
        assert np.array_equal(a, np.ones_like(s))
    else:
        assert a[np.argmax(s)] == 1.0 and a[np.argmin(s)] == 0.1
        assert np.all((a >= 0.1) & (a <= 1.0))


# -- the revised floor rule: normalisation over the sectors with evidence --------------------
def test_one_detected_sector_keeps_its_evidence():
    # The old rule gave every empty sector the lowest non-empty s, so s = [0, 0, 0.9, 0, ...] came out all 1.0.
    s = np.array([0.0, 0.0, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0])
    evidence = s > 0
    assert normalize(s, evidence).tolist() == [0.1, 0.1, 1.0, 0.1, 0.1, 0.1, 0.1, 0.1]


def test_all_empty_is_no_preference_and_all_equal_is_all_one():
    assert normalize(np.zeros(8), np.zeros(8, dtype=bool)).tolist() == [1.0] * 8
    s = np.array([0.4, 0.0, 0.4, 0.4])
    assert normalize(s, np.array([True, False, True, True])).tolist() == [1.0, 0.1, 1.0, 1.0]
    assert normalize(np.full(4, 0.4), np.ones(4, dtype=bool)).tolist() == [1.0] * 4


def test_the_floor_rule_through_normalisation():
    s = np.array([0.5, -7.0, 0.2, np.nan, 0.9, 3.0, 0.0, 0.3])  # values without evidence are ignored, NaN too
    evidence = np.array([True, False, True, False, True, False, False, True])
    a = normalize(s, evidence)
    assert a[~evidence].tolist() == [0.1] * 4
    assert a[evidence] == pytest.approx([0.1 + 0.9 * 0.3 / 0.7, 0.1, 1.0, 0.1 + 0.9 * 0.1 / 0.7])
    assert a[2] == 0.1 and a[4] == 1.0  # exactly, like the plain rule
    with pytest.raises(ValueError, match="non-finite"):
        normalize(np.array([np.nan, 0.5]), np.array([True, True]))
    with pytest.raises(ValueError, match="mask"):
        normalize(np.zeros(4), np.zeros(3, dtype=bool))
    assert normalize(s[evidence]).tolist() == a[evidence].tolist()  # all evidence = the paper's plain rule
