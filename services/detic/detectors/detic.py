"""Detic (detectron2), the paper's detector, as an optional backend.

Detic runs on the whole band at once (it resizes by the shortest side, so
the 4:1 band keeps its shape). Its classifier is zero-shot: one CLIP text
embedding per vocabulary name, with Detic's prompt ``"a {}"``, swapped into
the model with Detic's ``reset_cls_test``, the way Detic's own demo does for
a custom vocabulary.

detectron2 and Detic are not on PyPI, so they are imported only when this
backend is constructed, and a missing one fails with the install steps
(:data:`INSTALL_HINT`). The glue that does not need them is plain functions,
tested without detectron2: :func:`zero_shot_classifier` (names → D×C
classifier matrix, given any text encoder) and :func:`predictions_to_detections`
(detectron2 ``Instances`` fields → :class:`BandDetections`).
"""

from __future__ import annotations

import importlib
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from common.runtime import resolve_device, resolve_precision
from services.detic.backend import BandDetections, ModelUnavailable, select_detections
from services.detic.vocabulary import Vocabulary

if TYPE_CHECKING:
    from services.detic.backend import DetectorContext
    from services.detic.detectors.configuration_detic import DeticConfig

log = logging.getLogger("detic.detectron2")

DEFAULT_PROMPT = "a {}"  # Detic's prompt (``get_clip_embeddings(vocabulary, prompt='a ')``)

INSTALL_HINT = """\
the 'detic' detector needs detectron2 and Detic, which are not on PyPI. Install them from their repositories:
    pip install 'git+https://github.com/facebookresearch/detectron2.git'
    git clone --recursive https://github.com/facebookresearch/Detic.git
    pip install -r Detic/requirements.txt
then download a model (e.g. Detic_LCOCOI21k_CLIP_SwinB_896b32_4x_ft4x_max-size.pth from Detic's model zoo)
and run with
    --detector detic --detic-root Detic \\
    --detic-config Detic/configs/Detic_LCOCOI21k_CLIP_SwinB_896b32_4x_ft4x_max-size.yaml \\
    --detic-weights PATH/TO/Detic_LCOCOI21k_CLIP_SwinB_896b32_4x_ft4x_max-size.pth
Detic's text encoder also needs the CLIP ViT-B/32 weights in its cache (~/.cache/clip/ViT-B-32.pt) when
offline, and its configs name files of the checkout (datasets/metadata/...): pass --detic-root.
Or use the default detector: --detector owlvit."""


def zero_shot_classifier(
    names: Sequence[str],
    encode_texts: Callable[[list[str]], Any],
    prompt: str = DEFAULT_PROMPT,
    batch_size: int = 256,
) -> np.ndarray:
    """Detic's zero-shot classifier for ``names``: D×C float32, every column L2-normalised.

    ``encode_texts`` maps a list of prompts to an array-like of shape
    (len, D) (Detic's CLIP text encoder in production). Column c is the
    embedding of ``prompt.format(names[c])``; Detic's head normalises the
    columns again when it is configured to, so normalising here changes
    nothing there and makes the matrix usable either way.
    """
    if not names:
        raise ValueError("an empty vocabulary has no classifier")
    texts = [prompt.format(n) for n in names]
    parts = []
    for i in range(0, len(texts), batch_size):
        emb = encode_texts(texts[i : i + batch_size])
        if hasattr(emb, "detach"):  # a torch tensor
            emb = emb.detach().float().cpu().numpy()
        emb = np.asarray(emb, dtype=np.float32)
        if emb.ndim != 2 or emb.shape[0] != len(texts[i : i + batch_size]):
            raise ValueError(f"text encoder returned shape {emb.shape} for {len(texts[i : i + batch_size])} prompts")
        parts.append(emb)
    emb = np.concatenate(parts)
    norms = np.linalg.norm(emb, axis=1, keepdims=True)
    if not np.all(np.isfinite(emb)) or np.any(norms == 0):
        raise ValueError("text encoder returned a zero or non-finite embedding")
    return np.ascontiguousarray((emb / norms).T)


