"""The CLIP scorer's backends (``--clip-backend``): the :data:`CLIP_BACKENDS` registry.

An entry pairs a light configuration class (``configuration_<name>.py``)
with a factory ``factory(config, context) -> SectorModel`` that imports its
stack (torch, open_clip) only when called. :class:`ClipContext` is what the
service gives every backend besides its own config: where to run and how to
cut the band.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from common.registry import Registry
from services.clip.configuration_open_clip import OpenClipConfig
from services.clip.configuration_oracle import OracleClipConfig


@dataclass(frozen=True)
class ClipContext:
    """The service's settings every CLIP backend shares."""

    n_split: int = 8
    overlap: float = 0.25
    fit: str = "squash"
    device: str = "auto"
    precision: str = "auto"
    #: Where the image tower runs (``--runtime``: torch or onnxruntime; services/clip/runtimes.py).
    runtime: str = "torch"
    #: The service's bus, for stand-ins that read it (the simulator's oracle); None outside a service.
    bus: Any = None


CLIP_BACKENDS = Registry("CLIP backend")
CLIP_BACKENDS.add("open_clip", OpenClipConfig, "services.clip.loader:build", "open_clip models (the paper's ViT-B-32)", prefix="clip")
CLIP_BACKENDS.add("oracle", OracleClipConfig, "services.clip.oracle:build", "simulation stand-in: scores from the simulator's ground truth", prefix="oracle")
