"""Frames on the wire: header and pixels side by side, over the network and through shared memory.

Two real zenoh peers on loopback. What is checked: the pixels arrive
identical for rgb8, bgr8 and jpeg; the decoded image is a view of the
received buffer (no copy after the one out of zenoh); shared memory is used
when both peers allow it and the network when one does not, transparently;
payloads that lie (truncated, a size the pixels do not have, the old format)
are refused with a logged reason while the subscriber keeps running.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import threading

import msgpack
import numpy as np
import pytest

from common.bus import ZenohBus
from common.messages import FRAME_MAGIC, Frame, FrameBuffer, MessageError
from common.zconfig import BusOptions, loopback_options, zenoh_config
from tests.helpers import free_port, wait_for

pytestmark = pytest.mark.zenoh

W, H = 640, 160
KEY = "frames/equirect"


@contextlib.asynccontextmanager
async def peers(*, publisher_shm: bool = True, subscriber_shm: bool = True):
    """A publishing and a subscribing peer on loopback (the subscriber listens, the publisher connects)."""
    port = free_port()
    sub_opts = BusOptions(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",), shm=subscriber_shm)
    pub_opts = BusOptions(**{**loopback_options(0, mode="peer", connect_ports=(port,)).__dict__, "shm": publisher_shm})
    sub = ZenohBus(zenoh_config(sub_opts), describe="sub", shm=subscriber_shm)
    pub = ZenohBus(zenoh_config(pub_opts), describe="pub", shm=publisher_shm)
    async with sub, pub:
        await wait_for(lambda: bool(list(sub.session.info.peers_zid())), 10.0, "peers connected")
        yield pub, sub


class Received:
    """Frames decoded on zenoh's thread, with the payload each came in (to check for copies)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[bytes, Frame]] = []

    def decode(self, payload: bytes) -> Frame:
        frame = Frame.decode(payload)
        with self.lock:
            self.items.append((payload, frame))
        return frame


def image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def smooth_image(seed: int = 0) -> np.ndarray:
    """Noise averaged over 4x4 blocks: what JPEG (4:2:0 chroma) keeps, unlike per-pixel colour noise."""
    small = np.random.default_rng(seed).integers(0, 256, (H // 4, W // 4, 3), dtype=np.uint8)
    return np.repeat(np.repeat(small, 4, axis=0), 4, axis=1)


async def send_until(pub, payload_of, got: Received, count: int = 1, timeout: float = 10.0) -> None:
    """Publish until ``count`` frames arrived (the first puts may precede the routed subscription)."""
    deadline = asyncio.get_running_loop().time() + timeout
    seq = 0
    while True:
        with got.lock:
            if len(got.items) >= count:
                return
        assert asyncio.get_running_loop().time() < deadline, f"{len(got.items)} of {count} frames arrived"
        pub.put(KEY, payload_of(seq))
        seq += 1
        with contextlib.suppress(AssertionError):  # not yet: publish again
            await wait_for(lambda: len(got.items) >= count, 0.1, "frames", interval=0.005)


@pytest.mark.parametrize("shm", [True, False], ids=["shared-memory", "network"])
@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "jpeg"])
async def test_frame_round_trip_pixels_identical_and_a_view_of_the_received_buffer(shm, encoding):
    img = smooth_image() if encoding == "jpeg" else image()
    async with peers(publisher_shm=shm, subscriber_shm=shm) as (pub, sub):
        got = Received()
        sub.subscribe_latest(KEY, got.decode)
        if encoding == "jpeg":
            payload_of = lambda seq: Frame.from_image(img, seq=seq, stamp_ns=seq + 1, encoding="jpeg").encode()  # noqa: E731
        else:
            buffer = FrameBuffer(W, H, encoding)

            def payload_of(seq: int) -> bytearray:
                np.copyto(buffer.pixels, img if encoding == "rgb8" else img[:, :, ::-1])  # the producer writes in place
                return buffer.seal(seq=seq, stamp_ns=seq + 1, source="test")

        await send_until(pub, payload_of, got)
        payload, frame = got.items[0]
        assert (frame.width, frame.height, frame.encoding) == (W, H, encoding)
        rgb = frame.image()
        if encoding == "jpeg":
            assert np.abs(rgb.astype(int) - img).mean() < 20  # lossy
        else:
            assert np.array_equal(rgb, img) and np.array_equal(frame.image("bgr"), img[:, :, ::-1])
            # No copy after receipt: the image is a view of the very bytes zenoh handed over.
            assert np.shares_memory(rgb, np.frombuffer(payload, np.uint8)) and not rgb.flags.writeable
        if shm:
            assert pub.shm.sent >= 1 and sub.shm_received >= 1  # it really went through shared memory
        else:
            assert pub.shm is None and sub.shm_received == 0


