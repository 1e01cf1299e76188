"""Where CLIP's image tower runs (``--runtime``) and at what precision, behind one agreement guard.

``--runtime torch`` (default) runs open_clip's own modules; ``--runtime
onnxruntime`` runs an ONNX export of the same weights on ONNX Runtime's CPU
provider (:mod:`services.clip.onnx_runtime`). The text tower always stays in
torch: it encodes one instruction at a time, once per text.

``--precision`` means the same in both:

* ``fp32``: float32 weights and activations;
* ``int8``: **dynamic int8 quantisation of the image tower's weights**; the
  activations are quantised per batch as they come (torch:
  ``torch.ao.quantization.quantize_dynamic`` of its ``nn.Linear`` layers,
  i.e. the MLPs and attention's output projection; the fused query/key/value
  projection is a bare parameter and stays fp32; ONNX Runtime:
  ``quantize_dynamic`` of every MatMul with constant weights, attention
  included; in both the patch embedding's convolution stays fp32). CPU only.
* ``fp16``/``bf16``: torch only (fp16 on CUDA), as before.

**The agreement guard.** Quantisation quality depends on the weights (a few
outlier weights in a layer and per-tensor int8 flattens the rest), so it is
checked on the user's own weights every time int8 is loaded: the int8
tower's embeddings of :func:`probe_crops` (fixed, seeded, 8 crops) are
compared with torch fp32's on the same weights, and if the smallest cosine
is below :data:`INT8_MIN_COSINE` int8 is refused with a warning that gives
the cosine, and fp32 runs instead (in the same runtime). The cosine is in
the start-up log line either way (``int8_cosine=``).
"""

from __future__ import annotations

import logging
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.clip.weights import ModelLoadError, WeightsSource

if TYPE_CHECKING:
    from services.clip.model import ClipSectorModel

log = logging.getLogger("clip.runtime")

RUNTIMES = ("torch", "onnxruntime")
#: The resolved precisions :func:`attach_image_tower` runs: all of ONNX Runtime's, and torch's int8.
PRECISIONS = ("fp32", "int8")
#: The smallest cosine between int8 and fp32 embeddings of the probe crops that int8 may have.
INT8_MIN_COSINE = 0.995
PROBE_COUNT = 8


