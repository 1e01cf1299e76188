"""Detic scorer: detections on the whole band, label sentences, Sentence-BERT on ``scores/detic``.

Reads:     ``frames/equirect`` (Frame, newest only), ``cmd/instruction`` (Instruction, current).
Publishes: ``scores/detic`` (Scores, with each sector's sentence), ``detections/detic``
           (Detections on the whole band, for the viewer).
Settings:  ``n_split``, ``overlap``, ``max_rate_hz`` (paper: 8, 0.25, 5); ``detector``
           (``owlvit`` | ``detic``) with each backend's own settings beside it
           (``--owlvit-*``: services/detic/detectors/configuration_owlvit.py,
           ``--detic-*``: configuration_detic.py); ``vocabulary``, ``sbert_model``,
           ``sentence_cache_size``, ``device``, ``threads``, ``precision``;
           ``python -m services.detic --help`` gives each with its default and
           ``REFLEXNAV_DETIC_<NAME>`` as its environment variable (docs/detic.md has the table).

The method (paper; docs/design.md): detect once on the whole band; give each
box to every sector it overlaps, clipped to the sector; per sector, join the
plain label names (the LVIS name without its sense in parentheses) by clipped
area, largest first, with ", "; s_i = cos(SBERT(sentence_i), SBERT(instruction));
the sectors with detections are normalised among themselves and a sector with
none sits at the floor a_i = 0.1 (all 1.0 when every sector is empty). The pure parts live in
:mod:`services.detic.sentences` and :mod:`services.detic.tiling`; the
detectors are a registry (:data:`services.detic.detectors.DETECTORS`).

Models load once, at start, in a worker thread; a model (or vocabulary)
that cannot be loaded stops the service at once, with exit status 2 and a
message saying how to provide it offline. The loop (newest frame, rate cap, current instruction, stale
results, publishing) is :func:`common.scorer.run_scorer`, shared with CLIP.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from common.bus import Bus
from common.hub import offline_unless_reachable
from common.keys import DETECTIONS_DETIC, SCORES_DETIC
from common.messages import MAX_SECTORS
from common.runtime import RuntimeSettings, apply_threads, resolve_device
from common.scorer import EXIT_NO_MODEL, SectorResult, run_scorer
from common.settings import SettingsError, backend, backend_config, setting
from services.detic.backend import BandDetections, Detector, DetectorContext, ModelUnavailable, looks_local
from services.detic.detectors import DETECTORS
from services.detic.sbert import DEFAULT_CACHE_SIZE, DEFAULT_MODEL, SentenceEncoder
from services.detic.sentences import cosine_similarities, sector_sentences
from services.detic.vocabulary import VocabularyError, load_vocabulary

log = logging.getLogger("detic")

#: Bands smaller than this are not scored (nothing can be detected in them).
MIN_BAND_HEIGHT_PX = 16
MIN_BAND_WIDTH_PX = 16
MAX_MODEL_NAME_CHARS = 256  # Scores.model


@dataclass(frozen=True)
class Settings(RuntimeSettings):
    n_split: int = setting(8, "number of sectors N (paper: 8)", min=1, max=MAX_SECTORS)
    overlap: float = setting(0.25, "each sector widened by this fraction of W/N on each side (paper: 0.25)", min=0.0)
    max_rate_hz: float = setting(5.0, "scoring rate cap (paper preset: 5)", min=0.1, max=1000.0)
    detector: str = backend(DETECTORS, "owlvit", "detector backend")
    detector_config: Any = backend_config("detector")
    vocabulary: str = setting("", "class names file, one per line ('' = LVIS v1, the 1203 shipped names)")
    sbert_model: str = setting(DEFAULT_MODEL, "Sentence-BERT model: name, hub name or local folder")
    sentence_cache_size: int = setting(
        DEFAULT_CACHE_SIZE, "Sentence-BERT embeddings kept, by text (0 = embed every sentence anew)", min=0, max=10**6
    )

    def check(self) -> None:
        super().check()
        limit = 0.5 * (self.n_split - 1) + 0.5  # what common.sectors.sector_columns accepts
        if self.overlap > limit:
            raise SettingsError(f"overlap: {self.overlap} is above {limit} for n_split={self.n_split}")
        # Local files are checked here, at start and before the bus connects; hub names only when loading.
        if self.vocabulary and not Path(self.vocabulary).expanduser().is_file():
            raise SettingsError(f"vocabulary: no such file: {self.vocabulary}")
        if looks_local(self.sbert_model) and not Path(self.sbert_model).expanduser().exists():
            raise SettingsError(f"sbert_model: no such folder: {self.sbert_model}")


def band_problem(band: np.ndarray, n_split: int) -> str | None:
    """Why ``band`` cannot be scored, or None when it can."""
    if band.ndim != 3 or band.shape[2] != 3 or band.dtype != np.uint8:
        return f"expected HxWx3 uint8, got {band.shape} {band.dtype}"
    height, width = band.shape[:2]
    if height < MIN_BAND_HEIGHT_PX or width < max(MIN_BAND_WIDTH_PX, n_split):
        return f"{width}x{height} is smaller than {max(MIN_BAND_WIDTH_PX, n_split)}x{MIN_BAND_HEIGHT_PX}"
    return None


def sector_results(
    detections: Sequence[BandDetections],
    sizes: Sequence[tuple[int, int]],
    encoder: SentenceEncoder,
    query: np.ndarray,
    *,
    n_split: int,
    overlap: float,
) -> list[SectorResult]:
    """The paper's Detic scores of each band from its detections; ``sizes`` are (width, height).

    All non-empty sentences of all bands are embedded in one call.
    """
    per_band = [
        sector_sentences(d.labels, d.boxes_xyxy, w, h, n_split, overlap) for d, (w, h) in zip(detections, sizes)
    ]
    flat = [s for sentences in per_band for s in sentences if s]
    sims = iter(cosine_similarities(encoder.encode(flat), query).tolist()) if flat else iter(())
    results = []
    for d, sentences in zip(detections, per_band):
        evidence = np.array([bool(text) for text in sentences])
        s = np.array([next(sims) if text else 0.0 for text in sentences])
        results.append(SectorResult(s, tuple(sentences), d.as_message_fields(), evidence=evidence))
    return results


class DeticScorer:
    """The Detic scorer's model side (a :class:`common.scorer.SectorModel`)."""

    def __init__(self, detector: Detector, encoder: SentenceEncoder, *, n_split: int, overlap: float) -> None:
        self.detector = detector
        self.encoder = encoder
        self.n_split = n_split
        self.overlap = overlap
        self.name = f"{detector.name}+{encoder.name}"[:MAX_MODEL_NAME_CHARS]
        self._query: np.ndarray | None = None

    def prepare(self, text: str) -> None:
        """Embed the instruction; one that is too long for the sentence model is truncated, with a warning."""
        if self.encoder.is_truncated(text):
            log.warning(
                "instruction longer than the sentence model's context: only its start is used",
                extra={"fields": {"max_tokens": self.encoder.max_tokens, "chars": len(text)}},
            )
        self._query = self.encoder.encode([text])[0]

    def score(self, bands: Sequence[np.ndarray]) -> list[SectorResult]:
        """s_i of every band; a band that cannot be scored is declined (skipped, with its reason)."""
        if self._query is None:
            raise RuntimeError("score() before prepare(): no instruction embedding")
        results: list[SectorResult | None] = [None] * len(bands)
        usable = []
        for i, band in enumerate(bands):
            problem = band_problem(band, self.n_split)
            if problem is None:
                usable.append(i)
            else:
                results[i] = SectorResult.skip(problem)
        if usable:
            detections = self.detector.detect([bands[i] for i in usable])
            sizes = [(bands[i].shape[1], bands[i].shape[0]) for i in usable]
            scored = sector_results(detections, sizes, self.encoder, self._query, n_split=self.n_split, overlap=self.overlap)
            for i, result in zip(usable, scored):
                results[i] = result
        return results  # type: ignore[return-value]


