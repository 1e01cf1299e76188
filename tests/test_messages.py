"""Message contracts: round trips, validation, and fuzzing every decoder."""

from __future__ import annotations

import dataclasses
import math
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.messages import (
    FRAME_MAGIC,
    MESSAGE_FOR_KEY,
    Detections,
    EStop,
    Frame,
    Instruction,
    MessageError,
    Odom,
    Scan,
    Scores,
    SimTruth,
    Velocity,
)

IMG = (np.arange(4 * 6 * 3) % 256).astype(np.uint8).reshape(4, 6, 3)

VALID = {
    "frame": Frame.from_image(IMG, seq=3, stamp_ns=10, source="test"),
    "instruction": Instruction(id=1, text="Go to the kitchen", stamp_ns=5, mode="clip"),
    "scores": Scores(
        model="ViT-B-32",
        frame_seq=3,
        frame_stamp_ns=10,
        stamp_ns=11,
        instruction_id=1,
        sector_yaw_rad=(2.0, 1.0, -1.0),
        similarity=(0.2, 0.3, 0.25),
        normalized=(0.1, 1.0, 0.55),
        compute_ms=4.5,
    ),
    "detections": Detections(frame_seq=3, stamp_ns=12, labels=("table",), boxes_xyxy=((1, 2, 30, 40),), scores=(0.9,)),
    "velocity": Velocity(stamp_ns=1, linear_x_mps=0.3, linear_y_mps=0.0, angular_z_radps=-0.2, heading_rad=-0.4, reason="track"),
    "scan": Scan(
        stamp_ns=1, angle_min_rad=-1.9, angle_increment_rad=0.01, range_min_m=0.05, range_max_m=25.0,
        ranges_m=(1.0, math.inf, 2.5),
    ),
    "odom": Odom(stamp_ns=1, x_m=1.0, y_m=-2.0, yaw_rad=0.5),
    "estop": EStop(stamp_ns=1, engaged=True, reason="operator"),
}
TYPES = sorted({type(m) for m in VALID.values()}, key=lambda t: t.__name__)


def pack(cls, d: dict) -> bytes:
    """A payload of ``cls`` from a field map: a msgpack map, or for a Frame its header and pixels side by side."""
    if cls is not Frame:
        return msgpack.packb(d, use_bin_type=True)
    d = dict(d)
    data = d.pop("data", b"")
    data = bytes(data) if isinstance(data, (bytes, bytearray, memoryview)) else b""
    d.setdefault("size", len(data))
    header = msgpack.packb(d, use_bin_type=True)
    return FRAME_MAGIC + struct.pack("<II", len(header), 12 + len(header)) + header + data


def header_of(payload: bytes) -> dict:
    if payload.startswith(FRAME_MAGIC):
        (n,) = struct.unpack_from("<I", payload, 4)
        return msgpack.unpackb(payload[12 : 12 + n])
    return msgpack.unpackb(payload)


@pytest.mark.parametrize("name", sorted(VALID))
def test_roundtrip(name):
    msg = VALID[name]
    back = type(msg).decode(msg.encode())
    assert back == msg
    assert header_of(msg.encode())["v"] == (2 if name == "frame" else 1)


def test_every_key_has_a_message_type():
    from common import keys

    assert set(keys.ALL_KEYS) <= set(MESSAGE_FOR_KEY)


def test_frame_image_roundtrip_rgb8_and_jpeg():
    img = np.random.default_rng(0).integers(0, 255, (50, 80, 3), dtype=np.uint8)
    raw = Frame.decode(Frame.from_image(img, seq=1, stamp_ns=1).encode())
    assert np.array_equal(raw.image(), img)
    smooth = np.repeat(np.linspace(0, 255, 80, dtype=np.uint8)[None, :, None], 50, 0).repeat(3, 2)
    jpg = Frame.decode(Frame.from_image(smooth, seq=1, stamp_ns=1, encoding="jpeg", jpeg_quality=95).encode())
    assert jpg.encoding == "jpeg" and jpg.image().shape == (50, 80, 3)
    assert np.abs(jpg.image().astype(int) - smooth).mean() < 3


def payload(msg, **changes):
    d = msg.to_dict()
    d.update(changes)
    return pack(type(msg), d)


