"""Detic scorer, pure parts: sentences per sector, empty sectors, tiling, NMS, vocabulary, settings, glue.

No model and no torch here: plain arrays in, plain arrays out.
"""

from __future__ import annotations

import fnmatch
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.sectors import normalize, sector_columns
from common.settings import SettingsError
from services.detic.backend import BandDetections, ModelUnavailable, select_detections
from services.detic.detectors import DETECTORS
from services.detic.detectors.detic import (
    INSTALL_HINT,
    DeticDetector,
    predictions_to_detections,
    resolve_checkout_path,
    zero_shot_classifier,
)
from services.detic.detectors.configuration_detic import DeticConfig
from services.detic.detectors.configuration_owlvit import OwlVitConfig
from services.detic.sentences import (
    clipped_widths,
    cosine_similarities,
    plain_label,
    sector_sentences,
    sector_spans,
)
from services.detic.service import DeticScorer, Settings, band_problem
from services.detic.tiling import circular_iou, crop_tiles, nms, tile_layout, tiles_to_band
from services.detic.vocabulary import VocabularyError, load_vocabulary, lvis_v1, parse_vocabulary

W, H, N = 2000, 500, 8
STEP = W // N  # 250 columns per nominal sector; with overlap 0.25 a sector is 375 wide


def box(x0: float, x1: float, y0: float = 100.0, y1: float = 300.0) -> list[float]:
    return [x0, y0, x1, y1]


# -- sectors and sentences ----------------------------------------------------------------


def test_sector_spans_are_the_shared_sector_columns():
    spans = sector_spans(W, N, 0.25)
    for (start, stop), cols in zip(spans, sector_columns(W, N, 0.25)):
        assert start == cols[0] and stop - start == len(cols)
    assert spans[0].tolist() == [1938, 2313]  # 62 columns before the seam, 313 after
    assert spans[3].tolist() == [688, 1063]


def test_clipped_widths_count_only_columns_inside_each_sector():
    spans = sector_spans(W, N, 0.0)  # no overlap: sector i is [250 i, 250 (i + 1))
    widths = clipped_widths(np.array([box(260, 300), box(200, 300), box(1950, 2050), box(0, 2000)]), spans, W)
    assert widths[0].tolist() == [0, 40, 0, 0, 0, 0, 0, 0]
    assert widths[1].tolist() == [50, 50, 0, 0, 0, 0, 0, 0]
    assert widths[2].tolist() == [50, 0, 0, 0, 0, 0, 0, 50]  # across the seam: both ends
    assert widths[3].tolist() == [250] * 8  # the whole circle, each column once


@settings(max_examples=200, deadline=None)
@given(
    x0=st.floats(0, W - 1e-3),
    w=st.floats(0, 3 * W),
    overlap=st.sampled_from([0.0, 0.25, 0.5]),
)
def test_clipped_widths_cover_a_box_exactly_once_without_overlap_and_never_exceed_it(x0, w, overlap):
    spans = sector_spans(W, N, overlap)
    widths = clipped_widths(np.array([box(x0, x0 + w)]), spans, W)[0]
    assert (widths >= 0).all() and (widths <= spans[:, 1] - spans[:, 0] + 1e-9).all()
    if overlap == 0.0:
        assert widths.sum() == pytest.approx(min(w, W), abs=1e-6)
    else:
        assert widths.sum() >= min(w, W) - 1e-6


def test_sentence_is_labels_by_area_inside_the_sector_largest_first():
    # The paper's example, all in sector 2 (columns 438 .. 812 with overlap 0.25).
    labels = ["apple", "monitor", "table", "monitor"]
    boxes = np.array([box(700, 720, 200, 220), box(500, 600), box(450, 800, 250, 500), box(610, 700, 100, 250)])
    sentences = sector_sentences(labels, boxes, W, H, N, 0.25)
    assert sentences[2] == "table, monitor, monitor, apple"
    assert sentences[0] == sentences[5] == ""


