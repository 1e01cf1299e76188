"""CLIP scorer: per-sector image-text similarity on ``scores/clip``.

Reads:     ``frames/equirect`` (newest only), ``cmd/instruction`` (current).
Publishes: ``scores/clip`` (Scores, latest-only).
Settings:  see ``python -m services.clip --help``.

This version runs the scorer's loop (newest frame, at most ``max_rate_hz``,
current instruction) without a model; the open_clip backend is the scorers
issue's work, and until then nothing is published on ``scores/clip``.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

from common.bus import Bus
from common.messages import Frame
from common.settings import Settings as _Base
from common.settings import setting

log = logging.getLogger("clip")


@dataclass(frozen=True)
class Settings(_Base):
    max_rate_hz: float = setting(12.0, "scoring rate cap (paper preset: 12)", min=0.1, max=1000.0)


async def main(settings: Settings, bus: Bus) -> None:
    frames = bus.subscribe_latest(bus.keys.frames_equirect, Frame.decode)
    await frames.next()
    log.warning("no scoring backend in this version: frames are not scored")
    await asyncio.Event().wait()
