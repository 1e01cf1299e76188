"""CLIP's image tower in ONNX Runtime and at int8, the agreement guard, the export cache, and ``--n-split auto``.

The tiny random open_clip model (tests/conftest.py ``tiny_clip``) is copied
into each test's own folder, so the export cache that lands beside the
weights starts empty, and loaded through the service's own path (settings
-> ``load_model``). Agreement is measured against torch fp32 on the same
weights; a model that int8 breaks is made by giving two MLP layers one
outlier weight each (per-tensor int8 then rounds the rest of the layer to
zero). The service runs once as a subprocess over zenoh with ``--runtime
onnxruntime --precision int8 --n-split auto``; the choice of N is also
checked in-process with a fake timing function.
"""

from __future__ import annotations

import asyncio
import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("open_clip")
pytest.importorskip("onnxruntime")

from common.bus import MemoryBus, MemoryNetwork, Traffic  # noqa: E402
from common.messages import Frame, Instruction, Scores  # noqa: E402
from common.sectors import sector_yaws  # noqa: E402
from common.settings import SettingsError  # noqa: E402
from services.clip import onnx_runtime, service  # noqa: E402
from services.clip.configuration_open_clip import OpenClipConfig  # noqa: E402
from services.clip.offline import SavedClip, save_random_clip  # noqa: E402
from services.clip.runtimes import INT8_MIN_COSINE, probe_crops  # noqa: E402
from services.clip.service import AUTO, Settings, choose_n_split, load_model  # noqa: E402
from tests.helpers import (  # noqa: E402
    LineReader,
    free_port,
    put_until,
    router_bus,
    score_from,
    stop_and_check,
)
from tests.test_clip_service import clip_service  # noqa: E402

pytestmark = [pytest.mark.models, pytest.mark.usefixtures("torch_one_thread")]

W, H, N = 2000, 500, 8


@pytest.fixture
def weights(tiny_clip, tmp_path) -> SavedClip:
    """The tiny model's checkpoint in a folder of this test's own (the ONNX cache goes beside it)."""
    folder = tmp_path / "weights"
    folder.mkdir()
    checkpoint = folder / "tiny-clip.pt"
    shutil.copy(tiny_clip.checkpoint, checkpoint)
    return SavedClip(tiny_clip.name, tiny_clip.config, checkpoint, tiny_clip.hub_folder)


def settings_for(saved: SavedClip, checkpoint: Path | None = None, **changes) -> Settings:
    config = OpenClipConfig(model=saved.name, model_config=str(saved.config), pretrained=str(checkpoint or saved.checkpoint))
    return Settings(**{"clip_backend_config": config, "device": "cpu", **changes})


def load(saved: SavedClip, checkpoint: Path | None = None, **changes):
    return asyncio.run(load_model(settings_for(saved, checkpoint, **changes)))


def bands(count: int = 2, seed: int = 7) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(count)]


