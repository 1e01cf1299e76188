"""Frame sources: what the camera service reads, chosen by ``--source``.

``--source`` spec                       source
--------------------------------------  ---------------------------------------------
``synthetic``                           :class:`SyntheticSource`, a rendered band (the default)
``uvc:0``, ``uvc:/dev/video0``          :class:`UvcSource`, a V4L2/UVC device in MJPEG (the Insta360 Air)
``video:FILE`` or a video file path     :class:`VideoSource`, any file OpenCV/FFmpeg reads
``images:DIR|GLOB`` or a dir/glob/image :class:`ImageSource`, image files in name order, looping

Each kind is an entry of :data:`SOURCES` with its own config
(:mod:`services.camera.configuration_sources`). ``read`` gives either an
HxWx3 uint8 image in the source's own channel ``order`` (``rgb`` for the
synthetic band, ``bgr`` for what OpenCV decodes), or a :class:`Jpeg` when
the source can hand over its frames still compressed (an MJPEG camera or
video, JPEG files): the camera service then decodes them itself, with
libjpeg-turbo, straight to RGB. Nothing is flipped forth and back. ``read`` blocks
until the next frame. Failures are :class:`SourceError` with a message that
names the source; the end of a finite source is :class:`SourceEnded`. A
``live`` source (a device) is reopened with backoff by :class:`Grabber`; any
other stops the service with its error.

:class:`Grabber` runs a source on its own thread and hands over only the
newest frame (the service never queues frames), paced at the source's
``period_s`` for files; a device paces itself.
"""

from __future__ import annotations

import glob
import logging
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

import cv2
import numpy as np

from common.clock import Backoff, Clock, SystemClock
from common.log import RateLimitedLog
from common.registry import Registry
from services.camera.configuration_sources import ImagesConfig, SyntheticConfig, UvcConfig, VideoConfig

log = logging.getLogger("camera")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
#: The Insta360 Air's USB id (modes 1472x736, 2176x1088, 3008x1504, both circles side by side, 30 fps).
INSTA360_AIR_USB_ID = "2e1a:1000"


@dataclass(frozen=True)
class Jpeg:
    """A frame still compressed: one JPEG file (bytes, or the 1-D uint8 array OpenCV hands over)."""

    data: bytes | np.ndarray


class SourceError(RuntimeError):
    """A source that cannot be opened or read; the message names it."""


class SourceEnded(SourceError):
    """A finite source (a video file without ``loop``) has no more frames."""


class Source(Protocol):
    #: Shown in logs and in ``Frame.source``.
    name: str
    #: A device: reopened with backoff on failure instead of stopping the service.
    live: bool
    #: Seconds between frames for playback (files); None when ``read`` paces itself.
    period_s: float | None
    #: What the frames are: ``fisheye`` (dual fisheye), ``equirect`` (a panorama) or ``band``.
    kind: str
    #: Channel order of the images ``read`` returns (a Jpeg decodes to RGB).
    order: str

    def open(self) -> None: ...

    def read(self) -> np.ndarray | Jpeg: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SourceContext:
    """What the service tells every source besides its own config."""

    #: What a camera or file gives: ``fisheye`` (dual fisheye, stitched) or ``equirect`` (a panorama).
    kind: str = "fisheye"
    band_width: int = 2000
    band_height: int = 500


# ---------------------------------------------------------------------------------------
# Sources
# ---------------------------------------------------------------------------------------


class SyntheticSource:
    """The synthetic band (services/camera/synthetic.py), for machines without a camera."""

    live = False
    kind = "band"
    order = "rgb"

    def __init__(self, config: SyntheticConfig, arg: str, ctx: SourceContext) -> None:
        self.name = "synthetic"
        self.period_s = 1.0 / config.rate_hz
        self._size = (ctx.band_width, ctx.band_height)
        self._band = None
        self._t0 = 0.0

    def open(self) -> None:
        from services.camera.synthetic import SyntheticBand

        self._band = SyntheticBand(*self._size)
        self._t0 = time.monotonic()

    def read(self) -> np.ndarray:
        assert self._band is not None, "open() first"
        return self._band.render(time.monotonic() - self._t0)  # RGB, as rendered

    def close(self) -> None:
        self._band = None


