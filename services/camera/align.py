"""Alignment of the overlap (Ho & Budagavi's third step): warps from control points.

Pure logic; no bus. The user looks at each lens's *unwarped image* (what
``calibrate unwarp`` writes: an equirectangular image centred on that lens's
axis, ``image_width`` x ``image_width``/2, column x facing lens-local yaw
λ = π − 2π(x + 0.5)/width, row y at latitude φ = π/2 − 2π(y + 0.5)/width)
and marks the same scene point in the front and in the rear image, in the
two overlaps (around λ = ±90°). Each pair says that one direction appears at
two places; a warp per lens, 2D affine or homography on (λ, φ) in radians,
is fitted by least squares so that both lenses sample the same direction:

* ``reference="front"`` (Ho & Budagavi): the front lens keeps the identity,
  the rear's warp takes the front's observation to the rear's;
* ``reference="midpoint"``: both lenses move half way.

The warp maps the angles the band asks for to the angles sampled in that
lens (the direction a remap needs), exactly as :mod:`services.camera.stitch`
applies it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.sectors import wrap_angle
from services.camera.calibration import IDENTITY_WARP, Calibration, CalibrationError, apply_warp
from services.camera.stitch import sample_lens

MODELS = ("affine", "homography")
REFERENCES = ("front", "midpoint")


def pixel_to_local(x: np.ndarray, y: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Unwarped-image pixels → lens-local (λ, φ) in radians."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    return np.pi - 2 * np.pi * (x + 0.5) / width, np.pi / 2 - 2 * np.pi * (y + 0.5) / width


def local_to_pixel(lam: np.ndarray, lat: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pixel_to_local`."""
    lam = wrap_angle(lam)
    return (np.pi - lam) * width / (2 * np.pi) - 0.5, (np.pi / 2 - np.asarray(lat)) * width / (2 * np.pi) - 0.5


