"""CLIP scorer: crops, preprocessing and the image encoder, batched vs one crop at a time.

Per frame of a 2000x500 band (overlap 0.25), for N = 4, 8, 16, 32 sectors:

* crop + preprocess: cut the sectors (wrap-around ones joined), fit each to
  the encoder's 224x224 input (``squash``, INTER_AREA), and turn the uint8
  crops into the normalised NCHW tensor on the device;
* the image encoder on all N crops as one batch, and on the same crops one
  at a time, and their ratio (same run, same crops);
* the whole ``score`` call at the default N = 8 (crop, preprocess, encode,
  cosine with the cached instruction), and encoding one instruction.

Architectures: ViT-B-32 (the paper's CLIP) and ViT-S-32, with random weights
(``--clip-pretrained random``: the cost of a forward pass does not depend on
the weights, and no download is needed). On the CPU, torch and OpenCV run on
one thread (``torch.set_num_threads(1)``, ``cv2.setNumThreads(1)``) unless
``REFLEXNAV_BENCH_THREADS`` says otherwise; on CUDA the encoders run in fp16
(open_clip's ``fp16`` precision), as the service does. Every row's note
names the device, dtype and thread count. Each figure is a median over
repeated runs after warm-up.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from benchmarks.common import Row, median_time_s

ARCHS = ("ViT-B-32", "ViT-S-32")
SPLITS = (4, 8, 16, 32)
W, H = 2000, 500
OVERLAP = 0.25


def textured_band(width: int = W, height: int = H) -> np.ndarray:
    """Smooth colour noise: content for the resize to average (its values do not change the timing)."""
    rng = np.random.default_rng(0)
    noise = rng.normal(128, 60, (height, width, 3)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 3.0), 0, 255).astype(np.uint8)


def run(quick: bool) -> list[Row]:
    import torch

    from services.clip.loader import load_open_clip
    from services.clip.model import ClipSectorModel

    cuda = torch.cuda.is_available()
    device = "cuda" if cuda else "cpu"
    threads_before, cv_threads_before = torch.get_num_threads(), cv2.getNumThreads()
    threads = int(os.environ.get("REFLEXNAV_BENCH_THREADS", "1"))
    if not cuda:
        torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    repeats, warmup = (2, 1) if quick else (10, 3)

    def timed(fn) -> float:
        def call() -> None:
            fn()
            if cuda:
                torch.cuda.synchronize()

        return median_time_s(call, repeats=repeats, warmup=warmup)

    band = textured_band()
    rows: list[Row] = []
    try:
        for arch in ARCHS:
            loaded = load_open_clip(arch, "random", device=device)
            dtype = str(loaded.dtype).removeprefix("torch.")
            where = f"{device}{' ' + torch.cuda.get_device_name(0) if cuda else ''}, {dtype}, " + (
                f"torch threads {torch.get_num_threads()}" if not cuda else f"cv2 threads {threads}"
            )
            for n in SPLITS:
                m = ClipSectorModel.from_loaded(loaded, n_split=n, overlap=OVERLAP, fit="squash")
                m.prepare("go to the kitchen")
                note = f"{n} crops {'x'.join(map(str, m.input_hw))}; {where}"
                t_pre = timed(lambda: m.to_input(m.fit_crops([band])))
                pixels = m.fit_crops([band]).copy()
                t_batch = timed(lambda: m.embed_crops(pixels))
                t_one = timed(lambda: m.embed_crops(pixels, batch_size=1))
                label = f"{arch} N={n}"
                rows += [
                    Row(f"{label}: crop+preprocess", t_pre * 1e3, "ms", note),
                    Row(f"{label}: forward batched", t_batch * 1e3, "ms", note),
                    Row(f"{label}: forward one crop at a time", t_one * 1e3, "ms", note),
                    Row(f"{label}: one-at-a-time / batched", t_one / t_batch, "x", "same run, same crops"),
                ]
            m = ClipSectorModel.from_loaded(loaded, n_split=8, overlap=OVERLAP, fit="squash")
            m.prepare("go to the kitchen")
            t_frame = timed(lambda: m.score([band]))
            rows += [
                Row(f"{arch} N=8: whole score() per frame", t_frame * 1e3, "ms", f"crop, preprocess, encode, cosine; {where}"),
                Row(f"{arch} N=8: frames/s", 1.0 / t_frame, "fps", where),
                Row(f"{arch}: encode one instruction", timed(lambda: m.embed_text("go to the kitchen")) * 1e3, "ms",
                    f"once per instruction (cached); {where}"),
            ]  # fmt: skip
            del m, loaded
    finally:
        torch.set_num_threads(threads_before)
        cv2.setNumThreads(cv_threads_before)
    return rows
