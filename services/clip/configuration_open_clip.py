"""Settings of the ``open_clip`` CLIP backend (``--clip-backend open_clip``, flags ``--clip-*``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from common.settings import Settings, SettingsError, setting
from services.clip.weights import ModelLoadError, resolve_weights


@dataclass(frozen=True)
class OpenClipConfig(Settings):
    model: str = setting("ViT-B-32", "open_clip architecture name (the paper's CLIP: ViT-B-32)")
    pretrained: str = setting(
        "openai",
        "weights: an open_clip pretrained tag, a local checkpoint file or folder, or 'random' (benchmarks only)",
    )
    model_config: str = setting("", "local open_clip model-config JSON registered as --clip-model (custom architectures)")
    cache_dir: str = setting("", "where hub weights are cached (default: the Hugging Face cache)")

    def check(self) -> None:
        if not self.model.strip():
            raise SettingsError("model: must not be empty")
        if not self.pretrained.strip():
            raise SettingsError("pretrained: must not be empty (a tag, a local path, or 'random')")
        # Local paths are checked here, at start and before the bus connects (no heavy import needed);
        # a hub tag can only be tried when the model loads.
        try:
            source = resolve_weights(self.pretrained, self.model)
        except ModelLoadError as exc:
            raise SettingsError(str(exc)) from None
        if self.model_config:
            if not Path(self.model_config).expanduser().is_file():
                raise SettingsError(f"model_config: no such file: {self.model_config}")
            if source.kind == "tag":
                raise SettingsError(
                    f"pretrained: with --clip-model-config, give a local checkpoint or 'random', not the hub tag {source.value!r}"
                )
