"""What the Detic service's backends share: the detector contract, errors, devices.

Light on purpose: importing this (or the registry in
``services.detic.detectors``) imports no torch; each backend imports its
heavy stack when it is constructed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, Sequence

import numpy as np

from common.scorer import ModelUnavailable  # noqa: F401  (re-exported: the detectors raise it)

if TYPE_CHECKING:
    from services.detic.vocabulary import Vocabulary

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class DetectorContext:
    """What the service gives every detector factory beside the detector's own config."""

    vocabulary: Vocabulary
    #: A resolved torch device string (``cpu``, ``cuda:0``, ...).
    device: str = "cpu"
    #: ``--precision`` as given (common.runtime.resolve_precision resolves it for the device).
    precision: str = "auto"
    #: The service's bus, for stand-ins that read it (the simulator's oracle); None outside a service.
    bus: Any = None


def looks_local(value: str) -> bool:
    """A path rather than a hub name ('org/model' is a hub name)."""
    return value.startswith(("/", "./", "../", "~")) or (value != "" and len(Path(value).parts) > 2)


@dataclass(frozen=True)
class BandDetections:
    """Detections on one whole band, in band pixels, best score first.

    ``boxes_xyxy`` is M×4 float64 (``x0`` in [0, W); ``x1 > W`` for a box
    that crosses the seam), ``scores`` M values in [0, 1], ``labels`` M class
    names.
    """

    labels: tuple[str, ...]
    boxes_xyxy: np.ndarray
    scores: np.ndarray

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if not len(self.labels) == len(boxes) == len(scores):
            raise ValueError(f"labels/boxes/scores lengths {len(self.labels)}/{len(boxes)}/{len(scores)} differ")
        object.__setattr__(self, "boxes_xyxy", boxes)
        object.__setattr__(self, "scores", scores)

    def __len__(self) -> int:
        return len(self.labels)

    @classmethod
    def empty(cls) -> BandDetections:
        return cls((), np.zeros((0, 4)), np.zeros(0))

    def as_message_fields(self) -> tuple[tuple[str, ...], tuple[Box, ...], tuple[float, ...]]:
        """``(labels, boxes_xyxy, scores)`` as :class:`common.scorer.SectorResult` carries them."""
        boxes = tuple(tuple(float(v) for v in box) for box in self.boxes_xyxy)
        scores = tuple(float(min(max(s, 0.0), 1.0)) for s in self.scores)
        return self.labels, boxes, scores  # type: ignore[return-value]


class Detector(Protocol):
    """An open-vocabulary detector over whole bands; blocking, called from a worker thread."""

    #: Short description for ``Scores.model`` and logs, e.g. ``owlvit:google/owlvit-base-patch32``.
    name: str
    #: The class names it detects, in its class order.
    vocabulary: Vocabulary

    def detect(self, bands: Sequence[np.ndarray]) -> list[BandDetections]:
        """Detect on each H×W×3 uint8 RGB band; boxes in that band's pixels."""


def short_model_name(model: str) -> str:
    """A model's name for ``Scores.model`` and logs: a local folder's last component, a hub name as is."""
    path = Path(model).expanduser()
    return path.name if path.is_dir() else model


def select_detections(labels: np.ndarray, scores: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Mask of the detections whose score beats their own class's threshold (strictly, as transformers does)."""
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    return scores > np.asarray(thresholds, dtype=np.float64)[labels]