@pytest.mark.parametrize(
    "cls,data,why",
    [
        (Frame, payload(VALID["frame"], width=100_000, height=100_000), "width"),
        (Frame, payload(VALID["frame"], width=10_000, height=10_000, data=b"\0" * 12), "pixels"),
        (Frame, payload(VALID["frame"], data=b"\0" * 5), "needs"),
        (Frame, payload(VALID["frame"], encoding="jpeg"), "JPEG"),
        (Frame, payload(VALID["frame"], encoding="png"), "encoding"),
        (Velocity, payload(VALID["velocity"], linear_x_mps=float("nan")), "finite"),
        (Velocity, payload(VALID["velocity"], angular_z_radps=float("inf")), "finite"),
        (Velocity, payload(VALID["velocity"], linear_x_mps="fast"), "number"),
        (Velocity, payload(VALID["velocity"], reason="because"), "reason"),
        (Velocity, payload(VALID["velocity"], v=2), "version"),
        (Instruction, payload(VALID["instruction"], id=-1), "id"),
        (Instruction, payload(VALID["instruction"], text=None), "string"),
        (Instruction, payload(VALID["instruction"], mode="fast"), "mode"),
        (Scores, payload(VALID["scores"], similarity=[0.1, 0.2]), "similarity"),
        (Scores, payload(VALID["scores"], normalized=[0.1, float("nan"), 0.3]), r"normalized\[1\]: not finite"),
        (Scores, payload(VALID["scores"], similarity=[0.1, 0.2, float("inf")]), r"similarity\[2\]: not finite"),
        (Scores, payload(VALID["scores"], similarity=[0.1, True, 0.3]), r"similarity\[1\]: expected a number"),
        (Scores, payload(VALID["scores"], normalized=[0.1, 1.5, 0.3]), r"normalized\[1\]: 1.5 outside"),
        (Scores, payload(VALID["scores"], sentences=["a", "b" * 100_000, "c"]), r"sentences\[1\]"),
        (Scores, payload(VALID["scores"], sentences=["a", 7, "c"]), r"sentences\[1\]: expected a string"),
        (Scores, payload(VALID["scores"], sector_yaw_rad=[]), "sector"),
        (Detections, payload(VALID["detections"], boxes_xyxy=[[5, 5, 1, 1]]), "order"),
        (Detections, payload(VALID["detections"], scores=[]), "lengths"),
        (Scan, payload(VALID["scan"], ranges_m=[1.0, float("nan")]), "ranges_m"),
        (Scan, payload(VALID["scan"], ranges_m=[-1.0]), "ranges_m"),
        (Scan, payload(VALID["scan"], angle_increment_rad=0.0), "increment"),
        (EStop, payload(VALID["estop"], engaged=1), "boolean"),
        (Odom, msgpack.packb({"v": 1, "stamp_ns": 1, "x_m": 0.0}), "missing"),
        (Odom, msgpack.packb([1, 2, 3]), "map"),
        (Odom, b"\xc1", "msgpack"),
    ],
)
def test_invalid_payloads_name_the_problem(cls, data, why):
    with pytest.raises(MessageError, match=why):
        cls.decode(data)


def test_extra_fields_are_ignored_for_forward_compatibility():
    assert Odom.decode(payload(VALID["odom"], new_field=[1, 2])) == VALID["odom"]


def test_construction_validates_too():
    with pytest.raises(MessageError):
        Velocity(stamp_ns=1, linear_x_mps=math.nan, linear_y_mps=0.0, angular_z_radps=0.0)
    with pytest.raises(MessageError):
        Scores(
            model="m", frame_seq=0, frame_stamp_ns=0, stamp_ns=0, instruction_id=0,
            sector_yaw_rad=np.array([0.0, 1.0]), similarity=np.array([0.0, np.nan]), normalized=np.array([0.1, 1.0]),
        )


# -- fuzzing ----------------------------------------------------------------------------
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20) | st.binary(max_size=40),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=12), children, max_size=5),
    max_leaves=20,
)


def mutated(msg, data, values) -> bytes:
    """``msg``'s payload with one to three of its fields (or ``v``) removed or set to a drawn value.

    Two names no message has are among the fields, so some payloads carry unknown fields (which both
    decode paths skip).
    """
    d = msg.to_dict()
    fields = [f.name for f in dataclasses.fields(msg)] + ["v", "unknown", "x"]
    for _ in range(data.draw(st.integers(1, 3))):
        field = data.draw(st.sampled_from(fields))
        if data.draw(st.booleans()):
            d.pop(field, None)
        else:
            d[field] = data.draw(values)
    return pack(type(msg), d)


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
@FUZZ
@given(data=st.binary(max_size=300))
def test_fuzz_random_bytes_only_raise_message_error(cls, data):
    try:
        cls.decode(data)
    except MessageError:
        pass


