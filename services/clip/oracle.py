"""The ``oracle`` CLIP backend: a simulation stand-in that scores sectors from the simulator's ground truth.

Not a model, and named so everywhere (``Scores.model`` is ``oracle:sim``).
It stands in for CLIP where no weights are at hand (``reflexnav demo`` on a
machine without a network, ``reflexnav eval``): for every sector of a frame
it writes a short description of what the simulator says the sector shows,
the regions whose floor fills enough of its columns and the objects largest
inside it (``"kitchen, refrigerator, kitchen table"``; ``"wall"`` when
nothing is there), and scores it as the Detic scorer scores its sentences:
s_i = cos(SBERT(description_i), SBERT(instruction)), with the real
all-MiniLM-L6-v2. All sectors are normalised together, as CLIP's are.
Optional seeded Gaussian noise on s_i mimics CLIP's own.

The truth comes from a :class:`services.sim.truth.TruthSource`: over the
bus, ``sim/truth`` matched to the scored frame (:class:`~services.sim.truth.BusTruth`);
in the fast evaluation, handed over by the runner. A frame without truth
is declined (skipped, with the reason), never guessed.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Sequence

import numpy as np

from common.scorer import ModelUnavailable, SectorResult
from common.sectors import sector_columns
from services.detic.sentences import SEPARATOR, cosine_similarities, plain_label

if TYPE_CHECKING:
    from services.clip.backend import ClipContext
    from services.clip.configuration_oracle import OracleClipConfig
    from services.detic.sbert import SentenceEncoder
    from services.sim.render import BandTruth
    from services.sim.truth import TruthSource

log = logging.getLogger("clip.oracle")

NAME = "oracle:sim"
NO_TRUTH = "no ground truth for this frame (a simulation stand-in: is the simulator publishing sim/truth?)"


def describe_sectors(
    truth: BandTruth,
    n_split: int,
    overlap: float,
    *,
    max_objects: int = 3,
    min_pixels: int = 150,
    min_region_share: float = 0.45,
    empty: str = "wall",
) -> list[str]:
    """One description per sector: its regions (largest share first), then its largest objects.

    An object's pixels inside a sector are its visible pixels times the
    share of its visible columns that fall in the sector.
    """
    width = truth.width
    regions = np.asarray(truth.regions, dtype=object)
    masks = []
    for o in truth.objects:
        m = np.zeros(width, dtype=bool)
        for a, b in o.spans:
            m[np.arange(a, b) % width] = True
        masks.append(m)
    totals = [int(m.sum()) for m in masks]
    out = []
    for cols in sector_columns(width, n_split, overlap):
        words: list[str] = []
        names, counts = np.unique(regions[cols], return_counts=True)
        for name, count in sorted(zip(names.tolist(), counts.tolist()), key=lambda nc: -nc[1]):
            if name and count >= min_region_share * len(cols):
                words.append(name)
        inside = []
        for o, m, total in zip(truth.objects, masks, totals):
            share = int(m[cols].sum())
            pixels = o.pixels * share / total if total else 0.0
            if share and pixels >= max(min_pixels, 1):
                inside.append((pixels, plain_label(o.label)))
        inside.sort(key=lambda pl: -pl[0])
        words += [label for _, label in inside[:max_objects]]
        out.append(SEPARATOR.join(words) if words else empty)
    return out


class OracleClip:
    """The stand-in :class:`common.scorer.SectorModel` (see the module docstring)."""

    def __init__(
        self, config: OracleClipConfig, encoder: SentenceEncoder, truth: TruthSource, *, n_split: int, overlap: float
    ) -> None:
        self.config = config
        self.encoder = encoder
        self.truth = truth
        self.n_split = n_split
        self.overlap = overlap
        self.name = NAME
        self._query: np.ndarray | None = None
        self._rng = np.random.default_rng(config.seed)

    def describe(self) -> dict[str, str]:
        return {"stand_in": "simulation ground truth, not a model", "sbert": self.encoder.name}

    def reseed(self, seed: int) -> None:
        """Restart the noise from ``seed`` (one evaluation trial after another)."""
        self._rng = np.random.default_rng(seed)

    def prepare(self, text: str) -> None:
        self._query = self.encoder.encode([text])[0]

    def descriptions(self, truth: BandTruth) -> list[str]:
        c = self.config
        return describe_sectors(
            truth,
            self.n_split,
            self.overlap,
            max_objects=c.max_objects,
            min_pixels=c.min_pixels,
            min_region_share=c.min_region_share,
            empty=c.empty_description,
        )

    def score(self, bands: Sequence[np.ndarray]) -> list[SectorResult]:
        if self._query is None:
            raise RuntimeError("score() before prepare(): no instruction embedding")
        out = []
        for band in bands:
            truth = self.truth.truth_for(band)
            if truth is None:
                out.append(SectorResult.skip(NO_TRUTH))
                continue
            if truth.width != band.shape[1]:
                out.append(SectorResult.skip(f"ground truth is {truth.width} columns wide, the band {band.shape[1]}"))
                continue
            texts = self.descriptions(truth)
            s = cosine_similarities(self.encoder.encode(texts), self._query).astype(np.float64)
            if self.config.noise_std > 0:
                s = s + self._rng.normal(0.0, self.config.noise_std, size=s.shape)
            out.append(SectorResult(np.clip(s, -1.0, 1.0)))
        return out


def build(config: OracleClipConfig, context: ClipContext) -> OracleClip:
    """The stand-in for the CLIP service: truth from ``sim/truth`` on the service's bus."""
    from common.runtime import resolve_device
    from services.detic.sbert import SentenceEncoder
    from services.sim.truth import BusTruth

    if context.bus is None:
        raise ModelUnavailable(
            "--clip-backend oracle is a simulation stand-in: it reads the simulator's ground truth (sim/truth) "
            "from the bus, so it runs only as part of a simulated system (reflexnav demo, reflexnav eval)"
        )
    log.warning(
        "CLIP backend 'oracle': a simulation stand-in, scoring sectors from the simulator's ground truth, not from images"
    )
    encoder = SentenceEncoder(config.sbert_model, device=resolve_device(context.device))
    return OracleClip(config, encoder, BusTruth(context.bus), n_split=context.n_split, overlap=context.overlap)