def cosines(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    return torch.nn.functional.cosine_similarity(a, b, dim=-1).numpy()


def exports(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.suffix in (".onnx", ".json") and p.name != "tiny-clip.json")


def poor_int8_checkpoint(saved: SavedClip, path: Path) -> Path:
    """The same weights with one outlier in each MLP input layer: fp32 is fine, per-tensor int8 is not."""
    state = torch.load(saved.checkpoint, weights_only=True)
    for name in ("visual.transformer.resblocks.0.mlp.c_fc.weight", "visual.transformer.resblocks.1.mlp.c_fc.weight"):
        w = state[name]
        w[0, 0] = 200 * w.abs().max()
    torch.save(state, path)
    return path


# -- agreement with torch -------------------------------------------------------------------


def test_onnx_fp32_equals_torch_and_int8_in_both_runtimes_meets_the_guard(weights):
    torch_fp32 = load(weights)
    crops = torch_fp32.fit_crops(bands(2)).copy()
    reference = torch_fp32.embed_crops(crops)

    ort_fp32 = load(weights, runtime="onnxruntime", precision="fp32")
    assert (ort_fp32.runtime, ort_fp32.precision) == ("onnxruntime", "fp32")
    assert (ort_fp32.embed_crops(crops) - reference).abs().max() < 1e-4
    assert ort_fp32.embed_crops(crops[:3], batch_size=1).shape == (3, reference.shape[1])  # the batch axis is dynamic

    for runtime in ("onnxruntime", "torch"):
        int8 = load(weights, runtime=runtime, precision="int8")
        assert (int8.runtime, int8.precision) == (runtime, "int8"), int8.describe()
        assert int8.describe()["int8_cosine"] >= INT8_MIN_COSINE
        assert cosines(int8.embed_crops(crops), reference).min() >= INT8_MIN_COSINE, runtime

    # The text tower stays torch's: the same instruction embedding in every runtime.
    torch_fp32.prepare("go to the kitchen")
    ort_fp32.prepare("go to the kitchen")
    assert torch.equal(torch_fp32.embed_text("go to the kitchen"), ort_fp32.embed_text("go to the kitchen"))
    s_torch, s_ort = (m.score(bands(1))[0].similarity for m in (torch_fp32, ort_fp32))
    assert np.abs(s_torch - s_ort).max() < 1e-4


def test_the_guard_refuses_int8_on_weights_it_breaks_and_runs_fp32(weights, caplog):
    poor = poor_int8_checkpoint(weights, weights.checkpoint.parent / "poor.pt")
    torch_fp32 = load(weights, poor)
    crops = torch_fp32.fit_crops(bands(1)).copy()
    reference = torch_fp32.embed_crops(crops)
    for runtime in ("onnxruntime", "torch"):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="clip.runtime"):
            m = load(weights, poor, runtime=runtime, precision="int8")
        described = m.describe()
        assert (m.runtime, m.precision, described["int8"]) == (runtime, "fp32", "refused"), described
        assert described["int8_cosine"] < INT8_MIN_COSINE
        assert "int8 refused" in caplog.text and f"{INT8_MIN_COSINE}" in caplog.text and "running fp32" in caplog.text
        assert (m.embed_crops(crops) - reference).abs().max() < 1e-4  # what runs instead is fp32


# -- the export cache -----------------------------------------------------------------------


def test_a_second_start_reuses_the_export(weights, caplog):
    with caplog.at_level(logging.INFO, logger="clip.onnx"):
        first = load(weights, runtime="onnxruntime", precision="int8")
    assert first.describe()["onnx"] == "exported fp32,quantised int8" and "ONNX export" in caplog.text
    files = exports(weights.checkpoint.parent)
    assert len(files) == 3 and files[0].endswith(".fp32.onnx") and files[1].endswith(".int8.onnx")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="clip.onnx"):
        second = load(weights, runtime="onnxruntime", precision="int8")
    assert second.describe()["onnx"] == "reused int8"
    assert "ONNX cache reused" in caplog.text and "ONNX export" not in caplog.text and "quantisation" not in caplog.text
    assert exports(weights.checkpoint.parent) == files
    crops = first.fit_crops(bands(1)).copy()
    assert torch.equal(first.embed_crops(crops), second.embed_crops(crops))


def test_a_truncated_or_other_weights_cache_is_rebuilt_never_trusted(weights, tmp_path, caplog):
    folder = weights.checkpoint.parent
    load(weights, runtime="onnxruntime", precision="int8")
    (int8,) = folder.glob("*.int8.onnx")
    (fp32,) = folder.glob("*.fp32.onnx")
    meta = folder / int8.name.replace(".int8.onnx", ".json")

    # 1. Truncated: its size is not the recorded one.
    int8.write_bytes(int8.read_bytes()[: int8.stat().st_size // 2])
    with caplog.at_level(logging.WARNING, logger="clip.onnx"):
        m = load(weights, runtime="onnxruntime", precision="int8")
    assert "truncated" in caplog.text and m.precision == "int8"
    assert m.describe()["onnx"].startswith("rebuilt: truncated") and "quantised int8" in m.describe()["onnx"]

    # 2. Another model's export and metadata under these weights' names.
    other = tmp_path / "other"
    other_saved = save_random_clip(other, "tiny-clip", seed=1)
    load(other_saved, runtime="onnxruntime", precision="int8")
    (other_int8,) = other.glob("*.int8.onnx")
    shutil.copy(other_int8, int8)
    shutil.copy(other / other_int8.name.replace(".int8.onnx", ".json"), meta)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="clip.onnx"):
        m = load(weights, runtime="onnxruntime", precision="int8")
    assert "other weights" in caplog.text and m.precision == "int8"

    # 3. A forgery its metadata cannot show (another model's fp32 graph, its size and digest recorded as ours):
    #    the probe crops through it disagree with torch on these weights, so it is exported again.
    other_fp32 = next(other.glob("*.fp32.onnx"))
    shutil.copy(other_fp32, fp32)
    recorded = json.loads(meta.read_text())
    recorded["files"]["fp32"] = {"size": fp32.stat().st_size, "blake2b": onnx_runtime.file_digest(fp32)}
    meta.write_text(json.dumps(recorded))
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="clip.onnx"):
        m = load(weights, runtime="onnxruntime", precision="fp32")
    assert "differs from torch" in caplog.text and m.describe()["onnx"].endswith("exported fp32")
    reference = load(weights)
    crops = reference.fit_crops(bands(1)).copy()
    assert (m.embed_crops(crops) - reference.embed_crops(crops)).abs().max() < 1e-4

    # 4. Other weights at the same path: a new export, and the old one (of weights that are gone) removed.
    before = exports(folder)
    shutil.copy(other_saved.checkpoint, weights.checkpoint)
    load(weights, runtime="onnxruntime", precision="fp32")
    after = exports(folder)
    assert len(after) == 2 and not set(after) & set(before), (before, after)