@pytest.mark.parametrize("name", sorted(VALID))
@FUZZ
@given(data=st.data())
def test_fuzz_mutated_fields_decode_valid_or_raise_message_error(name, data):
    msg = VALID[name]
    raw = mutated(msg, data, msgpack_values)
    try:
        out = type(msg).decode(raw)
    except MessageError:
        return
    # Whatever decodes is a valid message: it re-encodes and decodes to itself.
    assert type(msg).decode(out.encode()) == out
    for name_, value in ((f.name, getattr(out, f.name)) for f in dataclasses.fields(out)):
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if isinstance(v, float):
                assert not math.isnan(v)
                # Only Scan.ranges_m may hold an infinity, and only +inf (no return).
                assert math.isfinite(v) or (name_ == "ranges_m" and v == math.inf), (name_, v)


@pytest.mark.parametrize("as_array", [False, True], ids=["list", "numpy"])
def test_minus_infinity_is_refused_where_plus_infinity_is_allowed(as_array):
    ranges = [1.0, -math.inf, 2.0]
    ranges = np.asarray(ranges) if as_array else ranges
    with pytest.raises(MessageError, match=r"ranges_m\[1\]"):
        Scan(1, -1.0, 0.5, 0.05, 25.0, ranges)
    with pytest.raises(MessageError, match="ranges_m"):
        Scan.decode(payload(VALID["scan"], ranges_m=[1.0, -math.inf]))
    ok = Scan(1, -1.0, 0.5, 0.05, 25.0, np.asarray([1.0, math.inf]) if as_array else [1.0, math.inf])
    assert ok.ranges_m == (1.0, math.inf)


# -- the msgspec path agrees with the checks ------------------------------------------------------------
def _outcome(decode, raw):
    try:
        return decode(raw)
    except MessageError as exc:
        return ("refused", str(exc))


@pytest.mark.parametrize("name", sorted(set(VALID) - {"frame"}))
@FUZZ
@given(data=st.data())
def test_fuzz_msgspec_path_accepts_exactly_what_the_checks_accept(name, data):
    """Mutated fields through ``decode`` (msgspec first) and ``decode_checked`` (the checks alone): same answer."""
    msg = VALID[name]
    raw = mutated(msg, data, msgpack_values | st.floats(-1e13, 1e13) | st.integers(-5, 2**63 + 5))
    fast, checked = _outcome(type(msg).decode, raw), _outcome(type(msg).decode_checked, raw)
    assert fast == checked
    if not isinstance(fast, tuple):
        assert [type(getattr(fast, f.name)) for f in dataclasses.fields(fast)] == [
            type(getattr(checked, f.name)) for f in dataclasses.fields(checked)
        ]


@pytest.mark.parametrize(
    "raw",
    [
        b"\x82\xa1v\x01\xa1z" + b"\x91" * 100_000 + b"\x01",  # nested past any recursion limit, in an unknown field
        b"\x82\xa1v\x01\xa8x_m" + b"\x91" * 100_000 + b"\x01",  # and in a known one
        b"\xde\x00\x41" + b"".join(msgpack.packb(f"k{i}") + b"\x00" for i in range(65)),  # 65 entries: over the map limit
    ],
    ids=["deep-unknown", "deep-known", "map-65"],
)
def test_hostile_payloads_are_refused_by_both_paths(raw):
    with pytest.raises(MessageError):
        Odom.decode(raw)
    with pytest.raises(MessageError):
        Odom.decode_checked(raw)


def test_a_valid_message_decodes_through_msgspec_without_the_checks(monkeypatch):
    """The fast path is taken: a valid Scores decodes with every Python check made to fail."""
    payload = VALID["scores"].encode()
    monkeypatch.setattr(Scores, "decode_checked", classmethod(lambda cls, p: pytest.fail("took the checks' path")))
    assert Scores.decode(payload) == VALID["scores"]


