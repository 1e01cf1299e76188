"""Camera service: publishes the equirectangular band on ``frames/equirect``.

Reads:     nothing from the bus (the camera device, file or synthetic source).
Publishes: ``frames/equirect`` (Frame, latest-only, at up to ``max_rate_hz``).
Settings:  see ``python -m services.camera --help``.

This version renders a synthetic band; the Insta360 Air device, file and
folder sources and the dual-fisheye stitching are the camera issue's work.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from common.bus import Bus
from common.clock import ticks
from common.messages import ENCODINGS, Frame
from common.settings import Settings as _Base
from common.settings import setting
from services.camera.synthetic import SyntheticBand

log = logging.getLogger("camera")


@dataclass(frozen=True)
class Settings(_Base):
    source: str = setting("synthetic", "frame source", choices=("synthetic",))
    max_rate_hz: float = setting(15.0, "publishing rate cap", min=0.1, max=240.0)
    width: int = setting(2000, "band width in pixels", min=16, max=16384)
    height: int = setting(500, "band height in pixels", min=4, max=16384)
    encoding: str = setting("rgb8", "frame encoding: rgb8 on one host, jpeg across hosts", choices=ENCODINGS)
    jpeg_quality: int = setting(90, "JPEG quality when encoding is jpeg", min=1, max=100)


async def main(settings: Settings, bus: Bus) -> None:
    source = SyntheticBand(settings.width, settings.height)
    pub = bus.publisher(bus.keys.frames_equirect)
    start = bus.clock.monotonic_ns()
    async for seq in ticks(settings.max_rate_hz, bus.clock):
        image = source.render((bus.clock.monotonic_ns() - start) / 1e9)
        pub.put(
            Frame.from_image(
                image,
                seq=seq,
                stamp_ns=bus.clock.time_ns(),
                encoding=settings.encoding,
                jpeg_quality=settings.jpeg_quality,
                source="synthetic",
            )
        )
