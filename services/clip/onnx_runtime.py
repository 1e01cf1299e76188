"""CLIP's image tower in ONNX Runtime: exported from the loaded weights, cached beside them.

``--runtime onnxruntime`` runs the image encoder (pixels already normalised,
NCHW float32, to the unnormalised embedding) as an ONNX graph on ONNX
Runtime's CPU provider; the text tower stays in torch. The graph takes the
fitted uint8 crops and normalises them itself, so a frame needs no torch op
on its pixels (torch's and ONNX Runtime's thread pools do not take turns on
the same cores). It is exported
from the weights the service has just loaded (``torch.onnx.export``, opset
17, a dynamic batch axis), so whatever ``--clip-pretrained`` names, a hub tag,
a file, a folder, the export is of exactly those weights. ``int8`` is ONNX
Runtime's dynamic quantisation of that export (``quantize_dynamic``, int8
weights per tensor, activations quantised per batch).

**The cache.** An export takes seconds (5 s and 0.35 GB for ViT-B-32, 3 s
more and 0.1 GB for int8), so it is kept and reused:

* *where*: beside the weights (the checkpoint file's folder, or the hub-style
  folder); for hub tags in the user cache (``$XDG_CACHE_HOME/reflexnav/clip-onnx``,
  default ``~/.cache/reflexnav/clip-onnx``); a weights folder that is not
  writable falls back to the user cache, with a log line that says so.
  Random weights (``--clip-pretrained random``) are new at every start: they
  are exported to a temporary folder and never cached.
* *what*: ``<arch>-<weights hash>.fp32.onnx``, ``….int8.onnx`` and
  ``….json``; the hash is a BLAKE2b digest of the image tower's state dict
  (names, dtypes, shapes and bytes), so other weights never meet this
  export, and the JSON records the architecture, the weights digest, the
  exporter's versions and each file's size and digest.
* *never trusted*: a file is used only when its JSON matches these weights
  and its size and digest match the JSON; then its output on fixed probe
  crops is compared with torch fp32 on the same weights (fp32 must agree to
  a cosine of :data:`FP32_MIN_COSINE`; int8 meets the agreement guard,
  :mod:`services.clip.runtimes`). A missing, truncated, corrupt or
  other-weights file is exported again (logged); older exports of the same
  architecture from the same weights path are removed when a new one is
  written.

onnx and onnxruntime are imported only here, when the runtime is chosen; a
missing one is a :class:`ModelLoadError` with the install hint.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from services.clip.weights import ModelLoadError, WeightsSource

log = logging.getLogger("clip.onnx")

#: Bumped whenever what is exported changes (input layout, outputs, quantisation), so older caches are redone.
FORMAT = 2
OPSET = 17
#: ONNX Runtime fp32 must reproduce torch fp32 at least this closely on the probe crops (min cosine).
FP32_MIN_COSINE = 0.99999
INPUT, OUTPUT = "image", "features"
PRECISIONS = ("fp32", "int8")
_CHUNK = 1 << 22


def user_cache_dir() -> Path:
    """Where exports go when the weights' own folder cannot take them: ``$XDG_CACHE_HOME/reflexnav/clip-onnx``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "reflexnav" / "clip-onnx"


