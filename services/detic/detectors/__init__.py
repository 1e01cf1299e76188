"""Detector backends by name (``--detector``): a dict from name to class.

Each class is built with ``from_settings(settings, vocabulary)`` and imports
its heavy stack (torch, transformers, detectron2) only then, so this
registry is cheap to import and ``--help`` works without any of them.
"""

from __future__ import annotations

from services.detic.detectors.detic import DeticDetector
from services.detic.detectors.owlvit import OwlVitDetector

DETECTORS: dict[str, type] = {
    "owlvit": OwlVitDetector,  # transformers OWL-ViT / OWLv2, tiled band (default)
    "detic": DeticDetector,  # detectron2 + Detic, the paper's detector (optional extra)
}

__all__ = ["DETECTORS", "DeticDetector", "OwlVitDetector"]
