"""Where the CLIP weights come from: ``--clip-pretrained`` resolved to a file, a folder, a hub tag or none.

Light on purpose (no torch, no open_clip): the CLIP backend's settings check
local paths with it at start, before the bus connects, and the loader
(:mod:`services.clip.loader`) builds on it. The resolution order is in the
loader's docstring.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.scorer import ModelUnavailable

RANDOM = "random"
WEIGHT_SUFFIXES = (".bin", ".pt", ".pth", ".safetensors")
#: What open_clip looks for next to an open_clip_config.json (it ignores ``.pt``).
HUB_FOLDER_SUFFIXES = (".safetensors", ".bin", ".pth")
HUB_CONFIG = "open_clip_config.json"
#: Checkpoint names looked for in a folder, best first (open_clip's own preference).
FOLDER_CHECKPOINTS = (
    "open_clip_model.safetensors",
    "open_clip_pytorch_model.safetensors",
    "open_clip_pytorch_model.bin",
    "open_clip_pytorch_model.pth",
    "model.safetensors",
    "pytorch_model.bin",
    "model.pth",
)

OFFLINE_HINT = """\
To provide the weights without network access, either:
  * download them once on a machine with network, e.g.
      python -c "import open_clip; open_clip.create_model('{model}', pretrained='{tag}')"
    which stores them in the Hugging Face cache (~/.cache/huggingface, or $HF_HOME);
    copy that cache here (or point --clip-cache-dir at a copy of its hub/ folder) and run with
    HF_HUB_OFFLINE=1; or
  * pass a local copy: --clip-pretrained /path/to/folder holding open_clip_config.json and
    open_clip_pytorch_model.bin (for ViT-B-32/openai: the files of
    https://huggingface.co/timm/vit_base_patch32_clip_224.openai), or a checkpoint file:
    --clip-pretrained /path/to/open_clip_pytorch_model.bin (OpenAI's weights as a bare file
    need --clip-model ViT-B-32-quickgelu, the activation they were trained with)."""


class ModelLoadError(ModelUnavailable):
    """The model or its weights could not be loaded; the message says why and what to do."""


@dataclass(frozen=True)
class WeightsSource:
    """What ``--clip-pretrained`` resolved to."""

    kind: str  # "random" | "file" | "folder" | "tag"
    value: str  # the file, the folder, or the tag

    def describe(self) -> str:
        return Path(self.value).name if self.kind in ("file", "folder") else self.value


def looks_like_path(value: str) -> bool:
    return os.sep in value or "/" in value or value.startswith((".", "~")) or value.lower().endswith(WEIGHT_SUFFIXES)


def resolve_weights(pretrained: str, model_name: str = "ViT-B-32") -> WeightsSource:
    """Classify ``--clip-pretrained`` (see the module docstring); raises ModelLoadError."""
    value = pretrained.strip()
    if not value:
        raise ModelLoadError("--clip-pretrained is empty: give a pretrained tag (e.g. openai), a local file or folder, or 'random'")
    if value == RANDOM:
        return WeightsSource("random", value)
    path = Path(value).expanduser()
    if path.is_file():
        return WeightsSource("file", str(path))
    if path.is_dir():
        if (path / HUB_CONFIG).is_file():
            # open_clip would quietly build a random model from a config folder without weights.
            if not any(p.is_file() and p.suffix in HUB_FOLDER_SUFFIXES for p in path.iterdir()):
                raise ModelLoadError(
                    f"--clip-pretrained folder {path} has {HUB_CONFIG} but no weights "
                    f"(a {', '.join(HUB_FOLDER_SUFFIXES)} file such as open_clip_pytorch_model.bin)\n"
                    + OFFLINE_HINT.format(model=model_name, tag="openai")
                )
            return WeightsSource("folder", str(path))
        for name in FOLDER_CHECKPOINTS:
            if (path / name).is_file():
                return WeightsSource("file", str(path / name))
        found = sorted(p for p in path.iterdir() if p.is_file() and p.suffix in WEIGHT_SUFFIXES)
        if len(found) == 1:
            return WeightsSource("file", str(found[0]))
        what = "no checkpoint" if not found else f"several checkpoints ({', '.join(p.name for p in found)})"
        raise ModelLoadError(f"--clip-pretrained folder {path} has no {HUB_CONFIG} and {what}: pass the checkpoint file itself")
    if looks_like_path(value):
        raise ModelLoadError(f"--clip-pretrained: no such file or folder: {path}\n" + OFFLINE_HINT.format(model=model_name, tag="openai"))
    return WeightsSource("tag", value)


def read_model_config(path: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(model_cfg, preprocess_cfg) from an open_clip model-config or hub-style config JSON."""
    try:
        obj = json.loads(Path(path).expanduser().read_text())
    except (OSError, ValueError) as exc:
        raise ModelLoadError(f"--clip-model-config {path}: cannot read it as JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise ModelLoadError(f"--clip-model-config {path}: expected a JSON object")
    model_cfg, preprocess_cfg = (obj["model_cfg"], obj.get("preprocess_cfg", {})) if "model_cfg" in obj else (obj, {})
    missing = [k for k in ("embed_dim", "vision_cfg", "text_cfg") if k not in model_cfg]
    if missing:
        raise ModelLoadError(f"--clip-model-config {path}: not an open_clip model config (missing {', '.join(missing)})")
    return model_cfg, preprocess_cfg