def test_a_cache_file_changed_in_place_is_caught_by_its_digest(weights, caplog):
    """Same size, other bytes (a bad disk, a partial overwrite): the digest refuses it, and it is made again."""
    folder = weights.checkpoint.parent
    load(weights, runtime="onnxruntime", precision="int8")
    (int8,) = folder.glob("*.int8.onnx")
    changed = bytearray(int8.read_bytes())
    middle = len(changed) // 2
    changed[middle : middle + 8] = bytes(b ^ 0xFF for b in changed[middle : middle + 8])
    int8.write_bytes(changed)
    with caplog.at_level(logging.WARNING, logger="clip.onnx"):
        m = load(weights, runtime="onnxruntime", precision="int8")
    assert "its digest is not the one recorded" in caplog.text
    assert m.precision == "int8" and m.describe()["onnx"].startswith("rebuilt: its digest is not the one recorded")
    assert int8.read_bytes() != bytes(changed)  # a new file, not the changed one


def test_an_fp32_export_slightly_off_torch_is_exported_again(weights, tmp_path, caplog):
    """ONNX fp32 must reproduce torch fp32 to a cosine of 0.99999 on the probe crops.

    An export of nearly the same weights (the projection nudged: a cosine of about 0.999), its size and digest
    recorded as these weights' own, is refused and exported again.
    """
    folder = weights.checkpoint.parent
    load(weights, runtime="onnxruntime", precision="fp32")
    (fp32,) = folder.glob("*.fp32.onnx")
    meta = folder / fp32.name.replace(".fp32.onnx", ".json")
    state = torch.load(weights.checkpoint, weights_only=True)
    proj = state["visual.proj"]
    state["visual.proj"] = proj + 0.03 * proj.std() * torch.randn(proj.shape, generator=torch.Generator().manual_seed(1))
    (tmp_path / "near").mkdir()
    near = SavedClip(weights.name, weights.config, tmp_path / "near" / "tiny-clip.pt", weights.hub_folder)
    torch.save(state, near.checkpoint)
    load(near, runtime="onnxruntime", precision="fp32")
    (near_fp32,) = (tmp_path / "near").glob("*.fp32.onnx")

    torch_fp32 = load(weights)
    probe = probe_crops(torch_fp32.input_hw)
    with torch.inference_mode():
        reference = torch_fp32.model.encode_image(torch_fp32.to_input(probe)).float()
    cosine = onnx_runtime.min_cosine(onnx_runtime.OnnxImageEncoder(near_fp32, 1)(probe), reference)
    assert 0.995 < cosine < 0.9999, cosine  # the premise: close, yet short of the bound

    shutil.copy(near_fp32, fp32)
    recorded = json.loads(meta.read_text())
    recorded["files"]["fp32"] = {"size": fp32.stat().st_size, "blake2b": onnx_runtime.file_digest(fp32)}
    meta.write_text(json.dumps(recorded))
    with caplog.at_level(logging.WARNING, logger="clip.onnx"):
        m = load(weights, runtime="onnxruntime", precision="fp32")
    assert "differs from torch" in caplog.text and m.describe()["onnx"].endswith("exported fp32")
    crops = torch_fp32.fit_crops(bands(1)).copy()
    assert cosines(m.embed_crops(crops), torch_fp32.embed_crops(crops)).min() >= 0.99999


