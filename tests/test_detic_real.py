"""The paper's Detic for real: detectron2 + Detic built from Detic's R18 config, random weights.

What ``make setup-detic`` installs (detectron2 built against the venv's
torch, Detic and CenterNet2 from their pinned commits) is run through the
``detic`` backend exactly as a user runs it: Detic's model is built from
``configs/Detic_LCOCOI21k_CLIP_R18_640b32_4x_ft4x_max-size.yaml`` with random
weights, saved as a checkpoint and loaded back through ``--detic-weights``
(:func:`services.detic.offline.save_random_detic`); the zero-shot classifier
comes from open_clip's ViT-B-32 text tower with random weights asked for
explicitly (``--detic-clip-pretrained random``). Random weights give boxes
with scores around 0.35, so the tests lower the threshold from Detic's 0.5 to
0.02 to have boxes to check the geometry of.

Skipped only where detectron2 or Detic cannot be found (``make setup-detic``
was not run); anything else that goes wrong fails.
"""

from __future__ import annotations

import importlib.util
import time

import numpy as np
import pytest


def _missing() -> str | None:
    for name in ("detectron2", "detectron2._C", "detic", "centernet", "clip"):
        if importlib.util.find_spec(name) is None:
            return (
                f"the Detic backend is not installed ({name} cannot be imported): run `make setup-detic` "
                "(REFLEXNAV_DETIC_SOURCES=DIR takes the sources from a folder of archives, as CI does)"
            )
    return None


MISSING = _missing()
pytestmark = [
    pytest.mark.detic,
    pytest.mark.models,
    pytest.mark.skipif(MISSING is not None, reason=MISSING or ""),
    # Deprecation notices of Detic's pinned dependencies, not of this code:
    pytest.mark.filterwarnings("ignore:pkg_resources is deprecated:UserWarning"),
    pytest.mark.filterwarnings("ignore:Importing from timm:FutureWarning"),
    pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:FutureWarning"),
    pytest.mark.filterwarnings("ignore:torch.meshgrid:UserWarning"),
]

W, H, N = 2000, 500, 8
THRESHOLD = 0.02  # random weights score boxes around 0.35: Detic's 0.5 would leave none to check
LVIS_SIZE = 1203


