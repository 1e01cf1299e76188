"""CLIP scorer: per-sector image-text similarity on ``scores/clip``.

Reads:     ``frames/equirect`` (newest only; ``**/frames/equirect`` with
           ``--namespace '*'``), ``cmd/instruction`` (current, per robot).
Publishes: ``scores/clip`` (Scores: s_i, a_i, sector yaws, frame seq and
           stamp, instruction id, compute time), under each robot's namespace.
Settings:  ``clip_backend`` (open_clip) and its own settings beside it
           (services/clip/configuration_open_clip.py: ``--clip-model``
           ViT-B-32, ``--clip-pretrained`` openai: a hub tag, a local
           checkpoint file or folder, or ``random``; ``--clip-model-config``,
           ``--clip-cache-dir``), ``device`` (auto|cpu|cuda[:N]|mps),
           ``threads``, ``precision`` (auto = fp16 on CUDA, fp32 elsewhere;
           fp32|fp16|bf16|int8), ``runtime`` (torch|onnxruntime: where the
           image tower runs), ``n_split`` (8, paper; or ``auto`` with
           ``target_hz``: the largest of 4, 8, 16 that holds the rate here,
           measured at start), ``overlap`` (0.25), ``fit`` (squash|pad),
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
from typing import Any, Callable

from common.bus import Bus
from common.hub import offline_unless_reachable
from common.keys import SCORES_CLIP
from common.messages import MAX_SECTORS
from common.runtime import RuntimeSettings, apply_threads
from common.scorer import EXIT_NO_MODEL, ModelUnavailable, run_scorer
from common.settings import SettingsError, backend, backend_config, setting
from services.clip.backend import CLIP_BACKENDS, ClipContext
from services.clip.crops import FIT_MODES
from services.clip.runtimes import RUNTIMES, onnxruntime_runs_on, onnxruntime_runs_precision

log = logging.getLogger("clip")

#: ``--n-split auto``: the value that spells it, and the sector counts it chooses from.
AUTO = 0
AUTO_CANDIDATES = (4, 8, 16)
#: The N a model is built with before ``auto`` has measured.
DEFAULT_N_SPLIT = 8


@dataclass(frozen=True)
class Settings(RuntimeSettings):
    clip_backend: str = backend(CLIP_BACKENDS, "open_clip", "model backend")
    clip_backend_config: Any = backend_config("clip_backend")
    runtime: str = setting(
        "torch", "where the image tower runs: torch, or onnxruntime (CPU; exported from the weights, cached beside them)",
        choices=RUNTIMES,
    )  # fmt: skip
    n_split: int = setting(
        8, "number of sectors N (paper: 8), or auto: the largest of 4, 8, 16 whose score() holds --target-hz here",
        min=1, max=MAX_SECTORS, words={"auto": AUTO},
    )  # fmt: skip
    target_hz: float = setting(
        0.0, "with --n-split auto: the scoring rate N must hold, measured at start (0: --max-rate-hz)", min=0.0, max=1000.0
    )
    overlap: float = setting(0.25, "sector widening on each side, as a fraction of W/N", min=0.0, max=2.0)
    fit: str = setting("squash", "fit a crop to the square input: squash (resize) or pad (keep aspect)", choices=FIT_MODES)
    max_rate_hz: float = setting(12.0, "scoring rate cap (paper preset: 12)", min=0.1, max=1000.0)

    def check(self) -> None:
        super().check()
        auto = self.n_split == AUTO
        n = min(AUTO_CANDIDATES) if auto else self.n_split
        most = 0.5 * (n - 1) + 0.5  # common.sectors.sector_columns' limit
        if self.overlap > most:
            raise SettingsError(f"overlap: {self.overlap} is above {most} for n_split={n}")
        if self.target_hz and not auto:
            raise SettingsError(f"target_hz: only with --n-split auto (n_split is {self.n_split})")
        if (auto or self.runtime != "torch") and self.clip_backend != "open_clip":
            what = "n_split: auto" if auto else f"runtime: {self.runtime}"
            raise SettingsError(f"{what} applies to the open_clip backend, not to {self.clip_backend}")
        if self.runtime == "onnxruntime":
            if not onnxruntime_runs_on(self.device):
                raise SettingsError(f"runtime: onnxruntime runs on the CPU, not {self.device} (use --runtime torch on CUDA)")
            if not onnxruntime_runs_precision(self.precision):
                raise SettingsError(f"precision: {self.precision} runs in the torch runtime; onnxruntime runs fp32 or int8")

    @property
    def rate_to_hold_hz(self) -> float:
        """What ``--n-split auto`` must hold: ``target_hz``, or the rate cap when it is not given."""
        return self.target_hz or self.max_rate_hz

    def context(self, bus: Any = None) -> ClipContext:
        n = DEFAULT_N_SPLIT if self.n_split == AUTO else self.n_split
        return ClipContext(n, self.overlap, self.fit, self.device, self.precision, runtime=self.runtime, bus=bus)


def score_time_s(model: Any, n_split: int) -> float:
    """Seconds one ``score()`` of a default 2000 x 500 band takes at ``n_split`` sectors (median of 3)."""
    return model.time_score(n_split)


def choose_n_split(
    model: Any,
    target_hz: float,
    *,
    candidates: tuple[int, ...] = AUTO_CANDIDATES,
    timing: Callable[[Any, int], float] = score_time_s,
) -> int:
    """The largest of ``candidates`` whose measured ``score()`` rate holds ``target_hz`` (else the smallest).

    ``timing(model, n)`` gives the seconds per frame at N = n (the real
    measurement by default; tests pass a fake one). Cost grows with N, so
    the measurement stops at the first N that misses the target. Logs the
    measured rates and the choice; leaves ``model.n_split`` at the choice.
    """
    rates: dict[int, float] = {}
    for n in sorted(candidates):
        rates[n] = 1.0 / max(timing(model, n), 1e-9)
        if rates[n] < target_hz:
            break
    holding = [n for n, hz in rates.items() if hz >= target_hz]
    chosen = max(holding) if holding else min(candidates)
    fields = {"chosen": chosen, "target_hz": target_hz}
    measured = ", ".join(f"{hz:.1f} Hz at N={n}" for n, hz in rates.items())
    if holding:
        log.info(f"n_split auto: N={chosen}, the largest that holds {target_hz:g} Hz (score() measured {measured})",
                 extra={"fields": fields})  # fmt: skip
    else:
        log.warning(f"n_split auto: no N holds {target_hz:g} Hz here (score() measured {measured}): N={chosen}, the smallest",
                    extra={"fields": fields})  # fmt: skip
    model.n_split = chosen
    return chosen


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


async def main(settings: Settings, bus: Bus, *, timing: Callable[[Any, int], float] = score_time_s) -> None:
    """Load the model, choose N if ``--n-split auto`` (``timing``: see :func:`choose_n_split`), and score."""
    offline_unless_reachable(log)  # a hub that cannot be reached: the local cache only, never minutes of retries
    try:
        model = await load_model(settings, bus)
    except ModelUnavailable as exc:
        log.error("cannot load the CLIP model: %s", exc)
        raise SystemExit(EXIT_NO_MODEL) from None
    n_split = settings.n_split
    if n_split == AUTO:
        n_split = await asyncio.to_thread(choose_n_split, model, settings.rate_to_hold_hz, timing=timing)
    await run_scorer(
        bus, model, scores_key=SCORES_CLIP, n_split=n_split, max_rate_hz=settings.max_rate_hz, log=log,
        service="clip",
    )
