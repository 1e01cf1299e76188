"""The CLIP sector model: s_i = cos(CLIP_image(crop_i), CLIP_text(Q)) for every sector.

Implements :class:`common.scorer.SectorModel` over an open_clip model:

* ``prepare(text)`` encodes the instruction once and caches the unit
  embedding (a small LRU, so robots on different instructions do not
  re-encode in turn). Text longer than the encoder's context is truncated by
  the tokenizer, with a logged warning, never an exception.
* ``score(bands)`` cuts every band into its ``n_split`` sectors, fits each
  crop to the encoder's square input (:mod:`services.clip.crops`: ``squash``
  or ``pad``, never a centre crop), and sends all crops of all bands through
  the image encoder as **one batch**; pixel normalisation (the model's own
  mean/std) happens on the device. On CUDA the encoders run in half precision
  (open_clip's ``fp16``: weights in fp16, LayerNorm in fp32); cosines are
  taken in float32. The image tower may run elsewhere
  (:meth:`ClipSectorModel.use_image_encoder`: ONNX Runtime, int8; see
  :mod:`services.clip.runtimes`); the text tower is always open_clip's.

Build one with :func:`services.clip.loader.load_open_clip` and
:meth:`ClipSectorModel.from_loaded`.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import statistics
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from common.scorer import SectorResult
from services.clip.crops import FIT_MODES, fit_bands

log = logging.getLogger("clip.model")

TEXT_CACHE_SIZE = 16


@functools.cache
def _timing_band() -> np.ndarray:
    """The seeded random 2000 x 500 band :meth:`ClipSectorModel.time_score` times by default, made once."""
    band = np.random.default_rng(0).integers(0, 256, (500, 2000, 3), dtype=np.uint8)
    band.flags.writeable = False
    return band


class ClipSectorModel:
    """Scores the sectors of equirectangular bands against a prepared instruction."""

    def __init__(
        self,
        model: Any,
        tokenizer: Any,
        *,
        name: str,
        n_split: int,
        overlap: float,
        fit: str = "squash",
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        context_length: int = 77,
    ) -> None:
        if fit not in FIT_MODES:
            raise ValueError(f"fit must be one of {FIT_MODES}, got {fit!r}")
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.name = name
        self.n_split = n_split
        self.overlap = overlap
        self.fit = fit
        self.device = torch.device(device)
        self.dtype = dtype
        self.context_length = context_length
        cfg = _preprocess_cfg(model)
        size = cfg.get("size", 224)
        self.input_hw: tuple[int, int] = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        mean = np.asarray(cfg.get("mean", (0.48145466, 0.4578275, 0.40821073)), dtype=np.float64)
        std = np.asarray(cfg.get("std", (0.26862954, 0.26130258, 0.27577711)), dtype=np.float64)
        #: Pad colour of the ``pad`` fit: the mean, so padding normalises to ~0.
        self.fill_rgb: tuple[int, int, int] = tuple(int(v) for v in np.clip(np.round(mean * 255), 0, 255))  # type: ignore[assignment]
        # (x/255 - mean)/std as one multiply-subtract on the device
        self._scale = torch.tensor(1.0 / (255.0 * std), dtype=torch.float32, device=self.device).view(1, 3, 1, 1)
        self._shift = torch.tensor(mean / std, dtype=torch.float32, device=self.device).view(1, 3, 1, 1)
        self._text: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._current: torch.Tensor | None = None
        self._buffers: dict[int, np.ndarray] = {}
        workers = min(8, torch.get_num_threads())
        self._fit_pool = ThreadPoolExecutor(workers, thread_name_prefix="clip-fit") if workers > 1 else None
        #: The image tower when it is not ``model.encode_image`` (ONNX Runtime): fitted uint8 crops -> (M, D).
        self.image_encoder: Callable[[np.ndarray], torch.Tensor] | None = None
        self.runtime = "torch"
        self.precision = {torch.float16: "fp16", torch.bfloat16: "bf16"}.get(dtype, "fp32")
        #: What the runtime reported at start (int8 agreement cosine, ONNX cache), for the start-up log.
        self.runtime_details: dict[str, Any] = {}

    @classmethod
    def from_loaded(cls, loaded: Any, *, n_split: int, overlap: float, fit: str = "squash") -> ClipSectorModel:
        """From a :class:`services.clip.loader.LoadedClip`."""
        return cls(
            loaded.model,
            loaded.tokenizer,
            name=loaded.name,
            n_split=n_split,
            overlap=overlap,
            fit=fit,
            device=loaded.device,
            dtype=loaded.dtype,
            context_length=loaded.context_length,
        )

    def describe(self) -> dict[str, Any]:
        """Where and how it runs, for the service's start-up log line."""
        return {
            "device": str(self.device),
            "runtime": self.runtime,
            "precision": self.precision,
            "dtype": str(self.dtype).removeprefix("torch."),
            "input": "x".join(map(str, self.input_hw)),
            "fit": self.fit,
            **self.runtime_details,
        }

    def use_image_encoder(
        self,
        encoder: Callable[[np.ndarray], torch.Tensor] | None,
        *,
        runtime: str,
        precision: str,
        details: dict[str, Any] | None = None,
    ) -> None:
        """Run the image tower through ``encoder`` (None: ``model.encode_image``, e.g. after quantising it).

        ``encoder`` takes fitted uint8 crops (M, H, W, 3), as :meth:`fit_crops`
        gives them, normalises them itself, and returns the unnormalised
        (M, D) float32 embeddings.
        """
        self.image_encoder = encoder
        self.runtime = runtime
        self.precision = precision
        self.runtime_details = dict(details or {})

    # -- text ----------------------------------------------------------------------------
    def prepare(self, text: str) -> None:
        """Make ``text`` the instruction that :meth:`score` compares against (cached per text)."""
        emb = self._text.get(text)
        if emb is None:
            emb = self.embed_text(text)
            self._text[text] = emb
            while len(self._text) > TEXT_CACHE_SIZE:
                self._text.popitem(last=False)
        else:
            self._text.move_to_end(text)
        self._current = emb

    def token_count(self, text: str) -> int:
        """Tokens ``text`` needs, start and end tokens included (before any truncation)."""
        encode = getattr(self.tokenizer, "encode", None)
        if callable(encode) and hasattr(self.tokenizer, "sot_token_id"):  # open_clip's SimpleTokenizer
            return len(encode(text)) + 2
        # Any other tokenizer: tokenise without a practical limit and count non-padding ids.
        long = self.tokenizer([text], context_length=4 * len(text) + 8)
        return int((long != 0).sum())

    @torch.inference_mode()
    def embed_text(self, text: str) -> torch.Tensor:
        """Unit text embedding (float32, on the device); truncates over-long text with a warning."""
        needed = self.token_count(text)
        if needed > self.context_length:
            log.warning(
                "instruction longer than the text encoder's context: truncated",
                extra={"fields": {"tokens": needed, "context": self.context_length, "text": text[:80] + "..."}},
            )
        tokens = self.tokenizer([text], context_length=self.context_length).to(self.device)
        feats = self.model.encode_text(tokens).float()
        return F.normalize(feats, dim=-1)[0]

    # -- images --------------------------------------------------------------------------
    def fit_crops(self, bands: Sequence[np.ndarray]) -> np.ndarray:
        """Every sector of every band fitted to the encoder input: (B*N, H, W, 3) uint8."""
        count = len(bands) * self.n_split
        buf = self._buffers.get(count)
        if buf is None:
            shape = (count, *self.input_hw, 3)
            if self.device.type == "cuda":  # page-locked, so the upload is a fast async DMA
                buf = torch.empty(shape, dtype=torch.uint8, pin_memory=True).numpy()
            else:
                buf = np.empty(shape, dtype=np.uint8)
            self._buffers = {count: buf}  # keep one: the batch size rarely changes
        # The crops of a frame are fitted on the CPU threads side by side (10.3 -> 7.4 ms for the 8 crops of a
        # 2000 x 500 band on two cores).
        return fit_bands(bands, self.n_split, self.overlap, self.input_hw, self.fit, self.fill_rgb, out=buf, pool=self._fit_pool)

    def normalisation(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(scale, shift), each (1, 3, 1, 1) float32: the encoder input is ``pixel * scale - shift`` per channel."""
        return self._scale, self._shift

    def to_input(self, pixels: np.ndarray) -> torch.Tensor:
        """uint8 NHWC crops to the normalised NCHW encoder input, on the device, in the model's dtype."""
        x = torch.from_numpy(pixels).to(self.device, non_blocking=True)
        x = x.permute(0, 3, 1, 2).float().mul_(self._scale).sub_(self._shift)
        return x.to(self.dtype).contiguous(memory_format=torch.contiguous_format)

    @torch.inference_mode()
    def embed_crops(self, pixels: np.ndarray, batch_size: int | None = None) -> torch.Tensor:
        """Unit image embeddings (M, D) float32 of fitted crops; ``batch_size`` None = one pass."""
        step = batch_size or len(pixels)
        feats = torch.cat([self.encode_pixels(pixels[i : i + step]).float() for i in range(0, len(pixels), step)])
        return F.normalize(feats, dim=-1)

    def encode_pixels(self, pixels: np.ndarray) -> torch.Tensor:
        """The image tower on fitted uint8 crops: (M, D) unnormalised embeddings, in whatever runtime it runs."""
        if self.image_encoder is not None:
            return self.image_encoder(pixels)
        return self.model.encode_image(self.to_input(pixels))

    def similarities(self, pixels: np.ndarray, batch_size: int | None = None) -> np.ndarray:
        """Cosine of each fitted crop with the prepared instruction, float64 (M,)."""
        if self._current is None:
            raise RuntimeError("prepare(text) must be called before scoring")
        with torch.inference_mode():
            s = self.embed_crops(pixels, batch_size) @ self._current
        return s.cpu().numpy().astype(np.float64)

    def score(self, bands: Sequence[np.ndarray]) -> list[SectorResult]:
        """s_i for every sector of every band, all crops in one encoder batch."""
        s = self.similarities(self.fit_crops(bands))
        return [SectorResult(similarity=row) for row in s.reshape(len(bands), self.n_split)]

    def warm_up(self) -> None:
        """One throw-away pass, so the first real frame does not pay for lazy initialisation."""
        with self._throw_away_instruction():
            self.score([np.zeros((max(self.input_hw[0], 8), self.n_split * 8, 3), dtype=np.uint8)])

    def time_score(self, n_split: int, band: np.ndarray | None = None, repeats: int = 3) -> float:
        """Median seconds of :meth:`score` on one ``band`` (default: a 2000 x 500 one) at ``n_split`` sectors,
        after one warm-up call; leaves the model at ``n_split``."""
        if band is None:
            band = _timing_band()
        self.n_split = n_split
        times = []
        with self._throw_away_instruction():
            self.score([band])
            for _ in range(max(1, repeats)):
                t0 = time.perf_counter()
                self.score([band])
                times.append(time.perf_counter() - t0)
        return statistics.median(times)

    @contextlib.contextmanager
    def _throw_away_instruction(self) -> Iterator[None]:
        previous = self._current
        self.prepare("warm-up")
        try:
            yield
        finally:
            self._text.pop("warm-up", None)
            self._current = previous


def _preprocess_cfg(model: Any) -> dict[str, Any]:
    import open_clip

    return dict(open_clip.get_model_preprocess_cfg(model))
