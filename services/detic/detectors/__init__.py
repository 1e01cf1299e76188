"""Detector backends by name (``--detector``): the :data:`DETECTORS` registry.

Each entry pairs a light configuration class (``configuration_<name>.py``)
with a factory ``factory(config, context) -> Detector`` that imports its
heavy stack (torch, transformers, detectron2) only when called, so this
registry is cheap to import and ``--help`` works without any of them.
"""

from __future__ import annotations

from common.registry import Registry
from services.detic.detectors.configuration_detic import DeticConfig
from services.detic.detectors.configuration_oracle import OracleDetectorConfig
from services.detic.detectors.configuration_owlvit import OwlVitConfig

DETECTORS = Registry("detector")
DETECTORS.add(
    "owlvit", OwlVitConfig, "services.detic.detectors.owlvit:build", "transformers OWL-ViT / OWLv2 on a tiled band (default)"
)
DETECTORS.add(
    "detic", DeticConfig, "services.detic.detectors.detic:build", "detectron2 + Detic, the paper's detector (built from source)"
)
DETECTORS.add("oracle", OracleDetectorConfig, "services.detic.detectors.oracle:build", "simulation stand-in: boxes from the simulator's ground truth")

__all__ = ["DETECTORS", "DeticConfig", "OwlVitConfig"]
