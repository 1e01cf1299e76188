"""Typed messages of the reflexnav bus, encoded as msgpack maps.

Every message is a frozen dataclass that validates itself on construction, so
an instance is valid whether code built it or :meth:`Message.decode` read it
off the wire. Each map carries the schema version ``v``; unknown extra fields
are ignored (a newer producer may add some), missing or malformed ones are a
:class:`MessageError` naming the field. Decoding never raises anything else.

Each field's check also declares, where it can, the same rule as a msgspec
type (``Annotated[float, Meta(ge=, le=)]`` and so on). From those a message
class gets a msgspec decoder that parses and validates a payload in one pass
in C, several times faster than the checks in Python; a payload it refuses
for any reason goes through the checks in Python, which decide and name the
problem. So a decode accepts what the checks accept, with their error
messages (one difference: an unknown field is skipped unread, where the
checks' msgpack parse also bounds the lengths inside it), and construction
in code is validated by the same checks.

Units live in field names (REP-103, SI): ``_m``, ``_mps``, ``_radps``,
``_rad``, ``_ns``, ``_ms``.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass, field
from typing import Annotated, Any, Callable, ClassVar, Iterator, Literal, NamedTuple, Self, Sequence

import msgpack
import msgspec
import numpy as np

from common import keys as _keys

SCHEMA_VERSION = 1

MAX_STAMP_NS = 2**63 - 1
MAX_SEQ = 2**63 - 1
MAX_SIDE_PX = 16384
MAX_PIXELS = 40_000_000  # 40 MP: larger than any band or fisheye frame we produce
MAX_PAYLOAD_BYTES = MAX_PIXELS * 3 + 4096
MAX_SECTORS = 256
MAX_DETECTIONS = 4096
MAX_SCAN_RAYS = 16384
MAX_TEXT_CHARS = 4096
MAX_LABEL_CHARS = 256
MAX_SENTENCE_CHARS = 8192

ENCODINGS = ("jpeg", "rgb8", "bgr8")
REASONS = ("track", "blocked", "arrived", "stale", "idle", "estop")
#: The reasons of a command that answers an instruction (the robot drives, is blocked, or has arrived).
ANSWER_REASONS = ("track", "blocked", "arrived")
#: Fusion modes (paper: ALL, CLIP, Detic); "" in an Instruction means "the fusion default".
MODES = ("all", "clip", "detic")


class MessageError(ValueError):
    """A payload or field that does not satisfy the message contract."""


Check = Callable[[str, Any], Any]

#: A check's msgspec type (``check.spec``): with ``check.after`` where there is one, it must accept only values
#: the check accepts, and decode them to what the check returns. A check without one is run in Python on
#: whatever msgspec decoded for the field.
_NO_SPEC = Any


def _spec(check: Check, spec: Any, after: Callable[[Any], bool] | None = None) -> Check:
    """Give ``check`` its msgspec type; ``after(value)``, if given, must also hold of what msgspec decoded
    (a rule msgspec cannot say), else the payload goes to the checks."""
    check.spec = spec  # type: ignore[attr-defined]
    check.after = after  # type: ignore[attr-defined]
    return check


def _fail(name: str, why: str) -> MessageError:
    return MessageError(f"{name}: {why}")


def _int_check(lo: int, hi: int) -> Check:
    def check(name: str, x: Any) -> int:
        if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
            raise _fail(name, f"expected an integer, got {type(x).__name__}")
        x = int(x)
        if not lo <= x <= hi:
            raise _fail(name, f"{x} outside [{lo}, {hi}]")
        return x

    return _spec(check, Annotated[int, msgspec.Meta(ge=lo, le=hi)])


def _float_value(name: str, x: Any, lo: float, hi: float, allow_inf: bool = False) -> float:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise _fail(name, f"expected a number, got {type(x).__name__}")
    x = float(x)
    if math.isnan(x) or (math.isinf(x) and not (allow_inf and x > 0)):
        raise _fail(name, f"not finite ({x})")
    if not math.isinf(x) and not lo <= x <= hi:
        raise _fail(name, f"{x} outside [{lo}, {hi}]")
    return x


def _float_spec(lo: float, hi: float) -> Any:
    """Finite, in [lo, hi]: NaN fails ``ge`` and an infinity one of the bounds, as in :func:`_float_value`."""
    return Annotated[float, msgspec.Meta(ge=lo, le=hi)]


def _float_check(lo: float = -1e12, hi: float = 1e12) -> Check:
    return _spec(lambda name, x: _float_value(name, x, lo, hi), _float_spec(lo, hi))


def _str_value(name: str, x: Any, max_len: int, choices: tuple[str, ...] | None) -> str:
    if not isinstance(x, str):
        raise _fail(name, f"expected a string, got {type(x).__name__}")
    if len(x) > max_len:
        raise _fail(name, f"{len(x)} characters, at most {max_len}")
    if choices is not None and x not in choices:
        raise _fail(name, f"{x!r} not one of {choices}")
    return x


def _str_spec(max_len: int, choices: tuple[str, ...] | None = None) -> Any:
    if choices is not None:
        return Literal[tuple(c for c in choices if len(c) <= max_len)]  # type: ignore[valid-type]
    return Annotated[str, msgspec.Meta(max_length=max_len)]  # characters, as len() counts them


def _str_check(max_len: int, choices: tuple[str, ...] | None = None) -> Check:
    return _spec(lambda name, x: _str_value(name, x, max_len, choices), _str_spec(max_len, choices))


def _bool_check(name: str, x: Any) -> bool:
    if not isinstance(x, (bool, np.bool_)):
        raise _fail(name, f"expected a boolean, got {type(x).__name__}")
    return bool(x)


_spec(_bool_check, bool)


def _seq(name: str, x: Any, max_len: int) -> tuple | np.ndarray:
    if isinstance(x, np.ndarray):
        if x.ndim != 1:
            raise _fail(name, f"expected a 1-D sequence, got shape {x.shape}")
    elif not isinstance(x, (list, tuple)):
        raise _fail(name, f"expected a sequence, got {type(x).__name__}")
    if len(x) > max_len:
        raise _fail(name, f"{len(x)} items, at most {max_len}")
    return x


def _floats_check(max_len: int, lo: float = -1e12, hi: float = 1e12, allow_inf: bool = False) -> Check:
    def check(name: str, x: Any) -> tuple[float, ...]:
        x = _seq(name, x, max_len)
        if isinstance(x, np.ndarray) and x.dtype.kind in "fiu":
            arr = x.astype(np.float64)
            ok = (arr >= lo) & (arr <= hi)
            if allow_inf:
                ok |= np.isposinf(arr)
            if not ok.all():
                i = int(np.flatnonzero(~ok)[0])
                raise _fail(f"{name}[{i}]", f"invalid value {arr[i]} (finite in [{lo}, {hi}] required)")
            return tuple(arr.tolist())
        # The common case, plain floats in range, without naming every item (NaN and inf fail the comparison
        # and take the named path below, which says what is wrong and where).
        if allow_inf:
            if all(type(v) is float and (lo <= v <= hi or v == math.inf) for v in x):
                return tuple(x)
        elif all(type(v) is float and lo <= v <= hi for v in x):
            return tuple(x)
        return tuple(_float_value(f"{name}[{i}]", v, lo, hi, allow_inf) for i, v in enumerate(x))

    if not allow_inf:
        return _spec(check, Annotated[tuple[_float_spec(lo, hi), ...], msgspec.Meta(max_length=max_len)])

    # "finite in [lo, hi] or +inf" is not one msgspec bound: msgspec checks the type (floats, no bools), numpy the values
    def in_range_or_inf(values: tuple[float, ...]) -> bool:
        arr = np.array(values, dtype=np.float64)
        return bool(((arr >= lo) & ((arr <= hi) | (arr == math.inf))).all())  # NaN fails both

    return _spec(check, Annotated[tuple[float, ...], msgspec.Meta(max_length=max_len)], in_range_or_inf)


def _strs_check(max_len: int, item_len: int) -> Check:
    def check(name: str, x: Any) -> tuple[str, ...]:
        x = _seq(name, x, max_len)
        if all(type(v) is str and len(v) <= item_len for v in x):
            return tuple(x)
        return tuple(_str_value(f"{name}[{i}]", v, item_len, None) for i, v in enumerate(x))

    return _spec(check, Annotated[tuple[_str_spec(item_len), ...], msgspec.Meta(max_length=max_len)])


def _rows(name: str, x: Any, max_rows: int, width: int, what: str) -> Iterator[tuple[str, Sequence[Any]]]:
    """Each row of a sequence of fixed-width rows, with its name for messages (``what`` says what a row is)."""
    if isinstance(x, np.ndarray):
        x = x.tolist()
    for i, row in enumerate(_seq(name, x, max_rows)):
        where = f"{name}[{i}]"
        row = _seq(where, row, width)
        if len(row) != width:
            raise _fail(where, f"{what}, got {len(row)}")
        yield where, row


def _boxes_check(name: str, x: Any) -> tuple[tuple[float, float, float, float], ...]:
    out = []
    for where, box in _rows(name, x, MAX_DETECTIONS, 4, "a box is 4 numbers (x0, y0, x1, y1)"):
        x0, y0, x1, y1 = (_float_value(where, v, -1e6, 1e6) for v in box)
        if x1 < x0 or y1 < y0:
            raise _fail(where, f"corners out of order ({x0}, {y0}, {x1}, {y1})")
        out.append((x0, y0, x1, y1))
    return tuple(out)


# _boxes_check has no spec: corner order is a rule across items, checked in Python.


def _field(check: Check, default: Any = dataclasses.MISSING) -> Any:
    """A dataclass field validated (and normalised) by ``check`` on construction."""
    return field(default=default, metadata={"check": check})


STAMP = _int_check(0, MAX_STAMP_NS)
SEQ = _int_check(0, MAX_SEQ)


class _Field(NamedTuple):
    name: str
    check: Check
    #: False when the field has a default (``default``) or a default factory.
    required: bool
    default: Any


_FIELDS: dict[type, tuple[_Field, ...]] = {}


def _fields_of(cls: type) -> tuple[_Field, ...]:
    """A message class's fields with their checks and defaults, worked out once per class."""
    got = _FIELDS.get(cls)
    if got is None:
        got = _FIELDS[cls] = tuple(
            _Field(f.name, f.metadata["check"], f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING,
                   f.default)
            for f in dataclasses.fields(cls)
        )  # fmt: skip
    return got


