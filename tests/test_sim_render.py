"""The simulated camera band against the design's conventions and hand-computed projections."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.sim.render import BandRenderer, circular_runs, covering_arc, render_band
from services.sim.scene import SUPPORT_COLOR, parse_scene

W, H = 2000, 500
CAMERA_M = 1.2
RED, BLUE, GREEN = [220, 20, 20], [20, 20, 220], [20, 200, 20]


def scene_with(objects, regions=(), robot=None, half_m=6.0):
    doc = {
        "room": [[-half_m, -half_m], [half_m, -half_m], [half_m, half_m], [-half_m, half_m]],
        "objects": list(objects),
        "regions": list(regions),
        "robot": robot or {"x": 0.0, "y": 0.0, "yaw": 0.0, "camera_height_m": CAMERA_M},
    }
    return parse_scene(json.dumps(doc), "test.json", json_format=True)


def box(label, x, y, size, color, **extra):
    return {"label": label, "center": [x, y], "size": list(size), "color": color, **extra}


def row_of(angle_rad: float) -> float:
    """Continuous row coordinate of a latitude: H/2 − lat·W/(2π) (the horizon is between rows 249 and 250)."""
    return H / 2 - angle_rad * W / (2 * math.pi)


def span_centre(span) -> float:
    return 0.5 * (span[0] + span[1]) - 0.5  # centre of columns [a, b): the mean of a and b − 1


def only(truth, label):
    found = [o for o in truth.objects if label in (o.label, o.scene_label)]
    assert len(found) == 1, truth.labels()
    return found[0]


@pytest.mark.parametrize(
    "x, y, robot_yaw, expected_column",
    [
        (3.0, 0.0, 0.0, 999.5),  # straight ahead: the centre of the band
        (0.0, 3.0, 0.0, 499.5),  # +90°, to the left: a quarter of the way
        (0.0, -3.0, 0.0, 1499.5),  # −90°, to the right
        (0.0, 3.0, math.pi / 2, 999.5),  # the robot turned left: now ahead
        (3.0, 3.0, 0.0, 749.5),  # +45°
    ],
)
def test_an_object_lands_at_the_column_its_bearing_gives(x, y, robot_yaw, expected_column):
    scene = scene_with([box("chair", x, y, (0.2, 0.2, 1.0), RED)])
    rgb, truth = render_band(scene, (0.0, 0.0, robot_yaw))
    chair = only(truth, "chair")
    assert len(chair.spans) == 1
    assert span_centre(chair.spans[0]) == pytest.approx(expected_column, abs=1.0)
    # width: the angle its footprint's corners subtend
    bearings = [math.atan2(y + dy, x + dx) for dx in (-0.1, 0.1) for dy in (-0.1, 0.1)]
    spread = max(bearings) - min(bearings)
    spread = min(spread, 2 * math.pi - spread)
    assert chair.spans[0][1] - chair.spans[0][0] == pytest.approx(spread * W / (2 * math.pi), abs=1.5)
    column = int(round(expected_column))
    pixel = rgb[(chair.rows[0] + chair.rows[1]) // 2, column].astype(int)
    assert pixel[0] > 2 * pixel[1] and pixel[0] > 2 * pixel[2], pixel  # red where the box is


def test_an_object_behind_the_robot_wraps_the_seam():
    scene = scene_with([box("chair", -3.0, 0.0, (0.2, 0.2, 1.0), RED)])
    _, truth = render_band(scene, (0.0, 0.0, 0.0))
    (span,) = only(truth, "chair").spans
    start, stop = span
    assert 0 <= start < W < stop  # one run across the seam, written with stop > W
    assert (start + stop) / 2 - 0.5 == pytest.approx(W - 0.5, abs=1.0)  # centred on the seam (yaw π)
    x0, y0, x1, y1 = only(truth, "chair").box(W)
    assert (x0, x1) == (start, stop) and y0 < y1


def test_rows_follow_the_latitude_convention():
    # a box on the floor whose top is exactly at camera height: its top edge is the horizon
    scene = scene_with([box("chair", 2.1, 0.0, (0.2, 0.4, CAMERA_M), RED)])
    _, truth = render_band(scene, (0.0, 0.0, 0.0))
    chair = only(truth, "chair")
    assert chair.rows[0] == H // 2  # first row below the horizon
    # bottom edge: the floor line at the front face, atan(h/d) below the horizon
    assert chair.rows[1] == math.ceil(row_of(-math.atan2(CAMERA_M, 2.0)) - 0.5)
    assert chair.distance_m == pytest.approx(2.0, rel=1e-5)  # the nearest column ray is 0.5 column off axis


def test_nearer_objects_are_taller_and_match_the_projection():
    near_m, far_m = 1.5, 3.0
    top_m = 2.0  # above the camera: the top edge is the front face's, at t_near
    objects = [
        box("chair", near_m, 0.0, (0.2, 0.3, top_m), RED),
        box("desk", 0.0, far_m, (0.3, 0.2, top_m), BLUE),
    ]
    _, truth = render_band(scene_with(objects), (0.0, 0.0, 0.0))
    near, far = only(truth, "chair"), only(truth, "desk")
    assert near.rows[1] - near.rows[0] > 1.8 * (far.rows[1] - far.rows[0])
    assert len(near.spans) == len(far.spans) == 1
    assert near.spans[0][1] - near.spans[0][0] > far.spans[0][1] - far.spans[0][0]
    for obj, d in ((near, near_m - 0.1), (far, far_m - 0.1)):
        top = math.ceil(row_of(math.atan2(top_m - CAMERA_M, d)) - 0.5)
        bottom = math.ceil(row_of(math.atan2(-CAMERA_M, d)) - 0.5)
        assert obj.rows == (top, bottom)
        assert obj.distance_m == pytest.approx(d, rel=1e-5)


def test_a_box_below_the_camera_shows_its_top_face():
    # a table: the camera looks down on it, so it reaches up to its far edge's angle
    scene = scene_with([box("table", 2.0, 0.0, (1.0, 0.6, 0.75), GREEN)])
    _, truth = render_band(scene, (0.0, 0.0, 0.0))
    table = only(truth, "table")
    # highest: the far edge's corners (2.5, ±0.3); the front edge alone would stop lower
    far_top = row_of(math.atan2(0.75 - CAMERA_M, math.hypot(2.5, 0.3)))
    front_top = row_of(math.atan2(0.75 - CAMERA_M, 1.5))
    assert abs(table.rows[0] - far_top) <= 1.0 and front_top - table.rows[0] > 30


def test_occlusion_hides_what_is_behind():
    objects = [
        box("bookcase", 1.5, 0.0, (0.2, 1.0, 2.0), RED),  # wide and tall, in front
        box("microwave_oven", 3.0, 0.0, (0.2, 0.2, 0.5), BLUE),  # small, behind it
    ]
    rgb, truth = render_band(scene_with(objects), (0.0, 0.0, 0.0))
    assert truth.labels() == ["bookcase"]  # the hidden one is not in the truth
    patch = rgb[330:370, 990:1010].reshape(-1, 3).astype(int)  # where the microwave would be
    assert (patch[:, 0] > patch[:, 2] + 100).all()  # the bookcase's red, no blue
    # without the bookcase the microwave shows there
    rgb2, truth2 = render_band(scene_with(objects[1:]), (0.0, 0.0, 0.0))
    assert truth2.labels() == ["microwave oven"]
    assert (rgb2[330:370, 995:1005, 2].astype(int) > rgb2[330:370, 995:1005, 0].astype(int) + 100).all()


def test_a_short_box_in_front_leaves_the_tall_ones_top_visible():
    objects = [
        box("chair", 1.5, 0.0, (0.2, 1.0, 0.9), RED),
        box("refrigerator", 3.0, 0.0, (0.2, 0.4, 2.0), BLUE),
    ]
    _, truth = render_band(scene_with(objects), (0.0, 0.0, 0.0))
    chair, fridge = only(truth, "chair"), only(truth, "refrigerator")
    # the chair's outline tops out at its top face's far corners (1.6, ±0.5)
    assert abs(chair.rows[0] - row_of(math.atan2(0.9 - CAMERA_M, math.hypot(1.6, 0.5)))) <= 1.0
    # the fridge shows only above the chair's far top edge, which straight ahead is 1.6 m away,
    # not down to its own foot on the floor
    assert fridge.rows[1] == math.ceil(row_of(math.atan2(0.9 - CAMERA_M, 1.6)) - 0.5)
    assert fridge.rows[1] < math.ceil(row_of(math.atan2(-CAMERA_M, 2.9)) - 0.5) - 50
    assert fridge.rows[0] == math.ceil(row_of(math.atan2(2.0 - CAMERA_M, 2.9)) - 0.5)
    # and without the chair it does reach the floor
    _, alone = render_band(scene_with(objects[1:]), (0.0, 0.0, 0.0))
    assert only(alone, "refrigerator").rows[1] == math.ceil(row_of(math.atan2(-CAMERA_M, 2.9)) - 0.5)


def test_an_object_stands_on_its_support_and_a_tv_on_its_table():
    objects = [
        box("microwave_oven", 2.0, 0.0, (0.4, 0.5, 0.3), BLUE, elevation=0.9),
        box("table", 0.0, 2.0, (0.6, 0.5, 0.6), RED),
        box("television_set", 0.0, 2.1, (0.6, 0.1, 0.7), BLUE, elevation=0.6, support=False),
    ]
    rgb, truth = render_band(scene_with(objects), (0.0, 0.0, 0.0))
    assert sorted(truth.labels()) == ["microwave oven", "table", "television set"]  # supports are not objects
    oven = only(truth, "microwave oven")
    # the oven's bottom edge is at its elevation, seen at its front face (1.8 m)
    assert oven.rows[1] == math.ceil(row_of(math.atan2(0.9 - CAMERA_M, 1.8)) - 0.5)
    below = rgb[oven.rows[1] + 5, 999].astype(int)  # the support: neutral, not the oven's blue
    assert np.abs(below - np.array(SUPPORT_COLOR)).max() < 60 and below[2] < 200
    # the TV stands at the back of the table: it covers the table's top behind it
    tv, table = only(truth, "television set"), only(truth, "table")
    tv_bottom = math.ceil(row_of(math.atan2(0.6 - CAMERA_M, 2.05)) - 0.5)
    assert tv.rows[1] == tv_bottom
    column = 499  # straight at the TV (+90°)
    assert rgb[tv_bottom - 2, column, 2] > rgb[tv_bottom - 2, column, 0] + 100  # TV blue above its bottom edge
    assert rgb[tv_bottom + 2, column, 0] > rgb[tv_bottom + 2, column, 2] + 100  # table red below it
    assert table.rows[1] > tv.rows[1]


def test_regions_per_column_and_under_the_robot():
    regions = [{"name": "kitchen", "polygon": [[1.5, -1.0], [4.0, -1.0], [4.0, 1.0], [1.5, 1.0]]}]
    scene = scene_with([], regions=regions)
    rgb, truth = render_band(scene, (0.0, 0.0, 0.0))
    assert truth.robot_region == ""
    assert truth.regions[999] == truth.regions[1000] == "kitchen"  # ahead
    assert truth.regions[499] == truth.regions[1499] == truth.regions[0] == ""  # sides and behind
    kitchen_cols = [u for u, r in enumerate(truth.regions) if r == "kitchen"]
    # the region's corners (1.5, ±1) bound the columns that see it
    half = math.atan2(1.0, 1.5) * W / (2 * math.pi)
    assert min(kitchen_cols) == pytest.approx(999.5 - half, abs=2) and max(kitchen_cols) == pytest.approx(999.5 + half, abs=2)
    floor_row = math.ceil(row_of(-math.atan2(CAMERA_M, 2.5)) - 0.5)  # a floor point 2.5 m ahead
    ahead, side = rgb[floor_row, 1000].astype(int), rgb[floor_row, 1499].astype(int)
    assert np.abs(ahead - side).sum() > 60  # the kitchen floor looks different from the plain floor
    # standing in it
    _, inside = render_band(scene, (2.5, 0.0, math.pi))
    assert inside.robot_region == "kitchen" and inside.regions[0] == "kitchen"


def test_band_shape_type_and_determinism():
    scene = scene_with([box("chair", 2.0, 1.0, (0.4, 0.4, 0.9), RED)])
    a, ta = render_band(scene, (0.3, -0.2, 0.4))
    b, tb = render_band(scene, (0.3, -0.2, 0.4))
    assert a.shape == (H, W, 3) and a.dtype == np.uint8 and a.flags["C_CONTIGUOUS"]
    assert np.array_equal(a, b) and ta == tb and ta.pose == (0.3, -0.2, 0.4)
    small, truth = BandRenderer(scene, 400, 100).render((0.3, -0.2, 0.4))
    assert small.shape == (100, 400, 3) and len(truth.regions) == 400 and truth.labels() == ["chair"]
    with pytest.raises(ValueError):
        BandRenderer(scene, 400, 300)  # taller than the half panorama


def test_a_band_rendered_into_a_frame_buffer_is_the_same_band_and_no_new_array():
    """The simulator renders rgb8 straight into the payload that travels (FrameBuffer), with the same pixels."""
    from common.messages import Frame, FrameBuffer

    scene = scene_with([box("chair", 2.0, 1.0, (0.4, 0.4, 0.9), RED)])
    renderer = BandRenderer(scene, W, H)
    expected, truth = renderer.render((0.3, -0.2, 0.4))
    buffer = FrameBuffer(W, H, "rgb8")
    got, truth_in_place = renderer.render((0.3, -0.2, 0.4), out=buffer.pixels)
    assert got is buffer.pixels and truth_in_place == truth
    frame = Frame.decode(buffer.seal(seq=1, stamp_ns=2, source="sim:test"))
    assert np.array_equal(frame.image(), expected)


def test_circular_runs_and_covering_arc():
    m = np.zeros(10, bool)
    m[[0, 1, 8, 9, 4]] = True
    assert circular_runs(m) == [(4, 5), (8, 12)]
    assert circular_runs(np.ones(4, bool)) == [(0, 4)] and circular_runs(np.zeros(4, bool)) == []
    assert covering_arc([(8, 12)], 10) == (8, 12)
    assert covering_arc([(1, 2), (8, 9)], 10) == (8, 12)  # the short way, across the seam
    assert covering_arc([(1, 2), (4, 5)], 10) == (1, 5)


def test_a_partition_wall_hides_what_stands_behind_it():
    """Walls occlude boxes as boxes do: the room's notch (a partition, as in the advanced scene's kitchen) hides a box."""
    notch = [[-3.0, -3.0], [0.95, -3.0], [0.95, 1.5], [1.05, 1.5], [1.05, -3.0], [3.0, -3.0], [3.0, 3.0], [-3.0, 3.0]]
    doc = {
        "room": notch,
        "objects": [box("refrigerator", 2.0, 0.0, (0.3, 0.3, 1.8), BLUE)],  # 1 m beyond the partition, dead ahead
        "robot": {"x": 0.0, "y": 0.0, "yaw": 0.0, "camera_height_m": CAMERA_M},
    }
    scene = parse_scene(json.dumps(doc), "partition.json", json_format=True)
    rgb, truth = render_band(scene, (0.0, 0.0, 0.0))
    assert truth.labels() == []
    ahead = rgb[200:300, 990:1010].reshape(-1, 3).astype(int)  # where the fridge would show: the partition's wall
    assert (np.abs(ahead - np.array(scene.wall_color)).max(axis=1) < 60).all()
    assert not (ahead[:, 2] > ahead[:, 0] + 100).any()  # none of the fridge's blue
    # from its side of the partition it is in plain view
    _, beside = render_band(scene, (2.0, 1.5, -math.pi / 2))
    assert beside.labels() == ["refrigerator"]