def test_sentence_order_uses_the_clipped_area_not_the_whole_box():
    # A huge sofa mostly in sector 3 barely reaches sector 2; the lamp is wholly in sector 2.
    labels = ["sofa", "lamp"]
    boxes = np.array([box(800, 1100, 0, 500), box(600, 700, 200, 300)])
    sentences = sector_sentences(labels, boxes, W, H, N, 0.25)
    assert sentences[2] == "lamp, sofa"  # sector 2 (438..812): sofa 13 x 500 px, lamp 100 x 100
    assert sentences[3] == "sofa, lamp"  # sector 3 (688..1062): sofa 263 x 500, lamp 12 x 100


def test_a_box_across_the_seam_belongs_to_the_sectors_on_both_sides():
    sentences = sector_sentences(["door"], np.array([box(1980, 2030)]), W, H, N, 0.0)
    assert sentences[0] == "door" and sentences[7] == "door"
    assert all(s == "" for s in sentences[1:7])


def test_equal_areas_keep_the_detection_order_and_boxes_outside_rows_count_nothing():
    labels = ["cup", "mug", "ghost"]
    boxes = np.array([box(300, 310), box(320, 330), box(300, 400, 600, 700)])  # the ghost is below the band
    assert sector_sentences(labels, boxes, W, H, N, 0.0)[1] == "cup, mug"


def test_sentence_stops_before_exceeding_the_message_limit():
    labels = ["chair"] * 10
    boxes = np.array([box(300, 400 - i) for i in range(10)])
    sentences = sector_sentences(labels, boxes, W, H, N, 0.0, max_chars=20)
    assert sentences[1] == "chair, chair, chair"  # 19 characters; one more would be 26


def test_sentence_building_rejects_mismatched_inputs():
    with pytest.raises(ValueError):
        sector_sentences(["a", "b"], np.array([box(0, 1)]), W, H, N, 0.25)


def test_plain_label_names_as_the_paper_writes_them():
    assert plain_label("monitor (computer equipment) computer monitor") == "monitor"
    assert plain_label("monitor_(computer_equipment) computer_monitor") == "monitor"
    assert plain_label("microwave_oven") == "microwave oven"
    assert plain_label("bow (weapon)") == "bow"
    assert plain_label("table") == "table"
    monitor = next(n for n in lvis_v1().names if n.startswith("monitor ("))
    labels = ["table", monitor, monitor, "apple"]
    boxes = np.array([box(260, 480), box(300, 400), box(300, 380), box(300, 320)])  # areas: largest first
    assert sector_sentences(labels, boxes, W, H, N, 0.0)[1] == "table, monitor, monitor, apple"


def test_cosine_similarities_are_cosines_and_zero_vectors_give_zero():
    e = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 0.0], [-2.0, 0.0]])
    assert cosine_similarities(e, np.array([3.0, 0.0])).tolist() == pytest.approx([1.0, 2**-0.5, 0.0, -1.0])


# -- tiling and NMS -----------------------------------------------------------------------


def test_tile_layout_wraps_evenly_spaced_squares_around_the_band():
    layout = tile_layout(W, H, 0.25)
    assert layout.side == H and layout.count == 6
    assert layout.starts == (0, 333, 667, 1000, 1333, 1667)
    covered = np.zeros(W, dtype=int)
    for k in range(layout.count):
        covered[layout.columns(k)] += 1
    assert covered.min() >= 1  # every column seen, including across the seam
    strides = np.diff(list(layout.starts) + [W])
    assert (H - strides >= 0.25 * H).all()  # neighbours share at least a quarter of a window


def test_tile_layout_counts():
    assert tile_layout(W, H, 0.0).starts == (0, 500, 1000, 1500)
    assert tile_layout(W, H, 0.25, count=2).count == 4  # raised to what covers the band
    assert tile_layout(W, H, 0.25, count=9).count == 9
    tall = tile_layout(300, 400, 0.25)
    assert tall.side == 300 and tall.starts == (0,)
    with pytest.raises(ValueError):
        tile_layout(W, H, 1.0)


