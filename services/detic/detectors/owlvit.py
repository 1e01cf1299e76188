"""OWL-ViT / OWLv2 (transformers) on a tiled 360° band: the default detector.

The band is cut into overlapping square windows that wrap around the seam
(:mod:`services.detic.tiling`), so objects keep their shape instead of being
squashed 4:1 into one square. All windows of all bands go through the model
as one batch. The vocabulary's text embeddings are computed once, at
construction; per frame only the image tower and the two small heads run,
exactly as ``OwlViTForObjectDetection.forward`` would with those queries
(``image_embedder`` → ``class_predictor`` + ``box_predictor``), and the
model's own image processor does the pre- and post-processing. Boxes are
then filtered by their class's score threshold, moved to band columns and
merged across windows with class-aware NMS on the circle.

``model`` is anything ``from_pretrained`` accepts: a hub name (from the
local cache when offline) or a folder saved with ``save_pretrained``
holding the model and its processor (tokenizer included). torch and
transformers are imported here only.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from common.libraries import download_progress, route_library_logs
from services.detic.backend import (
    BandDetections,
    ModelUnavailable,
    select_detections,
    short_model_name,
)
from services.detic.tiling import crop_tiles, nms, tile_layout, tiles_to_band
from services.detic.vocabulary import Vocabulary

if TYPE_CHECKING:
    from services.detic.backend import DetectorContext
    from services.detic.detectors.configuration_owlvit import OwlVitConfig

log = logging.getLogger("detic.owlvit")

DEFAULT_PROMPT = "a photo of a {}"  # OWL-ViT's own prompt for text queries
MODEL_TYPES = ("owlvit", "owlv2")


def _offline_hint(model: str, exc: BaseException) -> str:
    return (
        f"cannot load OWL-ViT model {model!r} ({type(exc).__name__}: {exc}). Without a network, provide it "
        f"offline: on a machine with internet run `hf download {model} --local-dir DIR` (or "
        f"`OwlViTForObjectDetection.from_pretrained(...).save_pretrained(DIR)` plus the processor), copy DIR "
        f"here and pass `--owlvit-model DIR`; or copy a Hugging Face cache that holds it and set HF_HOME."
    )


class OwlVitDetector:
    """Tiled open-vocabulary detection with a transformers OWL-ViT or OWLv2 model."""

    def __init__(
        self,
        model: Any,
        processor: Any,
        vocabulary: Vocabulary,
        *,
        name: str,
        device: str = "cpu",
        score_threshold: float = 0.1,
        nms_iou_threshold: float = 0.5,
        max_detections: int = 100,
        tile_overlap: float = 0.25,
        tile_count: int = 0,
        prompt: str = "",
        tile_batch_size: int = 16,
        text_batch_size: int = 256,
        dtype: Any = None,
    ) -> None:
        """Wrap a loaded model and processor; computes the vocabulary's text embeddings now."""
        import torch
        from transformers.models.owlv2.modeling_owlv2 import Owlv2ObjectDetectionOutput
        from transformers.models.owlvit.modeling_owlvit import OwlViTObjectDetectionOutput

        model_type = model.config.model_type
        if model_type not in MODEL_TYPES:
            raise ModelUnavailable(f"{name}: a {model_type!r} model; the owlvit detector runs owlvit or owlv2")
        self.name = name
        self.vocabulary = vocabulary
        self._torch = torch
        self._device = device
        self._dtype = dtype if dtype is not None else torch.float32
        self._model = model.to(device=device, dtype=self._dtype).eval()
        self._processor = processor
        self._output_cls = OwlViTObjectDetectionOutput if model_type == "owlvit" else Owlv2ObjectDetectionOutput
        self._base = model.owlvit if model_type == "owlvit" else model.owlv2
        self._thresholds = np.asarray(vocabulary.score_thresholds(score_threshold), dtype=np.float64)
        self._min_threshold = float(self._thresholds.min())
        self._nms_iou = nms_iou_threshold
        self._max_detections = max_detections
        self._tile_overlap = tile_overlap
        self._tile_count = tile_count
        self._tile_batch = tile_batch_size
        self._queries = self._encode_vocabulary(prompt or DEFAULT_PROMPT, text_batch_size)

    # -- construction ------------------------------------------------------------------
    @classmethod
    def load(cls, model: str, vocabulary: Vocabulary, *, device: str = "cpu", **options: Any) -> OwlVitDetector:
        """Load ``model`` (hub name or folder) and its processor; ModelUnavailable with a hint if that fails."""
        try:
            from transformers import AutoConfig, AutoProcessor, Owlv2ForObjectDetection, OwlViTForObjectDetection
        except ImportError as exc:
            raise ModelUnavailable(
                f"the owlvit detector needs torch and transformers ({exc}); install the models extra: "
                "pip install 'reflexnav[models]'"
            ) from None
        classes = {"owlvit": OwlViTForObjectDetection, "owlv2": Owlv2ForObjectDetection}
        route_library_logs()
        with download_progress():
            try:
                config = AutoConfig.from_pretrained(model)
            except (OSError, ValueError) as exc:
                raise ModelUnavailable(_offline_hint(model, exc)) from None
            if config.model_type not in classes:
                raise ModelUnavailable(
                    f"{model!r} is a {config.model_type!r} model; the owlvit detector runs {' or '.join(MODEL_TYPES)}"
                )
            try:
                processor = AutoProcessor.from_pretrained(model)
                net = classes[config.model_type].from_pretrained(model)
            except (OSError, ValueError) as exc:
                raise ModelUnavailable(_offline_hint(model, exc)) from None
        name = f"owlvit:{short_model_name(model)}"
        return cls(net, processor, vocabulary, name=name, device=device, **options)

    def _encode_vocabulary(self, prompt: str, batch_size: int) -> Any:
        """Text embeddings of every class (C×D on the model's device), computed once."""
        torch = self._torch
        tokenizer = self._processor.tokenizer
        context = int(self._model.config.text_config.max_position_embeddings)
        texts = [prompt.format(name) for name in self.vocabulary.names]
        lengths = [len(ids) for ids in tokenizer(texts, add_special_tokens=True)["input_ids"]]
        too_long = [t for t, n in zip(texts, lengths) if n > context]
        if too_long:
            log.warning(
                "class prompts longer than the text encoder's context are truncated",
                extra={"fields": {"count": len(too_long), "context_tokens": context, "first": too_long[0]}},
            )
        chunks = []
        with torch.inference_mode():
            for i in range(0, len(texts), batch_size):
                enc = tokenizer(
                    texts[i : i + batch_size],
                    padding="max_length",
                    truncation=True,
                    max_length=context,
                    return_tensors="pt",
                )
                out = self._base.get_text_features(
                    input_ids=enc["input_ids"].to(self._device), attention_mask=enc["attention_mask"].to(self._device)
                )
                # transformers 5 returns the projected embeddings as pooler_output; 4.x returns the tensor.
                chunks.append(out if isinstance(out, torch.Tensor) else out.pooler_output)
        return torch.cat(chunks)[None]  # 1×C×D, broadcast over a batch of windows

    # -- per frame ---------------------------------------------------------------------
    def detect(self, bands: Sequence[np.ndarray]) -> list[BandDetections]:
        """Detections on each whole band (boxes in that band's pixels), best score first."""
        layouts = [tile_layout(b.shape[1], b.shape[0], self._tile_overlap, self._tile_count) for b in bands]
        tiles = [t for band, layout in zip(bands, layouts) for t in crop_tiles(band, layout)]
        sides = [layout.side for layout in layouts for _ in layout.starts]
        raw = self._detect_tiles(tiles, sides)
        out, k = [], 0
        for layout in layouts:
            mine, k = raw[k : k + layout.count], k + layout.count
            boxes, _ = tiles_to_band([r[0] for r in mine], layout)
            scores = np.concatenate([r[1] for r in mine]) if mine else np.zeros(0)
            labels = np.concatenate([r[2] for r in mine]) if mine else np.zeros(0, dtype=np.int64)
            keep = nms(
                boxes, scores, labels, iou_threshold=self._nms_iou, width=layout.width, max_keep=self._max_detections
            )
            names = tuple(self.vocabulary.names[int(c)] for c in labels[keep])
            out.append(BandDetections(names, boxes[keep], scores[keep]))
        return out

    def preprocess(self, tiles: list[np.ndarray]) -> Any:
        """Square RGB windows to the model's pixel tensor, on its device, by the model's own image processor."""
        return self._processor.image_processor(
            images=tiles, return_tensors="pt", input_data_format="channels_last", device=self._device
        )["pixel_values"].to(self._device, self._dtype)

    def forward(self, pixels: Any) -> Any:
        """The image tower and both heads against the vocabulary's queries: the model's detection output."""
        feature_map, _ = self._model.image_embedder(pixel_values=pixels)
        b, h, w, d = feature_map.shape
        feats = feature_map.reshape(b, h * w, d)
        logits, _ = self._model.class_predictor(feats, self._queries.expand(b, -1, -1))
        boxes = self._model.box_predictor(feats, feature_map)
        return self._output_cls(logits=logits, pred_boxes=boxes)

    def _detect_tiles(self, tiles: list[np.ndarray], sides: list[int]) -> list[tuple[np.ndarray, ...]]:
        """(boxes in window pixels, scores, class indices) of each window, above its class threshold."""
        torch = self._torch
        image_processor = self._processor.image_processor
        results: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        with torch.inference_mode():
            for i in range(0, len(tiles), self._tile_batch):
                outputs = self.forward(self.preprocess(tiles[i : i + self._tile_batch]))
                sizes = [(s, s) for s in sides[i : i + self._tile_batch]]
                for r in image_processor.post_process_object_detection(
                    outputs, threshold=self._min_threshold, target_sizes=sizes
                ):
                    labels = r["labels"].cpu().numpy().astype(np.int64)
                    scores = r["scores"].float().cpu().numpy().astype(np.float64)
                    keep = select_detections(labels, scores, self._thresholds)
                    results.append((r["boxes"].float().cpu().numpy()[keep], scores[keep], labels[keep]))
        return results


def build(config: OwlVitConfig, context: DetectorContext) -> OwlVitDetector:
    """The ``owlvit`` entry of :data:`services.detic.detectors.DETECTORS`."""
    from common.runtime import resolve_precision, torch_dtype

    if context.precision == "int8":
        raise ModelUnavailable("the owlvit detector has no int8 path: use --precision auto, fp32, bf16 or fp16 (CUDA)")
    try:
        precision = resolve_precision(context.precision, context.device)
    except ValueError as exc:
        raise ModelUnavailable(str(exc)) from None
    return OwlVitDetector.load(
        config.model,
        context.vocabulary,
        device=context.device,
        dtype=torch_dtype(precision),
        score_threshold=config.score_threshold,
        nms_iou_threshold=config.nms_iou_threshold,
        max_detections=config.max_detections,
        tile_overlap=config.tile_overlap,
        tile_count=config.tile_count,
        prompt=config.prompt,
    )
