"""Where the CLIP weights come from: a local file or folder, a hub tag, or none.

``--clip-pretrained`` is resolved in this order:

1. ``random``: no weights at all (random initialisation), for benchmarks and
   smoke runs only; the scores then mean nothing and a warning says so.
2. An existing local **file** (``.bin``, ``.pt``, ``.pth``, ``.safetensors``; an
   open_clip state dict such as ``open_clip_pytorch_model.bin``): loaded into
   the ``--clip-model`` architecture.
3. An existing local **folder**: with an ``open_clip_config.json`` it is a
   hub-style model folder (architecture, preprocessing and weights all from
   it, as open_clip's ``local-dir:`` schema; ``--clip-model`` is then not
   used); otherwise the checkpoint file in it is used as in 2.
4. Anything that looks like a path (has a ``/``, starts with ``.``/``~``, or
   ends in a weights suffix) but does not exist: an error naming it.
5. Otherwise an open_clip **pretrained tag** of ``--clip-model`` (``openai``,
   ``laion2b_s34b_b79k``, ...), downloaded or taken from the Hugging Face
   cache. Offline and not cached, this fails with :data:`OFFLINE_HINT`.

``--clip-model-config FILE`` adds an architecture that open_clip does not
ship (a model-config JSON with ``embed_dim``, ``vision_cfg``, ``text_cfg``, or
a hub-style ``open_clip_config.json`` with ``model_cfg`` and optional
``preprocess_cfg``), registered under the name ``--clip-model`` gives.

Every failure is a :class:`ModelLoadError` whose message says what was tried
and how to provide weights offline. torch and open_clip are imported only
when a model is actually loaded, so ``--help`` stays fast.
"""

from __future__ import annotations

import contextlib
import json
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

from common.libraries import download_progress, route_library_logs
from services.clip.weights import (  # noqa: F401  (re-exported: the loader's public names)
    FOLDER_CHECKPOINTS,
    HUB_CONFIG,
    HUB_FOLDER_SUFFIXES,
    OFFLINE_HINT,
    RANDOM,
    WEIGHT_SUFFIXES,
    ModelLoadError,
    WeightsSource,
    looks_like_path,
    read_model_config,
    resolve_weights,
)

if TYPE_CHECKING:
    from services.clip.backend import ClipContext
    from services.clip.configuration_open_clip import OpenClipConfig

log = logging.getLogger("clip.loader")

@dataclass
class LoadedClip:
    """An open_clip model on its device, its tokenizer and what it was loaded from."""

    model: Any
    tokenizer: Any
    name: str  # e.g. "open_clip:ViT-B-32/openai", written into Scores.model
    device: Any  # torch.device
    dtype: Any  # torch dtype of the encoder's input
    context_length: int
    #: What --clip-pretrained resolved to (where an ONNX export of these weights is cached).
    source: WeightsSource


def resolve_device(device: str, precision: str) -> tuple[Any, Any, str]:
    """(torch.device, input dtype, open_clip precision) for ``--device``/``--precision`` (common.runtime).

    ``int8`` loads fp32 on the CPU: the image tower is quantised afterwards
    (:mod:`services.clip.runtimes`).
    """
    import torch

    from common.runtime import resolve_device as pick_device
    from common.runtime import resolve_precision, torch_dtype

    dev = torch.device(pick_device(device, precision))
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ModelLoadError(f"device {device}: CUDA is not available here (use --device cpu or auto)")
    try:
        precision = resolve_precision(precision, str(dev))
    except ValueError as exc:
        raise ModelLoadError(str(exc)) from None
    if precision == "int8":
        return dev, torch.float32, "fp32"
    return dev, torch_dtype(precision), precision


@contextlib.contextmanager
def _root_info_muted() -> Iterator[None]:
    """Drop INFO records logged on the root logger itself (open_clip 2.x's ``logging.info``) while building."""
    root = logging.getLogger()
    quiet = logging.Filter()
    quiet.filter = lambda record: record.levelno >= logging.WARNING  # type: ignore[method-assign]
    root.addFilter(quiet)
    try:
        yield
    finally:
        root.removeFilter(quiet)