class UvcSource:
    """A UVC device through OpenCV's V4L2 backend, MJPEG at the requested mode.

    The MJPEG frames are taken still compressed (``CAP_PROP_CONVERT_RGB`` off)
    and decoded by the service with libjpeg-turbo; a device that does not
    hand them over that way is read decoded, in BGR.
    """

    live = True
    period_s = None

    def __init__(self, config: UvcConfig, arg: str, ctx: SourceContext) -> None:
        self.precheck(arg)
        self.device: int | str = int(arg) if arg.isdigit() else arg
        self.name = f"uvc:{arg}"
        self.kind = ctx.kind
        self.order = "bgr"
        self._config = config
        self._cap: cv2.VideoCapture | None = None
        self._compressed = False

    @staticmethod
    def precheck(arg: str) -> None:
        """What can be refused before opening: a missing device name (a missing device is retried)."""
        if not arg:
            raise SourceError("uvc: give a device, e.g. uvc:0 or uvc:/dev/video0")

    def _path(self) -> str:
        return f"/dev/video{self.device}" if isinstance(self.device, int) else str(self.device)

    def open(self) -> None:
        path = self._path()
        if os.name == "posix" and not os.path.exists(path):
            raise SourceError(
                f"{self.name}: no such device {path} (is the camera plugged in? the Insta360 Air is USB {INSTA360_AIR_USB_ID})"
            )
        cap = cv2.VideoCapture(self.device if isinstance(self.device, int) else path, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self.name}: {path} exists but cannot be opened (permissions? in use by another process?)")
        c = self._config
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height)
        cap.set(cv2.CAP_PROP_FPS, c.rate_hz)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame, not a queue of old ones
        got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if got != (c.width, c.height):
            log.warning(
                "device mode differs from the request",
                extra={"fields": {"source": self.name, "asked": f"{c.width}x{c.height}", "got": f"{got[0]}x{got[1]}"}},
            )
        self._compressed = bool(cap.set(cv2.CAP_PROP_CONVERT_RGB, 0))
        self._cap = cap

    def read(self) -> np.ndarray | Jpeg:
        if self._cap is None:
            raise SourceError(f"{self.name}: not open")
        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise SourceError(f"{self.name}: no frame (device disconnected?)")
        if self._compressed:
            if frame.ndim <= 2 and frame.size > 2 and frame.flat[0] == 0xFF and frame.flat[1] == 0xD8:
                return Jpeg(frame.reshape(-1))
            # Not MJPEG after all (a YUYV mode): let OpenCV decode from the next frame on.
            self._compressed = False
            self._cap.set(cv2.CAP_PROP_CONVERT_RGB, 1)
            log.info("device does not hand over MJPEG: decoding with OpenCV", extra={"fields": {"source": self.name}})
            return self.read()
        return frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class VideoSource:
    """A video file, played at its own rate (or ``rate_hz``), optionally looping.

    An MJPEG video's frames are handed over still compressed (OpenCV's raw
    packets), for the service's own JPEG decoder; any other codec is decoded
    by OpenCV, in BGR.
    """

    live = False
    order = "bgr"

    def __init__(self, config: VideoConfig, arg: str, ctx: SourceContext) -> None:
        if not arg:
            raise SourceError("video: give a file, e.g. video:recording.mp4")
        self.path = Path(arg)
        self.name = f"video:{arg}"
        self.kind = ctx.kind
        self._config = config
        self._cap: cv2.VideoCapture | None = None
        self.period_s: float | None = None
        self.frames_read = 0

    @staticmethod
    def precheck(arg: str) -> None:
        """Refuse, before the bus connects, a file that is missing or unreadable."""
        if not arg:
            raise SourceError("video: give a file, e.g. video:recording.mp4")
        path = Path(arg).expanduser()
        if not path.is_file():
            raise SourceError(f"video:{arg}: no such file")
        if not os.access(path, os.R_OK):
            raise SourceError(f"video:{arg}: not readable (permissions)")

    def open(self) -> None:
        self.precheck(str(self.path))
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self.name}: not a video OpenCV can read")
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise SourceError(f"{self.name}: no decodable frame (unreadable or empty video)")
        native = cap.get(cv2.CAP_PROP_FPS)
        fps = self._config.rate_hz or (native if native and 0 < native <= 1000 else 30.0)
        self.period_s = 1.0 / fps
        self._mjpeg = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") == b"MJPG"
        if self._mjpeg:  # reopen in raw-packet mode: every packet of an MJPEG stream is a JPEG file
            cap.release()
            cap = self._raw_capture()
            ok, first = cap.read()
        self._cap = cap
        self._pending: np.ndarray | None = first
        self.frames_read = 0

    def _raw_capture(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.set(cv2.CAP_PROP_FORMAT, -1):
            self._mjpeg = False
        return cap

    def _wrap(self, frame: np.ndarray) -> np.ndarray | Jpeg:
        return Jpeg(frame.reshape(-1)) if self._mjpeg else frame

    def read(self) -> np.ndarray | Jpeg:
        if self._cap is None:
            raise SourceError(f"{self.name}: not open")
        frame, self._pending = self._pending, None
        if frame is None:
            ok, frame = self._cap.read()
            if (not ok or frame is None) and self._config.loop:
                self._cap.release()  # reopening rewinds every container; seeking does not
                self._cap = self._raw_capture() if self._mjpeg else cv2.VideoCapture(str(self.path))
                ok, frame = self._cap.read()
            if not ok:
                frame = None
        if frame is None:
            raise SourceEnded(f"{self.name}: ended after {self.frames_read} frames")
        self.frames_read += 1
        return self._wrap(frame)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class ImageSource:
    """Image files (a folder, a glob, or one file) in name order, looping forever.

    JPEG files are handed over still compressed (their header is checked
    here), other images decoded by OpenCV in BGR. An image that does not
    decode is logged and skipped; a source none of whose images decode is an
    error.
    """

    live = False
    order = "bgr"

    def __init__(self, config: ImagesConfig, arg: str, ctx: SourceContext) -> None:
        if not arg:
            raise SourceError("images: give a folder, a glob or a file, e.g. images:frames/*.jpg")
        self.pattern = arg
        self.name = f"images:{arg}"
        self.kind = ctx.kind
        self.period_s = 1.0 / config.rate_hz
        self.paths: list[Path] = []
        self._next = 0
        self._bad: set[Path] = set()
        self._warn = RateLimitedLog(log)

    def _list(self) -> list[Path]:
        paths = _list_images(self.pattern)
        if paths is None:
            raise SourceError(f"{self.name}: no such folder or file")
        return paths

    @classmethod
    def precheck(cls, arg: str) -> None:
        """Refuse, before the bus connects, a folder, glob or file with no image in it."""
        if not arg:
            raise SourceError("images: give a folder, a glob or a file, e.g. images:frames/*.jpg")
        if not _list_images(arg):
            raise SourceError(f"images:{arg}: no image files ({', '.join(IMAGE_SUFFIXES)})")

    def open(self) -> None:
        self.paths = self._list()
        if not self.paths:
            raise SourceError(f"{self.name}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        self._next = 0
        self._bad = set()

    def read(self) -> np.ndarray:
        if not self.paths:
            raise SourceError(f"{self.name}: not open")
        for _ in range(len(self.paths)):
            path = self.paths[self._next]
            self._next = (self._next + 1) % len(self.paths)
            if path in self._bad:
                continue
            frame = _read_image(path)
            if frame is not None:
                return frame
            self._bad.add(path)
            self._warn.warning(str(path), "image does not decode: skipped", source=self.name, file=str(path))
        raise SourceError(f"{self.name}: none of its {len(self.paths)} image file(s) decodes")

    def close(self) -> None:
        self.paths = []


def _read_image(path: Path) -> np.ndarray | Jpeg | None:
    """A JPEG file as it is (when its header parses), any other image decoded by OpenCV; None if neither works."""
    if path.suffix.lower() in (".jpg", ".jpeg"):
        import simplejpeg

        try:
            data = path.read_bytes()
            simplejpeg.decode_jpeg_header(data)
            return Jpeg(data)
        except (OSError, ValueError):
            return None
    return cv2.imread(str(path), cv2.IMREAD_COLOR)


def _is_glob(s: str) -> bool:
    return any(ch in s for ch in "*?[")


def _list_images(pattern: str) -> list[Path] | None:
    """The files of a folder, glob or single file, in name order; None when the pattern names nothing."""
    p = Path(pattern).expanduser()
    if p.is_dir():
        return sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES and q.is_file())
    if _is_glob(pattern):
        return sorted(Path(q) for q in glob.glob(os.path.expanduser(pattern)) if Path(q).is_file())
    if p.is_file():
        return [p]
    return None


#: ``--source`` kind → source class and its config (backends by registry).
SOURCES = Registry("camera source")
SOURCES.add("synthetic", SyntheticConfig, "services.camera.sources:SyntheticSource", "a rendered band, no camera needed")
SOURCES.add("uvc", UvcConfig, "services.camera.sources:UvcSource", "a V4L2/UVC device in MJPEG (the Insta360 Air)")
SOURCES.add("video", VideoConfig, "services.camera.sources:VideoSource", "a video file OpenCV/FFmpeg reads")
SOURCES.add("images", ImagesConfig, "services.camera.sources:ImageSource", "image files in name order, looping")

_SCHEME = re.compile(r"^([a-z]+):(.*)$")


def parse_source(spec: str) -> tuple[str, str]:
    """``--source`` → (scheme, argument); a bare path is an image folder/glob/file or a video.

    Raises ValueError for an unknown scheme or an empty spec.
    """
    spec = spec.strip()
    if not spec:
        raise ValueError("empty source (synthetic, uvc:N, video:FILE, images:DIR_OR_GLOB, or a path)")
    if spec in SOURCES:
        return spec, ""
    m = _SCHEME.match(spec)
    if m and m.group(1) in SOURCES:
        return m.group(1), m.group(2)
    if m and len(m.group(1)) > 1:  # "c:..." could be a Windows drive; longer words are typos
        raise ValueError(f"source {spec!r}: unknown kind {m.group(1)!r}; one of {', '.join(SOURCES.names())}")
    p = Path(spec)
    if p.is_dir() or _is_glob(spec) or p.suffix.lower() in IMAGE_SUFFIXES:
        return "images", spec
    return "video", spec


def source_kind(spec: str) -> str:
    """The registry entry ``--source spec`` selects (ValueError when none)."""
    return parse_source(spec)[0]


def precheck_source(spec: str) -> None:
    """Refuse what can be refused before anything opens (a missing file, an empty folder): SourceError."""
    scheme, arg = parse_source(spec)
    check = getattr(SOURCES[scheme].load(), "precheck", None)
    if check is not None:
        check(arg)


def make_source(spec: str, config: Any = None, ctx: SourceContext | None = None) -> Source:
    """The source ``spec`` names, with its own ``config`` (its kind's config class; None = its defaults)."""
    scheme, arg = parse_source(spec)
    return SOURCES.build(scheme, config if config is not None else SOURCES[scheme].config(), arg, ctx or SourceContext())


# ---------------------------------------------------------------------------------------
# The grabber thread
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Grabbed:
    """One frame off the source, stamped (wall clock, ns) when it was read."""

    #: An image in the source's channel ``order``, or a frame still compressed.
    image: np.ndarray | Jpeg
    stamp_ns: int
    index: int
    order: str = "bgr"


class Grabber:
    """Reads a source on its own thread; calls ``deliver`` with each frame, ``fail`` once on a fatal error.

    A live source that fails to open or read is closed and reopened after a
    :class:`Backoff` delay, logged each time, delivering nothing meanwhile
    (consumers see staleness, not old frames). For any other source the
    first error is fatal: ``fail(exc)`` is called and the thread ends.
    ``deliver`` runs on the grabber thread and must not block.
    """

    def __init__(
        self,
        source: Source,
        deliver: Callable[[Grabbed], None],
        fail: Callable[[BaseException], None],
        *,
        clock: Clock | None = None,
        backoff: Backoff | None = None,
    ) -> None:
        self.source = source
        self._deliver = deliver
        self._fail = fail
        self._clock = clock or SystemClock()
        self._backoff = backoff or Backoff()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"grabber {source.name}", daemon=True)
        #: Attempts to open the source, successful or not.
        self.open_attempts = 0
        self.frames = 0

    def __enter__(self) -> Grabber:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if not self._session():
                    return
        except BaseException as exc:  # a bug must reach the service, not die silently on a thread
            self._fail(exc)

    def _retry_or_fail(self, exc: SourceError, what: str) -> bool:
        """True to try again (live source), False after reporting a fatal error."""
        if not self.source.live:
            self._fail(exc)
            return False
        delay = self._backoff.next()
        log.error(f"{what}; retrying", extra={"fields": {"source": self.source.name, "reason": str(exc), "retry_in_s": delay}})
        self._stop.wait(delay)
        return not self._stop.is_set()

    def _session(self) -> bool:
        """Open, read until failure; False when the grabber should end."""
        src = self.source
        self.open_attempts += 1
        try:
            src.open()
        except SourceError as exc:
            return self._retry_or_fail(exc, "cannot open camera source")
        log.info("source open", extra={"fields": {"source": src.name, "kind": src.kind}})
        try:
            next_t = time.monotonic()
            first = True
            while not self._stop.is_set():
                try:
                    image = src.read()
                except SourceEnded as exc:
                    self._fail(exc)
                    return False
                except SourceError as exc:
                    return self._retry_or_fail(exc, "camera source failed")
                stamp = self._clock.time_ns()
                if first:
                    self._backoff.reset()
                    first = False
                self.frames += 1
                self._deliver(Grabbed(image, stamp, self.frames, src.order))
                if src.period_s:
                    next_t += src.period_s
                    wait = next_t - time.monotonic()
                    if wait < 0:  # fell behind: restart the grid rather than race
                        next_t = time.monotonic()
                    elif self._stop.wait(wait):
                        break
            return False
        finally:
            src.close()
