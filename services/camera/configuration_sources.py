"""Settings of the camera's frame sources, beside the sources (``--source KIND:ARG``).

The kind in ``--source`` (``synthetic``, ``uvc:0``, ``video:FILE``,
``images:DIR``, or a bare path) picks the entry; each entry's own flags are
``--<kind>-<field>`` (``--uvc-width``, ``--video-loop``). Light on purpose:
no OpenCV here.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.settings import Settings, setting


@dataclass(frozen=True)
class SyntheticConfig(Settings):
    rate_hz: float = setting(15.0, "frames rendered per second", min=0.1, max=1000.0)


@dataclass(frozen=True)
class UvcConfig(Settings):
    width: int = setting(2176, "UVC mode width (Insta360 Air: 1472, 2176, 3008)", min=16, max=16384)
    height: int = setting(1088, "UVC mode height (Insta360 Air: 736, 1088, 1504)", min=16, max=16384)
    rate_hz: float = setting(30.0, "UVC frame rate to ask for", min=1.0, max=240.0)


@dataclass(frozen=True)
class VideoConfig(Settings):
    rate_hz: float = setting(0.0, "playback rate; 0 = the video's own rate", min=0.0, max=1000.0)
    loop: bool = setting(False, "restart the video at its end (else the service stops there)")


@dataclass(frozen=True)
class ImagesConfig(Settings):
    rate_hz: float = setting(30.0, "playback rate (the folder loops)", min=0.1, max=1000.0)
