"""Dual-fisheye (or equirectangular) frames to the band, as precomputed remaps.

Pure logic on arrays (numpy, OpenCV); no bus. Everything that depends only
on the calibration and the sizes is computed once, at construction, so each
frame costs:

* one fixed-point remap over the whole band, each pixel from the lens that
  weighs most there (``cv2.convertMaps`` maps, the fast path), done tile by
  tile (:data:`TILE` pixels square, each tile's maps contiguous): the
  fisheye is 13.5 MB at 3008x1504, and a tile's reads stay within a small
  patch of it: 5–15 % faster a stitch than one call over the band (measured,
  docs/camera.md), the same pixels;
* one remap of the other lens over the overlap strips only, and the linear
  blend there (``cv2.blendLinear`` with the ramp weights);
* with vignetting in the calibration, one multiply by the precomputed gain.

That is Ho & Budagavi's four steps (vignetting compensation, unwarping,
alignment, blending) folded into the maps: for band pixel (u, v) and lens k,
the robot yaw is ``column_yaw(u)`` (π − 2π(u + 0.5)/W), the latitude is
π/2 − (row_start + v + 0.5)·2π/W (a W x W/2 panorama, square pixels); the
lens-local angles (yaw − yaw_offset − lens yaw, latitude) go through the
lens's alignment warp, then the equidistant projection gives the fisheye
pixel. The blend weight of lens k ramps linearly with the angular margin
to its circle's edge, fov/2 − θ, across the overlap; the gain is
1 / V(ρ). Exactly: band = Σ_k w_k · gain_k · fisheye(map_k), which
:meth:`FisheyeStitcher.reference` computes in floating point for tests.

Colour channels pass through untouched (the service keeps OpenCV's BGR).
Stitchers own scratch buffers: one instance per thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from common.sectors import column_yaw, wrap_angle
from services.camera.calibration import Calibration, Lens, apply_warp, directions

#: Map coordinate for "no lens sees this": far outside any frame, so remap gives black.
OUTSIDE = -100.0
#: Below this weight a lens's contribution is under half a grey level: not blended.
MIN_WEIGHT = 0.5 / 255
#: Side (pixels) of the band's remap tiles.
TILE = 250


class FrameSizeError(ValueError):
    """A frame whose size or type is not what the stitcher was built for."""


@dataclass(frozen=True)
class BandGeometry:
    """The output band: ``height`` rows of a ``width`` x ``width``/2 panorama from ``row_start``."""

    width: int = 2000
    height: int = 500
    #: First panorama row of the band; None centres the band on the horizon.
    row_start: int | None = None

    def __post_init__(self) -> None:
        if self.width < 4 or self.height < 1:
            raise ValueError(f"band {self.width}x{self.height}: too small")
        pano_rows = self.width // 2
        if self.row_start is None:
            object.__setattr__(self, "row_start", (pano_rows - self.height) // 2)
        assert self.row_start is not None
        if self.row_start < 0 or self.row_start + self.height > pano_rows:
            raise ValueError(
                f"band rows {self.row_start}..{self.row_start + self.height - 1} outside the "
                f"{self.width}x{pano_rows} panorama (rows 0..{pano_rows - 1})"
            )

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, 3)

    def yaws(self) -> np.ndarray:
        """Robot yaw (rad) each column faces, (W,)."""
        return np.asarray(column_yaw(np.arange(self.width), self.width))

    def latitudes(self) -> np.ndarray:
        """Latitude (rad, up positive) of each row, (H,)."""
        rows = self.row_start + np.arange(self.height) + 0.5  # type: ignore[operator]
        return np.pi / 2 - rows * (2 * np.pi / self.width)

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(yaw, latitude) of every band pixel, both (H, W)."""
        return np.meshgrid(self.yaws(), self.latitudes())


# ---------------------------------------------------------------------------------------
# Per-lens sampling and blend weights (float, used at construction only)
# ---------------------------------------------------------------------------------------


