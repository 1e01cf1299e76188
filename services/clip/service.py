"""CLIP scorer: per-sector image-text similarity on ``scores/clip``.

Reads:     ``frames/equirect`` (newest only; ``*/frames/equirect`` with
           ``--namespace '*'``), ``cmd/instruction`` (current, per robot).
Publishes: ``scores/clip`` (Scores: s_i, a_i, sector yaws, frame seq and
           stamp, instruction id, compute time), under each robot's namespace.
Settings:  ``backend`` (open_clip), ``clip_model`` (ViT-B-32),
           ``clip_pretrained`` (openai: a hub tag, a local checkpoint file or
           folder, or ``random``), ``clip_model_config`` (a local open_clip
           config JSON for custom architectures), ``clip_cache_dir``,
           ``device`` (auto|cpu|cuda[:N]), ``precision`` (auto = fp16 on CUDA,
           fp32 on the CPU), ``n_split`` (8, paper), ``overlap`` (0.25),
           ``fit`` (squash|pad), ``max_rate_hz`` (12, paper), ``cpu_threads``;
           ``python -m services.clip --help`` lists them with defaults.

The model is loaded once at start, in a worker thread; if it cannot be (no
weights offline, a missing file), the service logs why and how to provide
weights, and exits with status 2. The loop itself (newest frame, rate cap,
current instruction, stop, stale results, NaN rejection, publishing) is
:func:`common.scorer.run_scorer`; the model is :mod:`services.clip.model`.
Details and figures: docs/clip.md.
"""

from __future__ import annotations

import asyncio
import importlib
import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from common.bus import Bus
from common.keys import SCORES_CLIP
from common.messages import MAX_SECTORS
from common.scorer import run_scorer
from common.settings import Settings as _Base
from common.settings import SettingsError, setting

log = logging.getLogger("clip")

#: Backend name -> "module:function" building a SectorModel from Settings (imported only when chosen).
BACKENDS: dict[str, str] = {"open_clip": "services.clip.service:_load_open_clip"}
EXIT_NO_MODEL = 2
_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


@dataclass(frozen=True)
class Settings(_Base):
    backend: str = setting("open_clip", "model backend", choices=tuple(BACKENDS))
    clip_model: str = setting("ViT-B-32", "open_clip architecture name (the paper's CLIP: ViT-B-32)")
    clip_pretrained: str = setting(
        "openai",
        "weights: an open_clip pretrained tag, a local checkpoint file or folder, or 'random' (benchmarks only)",
    )
    clip_model_config: str = setting("", "local open_clip model-config JSON registered as --clip-model (custom architectures)")
    clip_cache_dir: str = setting("", "where hub weights are cached (default: the Hugging Face cache)")
    device: str = setting("auto", "torch device: auto (CUDA if present), cpu, cuda or cuda:N")
    precision: str = setting("auto", "encoder precision: auto = fp16 on CUDA, fp32 on CPU", choices=("auto", "fp32", "fp16", "bf16"))
    n_split: int = setting(8, "number of sectors N (paper: 8)", min=1, max=MAX_SECTORS)
    overlap: float = setting(0.25, "sector widening on each side, as a fraction of W/N", min=0.0, max=2.0)
    fit: str = setting("squash", "fit a crop to the square input: squash (resize) or pad (keep aspect)", choices=("squash", "pad"))
    max_rate_hz: float = setting(12.0, "scoring rate cap (paper preset: 12)", min=0.1, max=1000.0)
    cpu_threads: int = setting(0, "torch CPU threads (0: torch's default)", min=0, max=1024)

    def check(self) -> None:
        if not self.clip_model.strip():
            raise SettingsError("clip_model: must not be empty")
        if not self.clip_pretrained.strip():
            raise SettingsError("clip_pretrained: must not be empty (a tag, a local path, or 'random')")
        if not _DEVICE.match(self.device):
            raise SettingsError(f"device: {self.device!r} is not auto, cpu, cuda or cuda:N")
        if self.precision == "fp16" and self.device == "cpu":
            raise SettingsError("precision: fp16 needs a CUDA device (use fp32 or bf16 on the CPU)")
        most = 0.5 * (self.n_split - 1) + 0.5  # common.sectors.sector_columns' limit
        if self.overlap > most:
            raise SettingsError(f"overlap: {self.overlap} is above {most} for n_split={self.n_split}")
        # Local paths are checked here, at start and before the bus connects (no heavy import needed);
        # a hub tag can only be tried when the model loads.
        from services.clip.loader import ModelLoadError, resolve_weights

        try:
            source = resolve_weights(self.clip_pretrained, self.clip_model)
        except ModelLoadError as exc:
            raise SettingsError(str(exc)) from None
        if self.clip_model_config:
            if not Path(self.clip_model_config).expanduser().is_file():
                raise SettingsError(f"clip_model_config: no such file: {self.clip_model_config}")
            if source.kind == "tag":
                raise SettingsError(
                    f"clip_pretrained: with clip_model_config, give a local checkpoint or 'random', not the hub tag {source.value!r}"
                )


def _load_open_clip(settings: Settings) -> Any:
    import torch

    from services.clip.loader import load_open_clip
    from services.clip.model import ClipSectorModel

    if settings.cpu_threads:
        torch.set_num_threads(settings.cpu_threads)
    loaded = load_open_clip(
        settings.clip_model,
        settings.clip_pretrained,
        model_config=settings.clip_model_config,
        cache_dir=settings.clip_cache_dir,
        device=settings.device,
        precision=settings.precision,
    )
    model = ClipSectorModel.from_loaded(loaded, n_split=settings.n_split, overlap=settings.overlap, fit=settings.fit)
    model.warm_up()
    return model


def backend_loader(name: str) -> Callable[[Settings], Any]:
    module, _, func = BACKENDS[name].partition(":")
    return getattr(importlib.import_module(module), func)


async def load_model(settings: Settings) -> Any:
    """The SectorModel of ``settings.backend``, loaded in a worker thread; raises ModelLoadError."""
    t0 = time.perf_counter()
    model = await asyncio.to_thread(backend_loader(settings.backend), settings)
    log.info(
        "model loaded",
        extra={"fields": {"model": model.name, "device": str(model.device), "dtype": str(model.dtype).removeprefix("torch."),
                          "input": "x".join(map(str, model.input_hw)), "fit": model.fit,
                          "load_s": round(time.perf_counter() - t0, 2)}},
    )
    return model


async def main(settings: Settings, bus: Bus) -> None:
    from services.clip.loader import ModelLoadError

    try:
        model = await load_model(settings)
    except ModelLoadError as exc:
        log.error("cannot load the CLIP model: %s", exc)
        raise SystemExit(EXIT_NO_MODEL) from None
    await run_scorer(bus, model, scores_key=SCORES_CLIP, n_split=settings.n_split, max_rate_hz=settings.max_rate_hz, log=log)
