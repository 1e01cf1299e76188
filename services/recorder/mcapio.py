"""Bus payloads to and from MCAP: one channel per key, a schema name per message type.

Channels: the topic is the concrete zenoh key. Schemas, by key:

* a reflexnav key (``frames/equirect``, ``scores/clip``, ... under any
  namespace): ``reflexnav.<Type>`` (``reflexnav.Frame``, ``reflexnav.Scores``),
  message encoding ``reflexnav-frame`` for frames (header and pixels, docs/design.md)
  and ``msgpack`` for the rest;
* a zenoh-bridge-ros1 key (``{hex(type)}/{md5}/...``): the ROS type, schema
  encoding ``ros1msg`` with the full message definition (rosbags), message
  encoding ``ros1``;
* anything else: no schema, message encoding ``raw``.

``log_time`` is when the recorder received the message, ``publish_time``
the message's own ``stamp_ns`` when it has one.

What a replay must not do with a file (``reflexnav replay``): publish on a
channel whose topic is not one concrete key (:func:`key_refusal`: a
wildcard would reach every subscriber it matches, the robot's command keys
among them; an empty topic is no key at all), publish the robot's command
keys by default (:func:`is_control`), restamp an e-stop release
(:func:`restamp`), or play a file whose CRCs fail (:func:`verify`).
"""

from __future__ import annotations

import functools
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

import msgpack

from common import keys as _keys
from common.messages import FRAME_MAGIC, FRAME_PREFIX, MESSAGE_FOR_KEY, MessageError, peek_header, split_frame
from services.base.configuration_links import RosTopicsConfig
from services.base.ros import TWIST, Ros2Codec, ros1_type_name

PROFILE = "reflexnav"
_ROS1_KEY = re.compile(r"^([0-9a-f]+)/([0-9a-f]{32})/(.+)$")


#: The reflexnav keys that command the robot, under any namespace.
CONTROL_NAMES = (_keys.CMD_VELOCITY, _keys.CMD_ESTOP, _keys.CMD_INSTRUCTION)


class CorruptRecording(ValueError):
    """A recording whose CRCs fail, or that does not parse as MCAP; the message says where."""


@dataclass(frozen=True)
class Recorded:
    """One message read back: its key, when it was received (ns) and its payload as published."""

    key: str
    log_time_ns: int
    payload: bytes


@functools.lru_cache(maxsize=4096)
def message_type(key: str) -> str | None:
    """The reflexnav message type name of a concrete key under any namespace, or None (asked per message: cached)."""
    for name, cls in MESSAGE_FOR_KEY.items():
        if key == name or key.endswith("/" + name):
            return cls.__name__
    return None


def ros1_type(key: str) -> str | None:
    """``geometry_msgs/Twist`` for a zenoh-bridge-ros1 key, or None."""
    m = _ROS1_KEY.match(key)
    if not m:
        return None
    try:
        name = bytes.fromhex(m.group(1)).decode("ascii")
    except ValueError:
        return None
    return name if re.fullmatch(r"[A-Za-z_]\w*/[A-Za-z_]\w*", name) else None


def is_control(key: str) -> bool:
    """Whether concrete ``key`` commands the robot, as the base and the bridges name those keys.

    ``cmd/velocity``, ``cmd/estop`` and ``cmd/instruction`` under any
    namespace; a ``geometry_msgs/Twist`` on zenoh-bridge-ros1's keys
    (``{hex}/{md5}/cmd_vel``, with or without a namespace chunk, whatever
    the topic: a Twist is a velocity command); and the ROS 2 bridge's
    ``cmd_vel`` (``[<ns>/]cmd_vel``, the base's default topic).
    """
    if any(key == name or key.endswith("/" + name) for name in CONTROL_NAMES):
        return True
    if ros1_type(key) == ros1_type_name(TWIST):
        return True
    return _keys.key_matches(Ros2Codec.topic_key(RosTopicsConfig().cmd_vel_topic, "**"), key)


