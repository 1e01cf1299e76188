"""The scorers on a CUDA device, fp16: what one GPU box can serve.

Run by ``benchmarks/gpu.sh`` (which checks the driver first); on a machine
without CUDA it reports one row saying so and measures nothing.

* CLIP ViT-B-32 (the paper's), fp16, random weights (a forward pass costs
  the same whatever the weights): the whole ``score()`` of a 2000x500 band
  at N = 8, 16, 32, with the N crops in one encoder batch and one crop at a
  time; then one ``score()`` call on the newest frames of 8 robots (one
  batch of 8 x N crops) against 8 calls of one frame, at N = 8;
* OWL-ViT base-patch32, fp16, random weights: ``detect()`` on the band (its
  tiles in one batch), then on 8 robots' bands in one call.

Each figure is the median of repeated runs after warm-up, with
``torch.cuda.synchronize()`` inside the timed call. Rates are 1 / median.
"""

from __future__ import annotations

import numpy as np

from benchmarks.common import Row, median_time_s

W, H = 2000, 500
ROBOTS = 8


#: Not in a plain ``python -m benchmarks`` (needs CUDA: benchmarks/gpu.sh runs it).
IN_DEFAULT_RUN = False

def run(quick: bool) -> list[Row]:
    try:
        import torch
    except ImportError:
        return [Row("no torch: nothing measured", 0.0, "-", "install the models extra")]
    if not torch.cuda.is_available():
        return [Row("no CUDA device: nothing measured", 0.0, "-", "benchmarks/gpu.sh says why (driver, torch build)")]
    return measure("cuda", "fp16", quick)


def measure(device: str, precision: str, quick: bool) -> list[Row]:
    """The rows of :func:`run` on ``device`` in ``precision`` (``cpu``/``fp32`` only to check this code)."""
    import torch

    from benchmarks.bench_clip import textured_band
    from services.clip.loader import load_open_clip
    from services.clip.model import ClipSectorModel
    from services.detic.detectors.owlvit import OwlVitDetector
    from services.detic.offline import random_owlvit
    from services.detic.vocabulary import lvis_v1

    repeats, warmup = (1, 0) if quick == "check" else (5, 2) if quick else (20, 5)
    cuda = device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    gpu = torch.cuda.get_device_name(0) if cuda else "cpu"
    where = f"{gpu}, {precision}, torch {torch.__version__}, CUDA {torch.version.cuda}"
    band = textured_band(W, H)
    bands = [np.roll(band, 97 * k, axis=1) for k in range(ROBOTS)]
    rows: list[Row] = []

    def timed(fn) -> float:
        def call() -> None:
            fn()
            sync()

        return median_time_s(call, repeats=repeats, warmup=warmup)

    loaded = load_open_clip("ViT-B-32", "random", device=device, precision=precision)
    for n in (8, 16, 32):
        m = ClipSectorModel.from_loaded(loaded, n_split=n, overlap=0.25, fit="squash")
        m.prepare("go to the kitchen")
        t_batch = timed(lambda: m.score([band]))
        pixels = m.fit_crops([band]).copy()
        t_one = timed(lambda: m.similarities(pixels, batch_size=1))
        t_fwd = timed(lambda: m.similarities(pixels))
        rows += [
            Row(f"CLIP ViT-B-32 N={n}: score() per frame", t_batch * 1e3, "ms", f"crop, preprocess, encode, cosine; {where}"),
            Row(f"CLIP ViT-B-32 N={n}: frames/s", 1.0 / t_batch, "Hz", "one robot; goal >= 60 Hz"),
            Row(f"CLIP ViT-B-32 N={n}: encoder, crops one at a time / batched", t_one / t_fwd, "x", "same run, same crops"),
        ]
    m = ClipSectorModel.from_loaded(loaded, n_split=8, overlap=0.25, fit="squash")
    m.prepare("go to the kitchen")
    t_many = timed(lambda: m.score(bands))
    t_each = timed(lambda: [m.score([b]) for b in bands])
    rows += [
        Row(f"CLIP N=8: {ROBOTS} robots' frames in one score()", t_many * 1e3, "ms", where),
        Row("CLIP N=8: robots at 10 Hz one GPU serves (batched)", 0.1 / t_many * ROBOTS, "robots", "goal >= 8"),
        Row(f"CLIP N=8: {ROBOTS} calls of one frame / one call of {ROBOTS}", t_each / t_many, "x", "same run"),
    ]
    m = loaded = None  # freed before the cache is emptied
    if cuda:
        torch.cuda.empty_cache()

    model, processor = random_owlvit("base", seed=0)
    detector = OwlVitDetector(
        model, processor, lvis_v1(), name="owlvit:base-random", device=device,
        dtype=torch.float16 if precision == "fp16" else torch.float32,
    )
    t_one = timed(lambda: detector.detect([band]))
    t_many = timed(lambda: detector.detect(bands))
    rows += [
        Row("OWL-ViT base: detect() on the band", t_one * 1e3, "ms", f"tiles in one batch, 1203 LVIS queries; {where}"),
        Row("OWL-ViT base: frames/s", 1.0 / t_one, "Hz", "one robot; goal >= 20 Hz"),
        Row(f"OWL-ViT base: {ROBOTS} robots' bands in one detect()", t_many * 1e3, "ms", where),
        Row("OWL-ViT base: robots at 10 Hz one GPU serves", 0.1 / t_many * ROBOTS, "robots", "goal >= 8 (with CLIP beside it: less)"),
    ]
    return rows
