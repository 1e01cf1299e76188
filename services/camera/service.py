"""Camera service: the robot's 360° camera to the ``frames/equirect`` band.

Reads:     nothing from the bus; frames from ``--source`` (see sources.py):
           ``synthetic`` (default, no camera needed), ``uvc:0`` (the
           Insta360 Air, MJPEG), a video file, an image folder or glob.
Publishes: ``frames/equirect`` (Frame, latest-only: the newest frame at up
           to ``max_rate_hz``, never a queue; ``stamp_ns`` = capture time;
           ``--encoding raw`` (rgb8 or bgr8, the source's own channel order:
           nothing is flipped) on one host, ``jpeg`` across hosts);
           ``frames/fisheye`` (Frame, JPEG of the raw camera frame) at
           ``fisheye_rate_hz`` when that is above 0, for debugging.
Settings:  see :class:`Settings` or ``python -m services.camera --help``;
           each source kind's own flags (``--uvc-*``, ``--video-*``,
           ``--images-*``, ``--synthetic-*``) are in configuration_sources.py;
           the calibration file format is in docs/camera.md.

A dual-fisheye frame is stitched to the band with maps precomputed from the
calibration when the first frame shows the camera's size (stitch.py); an
``--input equirect`` frame is resampled the same way; the synthetic band
passes through. A live device that fails is reopened with backoff while
nothing is published (consumers see staleness, not old frames); a file
source that cannot be opened, or ends, stops the service with a one-line
error and exit status 1. A frame of the wrong size or type is logged and
skipped. ``python -m services.camera calibrate`` fits the alignment warps
(calibrate.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import Bus, Publisher
from common.clock import Backoff, RateCap
from common.log import RateLimitedLog
from common.messages import Frame, FrameBuffer
from common.settings import Settings as _Base
from common.settings import SettingsError, backend, backend_config, setting
from services.camera.calibration import Calibration, CalibrationError
from services.camera.sources import (
    SOURCES,
    Grabbed,
    Jpeg,
    Grabber,
    SourceContext,
    SourceEnded,
    SourceError,
    make_source,
    precheck_source,
    source_kind,
)
from services.camera.stitch import BandGeometry, EquirectResampler, FisheyeStitcher, FrameSizeError, Passthrough, band_maker

log = logging.getLogger("camera")

TWO_PI = 2 * math.pi


@dataclass(frozen=True)
class Settings(_Base):
    source: str = backend(
        SOURCES, "synthetic", "frame source: synthetic | uvc:N | uvc:/dev/videoN | video:FILE | images:DIR_OR_GLOB | a path",
        select=source_kind,
    )
    source_config: Any = backend_config("source")
    input: str = setting(
        "fisheye", "what a camera/file source gives: fisheye (dual fisheye, stitched) or equirect (a panorama)",
        choices=("fisheye", "equirect"),
    )
    calibration: str = setting("", "calibration file (JSON, or YAML with PyYAML); empty = an ideal Insta360 Air")
    width: int = setting(2000, "band width in pixels (the panorama is width x width/2)", min=16, max=16384)
    height: int = setting(500, "band height in pixels", min=4, max=8192)
    band_row_start: int = setting(-1, "first panorama row of the band; -1 centres it (250 for 2000x500)", min=-1, max=8192)
    yaw_offset_rad: float = setting(
        0.0, "robot yaw of the front lens's axis, added to the calibration file's yaw_offset_rad", min=-TWO_PI, max=TWO_PI
    )
    max_rate_hz: float = setting(15.0, "publishing rate cap", min=0.1, max=240.0)
    encoding: str = setting(
        "raw", "frame encoding: raw pixels in the camera's channel order (rgb8/bgr8) on one host, jpeg across hosts",
        choices=("raw", "jpeg"),
    )
    jpeg_quality: int = setting(90, "JPEG quality when encoding is jpeg", min=1, max=100)
    fisheye_rate_hz: float = setting(0.0, "also publish the raw frame as JPEG on frames/fisheye at this rate; 0 = off", min=0.0, max=60.0)
    retry_max_s: float = setting(5.0, "longest wait between attempts to reopen a live device", min=0.05, max=300.0)

    def check(self) -> None:
        # A file that is missing, or a folder without images, is refused here: before the bus connects.
        try:
            precheck_source(self.source)
        except SourceError as exc:
            raise SettingsError(f"source: {exc}") from None
        if self.calibration and not Path(self.calibration).expanduser().is_file():
            raise SettingsError(f"calibration: no such file: {self.calibration}")
        try:
            self.band()
        except ValueError as exc:
            raise SettingsError(f"width/height/band_row_start: {exc}") from None

    def band(self) -> BandGeometry:
        return BandGeometry(self.width, self.height, None if self.band_row_start < 0 else self.band_row_start)

    def source_context(self) -> SourceContext:
        return SourceContext(kind=self.input, band_width=self.width, band_height=self.height)

    def load_calibration(self) -> Calibration:
        return Calibration.load(self.calibration) if self.calibration else Calibration()


# ---------------------------------------------------------------------------------------
# Per-frame work (no bus)
# ---------------------------------------------------------------------------------------


class Pipeline:
    """A source frame to a ``frames/equirect`` payload: decode, stitch (or resample), encode.

    One path, in the source's own channel order: a compressed frame is
    decoded by libjpeg-turbo straight to RGB (fast DCT and upsampling) into a
    reused buffer; the band maker writes the band straight into the payload
    that travels (:class:`common.messages.FrameBuffer`, ``rgb8`` or ``bgr8``
    by the order), or into a scratch band that is JPEG-encoded. The maps are
    built from the first frame's size (the heavy part, done once); a later
    frame of another size or type is logged (rate-limited) and skipped. Not
    thread-safe: one frame at a time, and each payload must be handed to the
    bus before the next frame is processed (the buffer is reused).
    """

    def __init__(self, settings: Settings, calibration: Calibration, source_name: str, source_kind: str) -> None:
        self.settings = settings
        self.calibration = calibration
        self.source_name = source_name[:256]
        self.kind = source_kind
        self.band = settings.band()
        self.maker: FisheyeStitcher | EquirectResampler | Passthrough | None = None
        self._out = np.empty(self.band.shape, np.uint8)
        self._raw: dict[str, FrameBuffer] = {}
        self._decoded: np.ndarray | None = None
        self._warn = RateLimitedLog(log)
        self.skipped = 0

    def _build(self, image: np.ndarray) -> None:
        h, w = image.shape[:2]
        t0 = time.perf_counter()
        self.maker = band_maker(self.kind, self.calibration, (w, h), self.band, self.settings.yaw_offset_rad)
        log.info(
            "band maker ready",
            extra={"fields": {"kind": self.kind, "input": f"{w}x{h}", "band": f"{self.band.width}x{self.band.height}",
                              "rows": f"{self.band.row_start}..{self.band.row_start + self.band.height - 1}",  # type: ignore[operator]
                              "build_ms": round((time.perf_counter() - t0) * 1e3)}},
        )

    def decode(self, grabbed: Grabbed) -> tuple[np.ndarray, str] | None:
        """The source frame as an image and its channel order; a JPEG is decoded to RGB. None (logged) if it does not."""
        if not isinstance(grabbed.image, Jpeg):
            return grabbed.image, grabbed.order
        import simplejpeg

        data = grabbed.image.data
        try:
            height, width, _, _ = simplejpeg.decode_jpeg_header(data)
            if self._decoded is None or self._decoded.shape != (height, width, 3):
                self._decoded = np.empty((height, width, 3), np.uint8)
            simplejpeg.decode_jpeg(data, colorspace="RGB", fastdct=True, fastupsample=True, buffer=self._decoded)
        except ValueError as exc:
            return self._skip(f"JPEG frame does not decode ({exc})")
        return self._decoded, "rgb"

    def make_band(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray | None:
        """The band of one source frame (into ``out`` if given), or None (logged) when the frame does not fit."""
        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            return self._skip(f"expected HxWx3 uint8, got {getattr(image, 'shape', '?')} {getattr(image, 'dtype', type(image).__name__)}")
        if self.maker is None:
            self._build(image)
        assert self.maker is not None
        try:
            return self.maker(image, self._out if out is None else out)
        except FrameSizeError as exc:
            return self._skip(str(exc))

    def _skip(self, reason: str) -> None:
        self.skipped += 1
        self._warn.warning("skip", "frame skipped", source=self.source_name, reason=reason, skipped=self.skipped)
        return None

    def process(self, grabbed: Grabbed, seq: int) -> bytes | bytearray | None:
        """The payload of ``frames/equirect`` for one source frame, or None when it is skipped."""
        decoded = self.decode(grabbed)
        if decoded is None:
            return None
        image, order = decoded
        s = self.settings
        if s.encoding == "jpeg":
            band = self.make_band(image)
            if band is None:
                return None
            return Frame.from_image(
                band, seq=seq, stamp_ns=grabbed.stamp_ns, encoding="jpeg", order=order, jpeg_quality=s.jpeg_quality,
                source=self.source_name,
            ).encode()  # fmt: skip
        encoding = "rgb8" if order == "rgb" else "bgr8"
        buffer = self._raw.get(encoding)
        if buffer is None:
            buffer = self._raw[encoding] = FrameBuffer(self.band.width, self.band.height, encoding)
        if self.make_band(image, buffer.pixels) is None:
            return None
        return buffer.seal(seq=seq, stamp_ns=grabbed.stamp_ns, source=self.source_name)

    def fisheye(self, grabbed: Grabbed, seq: int) -> bytes | None:
        """The raw frame as JPEG, for ``frames/fisheye`` (a compressed frame goes as it came)."""
        if isinstance(grabbed.image, Jpeg):
            import simplejpeg

            data = bytes(grabbed.image.data)
            try:
                height, width, _, _ = simplejpeg.decode_jpeg_header(data)
            except ValueError:
                return None
            return Frame(seq, grabbed.stamp_ns, width, height, "jpeg", data, self.source_name).encode()
        return Frame.from_image(
            grabbed.image, seq=seq, stamp_ns=grabbed.stamp_ns, encoding="jpeg", order=grabbed.order,
            jpeg_quality=self.settings.jpeg_quality, source=self.source_name,
        ).encode()  # fmt: skip


# ---------------------------------------------------------------------------------------
# The service
# ---------------------------------------------------------------------------------------


class _Newest:
    """The grabber thread's newest frame (or its fatal error), handed to the event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._lock = threading.Lock()
        self._item: Grabbed | None = None
        self._error: BaseException | None = None
        self._event = asyncio.Event()
        #: Frames replaced by a newer one before the loop took them.
        self.dropped = 0

    def _wake(self) -> None:
        with contextlib.suppress(RuntimeError):  # loop closed during shutdown
            self._loop.call_soon_threadsafe(self._event.set)

    def put(self, item: Grabbed) -> None:
        with self._lock:
            if self._item is not None:
                self.dropped += 1
            self._item = item
        self._wake()

    def fail(self, exc: BaseException) -> None:
        with self._lock:
            self._error = exc
        self._wake()

    async def wait(self) -> None:
        """Until a frame or an error is there."""
        while True:
            with self._lock:
                if self._item is not None or self._error is not None:
                    return
            self._event.clear()
            await self._event.wait()

    def take(self) -> Grabbed | None:
        """The newest frame (None if none); raises the source's fatal error."""
        with self._lock:
            item, self._item = self._item, None
            if item is None and self._error is not None:
                raise self._error
            return item


