"""Offline stand-ins for OWL-ViT: a CLIP tokenizer from local files, random-weight model folders.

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
