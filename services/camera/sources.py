"""Frame sources: what the camera service reads, chosen by ``--source``.

``--source`` spec                       source
--------------------------------------  ---------------------------------------------
``synthetic``                           :class:`SyntheticSource`, a rendered band (the default)
``uvc:0``, ``uvc:/dev/video0``          :class:`UvcSource`, a V4L2/UVC device in MJPEG (the Insta360 Air)
``video:FILE`` or a video file path     :class:`VideoSource`, any file OpenCV/FFmpeg reads
``images:DIR|GLOB`` or a dir/glob/image :class:`ImageSource`, image files in name order, looping

Every source gives HxWx3 uint8 frames in OpenCV's BGR order; ``read`` blocks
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
from typing import Callable, Protocol

import cv2
import numpy as np

from common.clock import Backoff, Clock, SystemClock
from common.log import RateLimitedLog

log = logging.getLogger("camera")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
#: The Insta360 Air's USB id (modes 1472x736, 2176x1088, 3008x1504, both circles side by side, 30 fps).
INSTA360_AIR_USB_ID = "2e1a:1000"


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

    def open(self) -> None: ...

    def read(self) -> np.ndarray: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SourceOptions:
    """What the service's settings say about sources (flags live in service.Settings)."""

    kind: str = "fisheye"
    fps: float = 0.0
    loop: bool = False
    capture_width: int = 2176
    capture_height: int = 1088
    capture_fps: float = 30.0
    band_width: int = 2000
    band_height: int = 500
    synthetic_rate_hz: float = 15.0


# ---------------------------------------------------------------------------------------
# Sources
# ---------------------------------------------------------------------------------------


class SyntheticSource:
    """The synthetic band (services/camera/synthetic.py), for machines without a camera."""

    live = False
    kind = "band"

    def __init__(self, arg: str, opts: SourceOptions) -> None:
        self.name = "synthetic"
        self.period_s = 1.0 / (opts.fps or opts.synthetic_rate_hz)
        self._size = (opts.band_width, opts.band_height)
        self._band = None
        self._t0 = 0.0

    def open(self) -> None:
        from services.camera.synthetic import SyntheticBand

        self._band = SyntheticBand(*self._size)
        self._t0 = time.monotonic()

    def read(self) -> np.ndarray:
        assert self._band is not None, "open() first"
        rgb = self._band.render(time.monotonic() - self._t0)
        return np.ascontiguousarray(rgb[:, :, ::-1])

    def close(self) -> None:
        self._band = None


