"""The dual-fisheye camera model and its calibration file.

Pure data and geometry (numpy only); no bus, no OpenCV. The model follows
Ho & Budagavi (2017), the stitching method the paper uses:

* each lens is **equidistant**: a ray at angle θ from the optical axis lands
  at radius r = f·θ from the circle centre, with f = radius_px / (fov_rad / 2),
  so the circle's edge is half the field of view;
* each lens has a **rotation** (yaw, pitch, roll of its optical axis in the
  camera frame; the front lens looks along +x, the rear one has yaw π);
* **vignetting**: the lens darkens by V(ρ) = Σ c_i ρ^i at normalised radius
  ρ = r / radius_px; the stitcher multiplies by the gain 1 / V(ρ);
* **alignment**: a 3x3 warp per lens (affine or homography) acting on that
  lens's unwarped image in angle coordinates, fitted by ``calibrate fit``
  from control points in the overlap (see :mod:`services.camera.align`).

Frames (REP-103): the camera frame is the robot's rotated by
``yaw_offset_rad`` about z: x along the front lens's axis, y left, z up.
Image axes: x to the right, y down, pixel (0, 0)'s centre at (0, 0) (the
OpenCV convention). A point to the robot's left appears left of centre in
the front image, and right of centre in the rear one (it looks backward).

File format (JSON; YAML too where PyYAML is installed), every field
optional, documented with an example in ``docs/camera.md``::

    {"version": 1, "frame_size_px": [3008, 1504], "yaw_offset_rad": 0.0,
     "blend_width_rad": null,
     "lenses": [{"name": "front", "centre_px": [751.5, 751.5], "radius_px": 752,
                 "fov_rad": 3.665, "yaw_rad": 0, "pitch_rad": 0, "roll_rad": 0,
                 "vignetting": [1.0], "warp": [[1,0,0],[0,1,0],[0,0,1]]},
                {"name": "rear", ...}]}

Pixel figures refer to ``frame_size_px`` and are scaled to the frame the
camera actually delivers (the Insta360 Air has three modes of one aspect).
Without a file, or for a lens without ``centre_px``/``radius_px``, the
defaults describe an ideal Insta360 Air: circles centred in the left (front)
and right (rear) halves, radius half the frame height, field of view 210°.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1
#: The Insta360 Air's field of view per lens.
AIR_FOV_RAD = math.radians(210.0)
IDENTITY_WARP: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
LENS_NAMES = ("front", "rear")
#: Nominal yaw of each lens's axis in the camera frame.
NOMINAL_YAW_RAD = (0.0, math.pi)


class CalibrationError(ValueError):
    """A calibration file or value that is not valid; the message names the field."""


def directions(yaw: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 3) in a REP-103 frame for yaw (CCW from x) and latitude (up)."""
    c = np.cos(lat)
    return np.stack([c * np.cos(yaw), c * np.sin(yaw), np.sin(lat)], axis=-1)