def predictions_to_detections(
    boxes_xyxy: np.ndarray,
    scores: np.ndarray,
    classes: np.ndarray,
    names: Sequence[str],
    thresholds: np.ndarray,
    max_detections: int,
) -> BandDetections:
    """detectron2's ``pred_boxes.tensor``, ``scores``, ``pred_classes`` → detections, best first.

    Keeps a prediction when its score beats its class's threshold and its
    class index is in the vocabulary; at most ``max_detections``.
    """
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    classes = np.asarray(classes, dtype=np.int64).reshape(-1)
    if not len(boxes) == len(scores) == len(classes):
        raise ValueError(f"boxes/scores/classes lengths {len(boxes)}/{len(scores)}/{len(classes)} differ")
    known = (classes >= 0) & (classes < len(names))
    keep = np.zeros(len(scores), dtype=bool)
    keep[known] = select_detections(classes[known], scores[known], thresholds)
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(-scores[idx], kind="stable")][:max_detections]
    return BandDetections(tuple(names[c] for c in classes[idx]), boxes[idx], scores[idx])


#: Config entries that name files of a Detic checkout relative to its root (Detic's demo runs from there).
#: CAT_FREQ_PATH is read when the model is built whenever the config uses the federated loss, as Detic's do.
CHECKOUT_PATHS = ("MODEL.ROI_BOX_HEAD.CAT_FREQ_PATH",)


def resolve_checkout_path(path: str, root: Path | None, cwd: Path | None = None) -> str:
    """``path`` as the service should open it: relative paths missing from ``cwd`` are taken under ``root``.

    Detic's configs name metadata files relative to the Detic checkout
    (``datasets/metadata/lvis_v1_train_cat_info.json``); the service runs
    from anywhere, so a relative path that does not exist from the working
    directory but does under the checkout is made absolute there. Anything
    else is returned unchanged.
    """
    if not path or root is None or Path(path).is_absolute():
        return path
    if ((cwd or Path.cwd()) / path).exists():
        return path
    candidate = root / path
    return str(candidate) if candidate.exists() else path


def _checkout_root(detic_root: str, detic_module: Any) -> Path | None:
    """The Detic checkout: ``--detic-root``, else the folder above the imported ``detic`` package."""
    if detic_root:
        return Path(detic_root).expanduser().resolve()
    module_file = getattr(detic_module, "__file__", None)
    return Path(module_file).resolve().parents[1] if module_file else None


def _config_get(cfg: Any, dotted: str) -> Any:
    node = cfg
    for part in dotted.split("."):
        node = getattr(node, part, None)
        if node is None:
            return None
    return node


