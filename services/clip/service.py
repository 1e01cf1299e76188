"""CLIP scorer: per-sector image-text similarity on ``scores/clip``.

Reads:     ``frames/equirect`` (newest only; ``*/frames/equirect`` with
           ``--namespace '*'``), ``cmd/instruction`` (current, per robot).
Publishes: ``scores/clip`` (Scores: s_i, a_i, sector yaws, frame seq and
           stamp, instruction id, compute time), under each robot's namespace.
Settings:  ``clip_backend`` (open_clip) and its own settings beside it
           (services/clip/configuration_open_clip.py: ``--clip-model``
           ViT-B-32, ``--clip-pretrained`` openai: a hub tag, a local
           checkpoint file or folder, or ``random``; ``--clip-model-config``,
           ``--clip-cache-dir``), ``device`` (auto|cpu|cuda[:N]|mps),
           ``threads``, ``precision`` (auto = fp16 on CUDA, fp32 elsewhere),
           ``n_split`` (8, paper), ``overlap`` (0.25), ``fit`` (squash|pad),
           ``max_rate_hz`` (12, paper); ``python -m services.clip --help``
           lists them with defaults.

The model is loaded once at start, in a worker thread; if it cannot be (no
weights offline, a missing file), the service logs why and how to provide
weights, and exits with status 2. The loop itself (newest frame, rate cap,
current instruction, stop, stale results, NaN rejection, publishing) is
:func:`common.scorer.run_scorer`; the model is :mod:`services.clip.model`,
the backends are :data:`services.clip.backend.CLIP_BACKENDS`.
Details and figures: docs/clip.md.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Any

from common.bus import Bus
from common.keys import SCORES_CLIP
from common.messages import MAX_SECTORS
from common.runtime import RuntimeSettings, apply_threads
from common.scorer import EXIT_NO_MODEL, ModelUnavailable, run_scorer
from common.settings import SettingsError, backend, backend_config, setting
from services.clip.backend import CLIP_BACKENDS, ClipContext
from services.clip.crops import FIT_MODES

log = logging.getLogger("clip")


@dataclass(frozen=True)
class Settings(RuntimeSettings):
    clip_backend: str = backend(CLIP_BACKENDS, "open_clip", "model backend")
    clip_backend_config: Any = backend_config("clip_backend")
    n_split: int = setting(8, "number of sectors N (paper: 8)", min=1, max=MAX_SECTORS)
    overlap: float = setting(0.25, "sector widening on each side, as a fraction of W/N", min=0.0, max=2.0)
    fit: str = setting("squash", "fit a crop to the square input: squash (resize) or pad (keep aspect)", choices=FIT_MODES)
    max_rate_hz: float = setting(12.0, "scoring rate cap (paper preset: 12)", min=0.1, max=1000.0)

    def check(self) -> None:
        super().check()
        most = 0.5 * (self.n_split - 1) + 0.5  # common.sectors.sector_columns' limit
        if self.overlap > most:
            raise SettingsError(f"overlap: {self.overlap} is above {most} for n_split={self.n_split}")

    def context(self, bus: Any = None) -> ClipContext:
        return ClipContext(self.n_split, self.overlap, self.fit, self.device, self.precision, bus)


async def load_model(settings: Settings, bus: Any = None) -> Any:
    """The SectorModel of ``settings.clip_backend``, loaded in a worker thread; raises ModelUnavailable."""
    t0 = time.perf_counter()
    apply_threads(settings.threads)
    model = await asyncio.to_thread(
        CLIP_BACKENDS.build, settings.clip_backend, settings.clip_backend_config, settings.context(bus)
    )
    log.info(
        "model loaded",
        extra={"fields": {"model": model.name, **model.describe(), "load_s": round(time.perf_counter() - t0, 2)}},
    )
    return model


async def main(settings: Settings, bus: Bus) -> None:
    try:
        model = await load_model(settings, bus)
    except ModelUnavailable as exc:
        log.error("cannot load the CLIP model: %s", exc)
        raise SystemExit(EXIT_NO_MODEL) from None
    await run_scorer(bus, model, scores_key=SCORES_CLIP, n_split=settings.n_split, max_rate_hz=settings.max_rate_hz, log=log)
