"""Square tiles over a 360° band, and merging their boxes back (pure numpy).

OWL-ViT takes square images (768² for base-patch32). Squashing a 4:1 band
into one square would shrink objects four times horizontally, so the band is
cut into square windows of side H (the band height) that overlap and wrap
around the seam: the band is a circle, a window that runs past column W−1
continues at column 0. The windows are spaced evenly (stride W/n, rounded),
with n the smallest count that gives neighbours at least ``min_overlap`` of
a window in common.

Boxes come back per window in window pixels; :func:`tiles_to_band` moves
them to band columns (a box that crosses the seam keeps ``x0`` in [0, W) and
has ``x1 > W``), and :func:`nms` merges the copies that overlapping windows
found of the same object, with an IoU measured on the circle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from common.sectors import take_columns


@dataclass(frozen=True)
class TileLayout:
    """Where the square windows of one band size sit."""

    width: int
    height: int
    #: Side of every (square) window, px: the band height, or the width if the band is taller than wide.
    side: int
    #: First band column of each window; window k covers columns starts[k] .. starts[k] + side − 1 (mod width).
    starts: tuple[int, ...]

    @property
    def count(self) -> int:
        return len(self.starts)

    def columns(self, k: int) -> np.ndarray:
        """Band columns of window ``k``, in order, wrapped modulo the width."""
        return (self.starts[k] + np.arange(self.side)) % self.width


def tile_layout(width: int, height: int, min_overlap: float = 0.25, count: int = 0) -> TileLayout:
    """Evenly spaced square windows covering the whole circle of a ``width`` × ``height`` band.

    ``min_overlap`` is the least fraction of a window shared with each
    neighbour (in [0, 1)); ``count`` > 0 forces the number of windows (it is
    raised to the minimum that still covers the band). A band at least as
    tall as it is wide gets one window: the whole band, without wrap.
    """
    if width < 1 or height < 1:
        raise ValueError(f"band size must be positive, got {width}x{height}")
    if not 0.0 <= min_overlap < 1.0:
        raise ValueError(f"min_overlap must be in [0, 1), got {min_overlap}")
    if count < 0:
        raise ValueError(f"count must be >= 0 (0 = automatic), got {count}")
    side = min(width, height)
    if side == width:
        return TileLayout(width, height, side, (0,))
    needed = math.ceil(width / side)  # fewer windows leave columns uncovered
    n = count if count > 0 else math.ceil(width / (side * (1.0 - min_overlap)) - 1e-9)
    n = max(n, needed)
    starts = tuple(int(math.floor(k * width / n + 0.5)) % width for k in range(n))
    return TileLayout(width, height, side, starts)


def crop_tiles(band: np.ndarray, layout: TileLayout) -> list[np.ndarray]:
    """The windows of an H×W×C band, each side × side × C (wrapping ones joined across the seam)."""
    if band.shape[:2] != (layout.height, layout.width):
        raise ValueError(f"band is {band.shape[1]}x{band.shape[0]}, layout is for {layout.width}x{layout.height}")
    return [take_columns(band, layout.columns(k)) for k in range(layout.count)]


def tiles_to_band(tile_boxes: Sequence[np.ndarray], layout: TileLayout) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of every window in band coordinates, and the window index of each.

    Each window's boxes (K×4, window pixels) are clipped to the window, then
    shifted by the window's first column; ``x0`` is wrapped into [0, W), and
    ``x1`` keeps the box's width (so ``x1 > W`` for a box across the seam).
    """
    if len(tile_boxes) != layout.count:
        raise ValueError(f"{len(tile_boxes)} windows of boxes for a layout of {layout.count}")
    out, which = [], []
    for k, boxes in enumerate(tile_boxes):
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4).copy()
        b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0.0, layout.side)
        b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0.0, layout.height)
        b[:, 2] = np.maximum(b[:, 2], b[:, 0])
        b[:, 3] = np.maximum(b[:, 3], b[:, 1])
        w = b[:, 2] - b[:, 0]
        b[:, 0] = np.mod(b[:, 0] + layout.starts[k], layout.width)
        b[:, 2] = b[:, 0] + w
        out.append(b)
        which.append(np.full(len(b), k, dtype=np.int64))
    if not out:
        return np.zeros((0, 4)), np.zeros(0, dtype=np.int64)
    return np.concatenate(out), np.concatenate(which)


def circular_iou(a: np.ndarray, b: np.ndarray, width: int) -> np.ndarray:
    """IoU of every box in ``a`` (M×4) with every box in ``b`` (K×4) on a band that wraps at ``width``.

    The intersection is the largest over ``b`` shifted by −W, 0, +W, so the
    two halves of an object seen across the seam still match.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0.0, None)
    iw = np.zeros((len(a), len(b)))
    for shift in (-width, 0, width):
        w = np.minimum(a[:, None, 2], b[None, :, 2] + shift) - np.maximum(a[:, None, 0], b[None, :, 0] + shift)
        iw = np.maximum(iw, np.clip(w, 0.0, None))
    inter = iw * ih
    union = area_a[:, None] + area_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    labels: np.ndarray,
    *,
    iou_threshold: float,
    width: int,
    max_keep: int,
    class_aware: bool = True,
) -> np.ndarray:
    """Greedy non-maximum suppression on the circle; indices kept, best score first.

    A box is dropped when it overlaps an already kept box (of the same label
    when ``class_aware``, as detectron2's ``batched_nms``) with IoU above
    ``iou_threshold``; ``iou_threshold >= 1`` keeps everything. At most
    ``max_keep`` indices are returned. Ties in score keep the input order.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels).reshape(-1)
    if not len(boxes) == len(scores) == len(labels):
        raise ValueError(f"boxes/scores/labels lengths {len(boxes)}/{len(scores)}/{len(labels)} differ")
    order = np.argsort(-scores, kind="stable")
    kept = np.empty(min(max_keep, len(order)), dtype=np.int64)
    n = 0
    for i in order:
        if n == len(kept):
            break
        if n and iou_threshold < 1.0:
            prev = kept[:n]
            if class_aware:
                prev = prev[labels[prev] == labels[i]]
            if len(prev) and (circular_iou(boxes[i], boxes[prev], width)[0] > iou_threshold).any():
                continue
        kept[n] = i
        n += 1
    return kept[:n]