def build_scorer(settings: Settings, bus: Any = None) -> DeticScorer:
    """Load the vocabulary, the detector and Sentence-BERT (blocking, seconds to minutes).

    Raises ModelUnavailable or VocabularyError with a message that says how to fix it.
    """
    apply_threads(settings.threads)
    vocabulary = load_vocabulary(settings.vocabulary)
    device = resolve_device(settings.device)
    context = DetectorContext(vocabulary=vocabulary, device=device, precision=settings.precision, bus=bus)
    detector = DETECTORS.build(settings.detector, settings.detector_config, context)
    encoder = SentenceEncoder(settings.sbert_model, device=device, cache_size=settings.sentence_cache_size)
    return DeticScorer(detector, encoder, n_split=settings.n_split, overlap=settings.overlap)


async def main(settings: Settings, bus: Bus) -> None:
    fields = {
        "detector": settings.detector,
        "vocabulary": settings.vocabulary or "LVIS v1",
        "sbert": settings.sbert_model,
        "device": settings.device,
    }
    offline_unless_reachable(log)  # a hub that cannot be reached: the local cache only, never minutes of retries
    log.info("loading models", extra={"fields": fields})
    t0 = time.perf_counter()
    try:
        scorer = await asyncio.to_thread(build_scorer, settings, bus)
    except (ModelUnavailable, VocabularyError) as exc:
        log.error(f"cannot start: {exc}")
        raise SystemExit(EXIT_NO_MODEL) from None  # the message says it all: no traceback
    load_s = round(time.perf_counter() - t0, 1)
    loaded = {"model": scorer.name, "classes": len(scorer.detector.vocabulary), "load_s": load_s}
    log.info("models loaded", extra={"fields": loaded})
    await run_scorer(
        bus,
        scorer,
        scores_key=SCORES_DETIC,
        detections_key=DETECTIONS_DETIC,
        n_split=settings.n_split,
        max_rate_hz=settings.max_rate_hz,
        log=log,
        service="detic",
    )