def test_a_weights_folder_that_is_not_writable_falls_back_to_the_user_cache(weights, tmp_path, monkeypatch, caplog):
    folder = weights.checkpoint.parent
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    writable = onnx_runtime.can_write
    monkeypatch.setattr(onnx_runtime, "can_write", lambda f: Path(f) != folder and writable(f))  # works as root too
    with caplog.at_level(logging.WARNING, logger="clip.onnx"):
        m = load(weights, runtime="onnxruntime", precision="int8")
    user_cache = tmp_path / "xdg" / "reflexnav" / "clip-onnx"
    assert "not writable" in caplog.text and str(user_cache) in caplog.text
    assert m.precision == "int8" and exports(folder) == [] and len(exports(user_cache)) == 3
    assert m.describe()["onnx_cache"] == str(user_cache)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="clip.onnx"):
        again = load(weights, runtime="onnxruntime", precision="int8")
    assert again.describe()["onnx"] == "reused int8" and "ONNX export" not in caplog.text


# -- settings -------------------------------------------------------------------------------


def test_runtime_precision_and_auto_settings_refuse_what_cannot_run():
    import argparse

    parser = argparse.ArgumentParser()
    Settings.add_arguments(parser)
    args = parser.parse_args(["--n-split", "auto", "--target-hz", "10", "--runtime", "onnxruntime", "--precision", "int8"])
    s = Settings.from_args(args, env={}, env_prefix="REFLEXNAV_CLIP_")
    assert (s.n_split, s.target_hz, s.runtime, s.precision) == (AUTO, 10.0, "onnxruntime", "int8")
    assert s.context().n_split == 8 and s.context().runtime == "onnxruntime" and s.rate_to_hold_hz == 10.0
    assert Settings(n_split=AUTO).rate_to_hold_hz == 12.0  # no target: the rate cap
    env = Settings.from_args(parser.parse_args([]), env={"REFLEXNAV_CLIP_N_SPLIT": "auto"}, env_prefix="REFLEXNAV_CLIP_")
    assert env.n_split == AUTO
    for changes, message in [
        ({"target_hz": 10.0}, "target_hz: only with --n-split auto"),
        ({"runtime": "onnxruntime", "precision": "fp16", "device": "cpu"}, "precision"),
        ({"runtime": "onnxruntime", "device": "cuda"}, "runtime: onnxruntime runs on the CPU"),
        ({"precision": "int8", "device": "cuda"}, "int8 runs on the CPU"),
        ({"n_split": AUTO, "clip_backend": "oracle"}, "n_split: auto applies to the open_clip backend"),
        ({"runtime": "tensorrt"}, "runtime"),
    ]:
        with pytest.raises(SettingsError, match=message):
            Settings(**changes)


# -- the sector count from the rate ----------------------------------------------------------


def fake_timing(seconds: dict[int, float], calls: list[int]):
    def timing(model, n: int) -> float:
        calls.append(n)
        return seconds[n]

    return timing


def test_choose_n_split_picks_the_largest_n_that_holds_the_target_and_logs_the_rates(caplog):
    class Model:
        n_split = 8

    seconds = {4: 0.05, 8: 0.09, 16: 0.2}  # 20, 11.1 and 5 Hz
    calls: list[int] = []
    m = Model()
    with caplog.at_level(logging.INFO, logger="clip"):
        assert choose_n_split(m, 10.0, timing=fake_timing(seconds, calls)) == 8 == m.n_split
    assert calls == [4, 8, 16] and "N=8" in caplog.text and "20.0 Hz at N=4" in caplog.text and "5.0 Hz at N=16" in caplog.text
    calls.clear()
    assert choose_n_split(m, 15.0, timing=fake_timing(seconds, calls)) == 4 and calls == [4, 8]  # 16 not measured
    assert choose_n_split(m, 4.0, timing=fake_timing(seconds, [])) == 16
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="clip"):
        assert choose_n_split(m, 30.0, timing=fake_timing(seconds, [])) == 4 == m.n_split
    assert "no N holds 30 Hz" in caplog.text and "N=4, the smallest" in caplog.text


