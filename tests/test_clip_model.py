"""The CLIP scorer with real model code: a tiny random open_clip model saved to disk and loaded back.

:func:`services.clip.offline.save_random_clip` writes a tiny architecture
(ViT 64 wide, 2 layers, 32 px; text 64 wide, 2 layers, 16-token context)
as a config JSON, a checkpoint file and a hub-style folder; every test loads
them through the loader users use with real weights (the flags, the
settings, ``load_model``). Random weights make the scores meaningless, so
the tests check the computation (batching, preprocessing, caching,
truncation, NaN handling) against open_clip's own calls, never against
expected meanings. Nothing is fetched from a hub.
"""

from __future__ import annotations

import asyncio
import logging
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")
open_clip = pytest.importorskip("open_clip")

from common.bus import MemoryBus, Traffic  # noqa: E402
from common.keys import SCORES_CLIP  # noqa: E402
from common.messages import Frame, Instruction  # noqa: E402
from common.service import build_parser  # noqa: E402
from services.clip import service  # noqa: E402
from services.clip.loader import ModelLoadError, load_open_clip  # noqa: E402
from services.clip.model import ClipSectorModel  # noqa: E402
from services.clip.configuration_open_clip import OpenClipConfig  # noqa: E402
from services.clip.service import Settings, load_model  # noqa: E402
from tests.helpers import scorer_loop  # noqa: E402

pytestmark = [pytest.mark.models, pytest.mark.usefixtures("torch_one_thread")]

W, H, N = 2000, 500, 8


def tiny_settings(tiny_clip, **changes) -> Settings:
    config = OpenClipConfig(model=tiny_clip.name, model_config=str(tiny_clip.config), pretrained=str(tiny_clip.checkpoint))
    return Settings(**{"clip_backend_config": config, "device": "cpu", **changes})


@pytest.fixture(scope="module")
def model(tiny_clip) -> ClipSectorModel:
    """The service's own build (settings -> load_model), from the checkpoint file."""
    return asyncio.run(load_model(tiny_settings(tiny_clip)))


def bands(count: int = 2) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    return [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(count)]


def saved_state(tiny_clip) -> dict:
    return torch.load(tiny_clip.checkpoint, weights_only=True)


def same_weights(module, state) -> bool:
    mine = module.state_dict()
    return set(mine) == set(state) and all(torch.equal(mine[k].cpu().float(), state[k].float()) for k in state)


# -- loading ------------------------------------------------------------------------------


async def test_checkpoint_file_loads_back_through_the_command_line_flags(tiny_clip):
    parser = build_parser("clip", Settings, None)
    args = parser.parse_args(
        ["--clip-model", tiny_clip.name, "--clip-model-config", str(tiny_clip.config),
         "--clip-pretrained", str(tiny_clip.checkpoint), "--device", "cpu", "--n-split", "4"]
    )  # fmt: skip
    settings = Settings.from_args(args, env={}, env_prefix="REFLEXNAV_CLIP_")
    m = await load_model(settings)
    assert same_weights(m.model, saved_state(tiny_clip))
    assert m.name == "open_clip:tiny-clip/tiny-clip.pt" and m.n_split == 4 and m.fit == "squash"
    assert m.input_hw == (32, 32) and m.context_length == 16
    assert m.device.type == "cpu" and m.dtype == torch.float32  # precision auto: fp32 on the CPU
    assert not m.model.training


async def test_hub_style_folder_loads_with_its_own_config_and_weights(tiny_clip):
    m = await load_model(Settings(clip_backend_config=OpenClipConfig(pretrained=str(tiny_clip.hub_folder)), device="cpu", fit="pad"))
    assert same_weights(m.model, saved_state(tiny_clip))
    assert m.name == "open_clip:local-dir/tiny-clip-hub" and m.input_hw == (32, 32) and m.fit == "pad"
    m.prepare("go to the kitchen")
    assert np.isfinite(m.score(bands(1))[0].similarity).all()