@dataclass
class LensSampling:
    """Where band pixels sample one lens: fisheye pixel, margin to the circle edge, radius."""

    x: np.ndarray
    y: np.ndarray
    #: fov/2 − θ (rad): positive inside the circle; −1 where the pixel falls off the frame.
    margin: np.ndarray
    #: Normalised image radius θ / (fov/2), for the vignetting gain.
    rho: np.ndarray


def sample_lens(lens: Lens, cam_yaw: np.ndarray, lat: np.ndarray, frame_size: tuple[int, int]) -> LensSampling:
    """Fisheye pixels of ``lens`` for camera-frame (yaw, latitude) grids, through its warp."""
    lam = wrap_angle(cam_yaw - lens.yaw_rad)
    lam, lat = apply_warp(lens.warp_matrix, lam, lat)
    x, y, theta = lens.project(directions(lam + lens.yaw_rad, lat))
    half_fov = lens.fov_rad / 2
    margin = half_fov - theta
    w, h = frame_size
    off = (x < -0.5) | (x > w - 0.5) | (y < -0.5) | (y > h - 0.5)
    margin = np.where(off, -1.0, margin)
    return LensSampling(x, y, margin, theta / half_fov)


def blend_weights(m0: np.ndarray, m1: np.ndarray, width_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear-ramp weights of two lenses from their margins (rad) to their circle edges.

    w0 = 0.5 + (m0 − m1) / (2·width), clipped to [0, 1]: 0.5 on the seam where
    both margins are equal, reaching 1 (0) ``width_rad``/2 ... on either side;
    with ``width_rad`` the whole overlap (fov − π for back-to-back lenses) the
    ramp spans the overlap exactly. A lens whose margin is ≤ 0 weighs 0;
    where neither sees, both weigh 0.
    """
    w0 = np.clip(0.5 + (m0 - m1) / (2 * width_rad), 0.0, 1.0)
    v0, v1 = m0 > 0, m1 > 0
    w0 = np.where(v0 & ~v1, 1.0, np.where(v1 & ~v0, 0.0, w0))
    w1 = np.where(v1, 1.0 - w0, 0.0)
    w0 = np.where(v0, w0, 0.0)
    return w0, w1


def default_blend_width(calibration: Calibration) -> float:
    """The whole overlap: mean field of view − π, or a hairline when there is none."""
    if calibration.blend_width_rad is not None:
        return calibration.blend_width_rad
    fov = sum(lens.fov_rad for lens in calibration.lenses) / 2
    return max(fov - math.pi, 1e-3)


@dataclass
class _Layers:
    """Float sampling of both lenses over the band (construction time only)."""

    x: tuple[np.ndarray, np.ndarray]
    y: tuple[np.ndarray, np.ndarray]
    weight: tuple[np.ndarray, np.ndarray]
    gain: tuple[np.ndarray, np.ndarray]


def _layers(calibration: Calibration, frame_size: tuple[int, int], band: BandGeometry, yaw_offset_rad: float) -> _Layers:
    yaw, lat = band.grid()
    cam_yaw = yaw - (calibration.yaw_offset_rad + yaw_offset_rad)
    s = [sample_lens(lens, cam_yaw, lat, frame_size) for lens in calibration.lenses]
    w0, w1 = blend_weights(s[0].margin, s[1].margin, default_blend_width(calibration))
    gains = tuple(lens.gain(si.rho) if lens.has_vignetting else np.ones_like(si.rho) for lens, si in zip(calibration.lenses, s))
    return _Layers((s[0].x, s[1].x), (s[0].y, s[1].y), (w0, w1), gains)  # type: ignore[arg-type]


@dataclass
class _Strip:
    """One overlap rectangle: the secondary lens's maps and both blend weights there."""

    rows: slice
    cols: slice
    map1: np.ndarray
    map2: np.ndarray
    w_primary: np.ndarray
    w_secondary: np.ndarray
    scratch: np.ndarray


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True in a 1-D mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def _rectangles(mask: np.ndarray, row_bands: int = 4) -> list[tuple[slice, slice]]:
    """Rectangles covering every True pixel of ``mask``: column runs in each of a few row bands.

    The overlap of back-to-back lenses is narrowest on the horizon and widens
    toward the band's edges; a few row bands keep the blended area close to
    the overlap itself at the price of a few more calls per frame.
    """
    out = []
    bounds = np.linspace(0, mask.shape[0], row_bands + 1).round().astype(int)
    for b0, b1 in zip(bounds[:-1], bounds[1:]):
        for c0, c1 in _runs(mask[b0:b1].any(axis=0)):
            rows = np.flatnonzero(mask[b0:b1, c0:c1].any(axis=1))
            out.append((slice(int(b0) + int(rows[0]), int(b0) + int(rows[-1]) + 1), slice(c0, c1)))
    return out


def _fixed(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.convertMaps(x.astype(np.float32), y.astype(np.float32), cv2.CV_16SC2)


def _band_out(out: np.ndarray | None, band: BandGeometry) -> np.ndarray:
    """``out`` when it can hold the band (written through views, so it must be exactly that), else a new one."""
    if out is None:
        return np.empty(band.shape, np.uint8)
    if out.shape != band.shape or out.dtype != np.uint8:
        raise ValueError(f"out {out.shape} {out.dtype}: the band is {band.shape} uint8")
    return out


class FisheyeStitcher:
    """Dual-fisheye frames of one size to the band; see the module docstring."""

    kind = "fisheye"

    def __init__(
        self,
        calibration: Calibration,
        frame_size: tuple[int, int],
        band: BandGeometry = BandGeometry(),
        yaw_offset_rad: float = 0.0,
    ) -> None:
        """``frame_size`` is (width, height); ``yaw_offset_rad`` adds to the calibration's."""
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.band = band
        self.calibration = calibration.for_frame(*self.frame_size)
        self.yaw_offset_rad = yaw_offset_rad
        self.input_shape = (self.frame_size[1], self.frame_size[0], 3)
        layers = _layers(self.calibration, self.frame_size, band, yaw_offset_rad)
        self._build(layers)

    def _build(self, lay: _Layers) -> None:
        w0, w1 = lay.weight
        primary = w1 > w0
        seen = (w0 > 0) | (w1 > 0)
        pick = lambda a, b: np.where(primary, b, a)  # noqa: E731 - primary lens's value
        other = lambda a, b: np.where(primary, a, b)  # noqa: E731 - the other lens's value
        px = np.where(seen, pick(*lay.x), OUTSIDE)
        py = np.where(seen, pick(*lay.y), OUTSIDE)
        map1, map2 = _fixed(px, py)
        h, w = px.shape
        self._tiles = [
            (slice(r, r + TILE), slice(c, c + TILE), np.ascontiguousarray(map1[r : r + TILE, c : c + TILE]),
             np.ascontiguousarray(map2[r : r + TILE, c : c + TILE]))
            for r in range(0, h, TILE) for c in range(0, w, TILE)
        ]  # fmt: skip
        w_p, w_s = pick(w0, w1), other(w0, w1)
        g_p, g_s = pick(*lay.gain), other(*lay.gain)
        e_p, e_s = (w_p * g_p).astype(np.float32), (w_s * g_s).astype(np.float32)
        mixed = w_s > MIN_WEIGHT
        sx, sy = other(*lay.x), other(*lay.y)
        self._strips: list[_Strip] = []
        for r, c in _rectangles(mixed):
            m1, m2 = _fixed(np.where(mixed[r, c], sx[r, c], OUTSIDE), np.where(mixed[r, c], sy[r, c], OUTSIDE))
            es = np.where(mixed[r, c], e_s[r, c], 0.0).astype(np.float32)
            self._strips.append(
                _Strip(r, c, m1, m2, np.ascontiguousarray(e_p[r, c]), es, np.empty((*es.shape, 3), np.uint8))
            )
        #: Fraction of band pixels that are blended from both lenses.
        self.overlap_fraction = float(sum(s.w_secondary.size for s in self._strips)) / w0.size
        self._gain: np.ndarray | None = None
        self._gain_scale = 1.0
        if self.calibration.has_vignetting:
            # blendLinear normalises by e_p + e_s; the gain multiply restores that sum.
            total = np.where(mixed, e_p + e_s, e_p)
            shift = int(np.clip(math.floor(math.log2(255.0 / max(float(total.max()), 1e-6))), 0, 15))
            fixed = np.clip(np.rint(total * (1 << shift)), 0, 255).astype(np.uint8)
            self._gain = np.ascontiguousarray(np.repeat(fixed[:, :, None], 3, axis=2))
            self._gain_scale = 1.0 / (1 << shift)

    def check(self, frame: np.ndarray) -> None:
        if frame.shape != self.input_shape or frame.dtype != np.uint8:
            raise FrameSizeError(
                f"frame {frame.shape} {frame.dtype}, stitcher built for {self.input_shape} uint8"
            )

    def __call__(self, frame: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The band (H, W, 3) uint8 of one dual-fisheye frame; ``out`` is reused if given."""
        self.check(frame)
        band = _band_out(out, self.band)
        for rows, cols, m1, m2 in self._tiles:
            cv2.remap(frame, m1, m2, cv2.INTER_LINEAR, dst=band[rows, cols], borderMode=cv2.BORDER_CONSTANT)
        for s in self._strips:
            secondary = cv2.remap(frame, s.map1, s.map2, cv2.INTER_LINEAR, dst=s.scratch, borderMode=cv2.BORDER_CONSTANT)
            view = band[s.rows, s.cols]
            cv2.blendLinear(view, secondary, s.w_primary, s.w_secondary, dst=view)
        if self._gain is not None:
            cv2.multiply(band, self._gain, dst=band, scale=self._gain_scale)
        return band

    def reference(self, frame: np.ndarray) -> np.ndarray:
        """The same band in floating point (float maps, float blend): slow, for tests."""
        self.check(frame)
        lay = _layers(self.calibration, self.frame_size, self.band, self.yaw_offset_rad)
        acc = np.zeros(self.band.shape, np.float64)
        for k in range(2):
            img = cv2.remap(
                frame, lay.x[k].astype(np.float32), lay.y[k].astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
            acc += img * (lay.weight[k] * lay.gain[k])[:, :, None]
        return np.clip(np.rint(acc), 0, 255).astype(np.uint8)


class EquirectResampler:
    """Equirectangular input (a 360° panorama, or a band of one) to the band: one remap.

    The input covers 360° across its width, centre column facing the
    camera's front and columns growing clockwise (the band's own convention),
    with square pixels centred on the horizon: a 2:1 panorama spans ±90° of
    latitude, a 4:1 band ±45° (so the service's own recordings play back).
    Latitudes beyond the input repeat its top or bottom row.
    """

    kind = "equirect"

    def __init__(self, frame_size: tuple[int, int], band: BandGeometry = BandGeometry(), yaw_offset_rad: float = 0.0) -> None:
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.band = band
        self.input_shape = (self.frame_size[1], self.frame_size[0], 3)
        w_in, h_in = self.frame_size
        yaw, lat = band.grid()
        cam_yaw = wrap_angle(yaw - yaw_offset_rad)
        x = np.mod((np.pi - cam_yaw) * w_in / (2 * np.pi) - 0.5, w_in)
        y = np.clip(h_in / 2 - lat * w_in / (2 * np.pi) - 0.5, 0, h_in - 1)
        self._map1, self._map2 = _fixed(x, y)

    def check(self, frame: np.ndarray) -> None:
        if frame.shape != self.input_shape or frame.dtype != np.uint8:
            raise FrameSizeError(f"frame {frame.shape} {frame.dtype}, resampler built for {self.input_shape} uint8")

    def __call__(self, frame: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        self.check(frame)
        return cv2.remap(frame, self._map1, self._map2, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_WRAP)


class Passthrough:
    """A source that already renders the band at the output size (the synthetic one)."""

    kind = "band"

    def __init__(self, band: BandGeometry) -> None:
        self.band = band
        self.input_shape = band.shape

    def check(self, frame: np.ndarray) -> None:
        if frame.shape != self.input_shape or frame.dtype != np.uint8:
            raise FrameSizeError(f"frame {frame.shape} {frame.dtype}, expected the band {self.input_shape} uint8")

    def __call__(self, frame: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        self.check(frame)
        if out is None:
            return frame
        np.copyto(out, frame)
        return out


def band_maker(
    kind: str, calibration: Calibration, frame_size: tuple[int, int], band: BandGeometry, yaw_offset_rad: float = 0.0
) -> FisheyeStitcher | EquirectResampler | Passthrough:
    """What turns frames of ``kind`` (fisheye, equirect or band) and ``frame_size`` into the band.

    ``yaw_offset_rad`` adds to the calibration's, for fisheye and equirect input alike.
    """
    if kind == "fisheye":
        return FisheyeStitcher(calibration, frame_size, band, yaw_offset_rad)
    if kind == "equirect":
        return EquirectResampler(frame_size, band, calibration.yaw_offset_rad + yaw_offset_rad)
    if kind == "band":
        return Passthrough(band)
    raise ValueError(f"input kind {kind!r}: fisheye, equirect or band")


def render_dual_fisheye(panorama: np.ndarray, calibration: Calibration, frame_size: tuple[int, int]) -> np.ndarray:
    """What the camera would see of an equirectangular ``panorama`` (robot frame, 2:1).

    The inverse of stitching with the same model, vignetting applied: for
    benchmarks, demos and practising calibration. (The tests use their own,
    independent forward model.) A pixel inside both circles shows the first lens.
    """
    w, h = frame_size
    cal = calibration.for_frame(w, h)
    ph, pw = panorama.shape[:2]
    out = np.zeros((h, w, panorama.shape[2]), np.uint8)
    claimed = np.zeros((h, w), bool)
    for lens in cal.lenses:
        assert lens.centre_px is not None and lens.radius_px is not None
        (cx, cy), radius = lens.centre_px, lens.radius_px
        x0, x1 = max(int(cx - radius), 0), min(int(cx + radius) + 2, w)
        y0, y1 = max(int(cy - radius), 0), min(int(cy + radius) + 2, h)
        if x0 >= x1 or y0 >= y1:
            continue
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        r = np.hypot(xs - cx, ys - cy)
        inside = (r <= radius) & ~claimed[y0:y1, x0:x1]
        d = lens.unproject(xs, ys)
        yaw = np.arctan2(d[..., 1], d[..., 0]) + cal.yaw_offset_rad
        lat = np.arcsin(np.clip(d[..., 2], -1, 1))
        px = np.mod((np.pi - wrap_angle(yaw)) * pw / (2 * np.pi) - 0.5, pw).astype(np.float32)
        py = np.clip((np.pi / 2 - lat) * ph / np.pi - 0.5, 0, ph - 1).astype(np.float32)
        vals = cv2.remap(panorama, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).astype(np.float32)
        if lens.has_vignetting:
            vals *= np.polynomial.polynomial.polyval(np.clip(r / radius, 0, 1), lens.vignetting)[..., None].astype(np.float32)
        view = out[y0:y1, x0:x1]
        view[inside] = np.clip(np.rint(vals[inside]), 0, 255).astype(np.uint8)
        claimed[y0:y1, x0:x1] |= inside
    return out
