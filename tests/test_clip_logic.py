"""CLIP scorer, pure parts: sector crops and their fit, weights resolution, settings, and the scorer loop.

No model here. The crops are plain arrays (numpy + OpenCV); the loop tests
run :func:`common.scorer.run_scorer` on the in-memory bus with a stand-in
that returns scripted similarities -- it tests the loop (normalisation,
rejection, stop, stale results, namespaces), not a model. The model itself
is tested in ``test_clip_model.py``.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time

import numpy as np
import pytest

from common.bus import Traffic
from common.keys import SCORES_CLIP, Keys
from common.messages import Frame, Instruction, Scores
from common.scorer import SectorResult
from common.sectors import column_yaw, crop_sectors, sector_columns, sector_yaws, wrap_angle
from common.settings import SettingsError
from services.clip.crops import fit_bands, fit_crop
from services.clip.loader import OFFLINE_HINT, ModelLoadError, resolve_weights
from services.clip.configuration_open_clip import OpenClipConfig
from services.clip.service import Settings
from tests.helpers import scorer_loop

W, H, N = 2000, 500, 8
FILL = (123, 117, 104)  # the pad colour ClipSectorModel uses (OpenAI CLIP's mean)


def column_band(width: int = W, height: int = 4) -> np.ndarray:
    """An RGB band whose every pixel says its column: u = R + 256 G (B = 7)."""
    u = np.arange(width)
    row = np.stack([u % 256, u // 256, np.full(width, 7)], axis=1).astype(np.uint8)
    return np.ascontiguousarray(np.broadcast_to(row, (height, width, 3)))


def columns_of(crop: np.ndarray) -> list[int]:
    assert (crop == crop[:1]).all(), "every row of a crop holds the same columns"
    return (crop[0, :, 0].astype(int) + 256 * crop[0, :, 1].astype(int)).tolist()


def expected_columns(width: int, n: int, overlap: float, i: int) -> list[int]:
    """The design's sector i: [iW/N, (i+1)W/N) widened by overlap·W/N each side, rounded, modulo W."""
    step = width / n
    start, stop = math.floor(i * step - overlap * step + 0.5), math.floor((i + 1) * step + overlap * step + 0.5)
    return [c % width for c in range(start, stop)]


def ramp_band(width: int = W, height: int = H) -> np.ndarray:
    """A band whose rows say their height: value 255·y/(H−1) in every channel, constant along a row."""
    rows = np.round(np.arange(height) * 255.0 / (height - 1)).astype(np.uint8)
    return np.ascontiguousarray(np.broadcast_to(rows[:, None, None], (height, width, 3)))


# -- sector crops -------------------------------------------------------------------------


@pytest.mark.parametrize("n, overlap", [(8, 0.25), (8, 0.0), (3, 0.25), (16, 0.5), (5, 1.0)])
def test_each_crop_holds_exactly_its_sector_columns_including_the_wrap_around(n, overlap):
    band = column_band()
    crops = crop_sectors(band, n, overlap, copy=False)
    assert len(crops) == n
    for i, crop in enumerate(crops):
        assert crop.shape[0] == band.shape[0]  # every row of the band
        assert columns_of(crop) == expected_columns(W, n, overlap, i), f"sector {i}"


def test_default_geometry_wraps_sectors_zero_and_last_and_views_the_others():
    band = column_band()
    crops = crop_sectors(band, N, 0.25, copy=False)
    assert columns_of(crops[0]) == list(range(1938, 2000)) + list(range(0, 313))  # behind, left of the seam
    assert columns_of(crops[7]) == list(range(1688, 2000)) + list(range(0, 63))
    assert columns_of(crops[4]) == list(range(938, 1313))
    assert all(c.shape[1] == 375 for c in crops)
    for i in range(1, 7):  # no copy for a sector that does not wrap
        assert np.shares_memory(crops[i], band)
    assert not np.shares_memory(crops[0], band) and not np.shares_memory(crops[7], band)