def probe_crops(size_hw: tuple[int, int], count: int = PROBE_COUNT, seed: int = 0) -> np.ndarray:
    """Fixed uint8 crops (count, H, W, 3) with image-like statistics: smooth colour noise at several scales,
    gradients and edges. Their embeddings are what the guard compares; their meaning does not matter."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = size_hw
    out = np.empty((count, h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    for k in range(count):
        sigma = (0.5, 1.5, 4.0, 10.0)[k % 4] * max(h, w) / 224.0
        noise = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w, 3)).astype(np.float32), (0, 0), sigma)
        noise *= 60.0 / (noise.std() + 1e-6)
        angle = rng.uniform(0, np.pi)
        ramp = ((np.cos(angle) * xx + np.sin(angle) * yy) / max(h, w))[..., None] * rng.uniform(-120, 120, 3)
        img = rng.uniform(60, 200, 3)[None, None, :] + ramp + noise
        if k % 2:  # a hard-edged block, as objects and door frames give
            y0, x0 = rng.integers(0, h // 2), rng.integers(0, w // 2)
            img[y0 : y0 + h // 3, x0 : x0 + w // 3] = rng.uniform(0, 255, 3)
        out[k] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def check_runtime(runtime: str) -> None:
    """ModelLoadError unless ``runtime`` is one of :data:`RUNTIMES`."""
    if runtime not in RUNTIMES:
        raise ModelLoadError(f"--runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")


def onnxruntime_runs_on(device: str) -> bool:
    """Whether ONNX Runtime can run on ``--device``: the CPU only (``auto`` becomes the CPU)."""
    return device in ("auto", "cpu")


def onnxruntime_runs_precision(precision: str) -> bool:
    """Whether ONNX Runtime can run ``--precision``: fp32 or int8 (``auto`` is fp32 on the CPU)."""
    return precision == "auto" or precision in PRECISIONS


def attach_image_tower(
    model: ClipSectorModel,
    *,
    runtime: str,
    precision: str,
    source: WeightsSource,
    arch: str,
    threads: int,
    cache_folder: Path | None = None,
) -> None:
    """Make ``model`` (loaded in fp32 on the CPU) run its image tower in ``runtime`` at ``precision``.

    ``precision`` is resolved (``fp32`` or ``int8``; the torch runtime's other
    precisions never come here). Raises ModelLoadError when the runtime is
    missing or its export cannot be made.
    """
    import torch

    check_runtime(runtime)
    if precision not in PRECISIONS:
        raise ModelLoadError(f"--runtime {runtime} with --precision {precision}: {runtime} runs fp32 or int8 here")
    probe = probe_crops(model.input_hw)
    with torch.inference_mode():
        reference = model.model.encode_image(model.to_input(probe)).float()
    if runtime == "torch":
        _torch_int8(model, probe, reference)
        return
    if source.kind == "random" and cache_folder is None:
        # New weights every start: exported into a temporary folder, read into the session, removed.
        with tempfile.TemporaryDirectory(prefix="reflexnav-clip-onnx-") as tmp:
            log.info("random weights: the ONNX export is temporary, not cached")
            _onnx(model, precision, source, arch, threads, probe, reference, Path(tmp))
        return
    _onnx(model, precision, source, arch, threads, probe, reference, cache_folder)


def _guard(cosine: float, runtime: str) -> bool:
    if cosine >= INT8_MIN_COSINE:
        return True
    log.warning(
        f"int8 refused: on these weights its embeddings of the probe crops agree with fp32 only to a cosine of "
        f"{cosine:.4f} (the guard needs {INT8_MIN_COSINE}); running fp32",
        extra={"fields": {"runtime": runtime, "int8_cosine": round(cosine, 5)}},
    )
    return False


def _torch_int8(model: ClipSectorModel, probe: Any, reference: Any) -> None:
    import torch

    from services.clip.onnx_runtime import min_cosine

    try:
        quantize = torch.ao.quantization.quantize_dynamic
    except AttributeError:  # a torch without eager dynamic quantisation
        raise ModelLoadError("this torch has no torch.ao.quantization.quantize_dynamic: use --runtime onnxruntime for int8") from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.ao's deprecation notes (it still works, and is what int8 means here)
        quantized = quantize(model.model.visual, {torch.nn.Linear}, dtype=torch.qint8, inplace=False)
        with torch.inference_mode():
            cosine = min_cosine(quantized(model.to_input(probe)), reference)
    details = {"int8_cosine": round(cosine, 5)}
    if _guard(cosine, "torch"):
        model.model.visual = quantized
        model.use_image_encoder(None, runtime="torch", precision="int8", details=details)
    else:
        model.use_image_encoder(None, runtime="torch", precision="fp32", details={**details, "int8": "refused"})


def _onnx(
    model: ClipSectorModel,
    precision: str,
    source: WeightsSource,
    arch: str,
    threads: int,
    probe: Any,
    reference: Any,
    folder: Path | None,
) -> None:
    from services.clip.onnx_runtime import OnnxTower

    scale, shift = model.normalisation()
    tower = OnnxTower(
        model.model, model.input_hw, source, arch, scale=scale, shift=shift, probe=probe, reference=reference,
        threads=threads, folder=folder,
    )  # fmt: skip
    details: dict[str, Any] = {}
    encoder = None
    if precision == "int8":
        int8, cosine = tower.encoder("int8")
        details["int8_cosine"] = round(cosine, 5)
        if _guard(cosine, "onnxruntime"):
            encoder = int8
        else:
            details["int8"] = "refused"
            precision = "fp32"
    if encoder is None:
        encoder, cosine = tower.encoder("fp32")
        details["fp32_cosine"] = round(cosine, 6)
    details["onnx"] = ",".join(tower.cache.events)
    if tower.cache.fell_back:
        details["onnx_cache"] = str(encoder.path.parent)
    model.use_image_encoder(encoder, runtime="onnxruntime", precision=precision, details=details)
    # The torch image tower is no longer needed (the text tower is): its memory goes back.
    model.model.visual = _released(model.model.visual)


def _released(visual: Any) -> Any:
    """What stands where the torch image tower was once it runs in ONNX Runtime: no weights, a clear error."""
    import torch

    class ImageTowerInOnnxRuntime(torch.nn.Module):
        def forward(self, *args: Any, **kwargs: Any) -> Any:
            raise RuntimeError("this model's image tower runs in ONNX Runtime (--runtime onnxruntime), not in torch")

    stub = ImageTowerInOnnxRuntime()
    for name in ("preprocess_cfg", "image_size", "image_mean", "image_std"):  # what open_clip reads off it
        if hasattr(visual, name):
            setattr(stub, name, getattr(visual, name))
    return stub