@pytest.mark.parametrize("bad", [float("nan"), -math.inf, 2e5, -0.5], ids=["nan", "-inf", "over", "negative"])
def test_scan_ranges_take_plus_infinity_and_nothing_else_out_of_range_on_either_path(bad):
    ok = payload(VALID["scan"], ranges_m=[1.0, math.inf, 1e5])
    assert Scan.decode(ok).ranges_m == Scan.decode_checked(ok).ranges_m == (1.0, math.inf, 1e5)
    raw = payload(VALID["scan"], ranges_m=[1.0, math.inf, bad])
    for decode in (Scan.decode, Scan.decode_checked):
        with pytest.raises(MessageError, match=r"Scan\.ranges_m\[2\]"):
            decode(raw)


# -- the rules at their boundaries, on both paths ------------------------------------------------------
PI = math.pi
SCAN = VALID["scan"]
TRUTH = SimTruth(
    frame_seq=1, frame_stamp_ns=1, time_s=1.0, x_m=0.0, y_m=0.0, yaw_rad=0.0, linear_mps=0.0, angular_radps=0.0,
    path_m=0.0, collided=False, width=2000, height=500, labels=("table",), object_ids=(0,), scene_labels=("table",),
    boxes_xyxy=((1.0, 2.0, 30.0, 40.0),), pixels=(100.0,), distances_m=(1.5,),
)
#: Every bounded float field, with its documented bounds written out (not read from the code under test):
#: (message, field, lo, hi, other fields set so that only this one's bound decides).
FLOAT_BOUNDS = [
    ("scores", "sector_yaw_rad", -PI - 1e-6, PI + 1e-6, {}),
    ("scores", "similarity", -1.0 - 1e-3, 1.0 + 1e-3, {}),
    ("scores", "normalized", 0.0, 1.0 + 1e-6, {}),
    ("scores", "compute_ms", 0.0, 1e7, {}),
    ("detections", "scores", 0.0, 1.0, {}),
    ("velocity", "linear_x_mps", -20.0, 20.0, {}),
    ("velocity", "linear_y_mps", -20.0, 20.0, {}),
    ("velocity", "angular_z_radps", -50.0, 50.0, {}),
    ("velocity", "heading_rad", -PI - 1e-6, PI + 1e-6, {}),
    ("scan", "angle_min_rad", -2 * PI, 2 * PI, {}),
    ("scan", "angle_increment_rad", -PI, PI, {}),
    ("scan", "range_min_m", 0.0, 1e4, {"range_max_m": 1e4}),
    ("scan", "range_max_m", 0.0, 1e4, {"range_min_m": 0.0}),
    ("scan", "ranges_m", 0.0, 1e5, {}),
    ("scan", "sensor_x_m", -100.0, 100.0, {}),
    ("scan", "sensor_y_m", -100.0, 100.0, {}),
    ("scan", "sensor_yaw_rad", -2 * PI, 2 * PI, {}),
    ("odom", "x_m", -1e12, 1e12, {}),
    ("odom", "y_m", -1e12, 1e12, {}),
    ("odom", "yaw_rad", -2 * PI, 2 * PI, {}),
    ("odom", "linear_mps", -100.0, 100.0, {}),
    ("odom", "angular_radps", -100.0, 100.0, {}),
    ("truth", "time_s", 0.0, 1e9, {}),
    ("truth", "x_m", -1e12, 1e12, {}),
    ("truth", "y_m", -1e12, 1e12, {}),
    ("truth", "yaw_rad", -2 * PI, 2 * PI, {}),
    ("truth", "linear_mps", -100.0, 100.0, {}),
    ("truth", "angular_radps", -100.0, 100.0, {}),
    ("truth", "path_m", 0.0, 1e9, {}),
    ("truth", "pixels", 0.0, 40_000_000.0, {}),
    ("truth", "distances_m", 0.0, 1e6, {}),
]


def _with(msg, field: str, value: float, others: dict) -> bytes:
    old = getattr(msg, field)
    # a sequence keeps its length (the messages relate lengths); the bound goes in its last item
    new = old[:-1] + (value,) if isinstance(old, tuple) else value
    return payload(msg, **others, **{field: new})