@pytest.mark.parametrize("n", [1, 2, 4, 8, 16, 32])
def test_sector_yaws_follow_the_design_and_each_crop_is_centred_on_its_yaw(n):
    psi = sector_yaws(n)
    assert np.allclose(psi, wrap_angle(np.pi - 2 * np.pi * (np.arange(n) + 0.5) / n))
    for overlap in (0.0, 0.25):
        for cols, yaw in zip(sector_columns(W, n, overlap), psi):
            centre = (cols[(len(cols) - 1) // 2] + 0.5 * ((len(cols) + 1) % 2)) % W  # the middle, between columns if even
            assert abs(wrap_angle(column_yaw(centre, W) - yaw)) < 2 * math.pi / W * 1.01


@pytest.mark.parametrize("n, overlap", [(1, 0.25), (1, 0.5), (2, 0.75), (3, 1.5)])
def test_a_sector_wider_than_the_band_is_the_whole_circle_centred_on_its_yaw(n, overlap):
    band = column_band()
    for i, (crop, yaw) in enumerate(zip(crop_sectors(band, n, overlap, copy=False), sector_yaws(n))):
        cols = columns_of(crop)
        assert sorted(cols) == list(range(W))  # every column once
        assert abs(wrap_angle(column_yaw(cols[W // 2] - 0.5, W) - yaw)) < 2 * math.pi / W * 1.01, f"sector {i}"


# -- fitting a crop to the encoder input ----------------------------------------------------


def test_squash_keeps_every_row_top_to_bottom():
    crop = crop_sectors(ramp_band(), N, 0.25, copy=False)[3]  # 375 x 500, taller than wide
    out = fit_crop(crop, (224, 224), "squash", FILL)
    assert out.shape == (224, 224, 3)
    # Output row r is the area average of input rows [r·500/224, (r+1)·500/224): the whole height, in order.
    ramp = crop[:, 0, 0].astype(float)
    expected = [ramp[int(r * 500 / 224) : int(math.ceil((r + 1) * 500 / 224))].mean() for r in range(224)]
    assert np.abs(out[:, :, 0].mean(axis=1) - expected).max() <= 1.5
    assert out[0, :, 0].max() <= 2 and out[-1, :, 0].min() >= 253  # the very top and bottom are in
    assert (out == out[:, :1]).all()  # constant along each row, as the input


def test_pad_keeps_every_row_and_the_aspect_ratio_on_the_fill_colour():
    crop = crop_sectors(ramp_band(), N, 0.25, copy=False)[3]
    out = fit_crop(crop, (224, 224), "pad", FILL)
    # 375 x 500 scaled by 224/500: 168 x 224, centred; full height, bars left and right.
    left, right = (224 - 168) // 2, (224 - 168) // 2 + 168
    assert (out[:, :left] == FILL).all() and (out[:, right:] == FILL).all()
    content = out[:, left:right, 0].astype(float)
    assert content[0].max() <= 2 and content[-1].min() >= 253  # top and bottom rows of the crop
    assert np.all(np.diff(content.mean(axis=1)) >= 0)  # rows in order
    squashed = fit_crop(crop, (224, 224), "squash", FILL)
    assert np.abs(content.mean(axis=1) - squashed[:, :, 0].mean(axis=1)).max() <= 1.5  # the same vertical mapping


@pytest.mark.parametrize("n", [8, 16, 32])  # 375, 188 and 94 px wide: shrinking in height, and growing in width from 16 on
@pytest.mark.parametrize("mode", ["squash", "pad"])
def test_fitting_averages_the_rows_it_shrinks_without_aliasing(n, mode):
    band = np.zeros((H, W, 3), np.uint8)
    band[::2] = 255  # the finest row pattern there is: must average to grey, not alias to stripes
    crop = crop_sectors(band, n, 0.25, copy=False)[1]
    out = fit_crop(crop, (224, 224), mode, FILL)
    content = out if mode == "squash" else out[:, (224 - round(crop.shape[1] * 224 / H)) // 2 :][:, :2]
    assert 100 <= content[:, :, 0].min() and content[:, :, 0].max() <= 155


def test_pad_of_a_wide_crop_puts_the_bars_above_and_below():
    wide = np.full((100, 300, 3), 200, np.uint8)
    out = fit_crop(wide, (64, 64), "pad", FILL)
    top = (64 - 21) // 2  # 300 x 100 scaled by 64/300: 64 x 21
    assert (out[:top] == FILL).all() and (out[top + 21 :] == FILL).all()
    assert (out[top : top + 21] == 200).all()


@pytest.mark.parametrize("mode", ["squash", "pad"])
def test_fit_bands_on_a_thread_pool_gives_the_same_crops(mode):
    """The model fits its crops on a pool of threads when torch has several: the result must not depend on it."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(3)
    bands = [rng.integers(0, 256, (50, 400, 3), dtype=np.uint8) for _ in range(2)]  # the seam sectors wrap
    alone = fit_bands(bands, 4, 0.25, (32, 32), mode, FILL)
    with ThreadPoolExecutor(2) as pool:
        assert np.array_equal(fit_bands(bands, 4, 0.25, (32, 32), mode, FILL, pool=pool), alone)


def test_fit_bands_is_band_major_and_checks_its_input():
    bands = [np.full((50, 400, 3), v, np.uint8) for v in (10, 90, 170)]
    out = fit_bands(bands, 4, 0.25, (32, 32), "squash", FILL)
    assert out.shape == (12, 32, 32, 3) and out.dtype == np.uint8
    assert [int(x) for x in out[:, 16, 16, 0]] == [10] * 4 + [90] * 4 + [170] * 4
    buf = np.empty((12, 32, 32, 3), np.uint8)
    assert fit_bands(bands, 4, 0.25, (32, 32), "pad", FILL, out=buf) is buf
    with pytest.raises(ValueError, match="out buffer"):
        fit_bands(bands, 4, 0.25, (32, 32), "squash", FILL, out=np.empty((11, 32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        fit_bands([np.zeros((50, 400), np.uint8)], 4, 0.25, (32, 32), "squash", FILL)
    with pytest.raises(ValueError, match="cannot be split"):
        fit_bands([np.zeros((50, 3, 3), np.uint8)], 4, 0.25, (32, 32), "squash", FILL)
    with pytest.raises(ValueError, match="fit mode"):
        fit_crop(bands[0], (32, 32), "centre", FILL)


# -- weights resolution and settings ----------------------------------------------------------


def test_weights_resolve_to_random_file_folder_or_tag(tmp_path):
    ckpt = tmp_path / "weights.pt"
    ckpt.write_bytes(b"x")
    hub = tmp_path / "hub"
    hub.mkdir()
    (hub / "open_clip_config.json").write_text("{}")
    (hub / "open_clip_pytorch_model.bin").write_bytes(b"x")
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "open_clip_pytorch_model.bin").write_bytes(b"x")
    assert resolve_weights("random").kind == "random"
    assert resolve_weights(str(ckpt)) == resolve_weights(f" {ckpt} ")
    assert resolve_weights(str(ckpt)).kind == "file"
    assert resolve_weights(str(hub)).kind == "folder"
    assert resolve_weights(str(plain)).value == str(plain / "open_clip_pytorch_model.bin")
    assert resolve_weights("laion2b_s34b_b79k").kind == "tag"


def test_weights_that_are_not_there_fail_naming_how_to_provide_them(tmp_path):
    for missing in (str(tmp_path / "nope.bin"), "./weights/clip.pt", "~/no/such/dir/"):
        with pytest.raises(ModelLoadError, match="no such file or folder") as err:
            resolve_weights(missing, "ViT-B-32")
        assert "--clip-pretrained /path/to" in str(err.value) and "HF_HUB_OFFLINE=1" in str(err.value)
    config_only = tmp_path / "config-only"
    config_only.mkdir()
    (config_only / "open_clip_config.json").write_text("{}")
    with pytest.raises(ModelLoadError, match="no weights"):  # open_clip would quietly build a random model
        resolve_weights(str(config_only))
    two = tmp_path / "two"
    two.mkdir()
    (two / "a.pt").write_bytes(b"x")
    (two / "b.pt").write_bytes(b"x")
    with pytest.raises(ModelLoadError, match="several checkpoints"):
        resolve_weights(str(two))
    assert "{model}" in OFFLINE_HINT and "{tag}" in OFFLINE_HINT


def test_settings_defaults_are_the_papers():
    s = Settings()
    assert s.clip_backend == "open_clip" and s.clip_backend_config == OpenClipConfig()
    assert (s.clip_backend_config.model, s.clip_backend_config.pretrained) == ("ViT-B-32", "openai")
    assert (s.n_split, s.overlap, s.max_rate_hz, s.fit, s.precision) == (8, 0.25, 12.0, "squash", "auto")


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"n_split": -1}, "n_split"),
        ({"overlap": 0.6, "n_split": 1}, "overlap"),
        ({"fit": "centre"}, "fit"),
        ({"device": "gpu"}, "device"),
        ({"device": "cpu", "precision": "fp16"}, "precision"),
        ({"max_rate_hz": 0.0}, "max_rate_hz"),
        ({"clip_backend": "onnx"}, "clip_backend"),
    ],
)
def test_settings_reject_what_they_cannot_use_and_name_the_field(changes, field):
    with pytest.raises(SettingsError, match=field):
        Settings(**changes)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"pretrained": "/no/such/weights.bin"}, "--clip-pretrained: no such file"),
        ({"pretrained": " "}, "pretrained"),
        ({"model": ""}, "model"),
        ({"model_config": "/no/such/config.json", "pretrained": "random"}, "model_config"),
    ],
)
def test_open_clip_config_rejects_what_it_cannot_use(changes, message):
    with pytest.raises(SettingsError, match=message):
        OpenClipConfig(**changes)


def test_settings_with_a_model_config_need_local_weights(tmp_path):
    cfg = tmp_path / "arch.json"
    cfg.write_text("{}")
    with pytest.raises(SettingsError, match="local checkpoint"):
        OpenClipConfig(model="mine", model_config=str(cfg), pretrained="openai")
    assert OpenClipConfig(model="mine", model_config=str(cfg), pretrained="random").model == "mine"


def test_open_clip_flags_keep_their_clip_prefix():
    import argparse

    parser = argparse.ArgumentParser()
    Settings.add_arguments(parser)
    args = parser.parse_args(["--clip-model", "ViT-S-32", "--clip-pretrained", "random", "--threads", "2"])
    s = Settings.from_args(args, env={"REFLEXNAV_CLIP_CLIP_CACHE_DIR": "/tmp/c"}, env_prefix="REFLEXNAV_CLIP_")
    assert s.clip_backend_config == OpenClipConfig(model="ViT-S-32", pretrained="random", cache_dir="/tmp/c")
    assert s.threads == 2


# -- the scorer loop with a scripted stand-in -------------------------------------------------


class Scripted:
    """Not a model: returns the next scripted similarities, and records what the loop asked."""

    name = "scripted"

    def __init__(self, *rows: list[float], gate: threading.Event | None = None) -> None:
        self.rows = list(rows)
        self.prepared: list[str] = []
        self.batches: list[int] = []
        self.gate = gate
        self.entered = threading.Event()

    def prepare(self, text: str) -> None:
        self.prepared.append(text)

    def score(self, bands):
        self.batches.append(len(bands))
        self.entered.set()
        if self.gate is not None:
            assert self.gate.wait(10.0)
        out = []
        for _ in bands:
            row = self.rows.pop(0) if len(self.rows) > 1 else self.rows[0]
            if isinstance(row, Exception):
                raise row
            out.append(SectorResult(np.asarray(row, dtype=np.float64)))
        return out


def frame(seq: int, width: int = 64, height: int = 8) -> Frame:
    return Frame.from_image(np.full((height, width, 3), seq % 256, np.uint8), seq=seq, stamp_ns=time.time_ns())


def instruction(id_: int, text: str) -> Instruction:
    return Instruction(id=id_, text=text, stamp_ns=time.time_ns())


async def score_of(bus, scores, f: Frame, timeout: float = 5.0) -> Scores:
    bus.put(bus.keys.frames_equirect, f)
    return (await scores.next(timeout)).msg


async def test_all_equal_similarities_mean_no_preference():
    async with scorer_loop(Scripted([0.25] * N), SCORES_CLIP) as (bus, scores, _):
        bus.put(bus.keys.cmd_instruction, instruction(1, "go to the kitchen"), Traffic.CONTROL)
        s = await score_of(bus, scores, frame(1))
        assert s.normalized == (1.0,) * N and s.similarity == (0.25,) * N
        assert s.frame_seq == 1 and s.instruction_id == 1 and s.model == "scripted"
        assert np.allclose(s.sector_yaw_rad, sector_yaws(N))


async def test_spread_normalises_to_the_papers_range_and_one_sector_is_no_preference():
    async with scorer_loop(Scripted([0.2, 0.4, 0.3, 0.2, 0.2, 0.2, 0.2, 0.2]), SCORES_CLIP) as (bus, scores, _):
        bus.put(bus.keys.cmd_instruction, instruction(1, "go"), Traffic.CONTROL)
        s = await score_of(bus, scores, frame(1))
        assert np.allclose(s.normalized, [0.1, 1.0, 0.55, 0.1, 0.1, 0.1, 0.1, 0.1])
    async with scorer_loop(Scripted([0.31]), SCORES_CLIP, n_split=1) as (bus, scores, _):
        bus.put(bus.keys.cmd_instruction, instruction(1, "go"), Traffic.CONTROL)
        s = await score_of(bus, scores, frame(1))
        assert s.normalized == (1.0,) and s.sector_yaw_rad == (0.0,) and s.similarity == (0.31,)


async def test_nan_inf_wrong_count_and_a_raising_model_are_not_published_and_the_loop_goes_on():
    nan = [0.1] * (N - 1) + [float("nan")]
    inf = [float("inf")] + [0.1] * (N - 1)
    good = [0.1 * i for i in range(N)]
    model = Scripted(nan, inf, [0.1] * (N - 1), RuntimeError("CUDA out of memory"), good)
    async with scorer_loop(model, SCORES_CLIP) as (bus, scores, stats):
        bus.put(bus.keys.cmd_instruction, instruction(1, "go"), Traffic.CONTROL)
        for seq in (1, 2, 3, 4):
            bus.put(bus.keys.frames_equirect, frame(seq))
            await asyncio.wait_for(_until(lambda: len(model.batches) == seq), 5.0)
        s = await score_of(bus, scores, frame(5))  # the first thing published is the good frame's
        assert s.frame_seq == 5 and np.isclose(s.normalized[-1], 1.0) and np.isclose(s.normalized[0], 0.1)
        assert stats.rejected == 3 and stats.failed == 1 and stats.published == 1


async def test_empty_instruction_stops_that_robot_and_a_new_one_scores_again():
    model = Scripted([0.1 * i for i in range(N)])
    async with scorer_loop(model, SCORES_CLIP, namespace="*") as (bus, _, stats):
        r1 = bus.subscribe_queued("r1/scores/clip", Scores.decode, depth=16)
        r2 = bus.subscribe_queued("r2/scores/clip", Scores.decode, depth=16)
        bus.put("r1/cmd/instruction", instruction(1, "go to the door"), Traffic.CONTROL)
        bus.put("r2/cmd/instruction", instruction(1, "go to the sofa"), Traffic.CONTROL)
        bus.put("r1/cmd/instruction", instruction(2, "  "), Traffic.CONTROL)  # stop (blank is empty)
        # Both frames go into one round: r2's answer means the round, r1's frame included, is done.
        bus.put("r1/frames/equirect", frame(1))
        bus.put("r2/frames/equirect", frame(2))
        assert (await r2.next(5.0)).msg.frame_seq == 2
        assert r1.received == 0 and stats.scored == 1 and model.prepared == ["go to the sofa"]
        bus.put("r1/cmd/instruction", instruction(3, "go to the window"), Traffic.CONTROL)
        bus.put("r1/frames/equirect", frame(3))
        s = (await r1.next(5.0)).msg
        assert (s.frame_seq, s.instruction_id) == (3, 3) and r1.received == 1


async def test_a_new_instruction_drops_the_result_in_flight_and_is_used_from_the_next_frame():
    gate = threading.Event()
    model = Scripted([0.1 * i for i in range(N)], gate=gate)
    async with scorer_loop(model, SCORES_CLIP) as (bus, scores, stats):
        bus.put(bus.keys.cmd_instruction, instruction(1, "go to the door"), Traffic.CONTROL)
        bus.put(bus.keys.frames_equirect, frame(1))
        await asyncio.to_thread(model.entered.wait, 5.0)  # frame 1 is being scored for instruction 1 ...
        bus.put(bus.keys.cmd_instruction, instruction(2, "go to the window"), Traffic.CONTROL)
        gate.set()  # ... and finishes after instruction 2 arrived: dropped
        await asyncio.wait_for(_until(lambda: stats.stale_results == 1), 5.0)
        s = await score_of(bus, scores, frame(2))
        assert (s.frame_seq, s.instruction_id) == (2, 2) and stats.published == 1
        assert model.prepared == ["go to the door", "go to the window"]


async def test_one_process_serves_every_robot_under_its_own_namespace():
    model = Scripted([0.1 * i for i in range(N)])
    async with scorer_loop(model, SCORES_CLIP, namespace="*") as (bus, _, stats):
        got: dict[str, list[Scores]] = {"r1": [], "r2": [], "r3": []}
        subs = {ns: bus.subscribe_queued(Keys(ns).scores_clip, Scores.decode, depth=16) for ns in got}
        bus.put("r1/cmd/instruction", instruction(5, "go to the kitchen"), Traffic.CONTROL)
        bus.put("r2/cmd/instruction", instruction(7, "go to the kitchen"), Traffic.CONTROL)
        bus.put("r3/cmd/instruction", instruction(9, "find the sofa"), Traffic.CONTROL)
        for i, ns in enumerate(got):  # all three before the loop looks: one round
            bus.put(f"{ns}/frames/equirect", frame(10 + i))
        for ns, sub in subs.items():
            got[ns].append((await sub.next(5.0)).msg)
        assert [(got[ns][0].frame_seq, got[ns][0].instruction_id) for ns in got] == [(10, 5), (11, 7), (12, 9)]
        # r1 and r2 share a text: one batch of two bands; r3's instruction is newer, so it went first.
        assert model.batches == [1, 2] and model.prepared == ["find the sofa", "go to the kitchen"]
        assert stats.published == 3


async def _until(predicate) -> None:
    while not predicate():
        await asyncio.sleep(0.005)
