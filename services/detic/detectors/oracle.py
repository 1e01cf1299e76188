"""The ``oracle`` detector: a simulation stand-in that turns the simulator's ground truth into boxes.

Not a model, and named so everywhere (its name, and so ``Scores.model``,
starts with ``oracle:sim``). Only the detector is a stand-in: the Detic
service's label sentences, Sentence-BERT and normalisation run on its boxes
exactly as on OWL-ViT's. For each visible object of the frame (the
simulator's ``sim/truth``, matched to the frame being scored) it emits the
object's vocabulary name and the box covering its visible columns and rows
(``x1 > W`` across the seam), score 1.0, largest first; an object whose name
is not in the service's vocabulary cannot be detected, nor one showing fewer
than ``min_pixels``.

Noise, all seeded (:meth:`OracleDetector.reseed`): ``miss_rate`` drops each
object independently per frame; ``flicker_rate`` flips a per-object
detected/missed state per frame, so misses come in runs, as a detector's do
when an object sits at its threshold; ``wrong_label_rate`` replaces a label
with a random other name of the vocabulary.

A band without ground truth raises (the scorer loop logs it and goes on):
it must not be answered with "nothing there".
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Sequence

import numpy as np

from services.detic.backend import BandDetections, ModelUnavailable

if TYPE_CHECKING:
    from services.detic.backend import DetectorContext
    from services.detic.detectors.configuration_oracle import OracleDetectorConfig
    from services.detic.vocabulary import Vocabulary
    from services.sim.truth import TruthSource

log = logging.getLogger("detic.oracle")

NAME = "oracle:sim"


class OracleDetector:
    """The stand-in :class:`services.detic.backend.Detector` (see the module docstring)."""

    def __init__(self, config: OracleDetectorConfig, vocabulary: Vocabulary, truth: TruthSource) -> None:
        self.config = config
        self.vocabulary = vocabulary
        self.truth = truth
        self.name = NAME
        self._known = set(vocabulary.names)
        self.reseed(config.seed)

    def reseed(self, seed: int) -> None:
        """Restart the noise from ``seed``, every object detected again (one evaluation trial after another)."""
        self._rng = np.random.default_rng(seed)
        self._flicker_off: set[int] = set()

    def detect(self, bands: Sequence[np.ndarray]) -> list[BandDetections]:
        out = []
        for band in bands:
            truth = self.truth.truth_for(band)
            if truth is None:
                raise RuntimeError(
                    "no ground truth for this frame (a simulation stand-in: is the simulator publishing sim/truth?)"
                )
            out.append(self._boxes(truth))
        return out

    def _boxes(self, truth) -> BandDetections:  # noqa: ANN001 (a BandTruth)
        c, rng = self.config, self._rng
        labels, boxes = [], []
        for o in truth.objects:
            if c.flicker_rate > 0 and rng.random() < c.flicker_rate:
                self._flicker_off ^= {o.index}
            if o.label not in self._known or o.pixels < c.min_pixels or o.index in self._flicker_off:
                continue
            if c.miss_rate > 0 and rng.random() < c.miss_rate:
                continue
            label = o.label
            if c.wrong_label_rate > 0 and rng.random() < c.wrong_label_rate:
                label = self.vocabulary.names[int(rng.integers(len(self.vocabulary.names)))]
            labels.append(label)
            boxes.append(o.box(truth.width))
        return BandDetections(tuple(labels), np.asarray(boxes, dtype=np.float64).reshape(-1, 4), np.ones(len(labels)))


def build(config: OracleDetectorConfig, context: DetectorContext) -> OracleDetector:
    """The stand-in for the Detic service: truth from ``sim/truth`` on the service's bus."""
    from services.sim.truth import BusTruth

    if context.bus is None:
        raise ModelUnavailable(
            "--detector oracle is a simulation stand-in: it reads the simulator's ground truth (sim/truth) "
            "from the bus, so it runs only as part of a simulated system (reflexnav demo, reflexnav eval)"
        )
    log.warning("detector 'oracle': a simulation stand-in, boxes from the simulator's ground truth, not from images")
    return OracleDetector(config, context.vocabulary, BusTruth(context.bus))