def test_crop_tiles_joins_the_window_that_crosses_the_seam():
    band = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    layout = tile_layout(W, H, 0.25)
    tiles = crop_tiles(band, layout)
    assert all(t.shape == (H, H, 3) for t in tiles)
    assert np.array_equal(tiles[1], band[:, 333:833])
    assert np.array_equal(tiles[5], np.concatenate([band[:, 1667:], band[:, :167]], axis=1))
    with pytest.raises(ValueError):
        crop_tiles(band[:, :100], layout)


def test_tiles_to_band_clips_shifts_and_wraps_boxes():
    layout = tile_layout(W, H, 0.25)
    per_tile = [np.zeros((0, 4))] * 6
    per_tile[1] = np.array([[10.0, 20.0, 30.0, 40.0], [-50.0, -5.0, 520.0, 600.0]])
    per_tile[5] = np.array([[300.0, 0.0, 400.0, 10.0], [400.0, 0.0, 450.0, 10.0]])
    boxes, which = tiles_to_band(per_tile, layout)
    assert boxes.tolist() == [
        [343.0, 20.0, 363.0, 40.0],
        [333.0, 0.0, 833.0, 500.0],  # clipped to its window first
        [1967.0, 0.0, 2067.0, 10.0],  # across the seam: x1 > W
        [67.0, 0.0, 117.0, 10.0],  # wholly past the seam: wrapped to the start
    ]
    assert which.tolist() == [1, 1, 5, 5]


def test_circular_iou_matches_the_halves_across_the_seam():
    a = np.array([box(1990, 2010, 0, 10)])
    b = np.array([box(0, 10, 0, 10), box(1990, 2010, 0, 10), box(500, 510, 0, 10)])
    assert circular_iou(a, b, W)[0].tolist() == pytest.approx([0.5, 1.0, 0.0])


def test_nms_merges_copies_from_overlapping_windows_per_class():
    boxes = np.array([box(100, 200), box(102, 201), box(100, 200), box(1995, 2095), box(0, 95), box(800, 900)])
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    labels = np.array([0, 0, 1, 2, 2, 0])
    keep = nms(boxes, scores, labels, iou_threshold=0.5, width=W, max_keep=100)
    assert keep.tolist() == [0, 2, 3, 5]  # same-class copy dropped, other class kept, seam copy dropped
    assert nms(boxes, scores, labels, iou_threshold=0.5, width=W, max_keep=100, class_aware=False).tolist() == [0, 3, 5]
    assert nms(boxes, scores, labels, iou_threshold=1.0, width=W, max_keep=100).tolist() == [0, 1, 2, 3, 4, 5]
    assert nms(boxes, scores, labels, iou_threshold=1.0, width=W, max_keep=2).tolist() == [0, 1]


# -- vocabulary ---------------------------------------------------------------------------


def test_lvis_v1_ships_1203_names_in_category_id_order():
    vocab = lvis_v1()
    assert len(vocab) == 1203 and len(set(vocab.names)) == 1203
    assert vocab.names[0] == "aerosol can" and vocab.names[-1] == "zucchini"
    assert vocab.names[686] == "microwave oven"  # LVIS id 687
    assert vocab.names[792] == "person" and vocab.names[1049] == "table"
    assert not any("_" in n for n in vocab.names)
    assert "bow (weapon)" in vocab.names and "Band Aid" in vocab.names
    assert vocab.thresholds == (None,) * 1203
    assert load_vocabulary("").names == vocab.names


