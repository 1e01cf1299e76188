"""From detections on the whole band to one label sentence and one s_i per sector.

The paper's Detic rule, exactly (docs/design.md, "The method"): detection
runs once on the whole band; each box is assigned to every sector it
overlaps, clipped to that sector; the labels of a sector are sorted by the
box's area inside the sector, largest first, and joined with ``", "``
("table, monitor, monitor, apple"), each label as its plain name
(:func:`plain_label`: ``monitor (computer equipment) computer monitor`` →
``monitor``). A sector with no detection has no sentence and no evidence:
the scorer loop normalises the other sectors among themselves and puts it at
the floor (``common.sectors.normalize`` with an evidence mask).

Pure numpy, no model. Boxes are ``(x0, y0, x1, y1)`` in band pixels. A box
that crosses the band's seam (the column where u wraps from W−1 to 0, right
behind the robot) has ``x0`` in [0, W) and ``x1 > W``: columns are taken
modulo W.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from common.messages import MAX_SENTENCE_CHARS
from common.sectors import sector_columns

SEPARATOR = ", "


def plain_label(name: str) -> str:
    """A class name as a sentence word: no sense in parentheses, underscores as spaces.

    LVIS names tell homonyms apart with a sense (``bow_(weapon)``) and, once,
    glue a synonym after it (``monitor_(computer_equipment) computer_monitor``);
    the paper's sentences read "table, monitor, monitor, apple", so what
    follows the first ``(`` is dropped. A name that is only a parenthesis is
    kept as it is.
    """
    text = name.replace("_", " ")
    head = text.split("(", 1)[0]
    plain = " ".join(head.split())
    return plain or " ".join(text.split())


def sector_spans(width: int, n_split: int, overlap: float) -> np.ndarray:
    """Each sector's columns as ``(start, stop)`` on the circle, shape (N, 2).

    Taken from :func:`common.sectors.sector_columns`, so Detic and CLIP agree
    on every column: ``start`` is in [0, width) and ``stop - start`` is the
    sector's width (``stop`` may exceed ``width``: the sector wraps).
    """
    spans = []
    for cols in sector_columns(width, n_split, overlap):
        start = int(cols[0]) if len(cols) else 0
        spans.append((start, start + len(cols)))
    return np.asarray(spans, dtype=np.float64).reshape(n_split, 2)


def clipped_widths(boxes_xyxy: np.ndarray, spans: np.ndarray, width: int) -> np.ndarray:
    """Columns of each box inside each sector, on the circle: shape (M, N).

    A box is first wrapped so that ``x0`` is in [0, width) and clipped to at
    most ``width`` columns; its overlap with a sector is then summed over the
    three translates −W, 0, +W, which counts every column once because a
    sector spans at most W columns.
    """
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    x0 = np.mod(boxes[:, 0], width)
    w = np.clip(boxes[:, 2] - boxes[:, 0], 0.0, float(width))
    start, stop = spans[:, 0][None, :], spans[:, 1][None, :]
    total = np.zeros((len(boxes), len(spans)))
    for shift in (-width, 0, width):
        lo = x0[:, None] + shift
        hi = lo + w[:, None]
        total += np.clip(np.minimum(hi, stop) - np.maximum(lo, start), 0.0, None)
    return total


def clipped_areas(boxes_xyxy: np.ndarray, width: int, height: int, n_split: int, overlap: float) -> np.ndarray:
    """Area (px²) of each box inside each sector, shape (M, N); rows are clipped to the band."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    rows = np.clip(np.minimum(boxes[:, 3], height) - np.maximum(boxes[:, 1], 0.0), 0.0, None)
    return clipped_widths(boxes, sector_spans(width, n_split, overlap), width) * rows[:, None]


def sector_sentences(
    labels: Sequence[str],
    boxes_xyxy: np.ndarray,
    width: int,
    height: int,
    n_split: int,
    overlap: float,
    max_chars: int = MAX_SENTENCE_CHARS,
) -> list[str]:
    """The label sentence of every sector (``""`` for a sector with no detection).

    Labels enter as their plain names (:func:`plain_label`), ordered by the
    box's area inside the sector, largest first; equal areas keep the
    detections' order (detectors list them by score, best first). A sentence stops before the label that would make it longer
    than ``max_chars`` (the smallest boxes are the ones left out), so it
    always fits in a Scores message.
    """
    if len(labels) != len(np.asarray(boxes_xyxy).reshape(-1, 4)):
        raise ValueError(f"{len(labels)} labels for {len(np.asarray(boxes_xyxy).reshape(-1, 4))} boxes")
    areas = clipped_areas(boxes_xyxy, width, height, n_split, overlap)
    plain = [plain_label(label) for label in labels]
    sentences = []
    for i in range(n_split):
        inside = np.flatnonzero(areas[:, i] > 0.0)
        order = inside[np.argsort(-areas[inside, i], kind="stable")]
        sentence = ""
        for j in order:
            word = plain[j]
            candidate = word if not sentence else sentence + SEPARATOR + word
            if len(candidate) > max_chars:
                break
            sentence = candidate
        sentences.append(sentence)
    return sentences


def cosine_similarities(sentence_embeddings: np.ndarray, query_embedding: np.ndarray) -> np.ndarray:
    """cos(e_k, q) for each row e_k; zero vectors give 0, never NaN."""
    e = np.asarray(sentence_embeddings, dtype=np.float64).reshape(-1, np.asarray(query_embedding).shape[-1])
    q = np.asarray(query_embedding, dtype=np.float64).reshape(-1)
    norms = np.linalg.norm(e, axis=1) * np.linalg.norm(q)
    dots = e @ q
    return np.divide(dots, norms, out=np.zeros_like(dots), where=norms > 0)
