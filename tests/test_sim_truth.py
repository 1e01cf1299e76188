"""The simulator's ground truth on the wire, and the two perception stand-ins that read it."""

from __future__ import annotations

import asyncio
import logging
import math
import time

import numpy as np
import pytest

from common.bus import MemoryBus, MemoryNetwork, Received
from common.keys import SIM_TRUTH, Keys
from common.messages import Frame, Instruction, MessageError, Scores, SimTruth
from common.scorer import SCORING_FRAMES, frame_of
from services.clip.configuration_oracle import OracleClipConfig
from services.clip.oracle import OracleClip, describe_sectors
from services.detic.detectors.configuration_oracle import OracleDetectorConfig
from services.detic.detectors.oracle import OracleDetector
from services.detic.vocabulary import lvis_v1
from services.sim.render import render_band
from services.sim.scene import load_scene
from services.sim.truth import BusTruth, LocalTruth, from_message, to_message
from tests.helpers import wait_for


@pytest.fixture(scope="module")
def basic():
    return load_scene("basic")


@pytest.fixture(scope="module")
def encoder():
    from services.detic.sbert import SentenceEncoder

    return SentenceEncoder()


def test_truth_survives_the_wire(basic):
    _, truth = render_band(basic, (0.3, -0.2, 2.5))  # facing back: the seam runs through the view
    msg = to_message(truth, frame_seq=7, frame_stamp_ns=123, time_s=1.5, speeds=(0.2, -0.1), path_m=0.4, collision=None)
    back = from_message(SimTruth.decode(msg.encode()))
    assert back.regions == truth.regions and back.pose == truth.pose and back.robot_region == truth.robot_region
    assert [(o.index, o.label, o.spans, o.pixels) for o in back.objects] == [
        (o.index, o.label, o.spans, o.pixels) for o in truth.objects
    ]
    assert msg.frame_seq == 7 and msg.linear_mps == 0.2 and not msg.collided
    assert any(b > truth.width for _, _, b in msg.object_spans + msg.region_runs) or any(
        box[2] > truth.width for box in msg.boxes_xyxy
    ), "this pose was chosen so something crosses the seam"


def test_truth_message_refuses_inconsistent_fields(basic):
    _, truth = render_band(basic, (0.0, 0.0, 0.0))
    good = to_message(truth, frame_seq=1, frame_stamp_ns=1, time_s=0.0).to_dict()
    for field, value, why in [
        ("labels", good["labels"][:-1], "values for"),
        ("object_spans", ((99, 0, 5),), "index 99"),
        ("region_runs", ((0, 1990, 4100),), "outside a band"),
        ("object_spans", ((0, 5, 5),), "not a run"),
    ]:
        bad = dict(good, **{field: value})
        bad.pop("v")
        with pytest.raises(MessageError, match=why):
            SimTruth(**bad)


def test_clip_stand_in_describes_what_each_sector_shows(basic):
    _, truth = render_band(basic, (0.0, 0.0, 0.0))
    words = describe_sectors(truth, 8, 0.25)
    # sectors 3 and 4 look ahead (±22.5°) into the kitchen; 7 and 0 look behind at the desk
    assert words[3].startswith("kitchen") and "microwave oven" in words[3] + words[4]
    assert "desk" in words[7] + words[0] and "kitchen" not in words[7] + words[0]
    empty = describe_sectors(truth, 8, 0.25, max_objects=0, min_region_share=1.01)
    assert set(empty) == {"wall"}


def test_clip_stand_in_scores_the_named_direction_highest(basic, encoder):
    truth_source = LocalTruth()
    model = OracleClip(OracleClipConfig(), encoder, truth_source, n_split=8, overlap=0.25)
    band, truth = render_band(basic, (0.0, 0.0, 0.0))
    model.prepare("Go to the desk")
    assert model.score([band])[0].skipped, "no truth attached: declined, never guessed"
    truth_source.attach(band, truth)
    s = model.score([band])[0].similarity
    assert int(np.argmax(s)) in (0, 7) and model.name == "oracle:sim"


def test_detector_stand_in_boxes_and_seeded_noise(basic):
    band, truth = render_band(basic, (0.0, 0.0, 0.0))
    src = LocalTruth()
    src.attach(band, truth)
    clean = OracleDetector(OracleDetectorConfig(), lvis_v1(), src).detect([band])[0]
    assert list(clean.labels) == [o.label for o in truth.objects]  # every object here shows 100 pixels or more
    assert np.allclose(clean.boxes_xyxy[0], truth.objects[0].box(truth.width))
    # min_pixels at the second-smallest object's count: it is detected (not fewer), the smallest is not
    smallest, bound = sorted(o.pixels for o in truth.objects)[:2]
    assert smallest < bound
    picky = OracleDetector(OracleDetectorConfig(min_pixels=bound), lvis_v1(), src).detect([band])[0]
    assert list(picky.labels) == [o.label for o in truth.objects if o.pixels != smallest]
    noisy_cfg = OracleDetectorConfig(miss_rate=0.3, wrong_label_rate=0.3, flicker_rate=0.3, seed=5)
    a = OracleDetector(noisy_cfg, lvis_v1(), src)
    b = OracleDetector(noisy_cfg, lvis_v1(), src)
    runs_a = [a.detect([band])[0].labels for _ in range(20)]
    runs_b = [b.detect([band])[0].labels for _ in range(20)]
    assert runs_a == runs_b, "same seed, same noise"
    assert any(r != clean.labels for r in runs_a) and any(len(r) < len(clean.labels) for r in runs_a)
    with pytest.raises(RuntimeError, match="no ground truth"):
        a.detect([band.copy()])