@pytest.mark.parametrize("name,field,lo,hi,others", FLOAT_BOUNDS, ids=[f"{m}.{f}" for m, f, *_ in FLOAT_BOUNDS])
def test_float_bounds_hold_exactly_on_both_paths(monkeypatch, name, field, lo, hi, others):
    """The bound itself is taken and the next float past it refused, by msgspec (``decode``) and by the checks.

    The fuzz comparing the two paths almost never draws a value in a gap a loosened bound opens.
    """
    msg = {"truth": TRUTH}.get(name) or VALID[name]
    cls = type(msg)
    def last(m):
        got = getattr(m, field)
        return got[-1] if isinstance(got, tuple) else got

    for value in (lo, hi):
        raw = _with(msg, field, value, others)
        assert last(cls.decode_checked(raw)) == value
        with monkeypatch.context() as m:  # the boundary is msgspec's to take, not a fall-back to the checks
            m.setattr(cls, "decode_checked", classmethod(lambda c, p: pytest.fail(f"msgspec refused {field}={value!r}")))
            assert last(cls.decode(raw)) == value
    for value in (math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf), lo - 1.0, hi * 2 + 1.0):
        raw = _with(msg, field, value, others)
        for decode in (cls.decode, cls.decode_checked):
            with pytest.raises(MessageError, match=field):
                decode(raw)


def test_scores_need_as_many_normalized_values_as_sectors():
    good = VALID["scores"]
    for short in ((0.1, 1.0), (0.1, 1.0, 0.5, 0.5)):
        with pytest.raises(MessageError, match="normalized: .* values for 3 sectors"):
            dataclasses.replace(good, normalized=short)
        raw = payload(good, normalized=list(short))
        for decode in (Scores.decode, Scores.decode_checked):
            with pytest.raises(MessageError, match="normalized"):
                decode(raw)


def test_a_scan_spans_at_most_one_turn():
    def scan(rays: int, increment: float) -> bytes:
        return payload(SCAN, angle_min_rad=-PI, angle_increment_rad=increment, ranges_m=[1.0] * rays)

    full = scan(361, 2 * PI / 360)  # 2π exactly (a 360° lidar closing the circle)
    assert Scan.decode(full) == Scan.decode_checked(full)
    for rays, increment in ((361, (2 * PI + 2e-3) / 360), (541, 2 * PI / 360), (721, 2 * PI / 360)):
        raw = scan(rays, increment)  # just over a turn, 1.5 turns, 2 turns
        for decode in (Scan.decode, Scan.decode_checked):
            with pytest.raises(MessageError, match="more than a turn"):
                decode(raw)
        with pytest.raises(MessageError, match="more than a turn"):
            Scan(1, -PI, increment, 0.05, 25.0, (1.0,) * rays)


def _frame_parts(frame: Frame) -> tuple[dict, bytes]:
    good = bytes(frame.encode())
    (header_len,) = struct.unpack_from("<I", good, 4)
    return msgpack.unpackb(good[12 : 12 + header_len]), good[12 + header_len :]


def _frame_payload(header: dict, pixels: bytes, offset_change: int = 0) -> bytes:
    h = msgpack.packb(header, use_bin_type=True)
    return FRAME_MAGIC + struct.pack("<II", len(h), 12 + len(h) + offset_change) + h + pixels


def test_a_frame_header_must_state_exactly_the_pixel_bytes_it_carries():
    header, pixels = _frame_parts(VALID["frame"])
    assert Frame.decode(_frame_payload(header, pixels)) == VALID["frame"]
    for size in (len(pixels) - 1, len(pixels) + 1, 0):
        with pytest.raises(MessageError, match="header says"):
            Frame.decode(_frame_payload({**header, "size": size}, pixels))
    jpeg = Frame.from_image(IMG, seq=1, stamp_ns=1, encoding="jpeg")  # no pixel count to catch it otherwise
    header, pixels = _frame_parts(jpeg)
    with pytest.raises(MessageError, match="header says"):
        Frame.decode(_frame_payload({**header, "size": len(pixels) - 10}, pixels))


def test_a_frames_pixels_never_start_inside_its_header():
    header, pixels = _frame_parts(VALID["frame"])
    for back in (3, 30, 60, 75):  # pixels starting that many bytes early: in the header, then in the prefix
        # a header that claims exactly the bytes from that offset on, as a raw frame of that size (one row)
        claims = {**header, "size": len(pixels) + back, "width": (len(pixels) + back) // 3, "height": 1}
        header_len = len(msgpack.packb(claims, use_bin_type=True))
        assert back <= header_len + 12 and (back > header_len) == (back == 75)
        with pytest.raises(MessageError, match="do not fit"):
            Frame.decode(_frame_payload(claims, pixels, -back))