def test_the_lvis_file_is_package_data_of_the_wheel():
    """pyproject's package-data must ship lvis_v1_names.txt, or an installed service has no vocabulary."""
    root = Path(__file__).resolve().parents[1]
    config = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert any(fnmatch.fnmatch("services.detic", pattern) for pattern in config["packages"]["find"]["include"])
    data = config["package-data"]
    patterns = data.get("*", []) + data.get("services.detic", [])
    assert any(fnmatch.fnmatch("lvis_v1_names.txt", pattern) for pattern in patterns)
    assert (root / "services" / "detic" / "lvis_v1_names.txt").is_file()


def test_custom_vocabulary_file_with_comments_and_per_class_thresholds(tmp_path):
    path = tmp_path / "vocab.txt"
    path.write_text("# kitchen\nmicrowave oven\t0.3\n\n  kettle  \nfridge\n", encoding="utf-8")
    vocab = load_vocabulary(str(path))
    assert vocab.names == ("microwave oven", "kettle", "fridge")
    assert vocab.score_thresholds(0.1) == [0.3, 0.1, 0.1]


@pytest.mark.parametrize(
    "text, where",
    [
        ("a\nb\na\n", "v:3"),
        ("a\tnope\n", "v:1"),
        ("a\t1.5\n", "v:1"),
        ("# only comments\n", "v"),
        ("x" * 300 + "\n", "v:1"),
    ],
)
def test_bad_vocabulary_files_name_the_line(text, where):
    with pytest.raises(VocabularyError, match=where):
        parse_vocabulary(text, "v")


def test_missing_vocabulary_file_is_a_clear_error(tmp_path):
    with pytest.raises(VocabularyError, match="cannot read"):
        load_vocabulary(str(tmp_path / "nope.txt"))


# -- settings -----------------------------------------------------------------------------


def test_settings_defaults_are_the_papers():
    s = Settings()
    assert (s.n_split, s.overlap, s.max_rate_hz) == (8, 0.25, 5.0)
    assert s.detector == "owlvit" and s.detector_config == OwlVitConfig()
    assert s.detector_config.model == "google/owlvit-base-patch32" and s.detector_config.score_threshold == 0.1
    assert DeticConfig().score_threshold == 0.5  # Detic's demo threshold, the detic backend's default
    assert s.sbert_model == "all-MiniLM-L6-v2" and s.vocabulary == ""
    assert {"owlvit", "detic"} <= set(DETECTORS.names())


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"detector": "yolo"}, "detector"),
        ({"device": "gpu"}, "device"),
        ({"n_split": 1, "overlap": 0.75}, "overlap"),
        ({"vocabulary": "/no/such/names.txt"}, "vocabulary"),
        ({"sbert_model": "./no-such-sbert"}, "sbert_model"),
        ({"precision": "fp16", "device": "cpu"}, "precision"),
        ({"detector": "detic", "detector_config": OwlVitConfig()}, "detector_config"),
    ],
)
def test_settings_reject_what_they_cannot_use_and_name_the_field(changes, field):
    with pytest.raises(SettingsError, match=field):
        Settings(**changes)


@pytest.mark.parametrize(
    "config, changes, field",
    [
        (OwlVitConfig, {"prompt": "a photo"}, "prompt"),
        (OwlVitConfig, {"score_threshold": 1.5}, "score_threshold"),
        (OwlVitConfig, {"tile_overlap": 0.95}, "tile_overlap"),
        (OwlVitConfig, {"max_detections": 0}, "max_detections"),
        (OwlVitConfig, {"model": "/no/such/owlvit"}, "model"),
        (DeticConfig, {"weights": "/no/such/detic.pth"}, "weights"),
        (DeticConfig, {"config": "/no/such/detic.yaml"}, "config"),
    ],
)
def test_backend_configs_reject_what_they_cannot_use(config, changes, field):
    with pytest.raises(SettingsError, match=field):
        config(**changes)


def parse(argv, env):
    import argparse

    parser = argparse.ArgumentParser()
    Settings.add_arguments(parser)
    return Settings.from_args(parser.parse_args(argv), env=env, env_prefix="REFLEXNAV_DETIC_")


