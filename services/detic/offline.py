"""Offline stand-ins for the detectors: a CLIP tokenizer from local files, random-weight models on disk.

Where no model hub can be reached (tests, benchmarks, air-gapped machines),
two things are still possible:

* :func:`clip_tokenizer` builds the CLIP BPE tokenizer OWL-ViT uses from the
  vocabulary that ``open_clip`` ships (``bpe_simple_vocab_16e6.txt.gz``); its
  ids match ``open_clip.tokenize`` and the hub's OWL-ViT tokenizer (padding
  with ``!``, id 0, as ``google/owlvit-base-patch32`` does);
* :func:`save_random_owlvit` writes a folder with a randomly initialised
  OWL-ViT and its processor, which ``from_pretrained(folder)`` loads back
  like any real checkpoint: the service runs it through exactly the code
  path it uses for real weights. ``size="base"`` has the shape of
  ``google/owlvit-base-patch32`` (for timing), ``size="tiny"`` is a few MB
  (for tests).

* :func:`save_random_detic` builds Detic's model from one of its configs
  with random weights (as detectron2 initialises it) and saves its state
  dict as detectron2 checkpoints hold it (``{"model": ...}``), which
  ``--detic-weights`` loads back like a file from Detic's model zoo. It
  needs detectron2 and Detic (``make setup-detic``).

Random weights detect nothing meaningful; they exercise the code, not the
model.
"""

from __future__ import annotations

import gzip
from pathlib import Path
from typing import Any

#: open_clip's SimpleTokenizer reads this many merges from the BPE file (49152 − 256 − 2).
_CLIP_MERGES = 49152 - 256 - 2

TINY = {
    "text_config": {
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "max_position_embeddings": 16,
    },
    "vision_config": {
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "image_size": 96,
        "patch_size": 16,
    },
    "projection_dim": 32,
}
#: OwlViTConfig's defaults are google/owlvit-base-patch32's shape (ViT-B/32 at 768², 12+12 layers).
BASE: dict[str, Any] = {}
SIZES = {"tiny": TINY, "base": BASE}


def clip_tokenizer(model_max_length: int = 16, pad_token: str = "!") -> Any:
    """A transformers ``CLIPTokenizer`` built from open_clip's shipped BPE vocabulary."""
    from open_clip.tokenizer import bytes_to_unicode, default_bpe
    from transformers import CLIPTokenizer

    lines = gzip.open(default_bpe()).read().decode("utf-8").split("\n")
    merges = [tuple(line.split()) for line in lines[1 : _CLIP_MERGES + 1]]
    symbols = list(bytes_to_unicode().values())
    tokens = symbols + [s + "</w>" for s in symbols] + ["".join(m) for m in merges]
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    vocab = {t: i for i, t in enumerate(tokens)}
    return CLIPTokenizer(vocab=vocab, merges=merges, pad_token=pad_token, model_max_length=model_max_length)


def random_owlvit(size: str = "tiny", seed: int = 0) -> tuple[Any, Any]:
    """A randomly initialised ``OwlViTForObjectDetection`` and its ``OwlViTProcessor``."""
    import torch
    from transformers import OwlViTConfig, OwlViTForObjectDetection, OwlViTImageProcessor, OwlViTProcessor

    if size not in SIZES:
        raise ValueError(f"size {size!r}: one of {', '.join(SIZES)}")
    config = OwlViTConfig(**SIZES[size])
    torch.manual_seed(seed)
    model = OwlViTForObjectDetection(config).eval()
    side = config.vision_config.image_size
    square = {"height": side, "width": side}
    image_processor = OwlViTImageProcessor(size=square, crop_size=square)
    tokenizer = clip_tokenizer(model_max_length=config.text_config.max_position_embeddings)
    return model, OwlViTProcessor(image_processor=image_processor, tokenizer=tokenizer)


def save_random_owlvit(folder: str | Path, size: str = "tiny", seed: int = 0) -> Path:
    """Write a random OWL-ViT and its processor to ``folder``; returns the folder."""
    folder = Path(folder)
    model, processor = random_owlvit(size, seed)
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder


#: Detic's configs the tests and the benchmark build (paths under a Detic checkout).
DETIC_R18 = "configs/Detic_LCOCOI21k_CLIP_R18_640b32_4x_ft4x_max-size.yaml"
DETIC_SWINB = "configs/Detic_LCOCOI21k_CLIP_SwinB_896b32_4x_ft4x_max-size.yaml"


def detic_checkout(detic_root: str = "") -> Path:
    """The Detic checkout in use: ``detic_root``, else the one the importable ``detic`` package lives in."""
    from services.detic.detectors.detic import import_detic

    if detic_root:
        return Path(detic_root).expanduser().resolve()
    mods = import_detic("")
    return Path(mods["detic_config"].__file__).resolve().parents[1]


def save_random_detic(path: str | Path, config: str = DETIC_R18, *, seed: int = 0, detic_root: str = "") -> Path:
    """Write a random-weights checkpoint of Detic's model for ``config`` to ``path``; returns ``path``.

    ``config`` is a config file, or a path relative to the Detic checkout
    (:data:`DETIC_R18`, :data:`DETIC_SWINB`). The model is built the way
    the ``detic`` detector builds it (``detic_cfg``), with torch's generator
    seeded by ``seed``, and saved whole (mask head and classifier included) as a
    zoo file is.
    """
    import torch

    from services.detic.detectors.detic import build_detic_model, detic_cfg, import_detic

    mods = import_detic(detic_root)
    config_file = Path(config)
    if not config_file.is_absolute() and not config_file.is_file():
        config_file = detic_checkout(detic_root) / config
    cfg = detic_cfg(mods, str(config_file), detic_root=detic_root, device="cpu", mask_on=True)
    torch.manual_seed(seed)
    model = build_detic_model(mods, cfg)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": model.state_dict()}, path)
    return path
