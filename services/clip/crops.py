"""Sector crops fitted to a CLIP image encoder's square input (numpy + OpenCV, no torch).

A sector crop of the default band is tall: 375 x 500 px (W=2000, H=500,
N=8, overlap 0.25), 188 x 500 at N=16. CLIP's stock preprocessing resizes the
shortest side to the input size and centre-crops, which would throw away the
top and bottom of such a crop (a quarter of a 375 x 500 crop, half of a
250 x 500 one) -- the floor in front of the robot and the tops of doors and
shelves. Two fits keep every pixel row:

* ``squash`` (the default): resize the whole crop to the input size, changing
  its aspect ratio (x1.33 taller-looking at the default geometry). Every
  input pixel of the encoder carries image content, and no artificial border
  enters the embedding.
* ``pad``: resize the longest side to the input size keeping the aspect
  ratio and centre the result on a canvas of the model's mean colour (which
  normalises to ~0). No distortion, but fewer content pixels (168 x 224 of
  224 x 224 at the default geometry) and a uniform border the encoder sees.

Resizing averages areas where it shrinks (``cv2.INTER_AREA``, antialiased,
which is what a 500 px tall crop going to 224 px needs) and interpolates
linearly where it enlarges. A crop narrower than the input (188 px at N = 16)
shrinks in height but grows in width; OpenCV's INTER_AREA then falls back to
plain interpolation on both axes and aliases the rows, so such a crop is
resized in two steps, height first. Crops are
taken straight from the band: a sector that does not wrap is a view (no
copy), one that wraps around the band's edges is joined from its two parts.
"""

from __future__ import annotations

from concurrent.futures import Executor
from typing import Sequence

import cv2
import numpy as np

from common.sectors import crop_sectors

FIT_MODES = ("squash", "pad")


def fit_crop(
    crop: np.ndarray,
    size_hw: tuple[int, int],
    mode: str,
    fill_rgb: tuple[int, int, int],
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Fit one HxWx3 uint8 crop to ``size_hw`` by ``mode`` (see the module docstring).

    Writes into ``out`` (``size_hw + (3,)`` uint8) when given, and returns it.
    """
    height, width = size_hw
    if out is None:
        out = np.empty((height, width, 3), dtype=np.uint8)
    h, w = crop.shape[:2]
    if h < 1 or w < 1:
        raise ValueError(f"empty crop {crop.shape}")
    if mode == "squash":
        _resize(crop, out)
        return out
    if mode == "pad":
        scale = min(height / h, width / w)
        nh, nw = max(1, min(height, round(h * scale))), max(1, min(width, round(w * scale)))
        out[...] = fill_rgb
        top, left = (height - nh) // 2, (width - nw) // 2
        _resize(crop, out[top : top + nh, left : left + nw])
        return out
    raise ValueError(f"fit mode {mode!r} is not one of {FIT_MODES}")


def _resize(src: np.ndarray, dst: np.ndarray) -> None:
    """Resize ``src`` into ``dst`` (a view is fine): area average where shrinking, linear where enlarging."""
    h, w = src.shape[:2]
    nh, nw = dst.shape[:2]
    if (nh > h) == (nw > w) or nh == h or nw == w:  # same direction on both axes (or one unchanged)
        cv2.resize(src, (nw, nh), dst=dst, interpolation=cv2.INTER_LINEAR if nh > h or nw > w else cv2.INTER_AREA)
        return
    # Shrinking one axis and enlarging the other: average the shrinking one first, then interpolate.
    if nh < h:
        mid = cv2.resize(src, (w, nh), interpolation=cv2.INTER_AREA)
    else:
        mid = cv2.resize(src, (nw, h), interpolation=cv2.INTER_AREA)
    cv2.resize(mid, (nw, nh), dst=dst, interpolation=cv2.INTER_LINEAR)


def fit_bands(
    bands: Sequence[np.ndarray],
    n_split: int,
    overlap: float,
    size_hw: tuple[int, int],
    mode: str,
    fill_rgb: tuple[int, int, int],
    out: np.ndarray | None = None,
    pool: Executor | None = None,
) -> np.ndarray:
    """All sectors of all bands, fitted: ``(len(bands) * n_split, H, W, 3)`` uint8, band-major.

    ``out`` may be a preallocated (e.g. pinned) buffer of exactly that shape.
    With ``pool`` the crops are fitted on its threads side by side (OpenCV's
    resize releases the GIL).
    """
    shape = (len(bands) * n_split, size_hw[0], size_hw[1], 3)
    if out is None:
        out = np.empty(shape, dtype=np.uint8)
    elif out.shape != shape or out.dtype != np.uint8:
        raise ValueError(f"out buffer is {out.shape} {out.dtype}, need {shape} uint8")
    crops = []
    for band in bands:
        if band.ndim != 3 or band.shape[2] != 3 or band.dtype != np.uint8:
            raise ValueError(f"expected an HxWx3 uint8 RGB band, got {band.shape} {band.dtype}")
        if band.shape[1] < n_split:
            raise ValueError(f"a band {band.shape[1]} px wide cannot be split into {n_split} sectors")
        crops += crop_sectors(band, n_split, overlap, copy=False)
    fit = lambda k: fit_crop(crops[k], size_hw, mode, fill_rgb, out[k])  # noqa: E731
    if pool is None or len(crops) < 2:
        for k in range(len(crops)):
            fit(k)
    else:
        list(pool.map(fit, range(len(crops))))
    return out