def can_write(folder: Path) -> bool:
    """Whether a file can be created in ``folder`` (made if missing): tried, not guessed from permissions."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".reflexnav-write-test-"):
            return True
    except OSError:
        return False


def weights_digest(module: torch.nn.Module) -> str:
    """BLAKE2b of ``module``'s state dict: every tensor's name, dtype, shape and bytes, in name order."""
    h = hashlib.blake2b(digest_size=16)
    for name, tensor in sorted(module.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}\n".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def file_digest(path: Path) -> str:
    h = hashlib.blake2b(digest_size=16)
    with path.open("rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-.") or "clip"


class _ImageTower(torch.nn.Module):
    """What is exported: fitted uint8 NHWC crops, normalised as :meth:`ClipSectorModel.to_input` does, into
    ``model.encode_image``. Pixels in, embeddings out: the ONNX path needs no torch op per frame."""

    def __init__(self, model: torch.nn.Module, scale: torch.Tensor, shift: torch.Tensor) -> None:
        super().__init__()
        self.model = model
        self.register_buffer("scale", scale.detach().float().cpu().reshape(1, 3, 1, 1).clone())
        self.register_buffer("shift", shift.detach().float().cpu().reshape(1, 3, 1, 1).clone())

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = pixels.permute(0, 3, 1, 2).float() * self.scale - self.shift
        return self.model.encode_image(x)


@contextlib.contextmanager
def _quiet_exporters() -> Iterator[None]:
    """The exporters' deprecation and advice warnings, and the quantiser's root-logger hint, kept out of the log."""
    root = logging.getLogger()
    level = root.level
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        root.setLevel(logging.ERROR)
        try:
            yield
        finally:
            root.setLevel(level)


def _import_onnxruntime() -> Any:
    try:
        import onnx  # noqa: F401  (the quantiser needs it)
        import onnxruntime
    except ImportError as exc:
        raise ModelLoadError(
            f"--runtime onnxruntime needs onnx and onnxruntime ({exc}); install: pip install 'reflexnav[models]'"
        ) from None
    return onnxruntime


@dataclass
class OnnxCache:
    """The exports of one model's image tower: where they live, and whether a file there can be used."""

    #: Folders looked in, in order; the first writable one takes new exports.
    folders: list[Path]
    #: ``<arch>-<weights hash>``: the file names' stem.
    stem: str
    weights: str
    source: str
    #: Set when the weights' own folder was not writable (logged once).
    fell_back: bool = False
    #: What happened, for the start-up log and the tests: "reused", "exported", "quantised", "rebuilt: why".
    events: list[str] = field(default_factory=list)

    @classmethod
    def for_weights(cls, source: WeightsSource, arch: str, weights: str, folder: Path | None = None) -> OnnxCache:
        """The cache of ``source``'s weights (``folder`` overrides where, e.g. a temporary one)."""
        if folder is not None:
            folders = [folder]
        elif source.kind == "file":
            folders = [Path(source.value).parent, user_cache_dir()]
        elif source.kind == "folder":
            folders = [Path(source.value), user_cache_dir()]
        else:  # a hub tag: the hub's own cache is not ours to write into
            folders = [user_cache_dir()]
        return cls(folders, f"{_slug(arch)}-{weights[:16]}", weights, f"{source.kind}:{source.value}")

    def _files(self, folder: Path, precision: str) -> tuple[Path, Path]:
        return folder / f"{self.stem}.{precision}.onnx", folder / f"{self.stem}.json"

    def _meta(self, folder: Path) -> dict[str, Any] | None:
        try:
            meta = json.loads((folder / f"{self.stem}.json").read_text())
        except (OSError, ValueError):
            return None
        return meta if isinstance(meta, dict) else None

    def find(self, precision: str) -> Path | None:
        """A usable cached export, or None (an unusable one is removed and the reason logged)."""
        for folder in self.folders:
            path, _ = self._files(folder, precision)
            if not path.exists():
                continue
            why = self._unusable(folder, path, precision)
            if why is None:
                return path
            self.discard(path, why)
        return None

    def _unusable(self, folder: Path, path: Path, precision: str) -> str | None:
        meta = self._meta(folder)
        if meta is None:
            return "no readable metadata beside it"
        if meta.get("format") != FORMAT or meta.get("weights") != self.weights:
            return "made from other weights or by another exporter version"
        entry = (meta.get("files") or {}).get(precision)
        if not isinstance(entry, dict):
            return "not recorded in its metadata"
        size = path.stat().st_size
        if size != entry.get("size"):
            return f"truncated or changed: {size} bytes, {entry.get('size')} recorded"
        if file_digest(path) != entry.get("blake2b"):
            return "its digest is not the one recorded"
        return None

    def discard(self, path: Path, why: str) -> None:
        self.events.append(f"rebuilt: {why}")
        log.warning(f"ONNX cache not usable ({why}): exported again", extra={"fields": {"file": str(path)}})
        with contextlib.suppress(OSError):
            path.unlink()

    def writable_folder(self) -> Path:
        for k, folder in enumerate(self.folders):
            if not can_write(folder):
                continue
            if k > 0 and not self.fell_back:
                self.fell_back = True
                log.warning(
                    f"the weights' folder {self.folders[0]} is not writable: the ONNX cache is in {folder}",
                    extra={"fields": {"not_writable": str(self.folders[0]), "cache": str(folder)}},
                )
            return folder
        raise ModelLoadError(f"no writable folder for the ONNX export: tried {', '.join(map(str, self.folders))}")

    def store(self, precision: str, produce: Callable[[Path], None]) -> Path:
        """Write a new export with ``produce(tmp_path)``, then its metadata; both atomically (rename)."""
        folder = self.writable_folder()
        path, meta_path = self._files(folder, precision)
        tmp = folder / f".{path.name}.{os.getpid()}.tmp"
        try:
            produce(tmp)
            entry = {"size": tmp.stat().st_size, "blake2b": file_digest(tmp)}
            os.replace(tmp, path)
        finally:
            with contextlib.suppress(OSError):
                tmp.unlink()
        meta = self._meta(folder) or {}
        if meta.get("weights") != self.weights or meta.get("format") != FORMAT:
            meta = {}
        files = dict(meta.get("files") or {})
        files[precision] = entry
        meta = {
            "format": FORMAT, "weights": self.weights, "source": self.source, "opset": OPSET,
            "torch": torch.__version__, "onnxruntime": _import_onnxruntime().__version__, "files": files,
        }  # fmt: skip
        tmp_meta = folder / f".{meta_path.name}.{os.getpid()}.tmp"
        tmp_meta.write_text(json.dumps(meta, indent=1))
        os.replace(tmp_meta, meta_path)
        self._prune(folder)
        return path

    def _prune(self, folder: Path) -> None:
        """Remove older exports of this architecture made from the same weights path (those weights are gone)."""
        arch = self.stem.rsplit("-", 1)[0]
        for other in folder.glob(f"{arch}-*.json"):
            stem = other.name.removesuffix(".json")
            if stem == self.stem or stem.rsplit("-", 1)[0] != arch:
                continue
            try:
                meta = json.loads(other.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(meta, dict) and meta.get("source") == self.source:
                for p in [other, *(folder / f"{stem}.{p}.onnx" for p in PRECISIONS)]:
                    with contextlib.suppress(OSError):
                        p.unlink()
                log.info("older ONNX export of these weights removed", extra={"fields": {"stem": stem}})


def export_fp32(model: torch.nn.Module, input_hw: tuple[int, int], scale: torch.Tensor, shift: torch.Tensor, path: Path) -> None:
    """Pixel normalisation and ``model.encode_image`` (fp32, CPU) as an ONNX graph with a dynamic batch axis:
    input ``image`` (B, H, W, 3) uint8, output ``features`` (B, D) float32, unnormalised."""
    example = torch.zeros(2, *input_hw, 3, dtype=torch.uint8)
    with _quiet_exporters(), torch.no_grad():
        torch.onnx.export(
            _ImageTower(model, scale, shift).eval(), (example,), str(path), input_names=[INPUT], output_names=[OUTPUT],
            dynamic_axes={INPUT: {0: "batch"}, OUTPUT: {0: "batch"}}, opset_version=OPSET, dynamo=False,
            do_constant_folding=True,
        )  # fmt: skip


def quantize_int8(source: Path, path: Path) -> None:
    """ONNX Runtime's dynamic int8 quantisation of ``source``'s matrix products (int8 weights per tensor).

    The patch embedding's convolution stays fp32 (as in torch, whose dynamic
    quantisation covers ``nn.Linear`` only): ONNX Runtime's ConvInteger took a
    third of ViT-B-32's int8 time here (34 of 102 ms for 8 crops) for 1 % of
    its multiply-adds.

    Weights use 7 bits (``reduce_range``): on an x86 CPU without VNNI
    instructions (AVX2 only) the u8 x s8 products saturate in 16-bit sums, and
    full-range weights fell to a cosine of 0.9934 to fp32 on the tiny test
    model (0.9997 with the reduced range; measured on an AMD EPYC with AVX2
    only). On VNNI CPUs the reduced range costs next to nothing.
    """
    _import_onnxruntime()
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with _quiet_exporters():
        quantize_dynamic(
            str(source), str(path), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"], reduce_range=True
        )


class OnnxImageEncoder:
    """An ONNX Runtime session as ``encode(pixels: (M, H, W, 3) uint8) -> (M, D) float32 tensor``."""

    def __init__(self, path: Path, threads: int) -> None:
        ort = _import_onnxruntime()
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(0, threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph/... types
            raise OnnxLoadError(f"{type(exc).__name__}: {str(exc)[:300]}") from None
        self.path = path

    def __call__(self, pixels: np.ndarray) -> torch.Tensor:
        (out,) = self.session.run([OUTPUT], {INPUT: np.ascontiguousarray(pixels, dtype=np.uint8)})
        return torch.from_numpy(np.asarray(out, dtype=np.float32))


class OnnxLoadError(RuntimeError):
    """A cached file that ONNX Runtime cannot load (corrupt in a way its size did not show)."""


def min_cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    """The smallest row-wise cosine between two (M, D) embedding batches."""
    return float(torch.nn.functional.cosine_similarity(a.float(), b.float(), dim=-1).min())


class OnnxTower:
    """The exports of one loaded model's image tower, and sessions on them, checked against torch fp32.

    ``scale``/``shift`` are the pixel normalisation (x * scale - shift on
    0..255 values, per channel), ``probe`` the uint8 probe crops and
    ``reference`` torch fp32's embeddings of them on the same weights
    (:mod:`services.clip.runtimes`).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        input_hw: tuple[int, int],
        source: WeightsSource,
        arch: str,
        *,
        scale: torch.Tensor,
        shift: torch.Tensor,
        probe: np.ndarray,
        reference: torch.Tensor,
        threads: int,
        folder: Path | None = None,
    ) -> None:
        _import_onnxruntime()
        self.model = model
        self.input_hw = input_hw
        self.scale, self.shift = scale, shift
        self.probe = probe
        self.reference = reference
        self.threads = threads
        self.cache = OnnxCache.for_weights(source, arch, weights_digest(getattr(model, "visual", model)), folder)
        #: Files this start wrote itself (no need to check their digests again).
        self._made: dict[str, Path] = {}
        #: Cached files this start has checked already (a 350 MB fp32 export is hashed once per start).
        self._checked: dict[str, Path] = {}

    def _cached(self, precision: str) -> Path | None:
        """This start's file of ``precision``, or the cache's once its digest checks out; None if neither."""
        path = self._made.get(precision) or self._checked.get(precision)
        if path is None:
            path = self.cache.find(precision)
            if path is not None:
                self._checked[precision] = path
        return path

    def _forget(self, precision: str) -> None:
        self._made.pop(precision, None)
        self._checked.pop(precision, None)

    def encoder(self, precision: str) -> tuple[OnnxImageEncoder, float]:
        """A session of ``precision`` and its min cosine to torch fp32 on the probes (exported if needed).

        fp32 that does not reproduce torch is exported once more and then
        refused (ModelLoadError); whether int8's cosine is good enough is the
        caller's guard.
        """
        for attempt in (1, 2):
            path = self._cached(precision)
            if path is None:
                path = self._make(precision)
            elif precision not in self._made:
                self.cache.events.append(f"reused {precision}")
                log.info("ONNX cache reused", extra={"fields": {"file": str(path)}})
            try:
                session = OnnxImageEncoder(path, self.threads)
            except OnnxLoadError as exc:
                self._forget(precision)
                self.cache.discard(path, f"ONNX Runtime cannot load it ({exc})")
                continue
            with torch.inference_mode():
                cosine = min_cosine(session(self.probe), self.reference)
            if precision == "fp32" and cosine < FP32_MIN_COSINE:
                self._forget(precision)
                self.cache.discard(path, f"its fp32 output differs from torch's (cosine {cosine:.6f})")
                if attempt == 2:
                    raise ModelLoadError(f"the ONNX export does not reproduce torch fp32 (cosine {cosine:.6f}): use --runtime torch")
                continue
            return session, cosine
        raise ModelLoadError(f"the ONNX {precision} export cannot be loaded by ONNX Runtime: use --runtime torch")

    def _make(self, precision: str) -> Path:
        t0 = time.perf_counter()
        if precision == "fp32":
            try:
                path = self.cache.store("fp32", lambda tmp: export_fp32(self.model, self.input_hw, self.scale, self.shift, tmp))
            except ModelLoadError:
                raise
            except Exception as exc:  # the exporter's many error types
                raise ModelLoadError(f"cannot export the image tower to ONNX ({type(exc).__name__}: {str(exc)[:300]}): use --runtime torch") from None
            self._made["fp32"] = path
            self.cache.events.append("exported fp32")
            log.info("ONNX export", extra={"fields": {"file": str(path), "mb": round(path.stat().st_size / 1e6, 1),
                                                      "export_s": round(time.perf_counter() - t0, 2)}})  # fmt: skip
            return path
        source = self._cached("fp32") or self._make("fp32")
        t0 = time.perf_counter()
        path = self.cache.store(precision, lambda tmp: quantize_int8(source, tmp))
        self._made[precision] = path
        self.cache.events.append(f"quantised {precision}")
        log.info("ONNX int8 quantisation", extra={"fields": {"file": str(path), "mb": round(path.stat().st_size / 1e6, 1),
                                                             "quantise_s": round(time.perf_counter() - t0, 2)}})  # fmt: skip
        return path
