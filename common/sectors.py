"""Sector geometry and score normalisation (the paper's method, exactly).

Pure numpy; no bus, no model. Conventions (REP-103, see docs/design.md):
column ``u`` of a band of width ``W`` faces yaw(u) = π − 2π(u + 0.5)/W
(centre forward, edges behind, ``u`` grows to the robot's right). Sector
``i`` of ``N`` nominally spans columns [iW/N, (i+1)W/N), widened by
``overlap``·W/N on each side and wrapping modulo W; its centre yaw is
ψ_i = π − 2π(i + 0.5)/N.
"""

from __future__ import annotations

import math

import numpy as np

#: Below this spread of similarities every sector is equally good (a_i = 1).
FLAT_SPREAD = 1e-6
#: a_i of the least similar sector, and of a sector with no evidence.
FLOOR = 0.1


def wrap_angle(theta: float | np.ndarray) -> float | np.ndarray:
    """Wrap to (−π, π]."""
    wrapped = np.pi - np.mod(np.pi - np.asarray(theta, dtype=np.float64), 2 * np.pi)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def column_yaw(u: float | np.ndarray, width: int) -> float | np.ndarray:
    """Yaw (rad) that column ``u`` of a ``width``-wide band faces."""
    return wrap_angle(np.pi - 2 * np.pi * (np.asarray(u, dtype=np.float64) + 0.5) / width)


def yaw_column(yaw: float, width: int) -> float:
    """Inverse of :func:`column_yaw`: the (fractional) column facing ``yaw``, in [0, width)."""
    return float(np.mod((np.pi - yaw) * width / (2 * np.pi) - 0.5, width))


def sector_yaws(n_split: int) -> np.ndarray:
    """Centre yaw ψ_i of each of the ``n_split`` sectors, wrapped to (−π, π]."""
    if n_split < 1:
        raise ValueError(f"n_split must be >= 1, got {n_split}")
    i = np.arange(n_split, dtype=np.float64)
    return wrap_angle(np.pi - 2 * np.pi * (i + 0.5) / n_split)


def sector_vectors(n_split: int) -> np.ndarray:
    """Unit vectors b_i = (cos ψ_i, sin ψ_i), shape (N, 2)."""
    psi = sector_yaws(n_split)
    return np.stack([np.cos(psi), np.sin(psi)], axis=1)


def sector_columns(width: int, n_split: int, overlap: float = 0.25) -> list[np.ndarray]:
    """The band columns of each sector, in left-to-right order, wrapping modulo ``width``.

    Bounds are rounded to whole columns: sector i takes
    round(iW/N − overlap·W/N) .. round((i+1)W/N + overlap·W/N) (exclusive),
    at most ``width`` columns; a wider one is trimmed equally at both ends,
    so the crop stays centred on the sector's yaw ψ_i.
    """
    if width < 1 or n_split < 1:
        raise ValueError(f"width and n_split must be >= 1, got {width}, {n_split}")
    if not 0.0 <= overlap <= 0.5 * (n_split - 1) + 0.5:
        raise ValueError(f"overlap must be in [0, (N-1)/2 + 1/2], got {overlap}")
    step = width / n_split
    out = []
    for i in range(n_split):
        start = int(math.floor(i * step - overlap * step + 0.5))
        stop = int(math.floor((i + 1) * step + overlap * step + 0.5))
        excess = stop - start - width
        if excess > 0:  # the whole circle: trim both ends, keep the centre
            start += excess // 2
            stop = start + width
        out.append(np.arange(start, stop) % width)
    return out


def take_columns(band: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``band[:, cols]`` for columns taken modulo W: a view when they are one run, else a joined copy."""
    first, count = int(cols[0]), len(cols)
    if first + count <= band.shape[1] and int(cols[-1]) == first + count - 1:
        return band[:, first : first + count]
    return band[:, cols]


def crop_sectors(band: np.ndarray, n_split: int, overlap: float = 0.25, *, copy: bool = True) -> list[np.ndarray]:
    """Crops of an HxWxC band, one per sector; wrap-around ones are joined.

    With ``copy`` every crop is a contiguous array of its own; without, a
    sector that does not wrap is a view of the band (no copy).
    """
    crops = [take_columns(band, cols) for cols in sector_columns(band.shape[1], n_split, overlap)]
    return [np.ascontiguousarray(c) for c in crops] if copy else crops


def normalize(similarity: np.ndarray, evidence: np.ndarray | None = None) -> np.ndarray:
    """a_i = 0.1 + 0.9 (s_i − s_min)/(s_max − s_min); all 1.0 when the spread is < 1e-6.

    With ``evidence`` (a boolean mask: which sectors have anything to score,
    Detic's sectors with detections), only those are normalised, among
    themselves (one of them, or all equal, gives 1.0); the others sit at the
    floor 0.1, and with no evidence anywhere every a_i is 1.0 (no preference).
    The values of ``similarity`` outside the evidence are ignored.

    Raises ValueError on NaN or infinite input where it is used: a model that
    produced them must not have its output published.
    """
    s = np.asarray(similarity, dtype=np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ValueError(f"expected a non-empty 1-D array of similarities, got shape {s.shape}")
    if evidence is None:
        has = np.ones(s.shape, dtype=bool)
    else:
        has = np.asarray(evidence, dtype=bool)
        if has.shape != s.shape:
            raise ValueError(f"evidence mask {has.shape} does not match similarities {s.shape}")
    if not has.any():
        return np.ones_like(s)
    used = s[has]
    if not np.isfinite(used).all():
        raise ValueError(f"non-finite similarity at sectors {np.flatnonzero(has & ~np.isfinite(s)).tolist()}")
    a = np.full_like(s, FLOOR)
    lo, hi = used.min(), used.max()
    if hi - lo < FLAT_SPREAD:
        a[has] = 1.0
    else:
        a[has] = FLOOR + (1.0 - FLOOR) * ((used - lo) / (hi - lo))  # the ratio first: exactly 0.1 at s_min, 1.0 at s_max
    return a