def unwarp(frame: np.ndarray, calibration: Calibration, lens_index: int, width: int = 2048) -> np.ndarray:
    """Lens ``lens_index``'s image as a lens-centred equirectangular image (black outside its circle).

    Any alignment warp in ``calibration`` is ignored: these are the images
    the control points are marked in.
    """
    h, w = frame.shape[:2]
    cal = calibration.for_frame(w, h)
    lens = dataclasses.replace(cal.lenses[lens_index], warp=IDENTITY_WARP)
    xs, ys = np.meshgrid(np.arange(width), np.arange(width // 2))
    lam, lat = pixel_to_local(xs, ys, width)
    s = sample_lens(lens, lam + lens.yaw_rad, lat, (w, h))
    x = np.where(s.margin > 0, s.x, -100).astype(np.float32)
    y = np.where(s.margin > 0, s.y, -100).astype(np.float32)
    return cv2.remap(frame, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


@dataclass(frozen=True)
class ControlPoints:
    """Pairs of pixels, (front image, rear image), in unwarped images of ``image_width``."""

    image_width: int
    pairs: tuple[tuple[tuple[float, float], tuple[float, float]], ...]

    @classmethod
    def load(cls, path: str | Path) -> ControlPoints:
        try:
            obj = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise CalibrationError(f"control points {str(path)!r}: {exc}") from None
        if not isinstance(obj, dict) or not isinstance(obj.get("image_width"), int) or obj["image_width"] < 8:
            raise CalibrationError(f"control points {str(path)!r}: needs 'image_width' (pixels) and 'pairs'")
        pairs = []
        for i, p in enumerate(obj.get("pairs", [])):
            try:
                f, r = p["front"], p["rear"]
                pairs.append(((float(f[0]), float(f[1])), (float(r[0]), float(r[1]))))
            except (KeyError, TypeError, IndexError, ValueError):
                raise CalibrationError(
                    f"control points {str(path)!r}: pairs[{i}] must be {{\"front\": [x, y], \"rear\": [x, y]}}"
                ) from None
        return cls(obj["image_width"], tuple(pairs))

    def save(self, path: str | Path) -> None:
        obj = {"image_width": self.image_width, "pairs": [{"front": list(f), "rear": list(r)} for f, r in self.pairs]}
        Path(path).write_text(json.dumps(obj, indent=2) + "\n")


@dataclass(frozen=True)
class FitReport:
    """How well the lenses agree on the control points, in degrees, before and after the fit."""

    before_deg: np.ndarray
    after_deg: np.ndarray

    def summary(self) -> str:
        b, a = self.before_deg, self.after_deg
        return (
            f"{len(b)} pairs: disagreement before {np.median(b):.3f} deg median / {b.max():.3f} max, "
            f"after {np.median(a):.3f} median / {a.max():.3f} max"
        )


def _angular_distance(lam0: np.ndarray, lat0: np.ndarray, lam1: np.ndarray, lat1: np.ndarray) -> np.ndarray:
    c = np.sin(lat0) * np.sin(lat1) + np.cos(lat0) * np.cos(lat1) * np.cos(lam1 - lam0)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _fit(src: np.ndarray, dst: np.ndarray, model: str) -> np.ndarray:
    if model == "homography":
        if len(src) < 4:
            raise CalibrationError(f"a homography needs at least 4 control-point pairs, got {len(src)}")
        m, _ = cv2.findHomography(src, dst, 0)
        if m is None:
            raise CalibrationError("control points are degenerate (collinear?): no homography")
        return m / m[2, 2]
    if len(src) < 3:
        raise CalibrationError(f"an affine warp needs at least 3 control-point pairs, got {len(src)}")
    a = np.hstack([src, np.ones((len(src), 1))])
    sol, _, rank, _ = np.linalg.lstsq(a, dst, rcond=None)
    if rank < 3:
        raise CalibrationError("control points are degenerate (collinear?): no affine warp")
    return np.vstack([sol.T, [0.0, 0.0, 1.0]])


def fit_warps(
    calibration: Calibration, points: ControlPoints, model: str = "affine", reference: str = "front"
) -> tuple[Calibration, FitReport]:
    """``calibration`` with both lenses' warps fitted to ``points``, and the residuals."""
    if model not in MODELS:
        raise CalibrationError(f"model {model!r}: one of {MODELS}")
    if reference not in REFERENCES:
        raise CalibrationError(f"reference {reference!r}: one of {REFERENCES}")
    if not points.pairs:
        raise CalibrationError("no control-point pairs")
    pts = np.array(points.pairs, dtype=np.float64)  # (n, 2 lenses, 2)
    front, rear = calibration.lenses
    obs = [pixel_to_local(pts[:, k, 0], pts[:, k, 1], points.image_width) for k in range(2)]
    # Camera-frame yaw of each observation.
    yaw = [obs[0][0] + front.yaw_rad, obs[1][0] + rear.yaw_rad]
    lat = [obs[0][1], obs[1][1]]
    before = _angular_distance(yaw[0], lat[0], yaw[1], lat[1])
    if reference == "front":
        t_yaw, t_lat = yaw[0], lat[0]
    else:
        t_yaw = yaw[0] + wrap_angle(yaw[1] - yaw[0]) / 2
        t_lat = (lat[0] + lat[1]) / 2
    lenses = []
    sampled = []
    for k, lens in enumerate(calibration.lenses):
        src = np.stack([wrap_angle(t_yaw - lens.yaw_rad), t_lat], axis=1)
        dst = np.stack([obs[k][0], obs[k][1]], axis=1)
        m = np.eye(3) if (reference == "front" and k == 0) else _fit(src, dst, model)
        lenses.append(dataclasses.replace(lens, warp=tuple(tuple(r) for r in m.tolist())))
        lam, la = apply_warp(m, src[:, 0], src[:, 1])
        sampled.append((lam + lens.yaw_rad, la))
    after = _angular_distance(sampled[0][0], sampled[0][1], yaw[0], lat[0]) + _angular_distance(
        sampled[1][0], sampled[1][1], yaw[1], lat[1]
    )
    if not np.isfinite(after).all():
        raise CalibrationError("the fitted warp is not finite at the control points")
    return calibration.replace(lenses=tuple(lenses)), FitReport(before, after)