def test_settings_from_flags_and_environment_per_backend():
    s = parse(["--owlvit-tile-count", "8"], {"REFLEXNAV_DETIC_OWLVIT_SCORE_THRESHOLD": "0.3"})
    assert s.detector_config == OwlVitConfig(score_threshold=0.3, tile_count=8)
    s = parse(["--detector", "detic", "--detic-score-threshold", "0.4"], {})
    assert s.detector_config == DeticConfig(score_threshold=0.4)


def test_a_flag_of_another_backend_is_an_error_that_names_both():
    with pytest.raises(SettingsError, match="--detic-weights: applies to --detector detic, not to owlvit"):
        parse(["--detic-weights", "x.pth"], {})
    with pytest.raises(SettingsError, match="--owlvit-model: no such folder"):
        parse(["--owlvit-model", "/no/such/model"], {})


# -- detector glue ------------------------------------------------------------------------


def test_select_detections_uses_each_class_threshold():
    keep = select_detections(np.array([0, 1, 1, 2]), np.array([0.2, 0.2, 0.6, 0.9]), np.array([0.1, 0.5, 0.95]))
    assert keep.tolist() == [True, False, True, False]


def test_detic_backend_without_detectron2_fails_with_install_steps(monkeypatch):
    for name in ("detectron2", "detectron2.config", "centernet", "detic"):
        monkeypatch.setitem(sys.modules, name, None)  # `import detectron2` now fails, installed or not
    with pytest.raises(ModelUnavailable) as err:
        DeticDetector("cfg.yaml", "model.pth", parse_vocabulary("cup\n", "v"))
    assert "make setup-detic" in str(err.value) and "git+https://github.com/facebookresearch/detectron2.git" in str(err.value)
    assert "--detic-config" in str(err.value) and "--detector owlvit" in INSTALL_HINT


def test_detic_metadata_paths_are_found_in_the_checkout_from_any_working_directory(tmp_path):
    checkout, elsewhere = tmp_path / "Detic", tmp_path / "run"
    (checkout / "datasets" / "metadata").mkdir(parents=True)
    (checkout / "datasets" / "metadata" / "lvis_v1_train_cat_info.json").write_text("[]")
    elsewhere.mkdir()
    rel = "datasets/metadata/lvis_v1_train_cat_info.json"
    assert resolve_checkout_path(rel, checkout, cwd=elsewhere) == str(checkout / rel)
    assert resolve_checkout_path(rel, checkout, cwd=checkout) == rel  # as Detic's demo runs: unchanged
    missing = "datasets/metadata/missing.json"
    assert resolve_checkout_path(missing, checkout, cwd=elsewhere) == missing
    assert resolve_checkout_path("/abs/file.json", checkout, cwd=elsewhere) == "/abs/file.json"
    assert resolve_checkout_path(rel, None, cwd=elsewhere) == rel


def test_zero_shot_classifier_is_unit_columns_of_prompted_names_in_order():
    seen: list[list[str]] = []

    def encode(texts: list[str]) -> np.ndarray:  # a stand-in text encoder: length and vowels
        seen.append(list(texts))
        return np.array([[len(t), sum(c in "aeiou" for c in t), 1.0] for t in texts])

    names = ["cup", "microwave oven", "sofa"]
    clf = zero_shot_classifier(names, encode, batch_size=2)
    assert seen == [["a cup", "a microwave oven"], ["a sofa"]]
    assert clf.shape == (3, 3) and clf.dtype == np.float32
    assert np.linalg.norm(clf, axis=0) == pytest.approx(np.ones(3))
    assert clf[:, 1] == pytest.approx(np.array([16, 7, 1]) / np.linalg.norm([16, 7, 1]))
    with pytest.raises(ValueError, match="zero"):
        zero_shot_classifier(["x"], lambda t: np.zeros((len(t), 3)))


