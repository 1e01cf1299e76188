"""Random-weight CLIP models written to disk, for tests and smoke runs without a model hub.

:func:`save_random_clip` builds an open_clip model of a given architecture
with random weights and writes what a user would have for real weights:

* ``<name>.json``: the architecture as an open_clip model config (what
  ``--clip-model-config`` takes),
* ``<name>.pt``: the state dict (what ``--clip-pretrained FILE`` takes),
* ``<name>-hub/``: a hub-style folder, ``open_clip_config.json`` (model and
  preprocess config) plus ``open_clip_pytorch_model.bin`` (what
  ``--clip-pretrained FOLDER`` takes, as a downloaded hub repository is laid out).

The service then loads them through exactly the loader it uses for real
weights. :data:`TINY` is a ViT of width 64 with 2 layers on 32 px inputs and a
2-layer text tower with a 16-token context: 3.4 M parameters (almost all of
them the token embedding of CLIP's 49 408-word vocabulary), 13.5 MB on disk,
milliseconds per forward pass. Random weights score nothing
meaningful; they exercise the code, not the model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: A tiny CLIP: ViT 64 wide, 2 layers, 32 px, patch 8; text 64 wide, 2 layers, context 16.
TINY: dict[str, Any] = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 2, "width": 64, "head_width": 32, "patch_size": 8},
    "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2},
}
#: OpenAI CLIP's pixel statistics (open_clip's defaults).
PREPROCESS: dict[str, Any] = {
    "mean": [0.48145466, 0.4578275, 0.40821073],
    "std": [0.26862954, 0.26130258, 0.27577711],
}


@dataclass(frozen=True)
class SavedClip:
    """Where :func:`save_random_clip` wrote the model."""

    name: str  # the architecture name to pass as --clip-model
    config: Path  # --clip-model-config
    checkpoint: Path  # --clip-pretrained FILE
    hub_folder: Path  # --clip-pretrained FOLDER (no --clip-model-config needed)


def save_random_clip(folder: str | Path, name: str = "tiny-clip", model_cfg: dict[str, Any] | None = None, seed: int = 0) -> SavedClip:
    """Build a random open_clip model of ``model_cfg`` (default :data:`TINY`) and save it under ``folder``."""
    import torch
    from open_clip.model import CLIP

    cfg = dict(TINY if model_cfg is None else model_cfg)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    # The CLIP class itself, not open_clip's registry: nothing global changes here.
    model = CLIP(cfg["embed_dim"], cfg["vision_cfg"], cfg["text_cfg"], quick_gelu=cfg.get("quick_gelu", False))
    state = model.state_dict()
    config = folder / f"{name}.json"
    config.write_text(json.dumps(cfg, indent=1))
    checkpoint = folder / f"{name}.pt"
    torch.save(state, checkpoint)
    hub = folder / f"{name}-hub"
    hub.mkdir(exist_ok=True)
    size = cfg["vision_cfg"]["image_size"]
    (hub / "open_clip_config.json").write_text(
        json.dumps({"model_cfg": cfg, "preprocess_cfg": {**PREPROCESS, "size": size}}, indent=1)
    )
    torch.save(state, hub / "open_clip_pytorch_model.bin")
    return SavedClip(name, config, checkpoint, hub)