def key_refusal(topic: str) -> str | None:
    """Why a channel's topic cannot be replayed as a key, or None when it is one concrete zenoh key.

    A wildcard (``*``, ``**``, ``$*`` in a chunk) published on would reach
    every subscriber it matches (``**``: the e-stop, the velocity commands
    and the scans alike); an empty topic, or one zenoh refuses, is no key.
    """
    import zenoh

    from common.zconfig import zenoh_reason

    if not topic:
        return "an empty topic is not a key"
    try:
        zenoh.KeyExpr(topic)
    except zenoh.ZError as exc:
        return f"not a zenoh key ({_cut(zenoh_reason(exc))})"
    if not _keys.is_concrete(topic):
        return "a wildcard, not one key: published, it would reach every key it matches (the robot's commands among them)"
    return None


def _cut(text: str, most: int = 120) -> str:
    return text if len(text) <= most else text[: most - 1] + "…"


class McapRecorder:
    """Writes payloads to an MCAP file, registering a channel (and schema) per key on first sight."""

    def __init__(self, out: BinaryIO) -> None:
        from mcap.writer import CompressionType, Writer

        # Uncompressed: frames are noise-like pixels or JPEG already, and compressing them costs a core.
        self._writer = Writer(out, compression=CompressionType.NONE)
        self._writer.start(profile=PROFILE, library="reflexnav")
        self._channels: dict[str, int] = {}
        self._schemas: dict[tuple[str, str], int] = {}
        self._sequence: dict[str, int] = {}

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get((name, encoding))
        if sid is None:
            sid = self._schemas[(name, encoding)] = self._writer.register_schema(name=name, encoding=encoding, data=data)
        return sid

    def _channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        ours, ros = message_type(key), ros1_type(key)
        if ours is not None:
            sid = self._schema(f"reflexnav.{ours}", "", b"")
            encoding = "reflexnav-frame" if ours == "Frame" else "msgpack"
        elif ros is not None:
            sid = self._schema(ros, "ros1msg", _ros1_definition(ros))
            encoding = "ros1"
        else:
            sid, encoding = 0, "raw"
        cid = self._channels[key] = self._writer.register_channel(topic=key, message_encoding=encoding, schema_id=sid)
        return cid

    def add(self, key: str, log_time_ns: int, payload: bytes) -> None:
        header = peek_header(payload) if message_type(key) else None
        stamp = header.get("stamp_ns") if header else None
        seq = self._sequence[key] = self._sequence.get(key, -1) + 1
        self._writer.add_message(
            self._channel(key), log_time=log_time_ns, data=payload,
            publish_time=stamp if isinstance(stamp, int) and stamp >= 0 else log_time_ns, sequence=seq,
        )  # fmt: skip

    def finish(self) -> None:
        self._writer.finish()


def read(path: str | Path, keys: str | None = None) -> Iterator[Recorded]:
    """The recording's messages in log-time order (``keys``: a zenoh key expression to keep)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            if keys is None or _keys.key_matches(keys, channel.topic):
                yield Recorded(channel.topic, message.log_time, bytes(message.data))


def summary(path: str | Path) -> dict[str, tuple[str, int]]:
    """{key: (schema name, message count)} of a recording."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        stats = make_reader(f).get_summary()
    if stats is None:
        return {}
    counts = stats.statistics.channel_message_counts if stats.statistics else {}
    out = {}
    for cid, channel in stats.channels.items():
        schema = stats.schemas.get(channel.schema_id)
        out[channel.topic] = (schema.name if schema else "", counts.get(cid, 0))
    return out