def load_open_clip(
    model_name: str,
    pretrained: str,
    *,
    model_config: str = "",
    cache_dir: str = "",
    device: str = "auto",
    precision: str = "auto",
) -> LoadedClip:
    """Build the open_clip model and tokenizer; every failure is a ModelLoadError."""
    source = resolve_weights(pretrained, model_name)
    if model_config and source.kind == "tag":
        raise ModelLoadError(
            f"--clip-model-config is set, so --clip-pretrained must be a local checkpoint or '{RANDOM}', not the hub tag {source.value!r}"
        )
    try:
        import open_clip
        import torch  # noqa: F401  (open_clip needs it; imported here so a missing one gets the hint)
    except ImportError as exc:
        raise ModelLoadError(f"the CLIP backend needs torch and open_clip_torch ({exc}); install: pip install 'reflexnav[models]'") from None
    dev, dtype, oc_precision = resolve_device(device, precision)
    kwargs: dict[str, Any] = {"precision": oc_precision, "device": dev, "cache_dir": cache_dir or None}

    # open_clip logs each build step at INFO (on the root logger in 2.x, on ``open_clip.*`` in 4.x) and the
    # hub prints its retries twice: route both through our one handler, warnings only; the service logs its
    # own one-line summary. A download without a terminal logs its progress.
    route_library_logs()
    with tempfile.TemporaryDirectory(prefix="reflexnav-clip-") as tmp, _root_info_muted(), download_progress():
        if model_config:
            model_cfg, preprocess_cfg = read_model_config(model_config)
            registered = open_clip.get_model_config(model_name)
            if registered is not None and registered != model_cfg:
                log.warning("--clip-model-config replaces a registered architecture", extra={"fields": {"model": model_name}})
            # open_clip names a registered config by its file name; write it under --clip-model's.
            (Path(tmp) / f"{model_name}.json").write_text(json.dumps(model_cfg))
            open_clip.add_model_config(tmp)
            if preprocess_cfg:
                kwargs["force_preprocess_cfg"] = preprocess_cfg
        if source.kind == "folder":
            arch = f"local-dir:{source.value}"
            create_args: tuple[Any, ...] = (arch,)
        else:
            arch = model_name
            if open_clip.get_model_config(model_name) is None and not model_name.startswith(("hf-hub:", "local-dir:")):
                raise ModelLoadError(
                    f"--clip-model {model_name!r} is not an open_clip architecture (see open_clip.list_models(), "
                    "e.g. ViT-B-32, ViT-S-32), and no --clip-model-config FILE describes it"
                )
            create_args = (model_name, None if source.kind == "random" else source.value)
            if source.kind == "tag":
                tags = open_clip.list_pretrained_tags_by_model(model_name)
                if source.value not in tags:
                    raise ModelLoadError(
                        f"--clip-pretrained {source.value!r} is neither a local file/folder nor a pretrained tag of "
                        f"{model_name} (tags: {', '.join(tags) or 'none'})\n" + OFFLINE_HINT.format(model=model_name, tag="openai")
                    )
                # OpenAI's weights were trained with QuickGELU; the plain config would run them wrong.
                tag_cfg = open_clip.get_pretrained_cfg(model_name, source.value)
                if tag_cfg.get("quick_gelu", False) and not open_clip.get_model_config(model_name).get("quick_gelu", False):
                    kwargs["force_quick_gelu"] = True
        try:
            model = open_clip.create_model(*create_args, **kwargs)
            tokenizer = open_clip.get_tokenizer(arch)
        except Exception as exc:  # open_clip raises RuntimeError/OSError/ValueError/HF errors
            hint = OFFLINE_HINT.format(model=model_name, tag=source.value if source.kind == "tag" else "openai")
            raise ModelLoadError(
                f"cannot load CLIP {arch} with weights {source.describe()!r}: {type(exc).__name__}: {str(exc)[:600]}\n{hint}"
            ) from None
    if source.kind == "random":
        log.warning("CLIP has random weights (--clip-pretrained random): its scores mean nothing")
    model.eval()
    context_length = int(getattr(model, "context_length", 0) or getattr(tokenizer, "context_length", 77))
    return LoadedClip(
        model=model,
        tokenizer=tokenizer,
        name=f"open_clip:{'local-dir' if source.kind == 'folder' else model_name}/{source.describe()}",
        device=dev,
        dtype=dtype,
        context_length=context_length,
        source=source,
    )


def build(config: OpenClipConfig, context: ClipContext, *, onnx_cache: Path | None = None) -> Any:
    """The ``open_clip`` entry of :data:`services.clip.backend.CLIP_BACKENDS`: a warmed-up ClipSectorModel.

    The context's ``runtime`` and ``precision``
    choose where the image tower runs (:mod:`services.clip.runtimes`): int8,
    and every precision of ONNX Runtime, start from the fp32 weights on the
    CPU, which the agreement guard compares them with. ``onnx_cache``, when
    given, is the one folder the ONNX export is cached in (random weights too).
    """
    from common.runtime import resolve_precision
    from services.clip.runtimes import check_runtime, onnxruntime_runs_on, onnxruntime_runs_precision

    runtime = context.runtime
    check_runtime(runtime)
    device, precision = context.device, context.precision
    if runtime == "onnxruntime":
        if not onnxruntime_runs_on(device):
            raise ModelLoadError(f"--runtime onnxruntime runs on the CPU, not {device}: use --device cpu, or --runtime torch on CUDA")
        if not onnxruntime_runs_precision(precision):
            raise ModelLoadError(f"--runtime onnxruntime runs fp32 or int8, not {precision}: use --runtime torch for {precision}")
        device = "cpu"
        precision = resolve_precision(precision, device)
    loaded = load_open_clip(
        config.model,
        config.pretrained,
        model_config=config.model_config,
        cache_dir=config.cache_dir,
        device=device,
        precision=precision,
    )
    from services.clip.model import ClipSectorModel

    model = ClipSectorModel.from_loaded(loaded, n_split=context.n_split, overlap=context.overlap, fit=context.fit)
    if runtime == "onnxruntime" or precision == "int8":
        import torch

        from services.clip.runtimes import attach_image_tower

        source = loaded.source
        arch = Path(source.value).name if source.kind == "folder" else config.model
        attach_image_tower(
            model, runtime=runtime, precision=precision, source=source, arch=arch, threads=torch.get_num_threads(),
            cache_folder=onnx_cache,
        )  # fmt: skip
    model.warm_up()
    return model