async def test_shared_memory_falls_back_to_the_network_for_a_peer_without_it():
    img = image(1)
    async with peers(publisher_shm=True, subscriber_shm=False) as (pub, sub):
        got = Received()
        sub.subscribe_latest(KEY, got.decode)
        buffer = FrameBuffer(W, H, "rgb8")
        np.copyto(buffer.pixels, img)
        await send_until(pub, lambda seq: buffer.seal(seq=seq, stamp_ns=1), got)
        assert np.array_equal(got.items[0][1].image(), img)
        assert pub.shm.sent >= 1  # written into shared memory on the publisher's side ...
        assert sub.shm_received == 0  # ... and carried to this peer over the network by zenoh


async def test_a_full_shared_memory_pool_falls_back_to_the_network_says_so_and_counts_it(caplog):
    """Readers holding every buffer of a small pool: the next frames go over the network, logged once, counted."""
    img = image(2)
    port = free_port()
    sub_opts = BusOptions(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",))
    pub_opts = loopback_options(0, mode="peer", connect_ports=(port,))
    frame_bytes = W * H * 3
    sub = ZenohBus(zenoh_config(sub_opts), describe="sub", shm=True)
    pub = ZenohBus(zenoh_config(pub_opts), describe="pub", shm=True, shm_pool_bytes=2 * frame_bytes + 4096)
    async with sub, pub:
        await wait_for(lambda: bool(list(sub.session.info.peers_zid())), 10.0, "peers connected")
        got = Received()
        sub.subscribe_queued(KEY, got.decode, depth=64)
        held = [pub.shm.wrap(bytes(Frame.from_image(img, seq=i, stamp_ns=1).encode())) for i in range(4)]
        with caplog.at_level(logging.WARNING, logger="reflexnav.bus"):
            await send_until(pub, lambda seq: Frame.from_image(img, seq=seq, stamp_ns=1).encode(), got)
        assert np.array_equal(got.items[0][1].image(), img)  # over the network, intact
        counts = pub.shm_counts()
        assert counts["written"] >= 1 and counts["fallbacks"] >= 3, counts
        pool_full = [r for r in caplog.records if "shared-memory pool full" in r.getMessage()]
        assert len(pool_full) == 1, [r.getMessage() for r in caplog.records]  # rate-limited: one line, not one per frame
        del held
    off = ZenohBus(zenoh_config(BusOptions(mode="peer", connect=(), listen=())), shm=False)
    assert off.shm_counts() is None


def v1_frame(img: np.ndarray) -> bytes:
    """A frame as schema v1 put it on the wire: one msgpack map with the pixels inside."""
    return msgpack.packb({"v": 1, "seq": 1, "stamp_ns": 1, "width": W, "height": H, "encoding": "rgb8",
                          "data": img.tobytes(), "source": "old"}, use_bin_type=True)  # fmt: skip


def lies(img: np.ndarray) -> dict[str, tuple[bytes, str]]:
    good = bytes(Frame.from_image(img, seq=1, stamp_ns=1).encode())
    (header_len,) = struct.unpack_from("<I", good, 4)
    header = msgpack.unpackb(good[12 : 12 + header_len])
    bigger = msgpack.packb({**header, "size": header["size"] + 3})
    return {  # the old format first: of a burst of drops the bus logs the first with its reason
        "old format": (v1_frame(img), "old-format frame"),
        "truncated": (good[: len(good) - 100], "payload carries"),
        "size disagrees": (FRAME_MAGIC + struct.pack("<II", len(bigger), 12 + len(bigger)) + bigger + good[12 + header_len :], "header says"),
        "offset past the end": (good[:8] + struct.pack("<I", len(good) + 1) + good[12:], "do not fit"),
    }


def test_lying_payloads_are_message_errors():
    for name, (payload, why) in lies(image()).items():
        with pytest.raises(MessageError, match=why):
            Frame.decode(payload)


async def test_lying_frames_are_refused_with_a_reason_and_the_subscriber_keeps_running(caplog):
    caplog.set_level(logging.WARNING, logger="reflexnav.bus")
    img = image(2)
    async with peers() as (pub, sub):
        got = Received()
        frames = sub.subscribe_latest(KEY, got.decode)
        await send_until(pub, lambda seq: bytes(Frame.from_image(img, seq=seq, stamp_ns=1).encode()), got)
        bad = lies(img)
        for payload, _ in bad.values():
            pub.put(KEY, payload)
        await wait_for(lambda: sub.dropped[KEY] >= len(bad), 10.0, "every lie dropped")
        reasons = " ".join(str(getattr(r, "fields", {}).get("reason", "")) for r in caplog.records)
        assert "old-format frame" in reasons  # the first drop of the burst is logged with its reason
        before = len(got.items)
        await send_until(pub, lambda seq: bytes(Frame.from_image(img, seq=100 + seq, stamp_ns=1).encode()), got, before + 1)
        assert frames.latest().msg.seq >= 100  # and it goes on