def verify(path: str | Path) -> bool:
    """Check every CRC the recording carries; returns whether its messages are covered by one.

    Chunk CRCs (what ``reflexnav record`` writes), the data section's CRC and
    the summary's, where the file has them; raises :class:`CorruptRecording`
    when one fails or a record does not parse. False: the file carries no CRC
    over its messages (a writer with CRCs off), so corruption there cannot be
    detected.
    """
    import zlib

    from mcap.exceptions import McapError
    from mcap.records import Chunk, DataEnd, Footer, Message
    from mcap.stream_reader import StreamReader, get_chunk_data_stream

    path = Path(path)
    size = path.stat().st_size
    covered, bare, data_crc, footer = True, False, 0, None
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=size).records:
                if isinstance(record, Chunk):
                    covered &= record.uncompressed_crc != 0
                    get_chunk_data_stream(record, validate_crc=True)
                elif isinstance(record, Message):
                    bare = True
                elif isinstance(record, DataEnd):
                    data_crc = record.data_section_crc
                elif isinstance(record, Footer):
                    footer = record
        except (McapError, ValueError, EOFError, struct.error, MemoryError) as exc:
            raise CorruptRecording(_cut(str(exc) or type(exc).__name__)) from None
        if footer is not None and footer.summary_crc and footer.summary_start:
            # the summary's CRC covers it up to the footer's own CRC field (the last 4 bytes before the magic)
            f.seek(footer.summary_start)
            summary_bytes = f.read(size - 8 - 4 - footer.summary_start)
            if zlib.crc32(summary_bytes) != footer.summary_crc:
                raise CorruptRecording("crc validation failed in the summary section")
    return data_crc != 0 or (covered and not bare)


def _ros1_definition(ros_type: str) -> bytes:
    try:
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS1_NOETIC)
        pkg, name = ros_type.split("/")
        return store.generate_msgdef(f"{pkg}/msg/{name}")[0].encode()
    except Exception:  # an unknown type, or no rosbags: the name still says what it is
        return b""




def restamp(key: str, payload: bytes, shift: Callable[[int], int]) -> bytes:
    """``payload`` with every stamp (``stamp_ns``, ``frame_stamp_ns``) mapped through ``shift``.

    For replaying a recording into live services as if it were happening
    now (``reflexnav replay --restamp``): fusion takes a score only while its
    frame is younger than ``stale_after_ms`` and stamped within
    ``max_clock_skew_ms`` of its arrival, so a recording replayed with its
    own stamps is all stale. A frame keeps its pixels byte for byte (only its
    header is rewritten); a reflexnav msgpack message keeps every other field;
    anything else (the ROS bridges' messages) is returned as it is. A stamp of
    0 (unset) stays 0; a payload that does not parse is returned as it is.

    An e-stop release (``cmd/estop`` with ``engaged`` false) is never
    restamped: made fresh, an hour-old release would count as a new one and
    lift a latch engaged since; with its recorded stamp its receivers refuse it.
    """
    if message_type(key) is None or is_estop_release(key, payload):
        return payload
    if bytes(payload[:4]) == FRAME_MAGIC:
        try:
            header, view, offset = split_frame(payload)
        except MessageError:  # a frame that does not parse goes out as it came (its subscribers drop it)
            return payload
        _shift_map(header, shift)
        packed = msgpack.packb(header, use_bin_type=True)
        if FRAME_PREFIX.size + len(packed) <= offset:  # in place: the pixels stay where they are
            out = bytearray(view[:offset])
            FRAME_PREFIX.pack_into(out, 0, FRAME_MAGIC, len(packed), offset)
            out[FRAME_PREFIX.size : offset] = packed + bytes(offset - FRAME_PREFIX.size - len(packed))
            return bytes(out) + bytes(view[offset:])
        new_offset = FRAME_PREFIX.size + len(packed)
        return FRAME_PREFIX.pack(FRAME_MAGIC, len(packed), new_offset) + packed + bytes(view[offset:])
    try:
        obj = msgpack.unpackb(payload, raw=False)
    except Exception:  # not a msgpack map: not ours to touch
        return payload
    if not isinstance(obj, dict):
        return payload
    _shift_map(obj, shift)
    return msgpack.packb(obj, use_bin_type=True)


def _shift_map(obj: dict, shift: Callable[[int], int]) -> None:
    for name, value in obj.items():
        if isinstance(name, str) and name.endswith("stamp_ns") and isinstance(value, int) and value > 0:
            obj[name] = max(0, int(shift(value)))


def is_estop_release(key: str, payload: bytes) -> bool:
    """Whether ``payload`` on ``key`` is an e-stop that does not plainly engage (a release, or unreadable)."""
    if message_type(key) != "EStop":
        return False
    header = peek_header(payload)
    return not (header and header.get("engaged") is True)
