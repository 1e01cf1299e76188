"""Settings of the ``owlvit`` detector (``--detector owlvit``, flags ``--owlvit-*``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from common.messages import MAX_DETECTIONS
from common.settings import Settings, SettingsError, setting
from services.detic.backend import looks_local

DEFAULT_MODEL = "google/owlvit-base-patch32"


@dataclass(frozen=True)
class OwlVitConfig(Settings):
    model: str = setting(DEFAULT_MODEL, "OWL-ViT/OWLv2 hub name (from the local cache offline) or local folder")
    score_threshold: float = setting(
        0.1, "keep a box whose class score is above this (OWL-ViT's scores run low: 0.1)", min=0.0, max=1.0
    )
    nms_iou_threshold: float = setting(
        0.5, "drop a box overlapping a better one of its class by more IoU (1 = no NMS)", min=0.0, max=1.0
    )
    max_detections: int = setting(100, "at most this many boxes per band, best first", min=1, max=MAX_DETECTIONS)
    tile_overlap: float = setting(0.25, "least fraction of a square window shared with each neighbour", min=0.0, max=0.9)
    tile_count: int = setting(0, "square windows per band (0 = the fewest that give tile_overlap)", min=0, max=64)
    prompt: str = setting("", "prompt around each class name, with {} ('' = OWL-ViT's own 'a photo of a {}')")

    def check(self) -> None:
        if self.prompt and self.prompt.count("{}") != 1:
            raise SettingsError(f"prompt: {self.prompt!r} must hold exactly one {{}} for the class name")
        if looks_local(self.model) and not Path(self.model).expanduser().exists():
            raise SettingsError(f"model: no such folder: {self.model}")