class UvcSource:
    """A UVC device through OpenCV's V4L2 backend, MJPEG at the requested mode."""

    live = True
    period_s = None

    def __init__(self, arg: str, opts: SourceOptions) -> None:
        if not arg:
            raise SourceError("uvc: give a device, e.g. uvc:0 or uvc:/dev/video0")
        self.device: int | str = int(arg) if arg.isdigit() else arg
        self.name = f"uvc:{arg}"
        self.kind = opts.kind
        self._opts = opts
        self._cap: cv2.VideoCapture | None = None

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
        o = self._opts
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, o.capture_width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, o.capture_height)
        cap.set(cv2.CAP_PROP_FPS, o.capture_fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame, not a queue of old ones
        got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if got != (o.capture_width, o.capture_height):
            log.warning(
                "device mode differs from the request",
                extra={"fields": {"source": self.name, "asked": f"{o.capture_width}x{o.capture_height}", "got": f"{got[0]}x{got[1]}"}},
            )
        self._cap = cap

    def read(self) -> np.ndarray:
        if self._cap is None:
            raise SourceError(f"{self.name}: not open")
        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise SourceError(f"{self.name}: no frame (device disconnected?)")
        return frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class VideoSource:
    """A video file, played at its own rate (or ``fps``), optionally looping."""

    live = False

    def __init__(self, arg: str, opts: SourceOptions) -> None:
        if not arg:
            raise SourceError("video: give a file, e.g. video:recording.mp4")
        self.path = Path(arg)
        self.name = f"video:{arg}"
        self.kind = opts.kind
        self._opts = opts
        self._cap: cv2.VideoCapture | None = None
        self.period_s: float | None = None
        self.frames_read = 0

    def open(self) -> None:
        if not self.path.is_file():
            raise SourceError(f"{self.name}: no such file")
        if not os.access(self.path, os.R_OK):
            raise SourceError(f"{self.name}: not readable (permissions)")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self.name}: not a video OpenCV can read")
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise SourceError(f"{self.name}: no decodable frame (unreadable or empty video)")
        native = cap.get(cv2.CAP_PROP_FPS)
        fps = self._opts.fps or (native if native and 0 < native <= 1000 else 30.0)
        self.period_s = 1.0 / fps
        self._cap = cap
        self._pending: np.ndarray | None = first
        self.frames_read = 0

    def read(self) -> np.ndarray:
        if self._cap is None:
            raise SourceError(f"{self.name}: not open")
        frame, self._pending = self._pending, None
        if frame is None:
            ok, frame = self._cap.read()
            if (not ok or frame is None) and self._opts.loop:
                self._cap.release()  # reopening rewinds every container; seeking does not
                self._cap = cv2.VideoCapture(str(self.path))
                ok, frame = self._cap.read()
            if not ok:
                frame = None
        if frame is None:
            raise SourceEnded(f"{self.name}: ended after {self.frames_read} frames")
        self.frames_read += 1
        return frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class ImageSource:
    """Image files (a folder, a glob, or one file) in name order, looping forever.

    An image that does not decode is logged and skipped; a source none of
    whose images decode is an error.
    """

    live = False

    def __init__(self, arg: str, opts: SourceOptions) -> None:
        if not arg:
            raise SourceError("images: give a folder, a glob or a file, e.g. images:frames/*.jpg")
        self.pattern = arg
        self.name = f"images:{arg}"
        self.kind = opts.kind
        self.period_s = 1.0 / (opts.fps or 30.0)
        self.paths: list[Path] = []
        self._next = 0
        self._bad: set[Path] = set()
        self._warn = RateLimitedLog(log)

    def _list(self) -> list[Path]:
        p = Path(self.pattern)
        if p.is_dir():
            return sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES and q.is_file())
        if _is_glob(self.pattern):
            return sorted(Path(q) for q in glob.glob(self.pattern) if Path(q).is_file())
        if p.is_file():
            return [p]
        raise SourceError(f"{self.name}: no such folder or file")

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
            frame = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if frame is not None:
                return frame
            self._bad.add(path)
            self._warn.warning(str(path), "image does not decode: skipped", source=self.name, file=str(path))
        raise SourceError(f"{self.name}: none of its {len(self.paths)} image file(s) decodes")

    def close(self) -> None:
        self.paths = []


def _is_glob(s: str) -> bool:
    return any(ch in s for ch in "*?[")


#: ``--source`` scheme → source class (backends by registry).
SOURCES: dict[str, Callable[[str, SourceOptions], Source]] = {
    "synthetic": SyntheticSource,
    "uvc": UvcSource,
    "video": VideoSource,
    "images": ImageSource,
}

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
        raise ValueError(f"source {spec!r}: unknown kind {m.group(1)!r}; one of {', '.join(SOURCES)}")
    p = Path(spec)
    if p.is_dir() or _is_glob(spec) or p.suffix.lower() in IMAGE_SUFFIXES:
        return "images", spec
    return "video", spec


def make_source(spec: str, opts: SourceOptions) -> Source:
    scheme, arg = parse_source(spec)
    return SOURCES[scheme](arg, opts)


# ---------------------------------------------------------------------------------------
# The grabber thread
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Grabbed:
    """One frame off the source, stamped (wall clock, ns) when it was read."""

    image: np.ndarray
    stamp_ns: int
    index: int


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
                self._deliver(Grabbed(image, stamp, self.frames))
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
