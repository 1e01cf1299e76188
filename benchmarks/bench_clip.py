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

Then, on the CPU, **runtime x precision** (``--runtime``, ``--precision``;
services/clip/runtimes.py): the whole ``score()`` of a frame for ViT-B-32 at
N = 4, 8, 16 with 1 and 2 threads (torch, ONNX Runtime and OpenCV all on that
many), for torch fp32 / bf16 / int8 and ONNX Runtime fp32 / int8, built
exactly as the service builds them (the same seeded random weights for
every row, exported once into a temporary cache); beside them the speed
ratio of each to torch fp32 at the same N and threads, the int8 agreement
cosine the guard measured (random weights: real ones may differ, which is
why the guard runs on the user's), and the N that ``--n-split auto
--target-hz 10`` would pick from those rates (the service measures it
again at its own start).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from benchmarks.common import Row, median_time_s

ARCHS = ("ViT-B-32", "ViT-S-32")
SPLITS = (4, 8, 16, 32)
W, H = 2000, 500
OVERLAP = 0.25
#: The runtime x precision section (CPU): what runs where, at which N, on how many threads.
RUNTIME_ARCH = "ViT-B-32"
RUNTIME_PRECISIONS = (("torch", "fp32"), ("torch", "bf16"), ("torch", "int8"), ("onnxruntime", "fp32"), ("onnxruntime", "int8"))
RUNTIME_SPLITS = (4, 8, 16)
RUNTIME_THREADS = (1, 2)
AUTO_TARGET_HZ = 10.0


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
            m = loaded = None  # this architecture freed before the next one loads
        rows += runtime_rows(band, repeats=repeats, warmup=warmup)
    finally:
        torch.set_num_threads(threads_before)
        cv2.setNumThreads(cv_threads_before)
    return rows


def build_cpu_model(runtime: str, precision: str, n_split: int, cache: Path):
    """ViT-B-32 with the same seeded random weights every call, in ``runtime`` at ``precision`` on the CPU, built by
    the service's loader (services/clip/loader.py ``build``), its ONNX export cached in ``cache``."""
    import torch

    from services.clip.backend import ClipContext
    from services.clip.configuration_open_clip import OpenClipConfig
    from services.clip.loader import build

    torch.manual_seed(0)
    config = OpenClipConfig(model=RUNTIME_ARCH, pretrained="random")
    context = ClipContext(n_split=n_split, overlap=OVERLAP, fit="squash", device="cpu", precision=precision, runtime=runtime)
    return build(config, context, onnx_cache=cache)


def runtime_rows(band: np.ndarray, *, repeats: int, warmup: int) -> list[Row]:
    """The runtime x precision x N x threads section (see the module docstring).

    For each thread count every model is built first, then timed in turns
    (one ``score()`` of each, round after round, medians over the rounds), so
    load from other work on the machine falls on all of them alike and the
    ratios stay comparable even when single figures wander.
    """
    import statistics
    import time

    import torch

    from services.clip.service import choose_n_split

    rows: list[Row] = []
    fps: dict[tuple[str, str, int, int], float] = {}
    cosine: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="reflexnav-bench-onnx-") as tmp:
        for threads in RUNTIME_THREADS:
            torch.set_num_threads(threads)
            cv2.setNumThreads(threads)
            models = {(rt, pr): build_cpu_model(rt, pr, 8, Path(tmp)) for rt, pr in RUNTIME_PRECISIONS}
            for (runtime, _), m in models.items():
                if "int8_cosine" in m.describe():
                    cosine[runtime] = float(m.describe()["int8_cosine"])
                m.prepare("go to the kitchen")
            for n in RUNTIME_SPLITS:
                times: dict[tuple[str, str], list[float]] = {key: [] for key in models}
                for m in models.values():
                    m.n_split = n
                    for _ in range(warmup):
                        m.score([band])
                for _ in range(repeats):
                    for key, m in models.items():
                        t0 = time.perf_counter()
                        m.score([band])
                        times[key].append(time.perf_counter() - t0)
                for (runtime, precision), m in models.items():
                    t = statistics.median(times[runtime, precision])
                    fps[runtime, precision, n, threads] = 1.0 / t
                    rows.append(Row(
                        f"{RUNTIME_ARCH} {runtime} {precision} N={n} threads={threads}: score()", 1.0 / t, "fps",
                        f"{t * 1e3:.1f} ms per frame; cpu, ran {m.precision}, torch/onnxruntime/cv2 threads {threads}",
                    ))  # fmt: skip
            del models
        for threads in RUNTIME_THREADS:
            for runtime, precision in RUNTIME_PRECISIONS:
                if (runtime, precision) == ("torch", "fp32"):
                    continue
                for n in RUNTIME_SPLITS:
                    rows.append(Row(
                        f"{runtime} {precision} / torch fp32, N={n} threads={threads}",
                        fps[runtime, precision, n, threads] / fps["torch", "fp32", n, threads], "x",
                        "speed ratio (frames/s), same run, timed in turns" + (
                            f"; int8 agreement cosine {cosine[runtime]:.5f}" if precision == "int8" and runtime in cosine else ""),
                    ))  # fmt: skip
        for runtime, c in cosine.items():
            rows.append(Row(f"{RUNTIME_ARCH} {runtime} int8: agreement with torch fp32", c, "cos",
                            f"{c:.5f}: min cosine over the guard's probe crops, random weights (the guard needs 0.995)"))  # fmt: skip
        for threads in RUNTIME_THREADS:
            for runtime, precision in RUNTIME_PRECISIONS:
                rates = {n: fps[runtime, precision, n, threads] for n in RUNTIME_SPLITS}
                picked = choose_n_split(SimpleNamespace(n_split=8), AUTO_TARGET_HZ, timing=lambda _m, n: 1.0 / rates[n])
                rows.append(Row(f"--n-split auto --target-hz {AUTO_TARGET_HZ:g}: {runtime} {precision} threads={threads}",
                                picked, "N", "from the rates above, by the service's rule"))  # fmt: skip
        rows += alone_rows(band, Path(tmp), repeats=repeats, warmup=warmup)
    return rows


def alone_rows(band: np.ndarray, cache: Path, *, repeats: int, warmup: int) -> list[Row]:
    """The headline: int8 in ONNX Runtime at N = 8 on every thread, as a service runs it, with no other model in
    memory (the turns above keep five models alive and their caches fight: about a quarter slower), and torch fp32
    the same way for the ratio."""
    import gc

    import torch

    threads = max(RUNTIME_THREADS)
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    fps: dict[str, float] = {}
    for runtime, precision in (("onnxruntime", "int8"), ("torch", "fp32")):
        m = build_cpu_model(runtime, precision, 8, cache)
        m.prepare("go to the kitchen")
        fps[runtime] = 1.0 / median_time_s(lambda m=m: m.score([band]), repeats=repeats, warmup=warmup)
        del m
        gc.collect()
    best = fps["onnxruntime"]
    return [
        Row(f"{RUNTIME_ARCH} onnxruntime int8 N=8 threads={threads}, alone: score() (aim >= 12)", best, "fps",
            f"{1e3 / best:.1f} ms per frame; {'meets' if best >= 12 else 'misses'} the paper's 12 Hz"),
        Row(f"{RUNTIME_ARCH} torch fp32 N=8 threads={threads}, alone: score()", fps["torch"], "fps", f"{1e3 / fps['torch']:.1f} ms per frame"),
        Row(f"onnxruntime int8 / torch fp32, N=8 threads={threads}, alone", best / fps["torch"], "x", "each model alone in memory, same run"),
    ]  # fmt: skip