def test_random_weights_say_so(tiny_clip, caplog):
    with caplog.at_level(logging.WARNING, logger="clip.loader"):
        loaded = load_open_clip(tiny_clip.name, "random", model_config=str(tiny_clip.config), device="cpu")
    assert loaded.name == "open_clip:tiny-clip/random" and "random weights" in caplog.text
    assert not same_weights(loaded.model, saved_state(tiny_clip))


# -- scoring ------------------------------------------------------------------------------


def test_batched_scoring_equals_one_crop_at_a_time_and_open_clips_own_computation(model):
    from torchvision.transforms import Normalize, ToTensor

    text = "go to the kitchen"
    model.prepare(text)
    two = bands(2)
    batched = model.score(two)
    assert [r.similarity.shape for r in batched] == [(N,), (N,)]
    pixels = model.fit_crops(two).copy()
    one_at_a_time = model.similarities(pixels, batch_size=1)
    assert np.abs(np.concatenate([r.similarity for r in batched]) - one_at_a_time).max() < 1e-5
    for band, result in zip(two, batched):  # a band's scores do not depend on its batch-mates
        assert np.abs(model.score([band])[0].similarity - result.similarity).max() < 1e-5

    # Reference: open_clip's tokenizer and encoders, torchvision's ToTensor + Normalize, crop by crop.
    cfg = open_clip.get_model_preprocess_cfg(model.model)
    normalize = Normalize(cfg["mean"], cfg["std"])
    tokenizer = open_clip.get_tokenizer(model_name_of(model))
    with torch.inference_mode():
        t = model.model.encode_text(tokenizer([text]))
        t = t / t.norm(dim=-1, keepdim=True)
        for k, crop in enumerate(pixels):
            x = normalize(ToTensor()(crop))[None]
            f = model.model.encode_image(x)
            s = float((f / f.norm(dim=-1, keepdim=True) @ t.T)[0, 0])
            assert abs(s - one_at_a_time[k]) < 1e-5, f"crop {k}"


def model_name_of(model: ClipSectorModel) -> str:
    return model.name.removeprefix("open_clip:").split("/")[0]


def test_the_pad_colour_normalises_to_about_zero(model):
    canvas = np.broadcast_to(np.array(model.fill_rgb, np.uint8), (1, *model.input_hw, 3)).copy()
    assert model.to_input(canvas).abs().max() < 0.01


def test_instruction_is_encoded_once_and_cached(model):
    calls: list[int] = []
    encode = model.model.encode_text

    def counting(*args, **kwargs):
        calls.append(1)
        return encode(*args, **kwargs)

    model.model.encode_text = counting
    try:
        model.prepare("find the red chair")
        first = model.score(bands(1))[0].similarity
        model.prepare("find the red chair")
        assert len(calls) == 1
        model.prepare("go to the window")
        assert len(calls) == 2
        model.prepare("find the red chair")  # back to the first: from the cache
        assert len(calls) == 2
        assert np.array_equal(model.score(bands(1))[0].similarity, first)
    finally:
        del model.model.encode_text  # the instance attribute; the class's method shows through again


def test_long_instruction_is_truncated_with_a_warning_not_an_exception(model, caplog):
    words = "go to the big red kitchen door and then turn left at the sofa near the window please".split()
    assert len(words) > model.context_length
    long = " ".join(words)
    with caplog.at_level(logging.WARNING, logger="clip.model"):
        model.prepare(long)
        s_long = model.score(bands(1))[0].similarity
    assert "truncated" in caplog.text and np.isfinite(s_long).all()
    # What is kept is the start: the first 14 words (one token each) plus the start and end tokens.
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="clip.model"):
        model.prepare(" ".join(words[: model.context_length - 2]))
        s_kept = model.score(bands(1))[0].similarity
    assert "truncated" not in caplog.text
    assert np.abs(s_long - s_kept).max() < 1e-6