class Message:
    """Base of every bus message: validation, msgpack encode and decode."""

    #: Schema version written as ``v`` and required on decode.
    VERSION: ClassVar[int] = SCHEMA_VERSION

    def __post_init__(self) -> None:
        for name, check, _, _ in _fields_of(type(self)):
            object.__setattr__(self, name, check(name, getattr(self, name)))
        self._check()

    def _check(self) -> None:
        """Cross-field rules; subclasses override."""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"v": self.VERSION}
        for f in _fields_of(type(self)):
            out[f.name] = getattr(self, f.name)
        return out

    def encode(self) -> bytes:
        return msgpack.packb(self.to_dict(), use_bin_type=True)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        """Parse and validate ``payload``; raises only :class:`MessageError`.

        msgspec's decoder first (one pass in C); whatever it refuses, the checks in Python decide and name.
        """
        wire = _WIRE.get(cls) or _Wire.of(cls)
        if len(payload) <= MAX_PAYLOAD_BYTES and _map_len_at_most(payload, _MAX_MAP_LEN):
            try:
                return wire.decode(payload)
            except Exception:  # noqa: BLE001 - refused (or anything else): the checks below say why, or accept it
                pass
        return cls.decode_checked(payload)

    @classmethod
    def decode_checked(cls, payload: bytes | bytearray | memoryview) -> Self:
        """:meth:`decode` by the checks in Python alone: the reference the msgspec path must agree with."""
        name = cls.__name__
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise MessageError(f"{name}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
        try:
            obj = msgpack.unpackb(
                payload,
                raw=False,
                use_list=False,
                strict_map_key=True,
                max_bin_len=MAX_PAYLOAD_BYTES,
                max_str_len=MAX_SENTENCE_CHARS * 4 * MAX_SECTORS,
                max_array_len=max(MAX_SCAN_RAYS, MAX_DETECTIONS),
                max_map_len=_MAX_MAP_LEN,
                max_ext_len=0,
            )
        except Exception as exc:  # msgpack raises a zoo of types; all mean "not our message"
            raise MessageError(f"{name}: not a msgpack map ({type(exc).__name__}: {exc})") from None
        if not isinstance(obj, dict):
            raise MessageError(f"{name}: expected a msgpack map, got {type(obj).__name__}")
        version = obj.get("v")
        if version != cls.VERSION:
            raise MessageError(f"{name}: schema version v={version!r}, expected {cls.VERSION}")
        return cls._build(obj)

    @classmethod
    def _build(cls, obj: dict[str, Any], **given: Any) -> Self:
        """The message from a decoded map's fields (``given`` ones come from elsewhere); raises only MessageError."""
        name = cls.__name__
        kwargs = {}
        for f in _fields_of(cls):
            if f.name in obj:
                kwargs[f.name] = obj[f.name]
            elif f.required and f.name not in given:
                raise MessageError(f"{name}: missing field {f.name!r}")
        try:
            return cls(**given, **kwargs)
        except MessageError as exc:
            raise MessageError(f"{name}.{exc}") from None
        except Exception as exc:  # defensive: a validator bug must not escape as another type
            raise MessageError(f"{name}: invalid ({type(exc).__name__}: {exc})") from None


_MAX_MAP_LEN = 64


def _map_len_at_most(payload: bytes | bytearray | memoryview, most: int) -> bool:
    """Is ``payload`` a msgpack map of at most ``most`` entries (by its first bytes)?"""
    if not payload:
        return False
    first = payload[0]
    if 0x80 <= first <= 0x8F:
        return first - 0x80 <= most
    if first == 0xDE and len(payload) >= 3:
        return int.from_bytes(payload[1:3], "big") <= most
    if first == 0xDF and len(payload) >= 5:
        return int.from_bytes(payload[1:5], "big") <= most
    return False


class _Wire:
    """A message class's msgspec decoder, made from its fields' checks, and the message from what it decodes.

    A field whose check declares a msgspec type (``check.spec``) is validated by msgspec; one without is
    decoded as any msgpack value and run through its check. The class's cross-field rules (``_check``)
    run as on construction. Built once per class.
    """

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        spec: list[tuple[Any, ...]] = [("v", Literal[cls.VERSION])]  # type: ignore[valid-type]
        fields = _fields_of(cls)
        self.names = tuple(f.name for f in fields)
        self.in_python: list[tuple[str, Check]] = []
        self.after: list[tuple[str, Callable[[Any], bool]]] = []
        for f in fields:
            kind = getattr(f.check, "spec", _NO_SPEC)
            # (a field with a default factory is required here: a payload without it goes to the checks)
            spec.append((f.name, kind) if f.default is dataclasses.MISSING else (f.name, kind, f.default))
            if kind is _NO_SPEC:
                self.in_python.append((f.name, f.check))
            elif getattr(f.check, "after", None) is not None:
                self.after.append((f.name, f.check.after))
        struct = msgspec.defstruct(f"{cls.__name__}Wire", spec, kw_only=True)
        self._decoder = msgspec.msgpack.Decoder(struct)
        self._astuple = msgspec.structs.astuple

    @classmethod
    def of(cls, message: type[Message]) -> _Wire:
        wire = _WIRE[message] = cls(message)
        return wire

    def decode(self, payload: bytes | bytearray | memoryview) -> Any:
        """The message, or any exception when msgspec or a check refuses (the caller then asks the checks)."""
        values = self._astuple(self._decoder.decode(payload))
        msg = object.__new__(self.cls)
        fields = msg.__dict__  # a frozen dataclass: its fields are set here, as __init__ would
        fields.update(zip(self.names, values[1:]))
        for name, check in self.in_python:
            fields[name] = check(name, fields[name])
        for name, holds in self.after:
            if not holds(fields[name]):
                raise MessageError(name)
        msg._check()
        return msg


_WIRE: dict[type, _Wire] = {}


def _buffer_check(max_len: int) -> Check:
    """Bytes-like pixels, kept as they are (a memoryview into a received payload stays a view: no copy)."""

    def check(name: str, x: Any) -> bytes | memoryview:
        if isinstance(x, (bytearray, memoryview)):
            x = memoryview(x).cast("B") if isinstance(x, memoryview) and x.format != "B" else memoryview(x)
            if not x.c_contiguous:
                raise _fail(name, "a buffer must be contiguous")
        elif not isinstance(x, bytes):
            raise _fail(name, f"expected bytes, got {type(x).__name__}")
        if len(x) > max_len:
            raise _fail(name, f"{len(x)} bytes, at most {max_len}")
        return x

    return check


#: The first bytes of a frame payload (schema v2): "RX" + "F2".
FRAME_MAGIC = b"RXF2"
FRAME_PREFIX = struct.Struct("<4sII")  # magic, header length, pixel offset
#: Bytes a FrameBuffer reserves for prefix + header (a header is ~120 bytes plus the source name).
FRAME_HEADER_SPACE = 512
#: Raw pixel encodings, by channel order; "jpeg" decodes to RGB.
RAW_ENCODINGS = {"rgb8": "rgb", "bgr8": "bgr"}


@dataclass(frozen=True)
class Frame(Message):
    """One equirectangular band (or a raw fisheye frame on ``frames/fisheye``).

    ``data`` is ``height*width*3`` bytes, row-major, in the camera's own
    channel order (``rgb8`` or ``bgr8``), or a JPEG file (``jpeg``).

    On the wire the pixels are not inside msgpack (docs/design.md, "Frames on
    the wire"): a 12-byte prefix (``RXF2``, the header's length, the pixels'
    offset), the msgpack header (``v`` 2 and every field but ``data``, plus
    ``size``), then the pixels. Decoding is one small header parse and a view
    of the received buffer; a frame of schema v1 (pixels inside one msgpack
    map) is refused with a reason that says so.
    """

    VERSION: ClassVar[int] = 2

    seq: int = _field(SEQ)
    stamp_ns: int = _field(STAMP)
    width: int = _field(_int_check(1, MAX_SIDE_PX))
    height: int = _field(_int_check(1, MAX_SIDE_PX))
    encoding: str = _field(_str_check(16, ENCODINGS))
    data: bytes | memoryview = _field(_buffer_check(MAX_PAYLOAD_BYTES))
    source: str = _field(_str_check(256), "")

    def _check(self) -> None:
        pixels = self.width * self.height
        if pixels > MAX_PIXELS:
            raise MessageError(f"width x height: {self.width}x{self.height} exceeds {MAX_PIXELS} pixels")
        if self.encoding in RAW_ENCODINGS and len(self.data) != pixels * 3:
            raise MessageError(
                f"data: {self.encoding} {self.width}x{self.height} needs {pixels * 3} bytes, got {len(self.data)}"
            )
        if self.encoding == "jpeg" and bytes(self.data[:2]) != b"\xff\xd8":
            raise MessageError("data: not a JPEG stream (no SOI marker)")

    # -- the wire -----------------------------------------------------------------------
    def _header(self) -> bytes:
        fields = {"v": self.VERSION, "seq": self.seq, "stamp_ns": self.stamp_ns, "width": self.width,
                  "height": self.height, "encoding": self.encoding, "source": self.source, "size": len(self.data)}  # fmt: skip
        return msgpack.packb(fields, use_bin_type=True)

    def encode(self) -> bytes:
        header = self._header()
        offset = FRAME_PREFIX.size + len(header)
        return b"".join((FRAME_PREFIX.pack(FRAME_MAGIC, len(header), offset), header, self.data))

    def to_dict(self) -> dict[str, Any]:
        out = super().to_dict()
        out["data"] = bytes(self.data)
        return out

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Frame:
        """Parse the prefix and header; ``data`` is a view of ``payload`` (no copy). Raises only MessageError."""
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise MessageError(f"Frame: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
        obj, view, offset = split_frame(payload)
        if obj.get("v") != cls.VERSION:
            raise MessageError(f"Frame: schema version v={obj.get('v')!r}, expected {cls.VERSION}")
        size = obj.pop("size", None)
        if not isinstance(size, int) or size != len(view) - offset:
            raise MessageError(f"Frame: header says {size!r} pixel bytes, the payload carries {len(view) - offset}")
        return cls._build(obj, data=view[offset:])

    # -- pixels -------------------------------------------------------------------------
    @classmethod
    def from_image(
        cls,
        image: np.ndarray,
        *,
        seq: int,
        stamp_ns: int,
        encoding: str = "rgb8",
        order: str = "rgb",
        jpeg_quality: int = 90,
        source: str = "",
    ) -> Frame:
        """Wrap an HxWx3 uint8 array whose channels are in ``order`` (``rgb``/``bgr``).

        ``jpeg`` encodes it; a raw encoding in the other order swaps the
        channels (a copy: producers publish their own order instead).
        """
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise MessageError(f"image: expected HxWx3 uint8, got {image.shape} {image.dtype}")
        if order not in ("rgb", "bgr"):
            raise MessageError(f"order: {order!r} is not rgb or bgr")
        height, width = image.shape[:2]
        if encoding == "jpeg":
            data = encode_jpeg(image, order, jpeg_quality)
        elif encoding in RAW_ENCODINGS:
            pixels = image if RAW_ENCODINGS[encoding] == order else image[:, :, ::-1]
            data = np.ascontiguousarray(pixels).tobytes()
        else:
            raise MessageError(f"encoding: {encoding!r} not one of {ENCODINGS}")
        return cls(seq=seq, stamp_ns=stamp_ns, width=width, height=height, encoding=encoding, data=data, source=source)

    def image(self, order: str = "rgb") -> np.ndarray:
        """The frame as an HxWx3 uint8 array in channel ``order`` (default RGB).

        A raw frame gives a read-only view of its buffer (the other order is
        a reversed-channel view: still no copy); a JPEG is decoded.
        """
        if self.encoding in RAW_ENCODINGS:
            pixels = np.frombuffer(self.data, dtype=np.uint8).reshape(self.height, self.width, 3)
            return pixels if RAW_ENCODINGS[self.encoding] == order else pixels[:, :, ::-1]
        image = decode_jpeg(self.data, order)
        if image.shape[:2] != (self.height, self.width):
            raise MessageError(f"data: JPEG is {image.shape[1]}x{image.shape[0]}, header says {self.width}x{self.height}")
        return image


class FrameBuffer:
    """A frame payload built in place: the producer writes pixels straight into the bytes that travel.

    ``pixels`` is an HxWx3 uint8 view (channel order of ``encoding``) of a
    bytearray laid out as the wire format; :meth:`seal` writes the header in
    front and returns the payload without copying the pixels. Reuse one
    buffer per frame size once the previous payload has been handed to the
    bus (a put copies it, or writes it into shared memory).
    """

    def __init__(self, width: int, height: int, encoding: str = "rgb8") -> None:
        if encoding not in RAW_ENCODINGS:
            raise MessageError(f"encoding: a FrameBuffer holds raw pixels ({', '.join(RAW_ENCODINGS)}), not {encoding!r}")
        self.width, self.height, self.encoding = width, height, encoding
        self._buf = bytearray(FRAME_HEADER_SPACE + width * height * 3)
        self.pixels = np.frombuffer(self._buf, dtype=np.uint8, offset=FRAME_HEADER_SPACE).reshape(height, width, 3)

    def seal(self, *, seq: int, stamp_ns: int, source: str = "") -> bytearray:
        """The payload of this frame (prefix, header, padding, the pixels as written), validated.

        It is the buffer itself, not a copy: hand it to the bus before writing the next frame.
        """
        frame = Frame(seq, stamp_ns, self.width, self.height, self.encoding, memoryview(self._buf)[FRAME_HEADER_SPACE:], source)
        header = frame._header()
        end = FRAME_PREFIX.size + len(header)
        if end > FRAME_HEADER_SPACE:
            raise MessageError(f"source: a header of {len(header)} bytes does not fit the frame's header space")
        FRAME_PREFIX.pack_into(self._buf, 0, FRAME_MAGIC, len(header), FRAME_HEADER_SPACE)
        self._buf[FRAME_PREFIX.size : end] = header
        self._buf[end:FRAME_HEADER_SPACE] = bytes(FRAME_HEADER_SPACE - end)
        return self._buf


def split_frame(payload: bytes | bytearray | memoryview) -> tuple[dict[str, Any], memoryview, int]:
    """A frame payload's header (its msgpack map, as decoded, bounded), a view of the payload and where the pixels start.

    The one parser of the ``RXF2`` prefix (:class:`Frame`, ``reflexnav status``, the recorder's restamp).
    Raises only MessageError: no prefix (an old-format frame named as such), a header and offset that do not
    fit the payload, a header that is not a small msgpack map. The header's fields are not checked here.
    """
    view = memoryview(payload).cast("B") if isinstance(payload, memoryview) else memoryview(payload)
    if len(view) < FRAME_PREFIX.size or bytes(view[:4]) != FRAME_MAGIC:
        first = view[0] if len(view) else None
        if first is not None and (0x80 <= first <= 0x8F or first in (0xDE, 0xDF)):
            raise MessageError(
                "Frame: an old-format frame (schema v1: pixels inside one msgpack map); this reader takes "
                "schema v2 (header and pixels side by side): update the publisher"
            )
        raise MessageError("Frame: not a frame (no RXF2 prefix)")
    _magic, header_len, offset = FRAME_PREFIX.unpack_from(view)
    if not FRAME_PREFIX.size + header_len <= offset <= len(view) or header_len > FRAME_HEADER_SPACE:
        raise MessageError(f"Frame: header of {header_len} bytes and pixels at {offset} do not fit a {len(view)}-byte payload")
    try:
        obj = msgpack.unpackb(
            view[FRAME_PREFIX.size : FRAME_PREFIX.size + header_len], raw=False, strict_map_key=True,
            max_bin_len=0, max_str_len=4096, max_array_len=0, max_map_len=16, max_ext_len=0,
        )  # fmt: skip
    except Exception as exc:
        raise MessageError(f"Frame: header is not a msgpack map ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise MessageError(f"Frame: header is a {type(obj).__name__}, not a map")
    return obj, view, offset


def peek_header(payload: bytes | bytearray | memoryview) -> dict[str, Any] | None:
    """The fields of any message payload without its bulk (a frame's header; a small map), or None.

    For tools that look at traffic (``reflexnav status``): bounded, never raises.
    """
    try:
        view = memoryview(payload)
        if bytes(view[:4]) == FRAME_MAGIC:
            obj, _, _ = split_frame(view)
        else:
            obj = msgpack.unpackb(view, raw=False, max_map_len=_MAX_MAP_LEN, max_array_len=100_000, max_bin_len=16 << 20)
    except Exception:
        return None
    return obj if isinstance(obj, dict) else None


def encode_jpeg(image: np.ndarray, order: str = "rgb", quality: int = 90) -> bytes:
    """A JPEG file of an HxWx3 uint8 image in channel ``order`` (libjpeg-turbo through simplejpeg).

    Chroma is subsampled 4:2:0, as OpenCV and most cameras do: against 4:4:4 it is about 40 % smaller and
    half the encode and decode time on a 2000x500 band, and the scorers' 224-pixel crops lose nothing of it.
    """
    import simplejpeg

    try:
        return simplejpeg.encode_jpeg(
            np.ascontiguousarray(image), quality=int(quality), colorspace=order.upper(), colorsubsampling="420"
        )
    except (ValueError, RuntimeError) as exc:
        raise MessageError(f"image: JPEG encoding failed ({exc})") from None


def decode_jpeg(data: bytes | memoryview, order: str = "rgb") -> np.ndarray:
    """An HxWx3 uint8 image in ``order`` from a JPEG file."""
    import simplejpeg

    try:
        return simplejpeg.decode_jpeg(bytes(data) if isinstance(data, memoryview) else data, colorspace=order.upper())
    except (ValueError, RuntimeError) as exc:
        raise MessageError(f"data: JPEG stream does not decode ({exc})") from None


@dataclass(frozen=True)
class Instruction(Message):
    """The operator's instruction; ``text == ""`` means stop.

    ``mode`` optionally overrides the fusion mode for this instruction
    (``all``/``clip``/``detic``; ``""`` keeps fusion's configured mode).
    """

    id: int = _field(SEQ)
    text: str = _field(_str_check(MAX_TEXT_CHARS))
    stamp_ns: int = _field(STAMP)
    mode: str = _field(_str_check(8, ("",) + MODES), "")

    @property
    def is_stop(self) -> bool:
        return not self.text.strip()


@dataclass(frozen=True)
class Scores(Message):
    """Per-sector scores of one frame by one scorer (``scores/clip``, ``scores/detic``)."""

    model: str = _field(_str_check(256))
    frame_seq: int = _field(SEQ)
    frame_stamp_ns: int = _field(STAMP)
    stamp_ns: int = _field(STAMP)
    instruction_id: int = _field(SEQ)
    sector_yaw_rad: tuple[float, ...] = _field(_floats_check(MAX_SECTORS, -math.pi - 1e-6, math.pi + 1e-6))
    similarity: tuple[float, ...] = _field(_floats_check(MAX_SECTORS, -1.0 - 1e-3, 1.0 + 1e-3))
    normalized: tuple[float, ...] = _field(_floats_check(MAX_SECTORS, 0.0, 1.0 + 1e-6))
    sentences: tuple[str, ...] = _field(_strs_check(MAX_SECTORS, MAX_SENTENCE_CHARS), ())
    compute_ms: float = _field(_float_check(0.0, 1e7), 0.0)

    @property
    def n(self) -> int:
        return len(self.sector_yaw_rad)

    def _check(self) -> None:
        n = self.n
        if n < 1:
            raise MessageError("sector_yaw_rad: at least one sector")
        for name in ("similarity", "normalized"):
            if len(getattr(self, name)) != n:
                raise MessageError(f"{name}: {len(getattr(self, name))} values for {n} sectors")
        if self.sentences and len(self.sentences) != n:
            raise MessageError(f"sentences: {len(self.sentences)} values for {n} sectors")


@dataclass(frozen=True)
class Detections(Message):
    """Detector output on the whole band, boxes in band pixel coordinates."""

    frame_seq: int = _field(SEQ)
    stamp_ns: int = _field(STAMP)
    labels: tuple[str, ...] = _field(_strs_check(MAX_DETECTIONS, MAX_LABEL_CHARS))
    boxes_xyxy: tuple[tuple[float, float, float, float], ...] = _field(_boxes_check)
    scores: tuple[float, ...] = _field(_floats_check(MAX_DETECTIONS, 0.0, 1.0))

    def _check(self) -> None:
        if not len(self.labels) == len(self.boxes_xyxy) == len(self.scores):
            raise MessageError(
                f"labels/boxes_xyxy/scores: lengths {len(self.labels)}/{len(self.boxes_xyxy)}/{len(self.scores)} differ"
            )


@dataclass(frozen=True)
class Velocity(Message):
    """A base command from fusion; ``reason`` says why it is what it is."""

    stamp_ns: int = _field(STAMP)
    linear_x_mps: float = _field(_float_check(-20.0, 20.0))
    linear_y_mps: float = _field(_float_check(-20.0, 20.0))
    angular_z_radps: float = _field(_float_check(-50.0, 50.0))
    heading_rad: float = _field(_float_check(-math.pi - 1e-6, math.pi + 1e-6), 0.0)
    mode: str = _field(_str_check(64), "")
    reason: str = _field(_str_check(16, REASONS), "idle")
    frame_seq: int = _field(SEQ, 0)

    @property
    def is_zero(self) -> bool:
        return self.linear_x_mps == 0.0 and self.linear_y_mps == 0.0 and self.angular_z_radps == 0.0


@dataclass(frozen=True)
class Scan(Message):
    """A planar laser scan (ROS LaserScan), sensor pose in the base frame.

    ``ranges_m`` holds metres, or ``inf`` for no return; readings outside
    ``[range_min_m, range_max_m]`` are invalid and ignored by consumers.
    """

    stamp_ns: int = _field(STAMP)
    angle_min_rad: float = _field(_float_check(-2 * math.pi, 2 * math.pi))
    angle_increment_rad: float = _field(_float_check(-math.pi, math.pi))
    range_min_m: float = _field(_float_check(0.0, 1e4))
    range_max_m: float = _field(_float_check(0.0, 1e4))
    ranges_m: tuple[float, ...] = _field(_floats_check(MAX_SCAN_RAYS, 0.0, 1e5, allow_inf=True))
    sensor_x_m: float = _field(_float_check(-100.0, 100.0), 0.0)
    sensor_y_m: float = _field(_float_check(-100.0, 100.0), 0.0)
    sensor_yaw_rad: float = _field(_float_check(-2 * math.pi, 2 * math.pi), 0.0)

    def _check(self) -> None:
        if self.range_max_m < self.range_min_m:
            raise MessageError(f"range_max_m: {self.range_max_m} below range_min_m {self.range_min_m}")
        if len(self.ranges_m) > 1 and self.angle_increment_rad == 0.0:
            raise MessageError("angle_increment_rad: zero with more than one ray")
        span = abs(self.angle_increment_rad) * max(len(self.ranges_m) - 1, 0)
        if span > 2 * math.pi + 1e-3:
            raise MessageError(f"angle_increment_rad: {len(self.ranges_m)} rays span {span:.3f} rad, more than a turn")


@dataclass(frozen=True)
class Odom(Message):
    """Planar odometry of the base in its odom frame."""

    stamp_ns: int = _field(STAMP)
    x_m: float = _field(_float_check())
    y_m: float = _field(_float_check())
    yaw_rad: float = _field(_float_check(-2 * math.pi, 2 * math.pi))
    linear_mps: float = _field(_float_check(-100.0, 100.0), 0.0)
    angular_radps: float = _field(_float_check(-100.0, 100.0), 0.0)


@dataclass(frozen=True)
class EStop(Message):
    """Emergency stop: latched while ``engaged`` until a release (``engaged=False``)."""

    stamp_ns: int = _field(STAMP)
    engaged: bool = _field(_bool_check)
    reason: str = _field(_str_check(MAX_LABEL_CHARS), "")


#: The message type of every data key (without namespace).
MESSAGE_FOR_KEY: dict[str, type[Message]] = {
    _keys.FRAMES_EQUIRECT: Frame,
    _keys.FRAMES_FISHEYE: Frame,
    _keys.SCORES_CLIP: Scores,
    _keys.SCORES_DETIC: Scores,
    _keys.DETECTIONS_DETIC: Detections,
    _keys.CMD_INSTRUCTION: Instruction,
    _keys.CMD_VELOCITY: Velocity,
    _keys.CMD_ESTOP: EStop,
    _keys.SENSORS_SCAN: Scan,
    _keys.STATE_ODOM: Odom,
}


# -- the simulator's ground truth (services/sim) ---------------------------------------------------

MAX_SIM_RUNS = 4096


_RUN_VALUE = _int_check(0, 2 * MAX_SIDE_PX)


def _runs_check(name: str, x: Any) -> tuple[tuple[int, int, int], ...]:
    """Column runs ``(index, start, stop)``: start in [0, MAX_SIDE_PX), start < stop <= start + MAX_SIDE_PX."""
    out = []
    for where, run in _rows(name, x, MAX_SIM_RUNS, 3, "a run is 3 integers (index, start, stop)"):
        index, start, stop = (_RUN_VALUE(where, v) for v in run)
        if not (start < MAX_SIDE_PX and start < stop <= start + MAX_SIDE_PX):
            raise _fail(where, f"columns ({start}, {stop}) are not a run")
        out.append((index, start, stop))
    return tuple(out)


# _runs_check has no spec either: its bounds relate the items of a run.


def _ints_check(max_len: int, lo: int, hi: int) -> Check:
    item = _int_check(lo, hi)

    def check(name: str, x: Any) -> tuple[int, ...]:
        x = _seq(name, x, max_len)
        return tuple(item(f"{name}[{i}]", v) for i, v in enumerate(x))

    return _spec(check, Annotated[tuple[item.spec, ...], msgspec.Meta(max_length=max_len)])  # type: ignore[attr-defined]


@dataclass(frozen=True)
class SimTruth(Message):
    """The simulator's ground truth at one camera frame (``sim/truth``), never a robot's data.

    ``frame_seq`` and ``frame_stamp_ns`` are those of the ``frames/equirect``
    frame it describes. The robot: world pose, its actual speeds, path
    length and simulated time so far, and the first collision. The frame:
    every visible object (vocabulary ``labels``, its index in the scene's
    objects ``object_ids``, the scene's ``scene_labels``, a covering box in band pixels with ``x1 > width`` across
    the seam, ``pixels`` visible, nearest ``distances_m``), largest first;
    ``object_spans`` are its visible column runs ``(object, start, stop)``
    and ``region_runs`` the columns whose floor shows a region
    ``(index into regions, start, stop)`` (``stop > width`` wraps the seam).
    """

    frame_seq: int = _field(SEQ)
    frame_stamp_ns: int = _field(STAMP)
    time_s: float = _field(_float_check(0.0, 1e9))
    x_m: float = _field(_float_check())
    y_m: float = _field(_float_check())
    yaw_rad: float = _field(_float_check(-2 * math.pi, 2 * math.pi))
    linear_mps: float = _field(_float_check(-100.0, 100.0))
    angular_radps: float = _field(_float_check(-100.0, 100.0))
    path_m: float = _field(_float_check(0.0, 1e9))
    collided: bool = _field(_bool_check)
    width: int = _field(_int_check(1, MAX_SIDE_PX))
    height: int = _field(_int_check(1, MAX_SIDE_PX))
    #: What the robot touched first ("" when nothing).
    collision: str = _field(_str_check(MAX_LABEL_CHARS), "")
    labels: tuple[str, ...] = _field(_strs_check(MAX_DETECTIONS, MAX_LABEL_CHARS), ())
    #: Each visible object's index in the scene's object list (stable from frame to frame).
    object_ids: tuple[int, ...] = _field(_ints_check(MAX_DETECTIONS, 0, MAX_DETECTIONS), ())
    scene_labels: tuple[str, ...] = _field(_strs_check(MAX_DETECTIONS, MAX_LABEL_CHARS), ())
    boxes_xyxy: tuple[tuple[float, float, float, float], ...] = _field(_boxes_check, ())
    pixels: tuple[float, ...] = _field(_floats_check(MAX_DETECTIONS, 0.0, float(MAX_PIXELS)), ())
    distances_m: tuple[float, ...] = _field(_floats_check(MAX_DETECTIONS, 0.0, 1e6), ())
    object_spans: tuple[tuple[int, int, int], ...] = _field(_runs_check, ())
    regions: tuple[str, ...] = _field(_strs_check(MAX_SIM_RUNS, MAX_LABEL_CHARS), ())
    region_runs: tuple[tuple[int, int, int], ...] = _field(_runs_check, ())
    #: The region the robot stands in ("" when none).
    robot_region: str = _field(_str_check(MAX_LABEL_CHARS), "")

    def _check(self) -> None:
        n = len(self.labels)
        for name in ("object_ids", "scene_labels", "boxes_xyxy", "pixels", "distances_m"):
            if len(getattr(self, name)) != n:
                raise MessageError(f"{name}: {len(getattr(self, name))} values for {n} labels")
        for name, count in (("object_spans", n), ("region_runs", len(self.regions))):
            for i, (index, start, stop) in enumerate(getattr(self, name)):
                if index >= count:
                    raise MessageError(f"{name}[{i}]: index {index}, only {count} to refer to")
                if start >= self.width or stop > start + self.width:
                    raise MessageError(f"{name}[{i}]: columns ({start}, {stop}) outside a band {self.width} wide")


MESSAGE_FOR_KEY[_keys.SIM_TRUTH] = SimTruth
