"""Detic scorer: per-frame cost of each step on a 2000x500 band.

Figures (medians over repeated runs after warm-up; every row names the torch
device and thread count it ran with):

* tiling + preprocessing: the band cut into 6 overlapping square windows
  (wrapping round the seam) and put through OWL-ViT's own image processor,
  at the base model's 768² and the tiny model's 96²;
* the detector on the band: the image tower and the two heads on those
  windows against the 1203 LVIS v1 text queries (forward only), and the
  whole ``OwlVitDetector.detect`` (preprocessing, forward, post-processing,
  per-class thresholds, NMS across windows). ``base`` has the architecture
  of google/owlvit-base-patch32 built from its config with random weights
  (no hub is reachable here): the same arithmetic as the real weights, but
  the number of boxes that pass the threshold, so the post-processing cost,
  is not the real model's. ``tiny`` is the test model;
* the vocabulary's text embeddings, computed once at start (1203 prompts);
* sentence building for 8 sectors from 40 boxes (pure numpy);
* Sentence-BERT: the real all-MiniLM-L6-v2 embedding 8 sector sentences
  with no cache, and with the sentence cache holding them (the ratio is
  measured in the same run), plus one instruction;
* the whole scorer (tiny detector + real MiniLM) per frame, as the service
  runs it;
* Detic, the paper's detector, where ``make setup-detic`` installed it: its
  R18 and SwinB architectures built from Detic's configs with random
  weights (saved and loaded back as ``--detic-weights``), ``detect()`` on the
  band at Detic's threshold 0.5 (fp32, masks off, as the backend runs it);
  and the 1203-class zero-shot classifier from open_clip's ViT-B-32 text
  tower (prompts cut to their longest) against Detic's own text encoder
  (77 tokens), on the same prompts in the same run.
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import Row, median_time_s

W, H, N = 2000, 500, 8
SENTENCE_LABELS = (
    "table", "chair", "monitor", "keyboard", "cup", "book", "sofa", "pillow", "lamp", "microwave oven",
    "refrigerator", "sink", "cabinet", "door", "window", "television set", "bottle", "plant", "clock", "bed",
)  # fmt: skip


def _band() -> np.ndarray:
    """A textured band (smooth noise), so the image processor sees an image, not a constant."""
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 255, (H // 10, W // 10, 3), dtype=np.uint8)
    return np.repeat(np.repeat(coarse, 10, axis=0), 10, axis=1)


def _boxes(count: int, rng: np.random.Generator) -> tuple[list[str], np.ndarray]:
    x0 = rng.uniform(0, W, count)
    y0 = rng.uniform(0, H * 0.8, count)
    w = rng.uniform(20, 400, count)
    h = rng.uniform(20, H * 0.5, count)
    labels = [SENTENCE_LABELS[i % len(SENTENCE_LABELS)] for i in range(count)]
    return labels, np.stack([x0, y0, x0 + w, np.minimum(y0 + h, H)], axis=1)


def run(quick: bool) -> list[Row]:
    import torch

    from common.runtime import resolve_device
    from services.detic.detectors.owlvit import OwlVitDetector
    from services.detic.offline import random_owlvit
    from services.detic.sbert import SentenceEncoder
    from services.detic.sentences import sector_sentences
    from services.detic.service import DeticScorer
    from services.detic.tiling import crop_tiles, tile_layout
    from services.detic.vocabulary import lvis_v1

    device = resolve_device("auto")
    threads = torch.get_num_threads()
    where = f"{device}, {threads} torch threads"
    band = _band()
    vocabulary = lvis_v1()
    layout = tile_layout(W, H, 0.25)
    rows: list[Row] = []

    for size, repeats in (("base", 3 if quick else 7), ("tiny", 10 if quick else 50)):
        t0 = time.perf_counter()
        model, processor = random_owlvit(size, seed=0)
        detector = OwlVitDetector(model, processor, vocabulary, name=f"owlvit:{size}-random", device=device)
        load_s = time.perf_counter() - t0
        side = model.config.vision_config.image_size
        rows.append(
            Row(f"owlvit {size}: build + 1203 text embeddings", load_s, "s", f"{where}; once at start, single run")
        )
        t = median_time_s(lambda: detector.preprocess(crop_tiles(band, layout)), repeats=max(repeats, 5), warmup=1)
        note = f"{where}; {layout.count} windows -> {side}²"
        rows.append(Row(f"owlvit {size}: tiling + preprocess", t * 1e3, "ms", note))

        pixels = detector.preprocess(crop_tiles(band, layout))

        def forward() -> None:
            with torch.inference_mode():
                detector.forward(pixels)
            if device.startswith("cuda"):
                torch.cuda.synchronize()

        t_forward = median_time_s(forward, repeats=repeats, warmup=1)
        patches = (side // model.config.vision_config.patch_size) ** 2
        note = f"{where}; {layout.count} windows x {patches} patches, 1203 queries"
        rows.append(Row(f"owlvit {size}: forward on the band", t_forward * 1e3, "ms", note))

        count = [0]

        def detect() -> None:
            count[0] = len(detector.detect([band])[0])

        t = median_time_s(detect, repeats=repeats, warmup=1)
        note = f"{where}; threshold 0.1, NMS 0.5, max 100; random weights: {count[0]} boxes kept"
        rows.append(Row(f"owlvit {size}: detect() on the band", t * 1e3, "ms", note))
        detector = model = None  # freed before the next size loads

    rng = np.random.default_rng(1)
    labels, boxes = _boxes(40, rng)
    sentences = sector_sentences(labels, boxes, W, H, N, 0.25)
    t = median_time_s(lambda: sector_sentences(labels, boxes, W, H, N, 0.25), repeats=200 if quick else 1000, warmup=10)
    rows.append(Row("sentences: 8 sectors from 40 boxes", t * 1e3, "ms", "numpy, one thread"))

    encoder = SentenceEncoder(device=device, cache_size=0)
    cached = SentenceEncoder(device=device)
    cached.encode(sentences)
    repeats = 10 if quick else 50
    t_cold = median_time_s(lambda: encoder.encode(sentences), repeats=repeats, warmup=2)
    t_warm = median_time_s(lambda: cached.encode(sentences), repeats=repeats * 10, warmup=2)
    words = sum(len(s.split()) for s in sentences)
    rows.append(Row("MiniLM: 8 sector sentences, no cache", t_cold * 1e3, "ms", f"{where}; {words} words in all"))
    rows.append(Row("MiniLM: 8 sector sentences, cached", t_warm * 1e3, "ms", f"{where}; every sentence a hit"))
    rows.append(Row("MiniLM: no cache / cached", t_cold / t_warm, "x", "same run"))
    instruction = "Please look at the microwave oven"
    t = median_time_s(lambda: encoder.encode([instruction]), repeats=repeats, warmup=2)
    rows.append(Row("MiniLM: one instruction", t * 1e3, "ms", f"{where}; once per new instruction"))

    model, processor = random_owlvit("tiny", seed=0)
    tiny = OwlVitDetector(model, processor, vocabulary, name="owlvit:tiny-random", device=device)
    scorer = DeticScorer(tiny, SentenceEncoder(device=device, cache_size=0), n_split=N, overlap=0.25)
    scorer.prepare(instruction)
    t = median_time_s(lambda: scorer.score([band]), repeats=repeats, warmup=2)
    rows.append(Row("scorer per frame: tiny owlvit + MiniLM", t * 1e3, "ms", f"{where}; no sentence cache"))
    rows += detic_rows(quick, band, vocabulary, device, where)
    return rows


def detic_rows(quick: bool, band: np.ndarray, vocabulary, device: str, where: str) -> list[Row]:
    """Detic R18 and SwinB on the band, and the classifier's two text encoders; [] without detectron2/Detic."""
    if any(importlib.util.find_spec(m) is None for m in ("detectron2", "detic", "centernet")):
        print("bench detic: detectron2/Detic not installed (make setup-detic): no Detic rows", file=sys.stderr)
        return []
    import torch

    from services.detic.detectors.detic import DeticDetector, clip_text_encoder, import_detic, zero_shot_classifier
    from services.detic.offline import DETIC_R18, DETIC_SWINB, detic_checkout, save_random_detic

    rows: list[Row] = []
    checkout = detic_checkout()
    repeats = 3 if quick else 7
    with tempfile.TemporaryDirectory(prefix="bench-detic-") as tmp:
        for arch, config in (("R18", DETIC_R18), ("SwinB", DETIC_SWINB)):
            weights = save_random_detic(Path(tmp) / f"detic-{arch}-random.pth", config, seed=0)
            t0 = time.perf_counter()
            detector = DeticDetector(str(checkout / config), str(weights), vocabulary, device=device, clip_pretrained="random")
            load_s = time.perf_counter() - t0
            weights.unlink()
            rows.append(Row(f"detic {arch}: build + 1203-class classifier", load_s, "s", f"{where}; once at start, single run"))
            h, w = detector.model_inputs(band)["image"].shape[1:]
            count = [0]

            def detect() -> None:
                count[0] = len(detector.detect([band])[0])
                if device.startswith("cuda"):
                    torch.cuda.synchronize()

            t = median_time_s(detect, repeats=repeats, warmup=1)
            note = f"{where}; resized to {w}x{h}, fp32, threshold 0.5; random weights: {count[0]} boxes kept"
            rows.append(Row(f"detic {arch}: detect() on the band", t * 1e3, "ms", note))
            detector = None  # free it before the next architecture is built

    # The classifier: the same prompts through both encoders (random weights: the arithmetic is the real one).
    names = list(vocabulary.names)
    encode, _ = clip_text_encoder("random", device=device)
    t_all = median_time_s(lambda: zero_shot_classifier(names, encode), repeats=1 if quick else 3, warmup=0)
    rows.append(Row("classifier: open_clip text tower, 1203 LVIS prompts", t_all, "s", f"{where}; prompts cut to their longest"))
    subset = names[:: max(1, len(names) // 128)][:128]
    detic_encoder = import_detic()["text_encoder"].build_text_encoder(pretrain=False).to(device).eval()

    def detic_encode(texts: list[str]):
        with torch.inference_mode():
            return detic_encoder(texts)

    t_ours = median_time_s(lambda: zero_shot_classifier(subset, encode), repeats=3, warmup=1)
    t_theirs = median_time_s(lambda: zero_shot_classifier(subset, detic_encode), repeats=1 if quick else 3, warmup=0)
    note = f"{where}; {len(subset)} LVIS prompts, same run"
    rows.append(Row("classifier: open_clip text tower, 128 prompts", t_ours * 1e3, "ms", note))
    rows.append(Row("classifier: Detic's text encoder (77 tokens), 128 prompts", t_theirs * 1e3, "ms", note))
    rows.append(Row("classifier: Detic's encoder / open_clip, trimmed", t_theirs / t_ours, "x", "same run"))
    return rows