def textured_band(seed: int = 0) -> np.ndarray:
    """Smooth noise, so the detector sees structure rather than per-pixel noise."""
    coarse = np.random.default_rng(seed).integers(0, 255, (H // 10, W // 10, 3), dtype=np.uint8)
    return np.repeat(np.repeat(coarse, 10, axis=0), 10, axis=1)


@pytest.fixture(scope="module")
def detic_r18(tmp_path_factory):
    """(config file, weights file): Detic's R18 model with random weights, saved as a zoo checkpoint is."""
    from services.detic.offline import DETIC_R18, detic_checkout, save_random_detic

    weights = save_random_detic(tmp_path_factory.mktemp("detic-r18") / "detic-r18-random.pth", DETIC_R18, seed=0)
    return str(detic_checkout() / DETIC_R18), str(weights)


@pytest.fixture(scope="module")
def r18_detector(detic_r18):
    """The registry's ``detic`` entry on that checkpoint, LVIS v1, a random (seeded) text tower."""
    import torch

    from services.detic.backend import DetectorContext
    from services.detic.detectors import DETECTORS
    from services.detic.detectors.configuration_detic import DeticConfig
    from services.detic.vocabulary import lvis_v1

    config_file, weights = detic_r18
    config = DeticConfig(config=config_file, weights=weights, score_threshold=THRESHOLD, clip_pretrained="random")
    torch.manual_seed(0)  # the random text tower
    return DETECTORS.build("detic", config, DetectorContext(vocabulary=lvis_v1(), device="cpu"))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_detic_r18_detects_lvis_classes_in_band_coordinates(r18_detector):
    import torch

    from services.detic.vocabulary import lvis_v1

    detector = r18_detector
    names = lvis_v1().names
    assert len(names) == LVIS_SIZE and detector.name == "detic:detic-r18-random.pth"

    # The classifier was reset to the vocabulary: one unit column per LVIS name, in every cascade stage
    # (Detic appends a zero background column).
    assert detector.model.roi_heads.num_classes == LVIS_SIZE
    assert detector.classifier.shape == (512, LVIS_SIZE)
    assert np.linalg.norm(detector.classifier, axis=0) == pytest.approx(np.ones(LVIS_SIZE), abs=1e-5)
    for stage in detector.model.roi_heads.box_predictor:
        zs = stage.cls_score.zs_weight.detach().cpu()
        assert zs.shape == (512, LVIS_SIZE + 1)
        assert torch.allclose(zs[:, :LVIS_SIZE], torch.from_numpy(detector.classifier), atol=1e-6)
        assert torch.count_nonzero(zs[:, LVIS_SIZE]) == 0
    assert not detector.cfg.MODEL.MASK_ON  # boxes only: the mask head is not run

    band = textured_band()
    (dets,) = detector.detect([band])
    assert 0 < len(dets) <= 100  # --detic-max-detections
    assert set(dets.labels) <= set(names)
    assert np.all(dets.scores > THRESHOLD) and np.all(dets.scores <= 1.0)
    assert np.all(np.diff(dets.scores) <= 0)  # best first
    boxes = dets.boxes_xyxy
    assert np.all(boxes[:, 0] >= 0) and np.all(boxes[:, 2] <= W) and np.all(boxes[:, 0] < boxes[:, 2])
    assert np.all(boxes[:, 1] >= 0) and np.all(boxes[:, 3] <= H) and np.all(boxes[:, 1] < boxes[:, 3])

    # Band coordinates: the model saw the band resized as Detic's demo resizes it (shape kept, longest side
    # at most INPUT.MAX_SIZE_TEST); its raw boxes, scaled back by W/w and H/h, are the detections.
    inputs = detector.model_inputs(band)
    h, w = inputs["image"].shape[1:]
    assert w <= detector.cfg.INPUT.MAX_SIZE_TEST and w / h == pytest.approx(W / H, rel=0.01)
    with torch.no_grad():
        raw = detector.model.inference([inputs], do_postprocess=False)[0].to("cpu")
    assert tuple(raw.image_size) == (h, w)
    scale = np.array([W / w, H / h, W / w, H / h])
    scaled = raw.pred_boxes.tensor.numpy().astype(np.float64) * scale
    scaled = np.clip(scaled, 0, [W, H, W, H])
    for box, score in zip(boxes, dets.scores):
        nearest = np.abs(scaled - box).max(axis=1)
        i = int(np.argmin(nearest))
        assert nearest[i] < 0.05 and float(raw.scores[i]) == pytest.approx(score, abs=1e-6)
    assert boxes[:, 2].max() > w  # somewhere past the resized width: these are band pixels

    # Several bands in one call: each its own detections, the same as alone.
    other = textured_band(1)
    both = detector.detect([band, other])
    assert len(both) == 2 and both[0].labels == dets.labels
    assert np.allclose(both[0].boxes_xyxy, boxes, atol=1e-2)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_weights_that_do_not_fit_the_config_are_refused_not_left_random(detic_r18, tmp_path):
    import torch

    from services.detic.backend import ModelUnavailable
    from services.detic.detectors.detic import DeticDetector
    from services.detic.vocabulary import parse_vocabulary

    config_file, weights = detic_r18
    state = torch.load(weights, map_location="cpu")["model"]
    partial = {k: v for k, v in state.items() if not k.startswith("backbone.")}
    torch.save({"model": partial}, tmp_path / "no-backbone.pth")
    with pytest.raises(ModelUnavailable, match="does not fit --detic-config: .* parameters missing"):
        DeticDetector(config_file, str(tmp_path / "no-backbone.pth"), parse_vocabulary("cup\n", "v"), clip_pretrained="random")
    (tmp_path / "garbage.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelUnavailable, match="cannot read Detic weights"):
        DeticDetector(config_file, str(tmp_path / "garbage.pth"), parse_vocabulary("cup\n", "v"), clip_pretrained="random")


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_open_clip_classifier_equals_detics_text_encoder_column_for_column(tmp_path):
    """Same random weights in both encoders → the same classifier, to 1e-5.

    Detic's ``CLIPTEXT`` is openai's CLIP text tower (QuickGELU, 77 tokens,
    the end-of-text token's output projected to 512-d); open_clip's
    ViT-B-32-quickgelu is the same network under the same parameter names,
    so Detic's state dict loads into it as is. The open_clip side runs
    through the backend's own loader from a checkpoint file, as
    ``--detic-clip-pretrained FILE`` does, and with its prompts cut to
    their longest (which must change nothing).
    """
    import open_clip
    import torch

    from services.detic.detectors.detic import (
        CLIP_ARCHITECTURE,
        clip_text_encoder,
        encode_tokens_trimmed,
        import_detic,
        zero_shot_classifier,
    )
    from services.detic.vocabulary import lvis_v1

    mods = import_detic()
    torch.manual_seed(0)
    detic_encoder = mods["text_encoder"].build_text_encoder(pretrain=False).eval()
    clip = open_clip.create_model(CLIP_ARCHITECTURE, pretrained=None)
    result = clip.load_state_dict(detic_encoder.state_dict(), strict=False)
    assert result.unexpected_keys == []
    assert all(k.startswith("visual.") or k == "logit_scale" for k in result.missing_keys), result.missing_keys
    torch.save(clip.state_dict(), tmp_path / "clip-from-detic.pt")

    encode, name = clip_text_encoder(str(tmp_path / "clip-from-detic.pt"), device="cpu")
    assert name.endswith("clip-from-detic.pt")

    # LVIS names: the first ones, the longest, and ones with parentheses, digits and capitals.
    lvis = lvis_v1().names
    longest = sorted(lvis, key=len)[-8:]
    odd = [n for n in lvis if "(" in n or any(c.isdigit() for c in n) or n != n.lower()][:8]
    names = list(dict.fromkeys([*lvis[:24], *longest, *odd]))

    with torch.inference_mode():
        ours = zero_shot_classifier(names, encode, batch_size=16)
        theirs = zero_shot_classifier(names, lambda texts: detic_encoder(texts), batch_size=16)
    assert ours.shape == theirs.shape == (512, len(names))
    assert np.abs(ours - theirs).max() < 1e-5
    # ... and the columns are told apart (a degenerate random encoder would make the check empty).
    gaps = np.abs(theirs[:, :, None] - theirs[:, None, :]).max(axis=0)
    assert gaps[~np.eye(len(names), dtype=bool)].min() > 1e-3

    # Cutting the padding changes nothing against open_clip's own encode_text (77 tokens).
    tokenizer = open_clip.get_tokenizer(CLIP_ARCHITECTURE)
    clip.eval()
    tokens = tokenizer([f"a {n}" for n in names[:6]])
    with torch.inference_mode():
        assert torch.allclose(encode_tokens_trimmed(clip, tokens), clip.encode_text(tokens), atol=1e-5)


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.timeout(300)
async def test_detic_service_scores_a_band_over_zenoh_with_the_sentence_rule(detic_r18):
    """``python -m services.detic --detector detic`` on that model: the design's Scores for a published band."""
    from common.messages import Detections, Instruction, Scores
    from common.sectors import normalize, sector_yaws
    from services.detic.sbert import SentenceEncoder
    from services.detic.sentences import cosine_similarities, sector_sentences
    from services.detic.vocabulary import lvis_v1
    from tests.helpers import (
        LineReader,
        band_frame,
        free_port,
        hold_instruction,
        router_bus,
        stop_and_check,
        wait_for,
    )
    from tests.test_detic_service import detic_service

    config_file, weights = detic_r18
    port = free_port()
    async with router_bus(port) as bus:
        keys = bus.keys
        scores = bus.subscribe_queued(keys.scores_detic, Scores.decode, depth=64)
        detections = bus.subscribe_queued(keys.detections_detic, Detections.decode, depth=64)
        proc = detic_service(
            port,
            "--detector", "detic",
            "--detic-config", config_file,
            "--detic-weights", weights,
            "--detic-clip-pretrained", "random",
            "--detic-score-threshold", str(THRESHOLD),
            "--threads", "2",
        )  # fmt: skip
        out = LineReader(proc)
        try:
            await wait_for(lambda: out.has("models loaded") or not proc.alive(), 240.0, "the Detic service loaded")
            assert proc.alive(), out.text()[-3000:]
            instruction = Instruction(id=7, text="Please look at the microwave oven", stamp_ns=time.time_ns())
            await hold_instruction(bus, instruction, "detic")
            # One band at a time, each given time to be scored (seconds on a shared CPU), so that nothing is
            # in flight when the service is stopped: a band still being detected would outlast its shutdown.
            s = None
            for seq in range(1, 7):
                bus.put(keys.frames_equirect, band_frame(seq))
                try:
                    s = (await scores.next(timeout=30.0)).msg
                    break
                except TimeoutError:
                    continue  # the frame went out before the service's subscription was routed: again
            assert s is not None, "no score for 6 published bands"
            while s.frame_seq < seq:  # an earlier band's score came late: the last one is still being scored
                s = (await scores.next(timeout=60.0)).msg
            assert s.frame_seq == seq and s.instruction_id == 7
            assert s.model.startswith("detic:detic-r18-random.pth+")
            det = (await detections.next(timeout=30.0)).msg
            while det.frame_seq < s.frame_seq:
                det = (await detections.next(timeout=30.0)).msg
            assert det.frame_seq == s.frame_seq
        finally:
            await stop_and_check(proc, out)

    # The design's shape: N sectors at the sector yaws, a label sentence each, a in [0.1, 1].
    assert s.n == N and len(s.sentences) == N and len(s.similarity) == N
    assert np.allclose(s.sector_yaw_rad, sector_yaws(N))
    assert 0 < len(det.labels) <= 100 and set(det.labels) <= set(lvis_v1().names)
    for x0, y0, x1, y1 in det.boxes_xyxy:
        assert 0.0 <= x0 < x1 <= W and 0.0 <= y0 < y1 <= H
    # The same rules as OWL-ViT's path, recomputed here from the published boxes: the sentences,
    # s_i = cos(SBERT(sentence_i), SBERT(instruction)), and the normalisation over the sectors with boxes.
    boxes = np.array(det.boxes_xyxy, dtype=np.float64)
    assert list(s.sentences) == sector_sentences(det.labels, boxes, W, H, N, 0.25)
    evidence = np.array([bool(t) for t in s.sentences])
    assert evidence.any()
    encoder = SentenceEncoder(device="cpu", cache_size=0)
    query = encoder.encode([instruction.text])[0]
    used = [t for t in s.sentences if t]
    expected = cosine_similarities(encoder.encode(used), query)
    assert np.array(s.similarity)[evidence] == pytest.approx(expected, abs=1e-4)
    assert np.array(s.normalized) == pytest.approx(normalize(np.array(s.similarity), evidence), abs=1e-6)
    assert min(s.normalized) == pytest.approx(0.1, abs=1e-6) or np.allclose(s.normalized, 1.0)