@pytest.mark.timeout(120)
async def test_service_with_n_split_auto_publishes_scores_of_the_chosen_n(weights):
    """service.main with a fake timing function: N = 8 holds 10 Hz, 16 does not; the scores carry N = 8."""
    settings = settings_for(weights, n_split=AUTO, target_hz=10.0, max_rate_hz=50.0)
    calls: list[int] = []
    net = MemoryNetwork()
    async with MemoryBus(net) as service_bus, MemoryBus(net) as bus:
        scores = bus.subscribe_queued(bus.keys.scores_clip, Scores.decode, depth=16)
        task = asyncio.create_task(service.main(settings, service_bus, timing=fake_timing({4: 0.05, 8: 0.09, 16: 0.2}, calls)))
        try:
            ins = Instruction(id=1, text="go to the kitchen", stamp_ns=time.time_ns())
            seq = 0

            def put() -> None:
                nonlocal seq
                seq += 1
                bus.put(bus.keys.cmd_instruction, ins, Traffic.CONTROL)
                bus.put(bus.keys.frames_equirect, Frame.from_image(bands(1, seed=seq)[0], seq=seq, stamp_ns=time.time_ns()))

            got = (await put_until(put, lambda: scores.next(), timeout=60.0)).msg
            assert got.n == 8 and np.allclose(got.sector_yaw_rad, sector_yaws(8)) and calls == [4, 8, 16]
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task


# -- the service as a subprocess over zenoh ------------------------------------------------


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
async def test_service_on_onnxruntime_int8_scores_like_torch_and_rotates_with_the_band(weights):
    """``--runtime onnxruntime --precision int8 --n-split auto --target-hz 1``: the tiny model holds 1 Hz at
    N = 16, so N = 16; scores have the design's shape, are close to torch fp32's on the same frames, and
    rolling the band by W/N columns rolls them by one sector."""
    n = 16
    port = free_port()
    rng = np.random.default_rng(3)
    base = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    rolled = np.roll(base, W // n, axis=1)  # column u now shows what column u - W/N showed
    async with router_bus(port) as bus:
        scores = bus.subscribe_queued(bus.keys.scores_clip, Scores.decode, depth=256)
        proc = clip_service(
            port, weights, "--runtime", "onnxruntime", "--precision", "int8", "--n-split", "auto", "--target-hz", "1"
        )
        out = LineReader(proc)
        try:
            ins = Instruction(id=1, text="Go to the kitchen", stamp_ns=time.time_ns())
            seq = 0

            async def scored(image: np.ndarray, timeout: float) -> Scores:
                """The score of ``image``: sent (with the instruction) until a score of one of its frames comes."""
                first = seq + 1

                def put() -> None:
                    nonlocal seq
                    seq += 1
                    bus.put(bus.keys.cmd_instruction, ins, Traffic.CONTROL)
                    bus.put(bus.keys.frames_equirect, Frame.from_image(image, seq=seq, stamp_ns=time.time_ns()))

                return await put_until(put, lambda: score_from(scores, first), timeout)

            s_base = await scored(base, 120.0)
            s_rolled = await scored(rolled, 30.0)
            assert out.has("n_split auto") and out.has("chosen=16") and out.has("runtime=onnxruntime")
            assert out.has("precision=int8") and out.has("int8_cosine=")
            for s in (s_base, s_rolled):
                assert s.model == "open_clip:tiny-clip/tiny-clip.pt" and s.n == n and s.instruction_id == 1
                assert np.allclose(s.sector_yaw_rad, sector_yaws(n)) and s.sentences == ()
                assert all(0.1 - 1e-9 <= a <= 1.0 for a in s.normalized) and max(s.normalized) == 1.0
                assert all(-1.0 <= x <= 1.0 for x in s.similarity) and s.compute_ms > 0
            assert np.abs(np.roll(s_base.similarity, 1) - np.asarray(s_rolled.similarity)).max() < 1e-3

            # Like the torch path: the same property there, and the same scores within what int8 changes.
            reference = await load_model(settings_for(weights, n_split=n))
            reference.prepare(ins.text)
            t_base, t_rolled = (r.similarity for r in reference.score([base, rolled]))
            assert np.abs(np.roll(t_base, 1) - t_rolled).max() < 1e-5
            assert np.abs(t_base - np.asarray(s_base.similarity)).max() < 0.01
            assert list(Path(weights.checkpoint.parent).glob("*.int8.onnx")), "the export is cached beside the weights"
        finally:
            await stop_and_check(proc, out)