def test_predictions_to_detections_filters_sorts_and_caps():
    boxes = np.array([box(0, 10), box(10, 20), box(20, 30), box(30, 40), box(40, 50)])
    scores = np.array([0.6, 0.9, 0.3, 0.8, 0.99])
    classes = np.array([0, 1, 0, 1, 7])  # class 7 is not in the vocabulary
    dets = predictions_to_detections(boxes, scores, classes, ["cup", "mug"], np.array([0.5, 0.5]), max_detections=2)
    assert dets.labels == ("mug", "mug") and dets.scores.tolist() == [0.9, 0.8]
    assert dets.boxes_xyxy.tolist() == [box(10, 20), box(30, 40)]


def test_band_detections_validate_and_convert_for_the_message():
    dets = BandDetections(("cup",), np.array([[1, 2, 3, 4]]), np.array([1.0000001]))
    assert dets.as_message_fields() == (("cup",), ((1.0, 2.0, 3.0, 4.0),), (1.0,))
    with pytest.raises(ValueError):
        BandDetections(("a", "b"), np.zeros((1, 4)), np.zeros(1))


def test_band_problem_declines_what_cannot_be_detected_in():
    assert band_problem(np.zeros((500, 2000, 3), np.uint8), 8) is None
    assert band_problem(np.zeros((80, 320, 3), np.uint8), 8) is None
    assert "smaller" in band_problem(np.zeros((4, 8, 3), np.uint8), 8)
    assert "uint8" in band_problem(np.zeros((500, 2000, 3), np.float32), 8)


class _RaisingDetector:
    """Not a model: a detector that fails, to check the scorer's glue survives it."""

    name = "raising"
    vocabulary = parse_vocabulary("cup\n", "v")
    calls = 0

    def detect(self, bands):
        self.calls += 1
        raise RuntimeError("CUDA out of memory")


class _FixedEncoder:
    """Not a model: unit vectors, so the glue can run without Sentence-BERT."""

    name = "fixed"
    max_tokens = 8

    def is_truncated(self, text):
        return len(text.split()) > self.max_tokens

    def encode(self, texts):
        return np.ones((len(texts), 4), dtype=np.float32) / 2.0


def test_scorer_declines_bad_bands_as_skips_and_lets_a_failing_detector_raise():
    detector = _RaisingDetector()
    scorer = DeticScorer(detector, _FixedEncoder(), n_split=8, overlap=0.25)
    with pytest.raises(RuntimeError, match="prepare"):
        scorer.score([np.zeros((500, 2000, 3), np.uint8)])
    scorer.prepare("go to the kitchen")
    small = scorer.score([np.zeros((4, 8, 3), np.uint8)])
    assert detector.calls == 0 and "smaller" in small[0].skipped  # a skip, not a NaN sentinel
    with pytest.raises(RuntimeError, match="CUDA out of memory"):  # the scorer loop logs it and goes on
        scorer.score([np.zeros((500, 2000, 3), np.uint8)])
    assert detector.calls == 1


class _OneBoxDetector:
    """Not a model: one fixed box, to check the evidence mask the scorer hands the loop."""

    name = "one-box"
    vocabulary = parse_vocabulary("microwave oven\n", "v")

    def detect(self, bands):
        return [BandDetections(("microwave oven",), np.array([box(800, 900)]), np.array([0.9])) for _ in bands]


def test_scorer_marks_only_sectors_with_detections_as_evidence():
    scorer = DeticScorer(_OneBoxDetector(), _FixedEncoder(), n_split=8, overlap=0.0)
    scorer.prepare("check the microwave oven")
    (result,) = scorer.score([np.zeros((500, 2000, 3), np.uint8)])
    assert result.evidence.tolist() == [False, False, False, True, False, False, False, False]
    assert normalize(result.similarity, result.evidence).tolist() == [0.1, 0.1, 0.1, 1.0, 0.1, 0.1, 0.1, 0.1]