def _config_set(cfg: Any, dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    node = cfg
    for part in parents:
        node = getattr(node, part)
    setattr(node, last, value)


def _import_detic(detic_root: str) -> dict[str, Any]:
    """detectron2, CenterNet2 and Detic's modules; ModelUnavailable with the install steps if missing."""
    if detic_root:
        root = Path(detic_root).expanduser().resolve()
        for p in (root / "third_party" / "CenterNet2", root):
            if str(p) not in sys.path:
                sys.path.insert(0, str(p))
    try:
        return {
            "config": importlib.import_module("detectron2.config"),
            "engine": importlib.import_module("detectron2.engine"),
            "centernet": importlib.import_module("centernet.config"),
            "detic_config": importlib.import_module("detic.config"),
            "detic_utils": importlib.import_module("detic.modeling.utils"),
            "text_encoder": importlib.import_module("detic.modeling.text.text_encoder"),
        }
    except ImportError as exc:
        raise ModelUnavailable(f"{INSTALL_HINT}\n(import failed: {exc})") from None


class DeticDetector:
    """detectron2 + Detic on the whole band, with a zero-shot classifier for the vocabulary."""

    def __init__(
        self,
        config_file: str,
        weights: str,
        vocabulary: Vocabulary,
        *,
        detic_root: str = "",
        device: str = "auto",
        score_threshold: float = 0.5,
        max_detections: int = 100,
        prompt: str = "",
    ) -> None:
        mods = _import_detic(detic_root)
        for what, path in (("--detic-config", config_file), ("--detic-weights", weights)):
            if not path or not Path(path).expanduser().is_file():
                raise ModelUnavailable(f"the 'detic' detector needs {what} FILE (got {path!r})\n{INSTALL_HINT}")
        import torch

        self.name = f"detic:{Path(weights).name}"
        self.vocabulary = vocabulary
        self._thresholds = np.asarray(vocabulary.score_thresholds(score_threshold), dtype=np.float64)
        self._max_detections = max_detections
        cfg = mods["config"].get_cfg()
        mods["centernet"].add_centernet_config(cfg)
        mods["detic_config"].add_detic_config(cfg)
        cfg.merge_from_file(str(Path(config_file).expanduser()))
        cfg.MODEL.WEIGHTS = str(Path(weights).expanduser())
        cfg.MODEL.DEVICE = resolve_device(device)
        cfg.MODEL.ROI_HEADS.SCORE_THRESH_TEST = float(self._thresholds.min())
        cfg.MODEL.ROI_BOX_HEAD.ZEROSHOT_WEIGHT_PATH = "rand"  # replaced below by the vocabulary's classifier
        cfg.MODEL.ROI_HEADS.ONE_CLASS_PER_PROPOSAL = True
        cfg.TEST.DETECTIONS_PER_IMAGE = max_detections
        root = _checkout_root(detic_root, mods["detic_config"])
        for key in CHECKOUT_PATHS:
            value = _config_get(cfg, key)
            if isinstance(value, str):
                _config_set(cfg, key, resolve_checkout_path(value, root))
        cfg.freeze()
        try:
            self._predictor = mods["engine"].DefaultPredictor(cfg)
            # Detic's CLIP text encoder: openai's `clip` package loads ViT-B/32 from ~/.cache/clip (or downloads it).
            text_encoder = mods["text_encoder"].build_text_encoder(pretrain=True).eval()
        except (OSError, RuntimeError, ImportError) as exc:  # a missing file or checkpoint, or openai's `clip`
            raise ModelUnavailable(
                f"cannot build Detic from {config_file} and {weights} ({type(exc).__name__}: {exc})\n{INSTALL_HINT}"
            ) from None
        with torch.inference_mode():
            classifier = zero_shot_classifier(vocabulary.names, text_encoder, prompt or DEFAULT_PROMPT)
        mods["detic_utils"].reset_cls_test(self._predictor.model, torch.from_numpy(classifier), len(vocabulary))

    def detect(self, bands: Sequence[np.ndarray]) -> list[BandDetections]:
        out = []
        for band in bands:
            bgr = np.ascontiguousarray(band[:, :, ::-1])  # DefaultPredictor takes BGR, whatever cfg.INPUT.FORMAT
            instances = self._predictor(bgr)["instances"].to("cpu")
            out.append(
                predictions_to_detections(
                    instances.pred_boxes.tensor.numpy(),
                    instances.scores.numpy(),
                    instances.pred_classes.numpy(),
                    self.vocabulary.names,
                    self._thresholds,
                    self._max_detections,
                )
            )
        return out


def build(config: DeticConfig, context: DetectorContext) -> DeticDetector:
    """The ``detic`` entry of :data:`services.detic.detectors.DETECTORS` (fp32: detectron2's ops are)."""
    if context.precision not in ("auto", "fp32"):
        raise ModelUnavailable(f"the detic detector runs in fp32 only, not {context.precision}: use --precision fp32 or auto")
    resolve_precision(context.precision, context.device)  # validates the pair like every backend
    return DeticDetector(
        config.config,
        config.weights,
        context.vocabulary,
        detic_root=config.root,
        device=context.device,
        score_threshold=config.score_threshold,
        max_detections=config.max_detections,
        prompt=config.prompt,
    )