def apply_warp(warp: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x', y') = warp · (x, y, 1), with the homogeneous divide."""
    w = warp[2, 0] * x + warp[2, 1] * y + warp[2, 2]
    return (warp[0, 0] * x + warp[0, 1] * y + warp[0, 2]) / w, (warp[1, 0] * x + warp[1, 1] * y + warp[1, 2]) / w


def _float(name: str, x: Any, lo: float = -1e9, hi: float = 1e9) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise CalibrationError(f"{name}: expected a number, got {x!r}")
    x = float(x)
    if not math.isfinite(x) or not lo <= x <= hi:
        raise CalibrationError(f"{name}: {x} must be finite and in [{lo}, {hi}]")
    return x


def _floats(name: str, x: Any, n: int | None = None, lo: float = -1e9, hi: float = 1e9) -> tuple[float, ...]:
    if not isinstance(x, (list, tuple, np.ndarray)):
        raise CalibrationError(f"{name}: expected a list of numbers, got {x!r}")
    if n is not None and len(x) != n:
        raise CalibrationError(f"{name}: expected {n} numbers, got {len(x)}")
    return tuple(_float(f"{name}[{i}]", v, lo, hi) for i, v in enumerate(x))


@dataclass(frozen=True)
class Lens:
    """One fisheye lens; ``centre_px``/``radius_px`` None = the ideal Air default."""

    name: str
    centre_px: tuple[float, float] | None = None
    radius_px: float | None = None
    fov_rad: float = AIR_FOV_RAD
    yaw_rad: float = 0.0
    pitch_rad: float = 0.0
    roll_rad: float = 0.0
    #: V(ρ) = Σ vignetting[i] ρ^i, the relative brightness at normalised radius ρ.
    vignetting: tuple[float, ...] = (1.0,)
    #: 3x3 warp of output lens-local angles (λ, φ) to the angles sampled in this lens.
    warp: tuple[tuple[float, ...], ...] = IDENTITY_WARP

    def __post_init__(self) -> None:
        p = f"lens {self.name}"
        if self.centre_px is not None:
            object.__setattr__(self, "centre_px", _floats(f"{p}.centre_px", self.centre_px, 2, -1e5, 1e5))
        if self.radius_px is not None:
            object.__setattr__(self, "radius_px", _float(f"{p}.radius_px", self.radius_px, 1.0, 1e5))
        object.__setattr__(self, "fov_rad", _float(f"{p}.fov_rad", self.fov_rad, 0.1, 2 * math.pi))
        for a in ("yaw_rad", "pitch_rad", "roll_rad"):
            object.__setattr__(self, a, _float(f"{p}.{a}", getattr(self, a), -2 * math.pi, 2 * math.pi))
        vig = _floats(f"{p}.vignetting", self.vignetting, None, -100.0, 100.0)
        if not 1 <= len(vig) <= 9:
            raise CalibrationError(f"{p}.vignetting: 1 to 9 polynomial coefficients, got {len(vig)}")
        v = np.polynomial.polynomial.polyval(np.linspace(0.0, 1.0, 101), vig)
        if not (v > 0.05).all():
            raise CalibrationError(f"{p}.vignetting: V(rho) = {vig} must stay above 0.05 for rho in [0, 1]")
        object.__setattr__(self, "vignetting", vig)
        rows = self.warp
        if not isinstance(rows, (list, tuple, np.ndarray)) or len(rows) not in (2, 3):
            raise CalibrationError(f"{p}.warp: expected a 2x3 (affine) or 3x3 (homography) matrix")
        warp = [_floats(f"{p}.warp[{i}]", r, 3) for i, r in enumerate(rows)]
        if len(warp) == 2:
            warp.append((0.0, 0.0, 1.0))
        m = np.array(warp)
        if abs(np.linalg.det(m)) < 1e-9 or abs(m[2, 2]) < 1e-9:
            raise CalibrationError(f"{p}.warp: singular matrix {warp}")
        object.__setattr__(self, "warp", tuple(tuple(r) for r in (m / m[2, 2]).tolist()))

    @property
    def has_vignetting(self) -> bool:
        return self.vignetting[0] != 1.0 or any(c != 0.0 for c in self.vignetting[1:])

    @property
    def warp_matrix(self) -> np.ndarray:
        return np.array(self.warp, dtype=np.float64)

    def basis(self) -> np.ndarray:
        """Rows: optical axis, image right, image down, as camera-frame unit vectors."""
        cy, sy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        cp, sp = math.cos(-self.pitch_rad), math.sin(-self.pitch_rad)
        cr, sr = math.cos(self.roll_rad), math.sin(self.roll_rad)
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        r = rz @ ry @ rx
        nominal = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # axis, right, down
        return (r @ nominal.T).T

    def gain(self, rho: np.ndarray) -> np.ndarray:
        """Vignetting compensation 1 / V(ρ)."""
        return 1.0 / np.polynomial.polynomial.polyval(np.clip(rho, 0.0, 1.0), self.vignetting)

    # -- projection (needs centre_px and radius_px: see Calibration.for_frame) ---------
    def _resolved(self) -> tuple[float, float, float]:
        if self.centre_px is None or self.radius_px is None:
            raise CalibrationError(f"lens {self.name}: not resolved for a frame size (Calibration.for_frame)")
        return self.centre_px[0], self.centre_px[1], self.radius_px

    def project(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-frame unit vectors (..., 3) → (x_px, y_px, θ) in this lens's image."""
        cx, cy, radius = self._resolved()
        axis, right, down = self.basis()
        z, x, y = d @ axis, d @ right, d @ down
        s = np.hypot(x, y)
        theta = np.arctan2(s, z)
        r = radius * theta / (self.fov_rad / 2)
        scale = np.divide(r, s, out=np.zeros_like(r), where=s > 1e-12)
        return cx + scale * x, cy + scale * y, theta

    def unproject(self, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
        """Pixels of this lens's image → camera-frame unit vectors (..., 3)."""
        cx, cy, radius = self._resolved()
        axis, right, down = self.basis()
        dx, dy = np.asarray(x_px, np.float64) - cx, np.asarray(y_px, np.float64) - cy
        r = np.hypot(dx, dy)
        theta = r / radius * (self.fov_rad / 2)
        k = np.divide(np.sin(theta), r, out=np.zeros_like(r), where=r > 1e-12)
        return (k * dx)[..., None] * right + (k * dy)[..., None] * down + np.cos(theta)[..., None] * axis


@dataclass(frozen=True)
class Calibration:
    """Both lenses, the camera's yaw on the robot, and the blend width."""

    lenses: tuple[Lens, Lens] = field(
        default_factory=lambda: (Lens("front", yaw_rad=NOMINAL_YAW_RAD[0]), Lens("rear", yaw_rad=NOMINAL_YAW_RAD[1]))
    )
    #: Robot yaw (CCW) of the front lens's axis: 0 when it looks where the robot drives.
    yaw_offset_rad: float = 0.0
    #: Width of the linear blend ramp across the overlap; None = the whole overlap.
    blend_width_rad: float | None = None
    #: (width, height) the pixel figures refer to; None = whatever frame arrives.
    frame_size_px: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if len(self.lenses) != 2:
            raise CalibrationError(f"lenses: exactly 2 (front, rear), got {len(self.lenses)}")
        object.__setattr__(self, "lenses", tuple(self.lenses))
        object.__setattr__(self, "yaw_offset_rad", _float("yaw_offset_rad", self.yaw_offset_rad, -2 * math.pi, 2 * math.pi))
        if self.blend_width_rad is not None:
            object.__setattr__(self, "blend_width_rad", _float("blend_width_rad", self.blend_width_rad, 1e-4, math.pi))
        if self.frame_size_px is not None:
            size = _floats("frame_size_px", self.frame_size_px, 2, 2, 1e5)
            if any(s != int(s) for s in size):
                raise CalibrationError(f"frame_size_px: whole pixels expected, got {self.frame_size_px}")
            object.__setattr__(self, "frame_size_px", (int(size[0]), int(size[1])))

    @property
    def has_vignetting(self) -> bool:
        return any(lens.has_vignetting for lens in self.lenses)

    def replace(self, **changes: Any) -> Calibration:
        return dataclasses.replace(self, **changes)

    def for_frame(self, width: int, height: int) -> Calibration:
        """This calibration in the pixels of a ``width`` x ``height`` frame.

        Pixel figures are scaled from ``frame_size_px``; missing centres and
        radii get the ideal Air values (circle centred in its half, radius
        half the height). Raises CalibrationError when the aspect differs.
        """
        if width < 2 or height < 1:
            raise CalibrationError(f"frame size {width}x{height}: too small for two fisheye circles")
        sx = sy = 1.0
        if self.frame_size_px is not None:
            ref_w, ref_h = self.frame_size_px
            sx, sy = width / ref_w, height / ref_h
            if abs(sx - sy) > 0.01 * max(sx, sy):
                raise CalibrationError(
                    f"frame_size_px: calibrated for {ref_w}x{ref_h}, the camera gives {width}x{height} (another aspect)"
                )
        lenses = []
        for i, lens in enumerate(self.lenses):
            if lens.centre_px is None:
                half = width / 2
                centre = (half * i + (half - 1) / 2, (height - 1) / 2)
            else:
                centre = ((lens.centre_px[0] + 0.5) * sx - 0.5, (lens.centre_px[1] + 0.5) * sy - 0.5)
            radius = height / 2 if lens.radius_px is None else lens.radius_px * (sx + sy) / 2
            lenses.append(dataclasses.replace(lens, centre_px=centre, radius_px=radius))
        return dataclasses.replace(self, lenses=tuple(lenses), frame_size_px=(width, height))

    # -- file format -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"version": FORMAT_VERSION}
        if self.frame_size_px is not None:
            out["frame_size_px"] = list(self.frame_size_px)
        out["yaw_offset_rad"] = self.yaw_offset_rad
        out["blend_width_rad"] = self.blend_width_rad
        out["lenses"] = []
        for lens in self.lenses:
            d = {f.name: getattr(lens, f.name) for f in dataclasses.fields(lens)}
            d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items() if v is not None}
            d["warp"] = [list(r) for r in lens.warp]
            out["lenses"].append(d)
        return out

    @classmethod
    def from_dict(cls, obj: Any) -> Calibration:
        if not isinstance(obj, dict):
            raise CalibrationError(f"expected a mapping at the top level, got {type(obj).__name__}")
        version = obj.get("version", FORMAT_VERSION)
        if version != FORMAT_VERSION:
            raise CalibrationError(f"version: {version!r}, this code reads {FORMAT_VERSION}")
        known = {"version", "frame_size_px", "yaw_offset_rad", "blend_width_rad", "lenses"}
        unknown = set(obj) - known
        if unknown:
            raise CalibrationError(f"unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
        raw_lenses = obj.get("lenses")
        if raw_lenses is None:
            raw_lenses = [{}, {}]
        if not isinstance(raw_lenses, (list, tuple)) or len(raw_lenses) != 2:
            raise CalibrationError("lenses: a list of exactly 2 lenses (front, rear)")
        lenses = []
        lens_fields = {f.name for f in dataclasses.fields(Lens)}
        for i, raw in enumerate(raw_lenses):
            if not isinstance(raw, dict):
                raise CalibrationError(f"lenses[{i}]: expected a mapping")
            unknown = set(raw) - lens_fields
            if unknown:
                raise CalibrationError(f"lenses[{i}]: unknown field(s) {sorted(unknown)}; known: {sorted(lens_fields)}")
            raw = {"name": LENS_NAMES[i], "yaw_rad": NOMINAL_YAW_RAD[i], **raw}
            if not isinstance(raw["name"], str):
                raise CalibrationError(f"lenses[{i}].name: expected a string")
            lenses.append(Lens(**raw))
        return cls(
            lenses=(lenses[0], lenses[1]),
            yaw_offset_rad=obj.get("yaw_offset_rad", 0.0),
            blend_width_rad=obj.get("blend_width_rad"),
            frame_size_px=obj.get("frame_size_px"),
        )

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a JSON (or, with PyYAML, YAML) calibration file."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise CalibrationError(f"calibration file {str(path)!r}: {exc.strerror or exc}") from None
        try:
            if path.suffix.lower() in (".yaml", ".yml"):
                obj = _yaml().safe_load(text)
            else:
                obj = json.loads(text)
        except CalibrationError:
            raise
        except Exception as exc:  # json and yaml raise their own types; both mean "not parseable"
            raise CalibrationError(f"calibration file {str(path)!r}: not valid {path.suffix or 'JSON'}: {exc}") from None
        try:
            return cls.from_dict(obj)
        except CalibrationError as exc:
            raise CalibrationError(f"calibration file {str(path)!r}: {exc}") from None

    def save(self, path: str | Path) -> None:
        path = Path(path)
        obj = self.to_dict()
        if path.suffix.lower() in (".yaml", ".yml"):
            path.write_text(_yaml().safe_dump(obj, sort_keys=False))
        else:
            path.write_text(json.dumps(obj, indent=2) + "\n")


def _yaml() -> Any:
    try:
        import yaml
    except ImportError:
        raise CalibrationError("YAML calibration files need PyYAML (pip install pyyaml); or use JSON") from None
    return yaml


def fit_vignetting(frame: np.ndarray, lens: Lens, degree: int = 4, bins: int = 64) -> tuple[float, ...]:
    """V(ρ) coefficients of ``lens`` (resolved) from a flat-field frame: an evenly lit white surface.

    The median brightness in rings of normalised radius ρ (up to 0.98, the
    rim itself is unreliable) is fitted by a polynomial of ``degree`` in ρ,
    scaled so that V(0) = 1. Raises CalibrationError when the circle is too
    dark or too small to tell.
    """
    cx, cy, radius = lens._resolved()
    grey = frame.astype(np.float64).mean(axis=2) if frame.ndim == 3 else frame.astype(np.float64)
    h, w = grey.shape
    x0, x1 = max(int(cx - radius), 0), min(int(cx + radius) + 2, w)
    y0, y1 = max(int(cy - radius), 0), min(int(cy + radius) + 2, h)
    ys, xs = np.mgrid[y0:y1, x0:x1]
    rho = np.hypot(xs - cx, ys - cy) / radius
    values = grey[y0:y1, x0:x1]
    inside = rho <= 0.98
    edges = np.linspace(0.0, 0.98, bins + 1)
    which = np.digitize(rho[inside], edges) - 1
    centres, medians = [], []
    for b in range(bins):
        ring = values[inside][which == b]
        if ring.size >= 8:
            centres.append((edges[b] + edges[b + 1]) / 2)
            medians.append(np.median(ring))
    if len(centres) < degree + 2 or max(medians) < 10:
        raise CalibrationError(f"lens {lens.name}: flat field too small or too dark to fit vignetting")
    coeffs = np.polynomial.polynomial.polyfit(centres, medians, degree)
    return tuple((coeffs / coeffs[0]).tolist())