async def test_a_model_that_computes_nan_is_not_published_and_the_next_frame_is(tiny_clip):
    """The real tiny model with a NaN in its image projection, through the scorer loop."""
    m = await load_model(tiny_settings(tiny_clip))
    proj = m.model.visual.proj
    kept = proj.detach().clone()
    async with scorer_loop(m, SCORES_CLIP, n_split=N, max_rate_hz=100.0, depth=8) as (bus, scores, stats):
        bus.put(bus.keys.cmd_instruction, Instruction(id=1, text="go", stamp_ns=time.time_ns()), Traffic.CONTROL)
        with torch.no_grad():
            proj[0, 0] = float("nan")
        bus.put(bus.keys.frames_equirect, Frame.from_image(bands(1)[0], seq=1, stamp_ns=time.time_ns()))
        deadline = time.monotonic() + 10.0
        while stats.rejected < 1:
            assert time.monotonic() < deadline, "the NaN result was never rejected"
            await asyncio.sleep(0.01)
        with torch.no_grad():
            proj.copy_(kept)
        bus.put(bus.keys.frames_equirect, Frame.from_image(bands(1)[0], seq=2, stamp_ns=time.time_ns()))
        got = (await scores.next(10.0)).msg
        assert got.frame_seq == 2 and stats.published == 1 and stats.rejected == 1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
async def test_on_cuda_the_encoders_run_in_half_precision(tiny_clip):
    m = await load_model(tiny_settings(tiny_clip, device="cuda"))
    assert m.dtype == torch.float16 and next(m.model.visual.parameters()).dtype == torch.float16
    m.prepare("go to the kitchen")
    pixels = m.fit_crops(bands(2)).copy()
    s = m.similarities(pixels)
    assert np.isfinite(s).all() and np.abs(s - m.similarities(pixels, batch_size=1)).max() < 2e-3


# -- weights that are not there -------------------------------------------------------------


def test_hub_tag_not_cached_offline_fails_saying_how_to_provide_weights(tmp_path):
    import huggingface_hub.constants

    assert huggingface_hub.constants.HF_HUB_OFFLINE, "tests must not reach a model hub (conftest sets HF_HUB_OFFLINE)"
    with pytest.raises(ModelLoadError) as err:
        load_open_clip("ViT-B-32", "openai", cache_dir=str(tmp_path / "empty-cache"), device="cpu")
    message = str(err.value)
    assert "without network access" in message and "--clip-pretrained /path/to" in message
    assert "HF_HUB_OFFLINE=1" in message and "timm/vit_base_patch32_clip_224.openai" in message


def test_unknown_tag_unknown_architecture_and_a_corrupt_file_fail_clearly(tiny_clip, tmp_path):
    with pytest.raises(ModelLoadError, match="tags: openai, ") as err:
        load_open_clip("ViT-B-32", "no-such-tag", device="cpu")
    assert "--clip-pretrained /path/to" in str(err.value)
    with pytest.raises(ModelLoadError, match="not an open_clip architecture"):
        load_open_clip("ViT-Q-99", "random", device="cpu")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(ModelLoadError, match="corrupt.pt") as err:
        load_open_clip(tiny_clip.name, str(corrupt), model_config=str(tiny_clip.config), device="cpu")
    assert "without network access" in str(err.value)


async def test_service_main_exits_with_status_2_when_the_model_cannot_load(tmp_path, caplog):
    config = OpenClipConfig(pretrained="openai", cache_dir=str(tmp_path / "empty-cache"))
    settings = Settings(clip_backend_config=config, device="cpu")
    async with MemoryBus() as bus:
        with caplog.at_level(logging.ERROR, logger="clip"), pytest.raises(SystemExit) as exited:
            await service.main(settings, bus)
    assert exited.value.code == service.EXIT_NO_MODEL == 2
    assert "cannot load the CLIP model" in caplog.text and "--clip-pretrained" in caplog.text