def _fatal(what: str, exc: Exception) -> SystemExit:
    log.error(what, extra={"fields": {"reason": str(exc)}})
    return SystemExit(1)


async def main(settings: Settings, bus: Bus) -> None:
    try:
        calibration = settings.load_calibration()
        source = make_source(settings.source, settings.source_config, settings.source_context())
    except (CalibrationError, SourceError) as exc:
        raise _fatal("camera cannot start", exc) from None
    pipeline = Pipeline(settings, calibration, source.name, source.kind)
    pub = bus.publisher(bus.keys.frames_equirect)
    fisheye_pub = bus.publisher(bus.keys.frames_fisheye) if settings.fisheye_rate_hz > 0 else None
    inbox = _Newest(asyncio.get_running_loop())
    grabber = Grabber(source, inbox.put, inbox.fail, clock=bus.clock, backoff=Backoff(0.25, settings.retry_max_s))
    with grabber:
        try:
            await _publish(settings, bus, pipeline, inbox, pub, fisheye_pub)
        except SourceEnded as exc:
            raise _fatal("camera source ended", exc) from None
        except (SourceError, CalibrationError) as exc:
            raise _fatal("camera source failed", exc) from None


async def _publish(
    settings: Settings, bus: Bus, pipeline: Pipeline, inbox: _Newest, pub: Publisher, fisheye_pub: Publisher | None
) -> None:
    """The newest frame, at most ``max_rate_hz`` times a second, until cancelled."""
    clock = bus.clock
    cap = RateCap(settings.max_rate_hz, clock)
    fisheye_period_ns = int(1e9 / settings.fisheye_rate_hz) if fisheye_pub is not None else 0
    last_fisheye_ns: int | None = None
    seq = fisheye_seq = 0
    while True:
        await inbox.wait()
        await cap.wait()
        grabbed = inbox.take()
        if grabbed is None:
            continue
        last_ns = clock.monotonic_ns()
        payload = await asyncio.to_thread(pipeline.process, grabbed, seq)
        if payload is not None:
            pub.put(payload)
            seq += 1
        if fisheye_pub is not None and (last_fisheye_ns is None or last_ns - last_fisheye_ns >= fisheye_period_ns):
            last_fisheye_ns = last_ns
            raw = await asyncio.to_thread(pipeline.fisheye, grabbed, fisheye_seq)
            if raw is not None:
                fisheye_pub.put(raw)
                fisheye_seq += 1