def test_detector_stand_in_flicker_flips_every_object_and_reseed_restores_them(basic):
    """flicker_rate 1: every object's detected/missed state flips every frame, so frames alternate none / all."""
    band, truth = render_band(basic, (0.0, 0.0, 0.0))
    src = LocalTruth()
    src.attach(band, truth)
    every = [o.label for o in truth.objects]
    detector = OracleDetector(OracleDetectorConfig(flicker_rate=1.0), lvis_v1(), src)
    assert [list(detector.detect([band])[0].labels) for _ in range(4)] == [[], every, [], every]
    detector.detect([band])  # off again ...
    detector.reseed(0)  # ... until a new trial: every object detected again, then the flips start over
    assert list(detector.detect([band])[0].labels) == []


def test_clip_stand_in_names_only_objects_with_min_pixels_in_the_sector(basic, encoder):
    band, truth = render_band(basic, (0.0, 0.0, 0.0))
    src = LocalTruth()
    src.attach(band, truth)
    default = OracleClip(OracleClipConfig(), encoder, src, n_split=8, overlap=0.25).descriptions(truth)
    assert default == describe_sectors(truth, 8, 0.25, min_pixels=150) and "microwave oven" in " ".join(default)
    blind = OracleClip(OracleClipConfig(min_pixels=10**7), encoder, src, n_split=8, overlap=0.25).descriptions(truth)
    assert set(blind) == {"wall", "kitchen"}  # regions still named, no object large enough
    # just above all the microwave shows (less inside any one sector): it is no longer named anywhere
    oven = next(o for o in truth.objects if o.label == "microwave oven")
    above = OracleClipConfig(min_pixels=int(oven.pixels) + 1)
    mid = OracleClip(above, encoder, src, n_split=8, overlap=0.25).descriptions(truth)
    assert "microwave oven" not in " ".join(mid) and "refrigerator" in " ".join(mid)


def test_clip_stand_in_noise_is_seeded_and_reseed_restarts_it(basic, encoder):
    band, truth = render_band(basic, (0.0, 0.0, 0.0))
    src = LocalTruth()
    src.attach(band, truth)

    def model(seed: int) -> OracleClip:
        m = OracleClip(OracleClipConfig(noise_std=0.05, seed=seed), encoder, src, n_split=8, overlap=0.25)
        m.prepare("Go to the kitchen")
        return m

    def three(m: OracleClip) -> list[list[float]]:
        return [m.score([band])[0].similarity.tolist() for _ in range(3)]

    clean = OracleClip(OracleClipConfig(), encoder, src, n_split=8, overlap=0.25)
    clean.prepare("Go to the kitchen")
    a = model(5)
    first = three(a)
    assert first == three(model(5)) and first != three(model(6))  # the config's seed
    assert len({tuple(s) for s in first}) == 3 and first[0] != clean.score([band])[0].similarity.tolist()
    a.reseed(5)  # a new trial with the same seed: the same noise again
    assert three(a) == first
    a.reseed(6)
    assert three(a) == three(model(6))


def test_frame_of_finds_the_band_of_the_model_call_in_progress():
    image = np.zeros((4, 8, 3), np.uint8)
    got = Received("frames/equirect", Frame.from_image(image, seq=3, stamp_ns=9), 0)
    assert frame_of(image) is None
    token = SCORING_FRAMES.set(((image, got),))
    try:
        assert frame_of(image) is got and frame_of(image.copy()) is None
    finally:
        SCORING_FRAMES.reset(token)


async def test_scorer_loop_finds_each_frames_truth_on_the_bus(basic, encoder):
    """The CLIP service's own loop with the stand-in: truth published beside frames is matched by seq."""
    from common.scorer import run_scorer

    net = MemoryNetwork()
    async with MemoryBus(net, keys=Keys()) as service_bus, MemoryBus(net, keys=Keys()) as sim_bus:
        model = OracleClip(OracleClipConfig(), encoder, BusTruth(service_bus), n_split=8, overlap=0.25)
        scores = sim_bus.subscribe_queued(sim_bus.keys.scores_clip, Scores.decode, depth=16)
        task = asyncio.create_task(
            run_scorer(
                service_bus, model, scores_key="scores/clip", n_split=8, max_rate_hz=100.0, log=logging.getLogger("t")
            )
        )
        try:
            await asyncio.sleep(0)
            ins = Instruction(id=1, text="Go to the desk", stamp_ns=time.time_ns())
            sim_bus.put(sim_bus.keys.cmd_instruction, ins)
            for seq, yaw in enumerate((0.0, math.pi)):  # facing the kitchen, then the desk
                band, truth = render_band(basic, (0.0, 0.0, yaw))
                stamp = time.time_ns()
                sim_bus.put(
                    sim_bus.keys.key(SIM_TRUTH), to_message(truth, frame_seq=seq, frame_stamp_ns=stamp, time_s=0.0)
                )
                sim_bus.put(sim_bus.keys.frames_equirect, Frame.from_image(band, seq=seq, stamp_ns=stamp))
                got = await asyncio.wait_for(scores.next(), 10.0)
                assert got.msg.frame_seq == seq and got.msg.model == "oracle:sim"
                best = int(np.argmax(got.msg.normalized))
                assert best in ((0, 7) if yaw == 0.0 else (3, 4)), (yaw, got.msg.normalized)
            # a frame whose truth never comes is declined, not scored
            band, _ = render_band(basic, (0.0, 0.0, 0.0))
            sim_bus.put(sim_bus.keys.frames_equirect, Frame.from_image(band, seq=99, stamp_ns=time.time_ns()))
            with pytest.raises(TimeoutError):
                await asyncio.wait_for(scores.next(), 1.5)
            await wait_for(lambda: model.truth.book.missed >= 1, 5.0, "the lookup missed")
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
