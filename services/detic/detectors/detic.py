"""Detic (detectron2), the paper's detector, as an optional backend.

Detic runs on the whole band at once, through the same resizing as its demo's
``DefaultPredictor`` (shortest side to ``INPUT.MIN_SIZE_TEST``, longest at most
``INPUT.MAX_SIZE_TEST``, so the 4:1 band keeps its shape); boxes come back in
band pixels. Its classifier is zero-shot: one CLIP ViT-B/32 text embedding per
vocabulary name, with Detic's prompt ``"a {}"``, swapped into the model with
Detic's ``reset_cls_test``, the way Detic's demo does for a custom vocabulary.
The text embeddings come from open_clip's ViT-B-32 text tower by default
(``--detic-classifier clip``): with OpenAI's weights it is the very model
Detic's own text encoder loads, so the CLIP scorer's download serves both;
``--detic-classifier detic`` uses Detic's encoder (openai's ``clip`` package).

What this backend changes from Detic's config, and why:

* ``MODEL.MASK_ON`` off: the method uses boxes only, and the mask head runs
  after the boxes are final, so boxes, scores and classes are unchanged
  while a band costs several times less when many boxes pass;
* ``MODEL.TIMM.PRETRAINED`` off: the backbone's weights come from the
  checkpoint, and an ImageNet download at start would only be overwritten;
* ``ROI_HEADS.ONE_CLASS_PER_PROPOSAL`` on (one label per box, as the sentence
  rule wants) and ``SCORE_THRESH_TEST`` = the lowest class threshold;
* the checkpoint must fit the config: a parameter it lacks (other than the
  classifier, which is replaced) is an error, never random weights.

detectron2 and Detic are not on PyPI (``make setup-detic`` builds and installs
them), so they are imported only when this backend is constructed, and a
missing one fails with the install steps (:data:`INSTALL_HINT`). The glue that
does not need them is plain functions, tested without detectron2:
:func:`zero_shot_classifier` (names → D×C classifier matrix, given any text
encoder) and :func:`predictions_to_detections` (detectron2 ``Instances``
fields → :class:`BandDetections`).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from common.runtime import resolve_device, resolve_precision
from services.detic.backend import BandDetections, ModelUnavailable, select_detections
from services.detic.detectors.configuration_detic import CLIP_ARCHITECTURE
from services.detic.vocabulary import Vocabulary

if TYPE_CHECKING:
    from services.detic.backend import DetectorContext
    from services.detic.detectors.configuration_detic import DeticConfig

log = logging.getLogger("detic.detectron2")

DEFAULT_PROMPT = "a {}"  # Detic's prompt (``get_clip_embeddings(vocabulary, prompt='a ')``)

INSTALL_HINT = """\
the 'detic' detector needs detectron2 and Detic, which are not on PyPI. In this project:
    make setup-detic        (scripts/setup-detic.sh: builds detectron2 against the venv's torch, installs Detic;
                             REFLEXNAV_DETIC_SOURCES=DIR takes the sources from a folder of archives)
or by hand, from their repositories:
    pip install --no-build-isolation 'git+https://github.com/facebookresearch/detectron2.git'
    git clone --recursive https://github.com/facebookresearch/Detic.git
    pip install timm clip-anytorch 'setuptools<81'     (and pass --detic-root Detic)
