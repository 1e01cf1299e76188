"""Detic scorer: detections on the whole band, label sentences, Sentence-BERT on ``scores/detic``.

Reads:     ``frames/equirect`` (Frame, newest only), ``cmd/instruction`` (Instruction, current).
Publishes: ``scores/detic`` (Scores, with each sector's sentence), ``detections/detic``
           (Detections on the whole band, for the viewer).
Settings:  ``n_split``, ``overlap``, ``max_rate_hz`` (paper: 8, 0.25, 5); ``detector``
           (``owlvit`` | ``detic``), ``detector_model``, ``detic_config``, ``detic_weights``,
           ``detic_root``, ``vocabulary``, ``text_prompt``, ``score_threshold``,
           ``nms_iou_threshold``, ``max_detections``, ``tile_overlap``, ``tile_count``,
           ``sbert_model``, ``sentence_cache_size``, ``device``, ``torch_threads``;
           ``python -m services.detic --help`` gives each with its default and
           ``REFLEXNAV_DETIC_<NAME>`` as its environment variable (docs/detic.md has the table).

The method (paper; docs/design.md): detect once on the whole band; give each
box to every sector it overlaps, clipped to the sector; per sector, join the
labels by clipped area, largest first, with ", "; s_i = cos(SBERT(sentence_i),
SBERT(instruction)); a sector with no detection gets the lowest non-empty s,
all 1.0 when every sector is empty. The pure parts live in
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
from typing import Sequence

import numpy as np

from common.bus import Bus
from common.keys import DETECTIONS_DETIC, SCORES_DETIC
from common.log import RateLimitedLog
from common.messages import MAX_DETECTIONS, MAX_SECTORS
from common.scorer import SectorResult, run_scorer
from common.settings import Settings as _Base
from common.settings import SettingsError, setting
from services.detic.backend import DEVICE_PATTERN, BandDetections, Detector, ModelUnavailable, resolve_device
from services.detic.detectors import DETECTORS
from services.detic.sbert import DEFAULT_CACHE_SIZE, DEFAULT_MODEL, SentenceEncoder
from services.detic.sentences import cosine_similarities, fill_empty_sectors, sector_sentences
from services.detic.vocabulary import VocabularyError, load_vocabulary

log = logging.getLogger("detic")

#: Bands smaller than this are not scored (nothing can be detected in them).
MIN_BAND_HEIGHT_PX = 16
MIN_BAND_WIDTH_PX = 16
MAX_MODEL_NAME_CHARS = 256  # Scores.model
#: Exit status when a model or the vocabulary cannot be loaded (as the CLIP scorer's).
EXIT_NO_MODEL = 2


@dataclass(frozen=True)
class Settings(_Base):
    n_split: int = setting(8, "number of sectors N (paper: 8)", min=1, max=MAX_SECTORS)
    overlap: float = setting(0.25, "each sector widened by this fraction of W/N on each side (paper: 0.25)", min=0.0)
    max_rate_hz: float = setting(5.0, "scoring rate cap (paper preset: 5)", min=0.1, max=1000.0)
    detector: str = setting("owlvit", "detector backend", choices=tuple(DETECTORS))
    detector_model: str = setting(
        "google/owlvit-base-patch32", "owlvit: OWL-ViT/OWLv2 hub name (from the local cache offline) or local folder"
    )
    detic_config: str = setting("", "detic: Detic config file (.yaml)")
    detic_weights: str = setting("", "detic: Detic weights file (.pth)")
    detic_root: str = setting("", "detic: a Detic checkout, put on sys.path ('' = already importable)")
    vocabulary: str = setting("", "class names file, one per line ('' = LVIS v1, the 1203 shipped names)")
    text_prompt: str = setting(
        "", "prompt around each class name, with {} ('' = the detector's own: 'a photo of a {}' / 'a {}')"
    )
    score_threshold: float = setting(
        0.1, "keep a box whose class score is above this (Detic's demo uses 0.5)", min=0.0, max=1.0
    )
    nms_iou_threshold: float = setting(
        0.5, "owlvit: drop a box overlapping a better one of its class by more IoU (1 = no NMS)", min=0.0, max=1.0
    )
    max_detections: int = setting(100, "at most this many boxes per band, best first", min=1, max=MAX_DETECTIONS)
    tile_overlap: float = setting(
        0.25, "owlvit: least fraction of a square window shared with each neighbour", min=0.0, max=0.9
    )
    tile_count: int = setting(
        0, "owlvit: square windows per band (0 = the fewest that give tile_overlap)", min=0, max=64
    )
    sbert_model: str = setting(DEFAULT_MODEL, "Sentence-BERT model: name, hub name or local folder")
    sentence_cache_size: int = setting(
        DEFAULT_CACHE_SIZE, "Sentence-BERT embeddings kept, by text (0 = embed every sentence anew)", min=0, max=10**6
    )
    device: str = setting("auto", "torch device: auto, cpu, cuda, cuda:N or mps")
    torch_threads: int = setting(0, "CPU threads torch may use (0 = torch's default)", min=0, max=1024)

    def check(self) -> None:
        limit = 0.5 * (self.n_split - 1) + 0.5  # what common.sectors.sector_columns accepts
        if self.overlap > limit:
            raise SettingsError(f"overlap: {self.overlap} is above {limit} for n_split={self.n_split}")
        if not DEVICE_PATTERN.match(self.device):
            raise SettingsError(f"device: {self.device!r} is not one of auto, cpu, mps, cuda, cuda:N")
        if self.text_prompt and self.text_prompt.count("{}") != 1:
            raise SettingsError(f"text_prompt: {self.text_prompt!r} must hold exactly one {{}} for the class name")
        # Local files are checked here, at start and before the bus connects; hub names only when loading.
        for name in ("vocabulary", "detic_config", "detic_weights"):
            value = getattr(self, name)
            if value and not Path(value).expanduser().is_file():
                raise SettingsError(f"{name}: no such file: {value}")
        for name in ("detector_model", "sbert_model", "detic_root"):
            value = getattr(self, name)
            if _looks_local(value) and not Path(value).expanduser().exists():
                raise SettingsError(f"{name}: no such folder: {value}")


def _looks_local(value: str) -> bool:
    """A path rather than a hub name ('org/model' is a hub name)."""
    return value.startswith(("/", "./", "../", "~")) or (value != "" and len(Path(value).parts) > 2)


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
        empty = np.array([not s for s in sentences])
        s = np.array([0.0 if not text else next(sims) for text in sentences])
        results.append(SectorResult(fill_empty_sectors(s, empty), tuple(sentences), d.as_message_fields()))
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
        self._warn = RateLimitedLog(log)

    def prepare(self, text: str) -> None:
        """Embed the instruction; one that is too long for the sentence model is truncated, with a warning."""
        if self.encoder.is_truncated(text):
            log.warning(
                "instruction longer than the sentence model's context: only its start is used",
                extra={"fields": {"max_tokens": self.encoder.max_tokens, "chars": len(text)}},
            )
        self._query = self.encoder.encode([text])[0]

    def score(self, bands: Sequence[np.ndarray]) -> list[SectorResult]:
        """s_i of every band; a band that cannot be scored gets NaN, which the loop never publishes."""
        if self._query is None:
            raise RuntimeError("score() before prepare(): no instruction embedding")
        declined = SectorResult(np.full(self.n_split, np.nan))
        results: list[SectorResult] = [declined] * len(bands)
        usable = []
        for i, band in enumerate(bands):
            problem = band_problem(band, self.n_split)
            if problem is None:
                usable.append(i)
            else:
                self._warn.warning("band", "frame not scored", reason=problem)
        if not usable:
            return results
        try:
            detections = self.detector.detect([bands[i] for i in usable])
            sizes = [(bands[i].shape[1], bands[i].shape[0]) for i in usable]
            scored = sector_results(
                detections, sizes, self.encoder, self._query, n_split=self.n_split, overlap=self.overlap
            )
        except Exception as exc:  # one bad frame (or a transient device error) must not end the service
            self._warn.warning("model", "scoring failed, frame not scored", error=f"{type(exc).__name__}: {exc}")
            log.debug("scoring failed", exc_info=True)
            return results
        for i, result in zip(usable, scored):
            results[i] = result
        return results


def build_scorer(settings: Settings) -> DeticScorer:
    """Load the vocabulary, the detector and Sentence-BERT (blocking, seconds to minutes).

    Raises ModelUnavailable or VocabularyError with a message that says how to fix it.
    """
    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)
    vocabulary = load_vocabulary(settings.vocabulary)
    detector = DETECTORS[settings.detector].from_settings(settings, vocabulary)
    encoder = SentenceEncoder(
        settings.sbert_model, device=resolve_device(settings.device), cache_size=settings.sentence_cache_size
    )
    return DeticScorer(detector, encoder, n_split=settings.n_split, overlap=settings.overlap)


async def main(settings: Settings, bus: Bus) -> None:
    fields = {
        "detector": settings.detector,
        "model": settings.detector_model if settings.detector == "owlvit" else settings.detic_weights,
        "vocabulary": settings.vocabulary or "LVIS v1",
        "sbert": settings.sbert_model,
        "device": settings.device,
    }
    log.info("loading models", extra={"fields": fields})
    t0 = time.perf_counter()
    try:
        scorer = await asyncio.to_thread(build_scorer, settings)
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
    )
