"""Settings of the ``detic`` detector (``--detector detic``, flags ``--detic-*``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from common.messages import MAX_DETECTIONS
from common.settings import Settings, SettingsError, setting
from services.detic.backend import looks_local

#: Where the zero-shot classifier's text embeddings come from (``--detic-classifier``).
CLASSIFIERS = ("clip", "detic")
#: open_clip's name for CLIP ViT-B/32 as OpenAI trained it (QuickGELU): Detic's text encoder's architecture.
CLIP_ARCHITECTURE = "ViT-B-32-quickgelu"


@dataclass(frozen=True)
class DeticConfig(Settings):
    config: str = setting("", "Detic config file (.yaml), e.g. .venv/src/Detic/configs/Detic_LCOCOI21k_CLIP_SwinB_896b32_4x_ft4x_max-size.yaml")
    weights: str = setting("", "Detic weights file (.pth) from Detic's model zoo")
    root: str = setting("", "a Detic checkout, put on sys.path ('' = already importable, as make setup-detic leaves it)")
    score_threshold: float = setting(0.5, "keep a box whose class score is above this (Detic's demo: 0.5)", min=0.0, max=1.0)
    max_detections: int = setting(100, "at most this many boxes per band, best first", min=1, max=MAX_DETECTIONS)
    prompt: str = setting("", "prompt around each class name, with {} ('' = Detic's own 'a {}')")
    classifier: str = setting(
        "clip",
        "zero-shot classifier from: clip = open_clip's ViT-B-32 text tower (--detic-clip-pretrained; the CLIP "
        "scorer's download), detic = Detic's own text encoder (openai's clip package, ~/.cache/clip/ViT-B-32.pt)",
        choices=CLASSIFIERS,
    )
    clip_pretrained: str = setting(
        "openai",
        "classifier clip: ViT-B-32 text weights as --clip-pretrained takes them: a pretrained tag (openai = "
        "Detic's CLIP), a local checkpoint file or folder, or 'random' (tests and benchmarks only)",
    )
    clip_cache_dir: str = setting("", "classifier clip: where hub weights are cached (default: the Hugging Face cache)")

    def check(self) -> None:
        if self.prompt and self.prompt.count("{}") != 1:
            raise SettingsError(f"prompt: {self.prompt!r} must hold exactly one {{}} for the class name")
        # Local files are checked here, at start and before the bus connects.
        for name in ("config", "weights"):
            value = getattr(self, name)
            if value and not Path(value).expanduser().is_file():
                raise SettingsError(f"{name}: no such file: {value}")
        if self.root and looks_local(self.root) and not Path(self.root).expanduser().is_dir():
            raise SettingsError(f"root: no such folder: {self.root}")
        if self.classifier == "clip":
            from services.clip.weights import ModelLoadError, resolve_weights  # light: no torch

            try:
                resolve_weights(self.clip_pretrained, CLIP_ARCHITECTURE)
            except ModelLoadError as exc:
                raise SettingsError(f"clip_pretrained: {str(exc).replace('--clip-pretrained', '--detic-clip-pretrained')}") from None