then download a model (e.g. Detic_LCOCOI21k_CLIP_SwinB_896b32_4x_ft4x_max-size.pth from Detic's model zoo)
and run with
    --detector detic \\
    --detic-config .venv/src/Detic/configs/Detic_LCOCOI21k_CLIP_SwinB_896b32_4x_ft4x_max-size.yaml \\
    --detic-weights PATH/TO/Detic_LCOCOI21k_CLIP_SwinB_896b32_4x_ft4x_max-size.pth
The classifier's text weights are the CLIP scorer's (open_clip ViT-B-32, OpenAI's: the Hugging Face cache
or --detic-clip-pretrained FILE|FOLDER offline). Or use the default detector: --detector owlvit."""

TextEncoder = Callable[[list[str]], Any]


def zero_shot_classifier(
    names: Sequence[str],
    encode_texts: TextEncoder,
    prompt: str = DEFAULT_PROMPT,
    batch_size: int = 256,
) -> np.ndarray:
    """Detic's zero-shot classifier for ``names``: D×C float32, every column L2-normalised.

    ``encode_texts`` maps a list of prompts to an array-like of shape
    (len, D) (a CLIP text encoder in production). Column c is the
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


def import_detic(detic_root: str = "") -> dict[str, Any]:
    """detectron2, CenterNet2 and Detic's modules; ModelUnavailable with the install steps if missing.

    ``detic_root`` (a Detic checkout) and its ``third_party/CenterNet2`` go
    first on ``sys.path``; '' uses what is importable (``make setup-detic``).
    """
    if detic_root:
        root = Path(detic_root).expanduser().resolve()
        for p in (root / "third_party" / "CenterNet2", root):
            if str(p) not in sys.path:
                sys.path.insert(0, str(p))
    try:
        return {
            "config": importlib.import_module("detectron2.config"),
            "modeling": importlib.import_module("detectron2.modeling"),
            "checkpoint": importlib.import_module("detectron2.checkpoint"),
            "transforms": importlib.import_module("detectron2.data.transforms"),
            "centernet": importlib.import_module("centernet.config"),
            "detic_config": importlib.import_module("detic.config"),
            "detic_utils": importlib.import_module("detic.modeling.utils"),
            "text_encoder": importlib.import_module("detic.modeling.text.text_encoder"),
        }
    except ImportError as exc:
        raise ModelUnavailable(f"{INSTALL_HINT}\n(import failed: {exc})") from None


def detic_cfg(
    mods: dict[str, Any],
    config_file: str,
    *,
    weights: str = "",
    detic_root: str = "",
    device: str = "cpu",
    score_threshold: float = 0.5,
    max_detections: int = 100,
    mask_on: bool = False,
) -> Any:
    """Detic's config from ``config_file``, set up for this backend (see the module docstring); frozen.

    ``mask_on`` keeps Detic's mask head (for writing a checkpoint shaped like a zoo file).
    """
    cfg = mods["config"].get_cfg()
    mods["centernet"].add_centernet_config(cfg)
    mods["detic_config"].add_detic_config(cfg)
    cfg.merge_from_file(str(Path(config_file).expanduser()))
    cfg.MODEL.WEIGHTS = str(Path(weights).expanduser()) if weights else ""
    cfg.MODEL.DEVICE = device
    cfg.MODEL.MASK_ON = bool(mask_on and cfg.MODEL.MASK_ON)
    cfg.MODEL.TIMM.PRETRAINED = False
    cfg.MODEL.ROI_HEADS.SCORE_THRESH_TEST = float(score_threshold)
    cfg.MODEL.ROI_BOX_HEAD.ZEROSHOT_WEIGHT_PATH = "rand"  # replaced by the vocabulary's classifier
    cfg.MODEL.ROI_HEADS.ONE_CLASS_PER_PROPOSAL = True
    cfg.TEST.DETECTIONS_PER_IMAGE = max_detections
    root = _checkout_root(detic_root, mods["detic_config"])
    for key in CHECKOUT_PATHS:
        value = _config_get(cfg, key)
        if isinstance(value, str):
            _config_set(cfg, key, resolve_checkout_path(value, root))
    cfg.freeze()
    return cfg


def build_detic_model(mods: dict[str, Any], cfg: Any) -> Any:
    """The model of ``cfg`` with random weights, in eval mode (Detic prints while building: sent to the log)."""
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        model = mods["modeling"].build_model(cfg)
    for line in printed.getvalue().splitlines():
        log.debug(line)
    return model.eval()


def load_weights(mods: dict[str, Any], model: Any, weights: str) -> None:
    """Load a Detic/detectron2 checkpoint into ``model``; ModelUnavailable if it does not fit.

    detectron2 itself only warns about what a checkpoint lacks and leaves
    those weights random; here a missing or mis-shaped parameter is an
    error (the zero-shot classifier ``zs_weight`` excepted: it is replaced).
    """
    class Checkpointer(mods["checkpoint"].DetectionCheckpointer):  # type: ignore[misc,name-defined]
        """detectron2's loader (.pth, Detectron .pkl, {'model': ...}), keeping what did not fit."""

        incompatible: Any = None

        def _load_model(self, checkpoint: Any) -> Any:  # fvcore's documented override point
            self.incompatible = super()._load_model(checkpoint)
            return self.incompatible

        def _log_incompatible_keys(self, incompatible: Any) -> None:
            pass  # judged below: unused keys (the mask head) are expected, missing ones are errors

    checkpointer = Checkpointer(model)
    try:
        checkpointer.load(weights)
    except Exception as exc:  # torch.load and pickle raise many types for a file that is not a checkpoint
        raise ModelUnavailable(f"cannot read Detic weights {weights}: {type(exc).__name__}: {str(exc)[:400]}") from None
    incompatible = checkpointer.incompatible
    if incompatible is None:
        raise ModelUnavailable(f"--detic-weights {weights} holds no model state dict")
    parameters = {name for name, _ in model.named_parameters()}
    missing = [k for k in incompatible.missing_keys if k in parameters and "zs_weight" not in k]
    misshapen = [k for k, *_ in incompatible.incorrect_shapes if k in parameters and "zs_weight" not in k]
    if missing or misshapen:
        raise ModelUnavailable(
            f"--detic-weights {weights} does not fit --detic-config: {len(missing)} parameters missing, "
            f"{len(misshapen)} of another shape (e.g. {', '.join((missing + misshapen)[:4])}); "
            "give the config the weights were trained with"
        )
    buffers = [k for k in incompatible.missing_keys if k not in parameters]
    if buffers:
        log.warning("Detic weights lack some buffers (left as built)", extra={"fields": {"count": len(buffers), "e.g.": buffers[0]}})


def encode_tokens_trimmed(model: Any, tokens: Any) -> Any:
    """open_clip CLIP's ``encode_text`` on ``tokens`` cut to their longest prompt.

    CLIP's text tower is causal and pools at the end-of-text token, so the
    padding after it never reaches the output: dropping the padded columns
    gives the same embeddings (to float rounding) for a fraction of the
    arithmetic (LVIS prompts are at most 12 tokens of the 77). Models
    without the plain CLIP text tower fall back to ``encode_text``.
    """
    import torch

    parts = ("token_embedding", "positional_embedding", "transformer", "ln_final", "text_projection", "attn_mask")
    if not all(getattr(model, p, None) is not None for p in parts) or getattr(model, "text_pool_type", "argmax") != "argmax":
        return model.encode_text(tokens)
    length = int((tokens != 0).sum(dim=1).max())
    tokens = tokens[:, :length]
    cast = model.transformer.get_cast_dtype() if hasattr(model.transformer, "get_cast_dtype") else torch.float32
    x = model.token_embedding(tokens).to(cast) + model.positional_embedding[:length].to(cast)
    batch_first = getattr(model.transformer, "batch_first", True)
    if not batch_first:
        x = x.permute(1, 0, 2)
    x = model.transformer(x, attn_mask=model.attn_mask[:length, :length])
    if not batch_first:
        x = x.permute(1, 0, 2)
    x = model.ln_final(x)
    x = x[torch.arange(x.shape[0], device=x.device), tokens.argmax(dim=-1)]
    projection = model.text_projection
    return projection(x) if isinstance(projection, torch.nn.Linear) else x @ projection


def clip_text_encoder(pretrained: str, *, device: str = "cpu", cache_dir: str = "") -> tuple[TextEncoder, str]:
    """(encode, name): open_clip's CLIP ViT-B/32 text tower as Detic's classifier text encoder.

    ``pretrained`` is resolved as the CLIP scorer's ``--clip-pretrained``
    (a tag such as ``openai``, a local file or folder, or ``random``, which
    only ever comes when asked for, and is logged). The architecture is
    fixed: Detic's heads were trained against ViT-B/32's 512-d text space.
    Prompts are encoded shortest first, in chunks, each cut to its longest
    prompt (:func:`encode_tokens_trimmed`).
    """
    import torch

    from services.clip.loader import load_open_clip

    loaded = load_open_clip(CLIP_ARCHITECTURE, pretrained, cache_dir=cache_dir, device=device, precision="fp32")
    if pretrained.strip() == "random":
        log.warning("Detic's classifier has random text weights (--detic-clip-pretrained random): its labels mean nothing")
    model, tokenizer = loaded.model, loaded.tokenizer
    model.visual = None  # only the text tower is used: free the image tower

    def encode(texts: list[str]) -> Any:
        tokens = tokenizer(texts).to(loaded.device)
        order = torch.argsort((tokens != 0).sum(dim=1), stable=True)
        out = None
        with torch.inference_mode():
            for i in range(0, len(texts), 64):
                idx = order[i : i + 64]
                emb = encode_tokens_trimmed(model, tokens[idx]).float()
                if out is None:
                    out = emb.new_empty((len(texts), emb.shape[1]))
                out[idx] = emb
        return out

    return encode, loaded.name


def detic_text_encoder(mods: dict[str, Any], *, device: str = "cpu") -> tuple[TextEncoder, str]:
    """(encode, name): Detic's own CLIP text encoder, with openai's ViT-B/32 weights (``~/.cache/clip``)."""
    import torch

    try:
        with contextlib.redirect_stdout(io.StringIO()):  # it prints 'Loading pretrained CLIP'
            encoder = mods["text_encoder"].build_text_encoder(pretrain=True)
    except Exception as exc:  # openai's clip.load: URLError offline, RuntimeError for a bad file
        raise ModelUnavailable(
            f"Detic's text encoder cannot load CLIP ViT-B/32 ({type(exc).__name__}: {str(exc)[:300]}): openai's clip "
            "package reads ~/.cache/clip/ViT-B-32.pt (copy it there offline), or use --detic-classifier clip"
        ) from None
    encoder = encoder.to(device).eval()

    def encode(texts: list[str]) -> Any:
        with torch.inference_mode():
            return encoder(texts)

    return encode, "detic-clip:ViT-B/32"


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
        classifier: str = "clip",
        clip_pretrained: str = "openai",
        clip_cache_dir: str = "",
    ) -> None:
        mods = import_detic(detic_root)
        for what, path in (("--detic-config", config_file), ("--detic-weights", weights)):
            if not path or not Path(path).expanduser().is_file():
                raise ModelUnavailable(f"the 'detic' detector needs {what} FILE (got {path!r})\n{INSTALL_HINT}")
        if classifier not in ("clip", "detic"):
            raise ModelUnavailable(f"--detic-classifier {classifier!r}: expected clip or detic")
        import torch

        device = resolve_device(device)
        self.name = f"detic:{Path(weights).name}"
        self.vocabulary = vocabulary
        self._thresholds = np.asarray(vocabulary.score_thresholds(score_threshold), dtype=np.float64)
        self._max_detections = max_detections
        self._torch = torch
        try:
            self.cfg = detic_cfg(
                mods, config_file, weights=weights, detic_root=detic_root, device=device,
                score_threshold=float(self._thresholds.min()), max_detections=max_detections,
            )  # fmt: skip
            self.model = build_detic_model(mods, self.cfg)
        except (OSError, RuntimeError, KeyError, ValueError, AssertionError) as exc:  # a bad config or a missing file
            raise ModelUnavailable(
                f"cannot build Detic from {config_file} ({type(exc).__name__}: {str(exc)[:400]})\n{INSTALL_HINT}"
            ) from None
        load_weights(mods, self.model, str(Path(weights).expanduser()))
        if classifier == "clip":
            encode, self.classifier_name = clip_text_encoder(clip_pretrained, device=device, cache_dir=clip_cache_dir)
        else:
            encode, self.classifier_name = detic_text_encoder(mods, device=device)
        matrix = zero_shot_classifier(vocabulary.names, encode, prompt or DEFAULT_PROMPT)
        width = int(self.cfg.MODEL.ROI_BOX_HEAD.ZEROSHOT_WEIGHT_DIM)
        if matrix.shape[0] != width:
            raise ModelUnavailable(f"the classifier's text embeddings are {matrix.shape[0]}-d; Detic's heads take {width}-d")
        #: D×C, the vocabulary's classifier as given to ``reset_cls_test`` (unit columns).
        self.classifier = matrix
        mods["detic_utils"].reset_cls_test(self.model, torch.from_numpy(matrix), len(vocabulary))
        self._resize = mods["transforms"].ResizeShortestEdge(
            [self.cfg.INPUT.MIN_SIZE_TEST, self.cfg.INPUT.MIN_SIZE_TEST], self.cfg.INPUT.MAX_SIZE_TEST
        )
        self._rgb = self.cfg.INPUT.FORMAT == "RGB"

    def model_inputs(self, band: np.ndarray) -> dict[str, Any]:
        """One band as detectron2 takes it: DefaultPredictor's resize, CHW float, the original size."""
        image = band if self._rgb else band[:, :, ::-1]
        height, width = image.shape[:2]
        resized = self._resize.get_transform(image).apply_image(np.ascontiguousarray(image))
        tensor = self._torch.as_tensor(resized.astype("float32").transpose(2, 0, 1))
        return {"image": tensor, "height": height, "width": width}

    def detect(self, bands: Sequence[np.ndarray]) -> list[BandDetections]:
        """All bands in one batch through the model; boxes in each band's pixels."""
        if not bands:
            return []
        with self._torch.no_grad():
            outputs = self.model([self.model_inputs(band) for band in bands])
        out = []
        for output in outputs:
            instances = output["instances"].to("cpu")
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
    detector = DeticDetector(
        config.config,
        config.weights,
        context.vocabulary,
        detic_root=config.root,
        device=context.device,
        score_threshold=config.score_threshold,
        max_detections=config.max_detections,
        prompt=config.prompt,
        classifier=config.classifier,
        clip_pretrained=config.clip_pretrained,
        clip_cache_dir=config.clip_cache_dir,
    )
    log.info(
        "Detic loaded",
        extra={"fields": {"weights": detector.name, "classifier": detector.classifier_name, "classes": len(context.vocabulary)}},
    )
    return detector
