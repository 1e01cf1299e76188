"""Camera stitching on synthetic data: round trips, vignetting, alignment, conventions.

The dual-fisheye frames are rendered by a forward model written here, apart
from the service's: a scene given as a function of direction (robot frame,
REP-103) is looked at through two equidistant lenses, so the band it should
stitch back to is known exactly.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.sectors import column_yaw
from services.camera import calibrate
from services.camera.align import ControlPoints, fit_warps
from services.camera.calibration import Calibration, CalibrationError, Lens
from services.camera.stitch import TILE, BandGeometry, EquirectResampler, FisheyeStitcher, FrameSizeError, render_dual_fisheye

FRAME = (1472, 736)  # the Insta360 Air's smallest mode
BAND = BandGeometry(1000, 250)  # rows 125..374 of a 1000x500 panorama: latitude ±45°
SECTOR = 2 * math.pi / 8


# ---------------------------------------------------------------------------------------
# The test's own forward model
# ---------------------------------------------------------------------------------------


def rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: ``v`` rotated by ``angle`` about unit ``axis`` (right-handed)."""
    axis = axis / np.linalg.norm(axis)
    return v * math.cos(angle) + np.cross(axis, v) * math.sin(angle) + axis * (axis @ v) * (1 - math.cos(angle))


def true_lens(index: int, frame=FRAME, d_yaw=0.0, d_roll=0.0, radius_scale=1.0, fov_deg=210.0):
    """(centre, radius, half_fov, axis, right, down) of an Air lens, optionally misaligned."""
    w, h = frame
    if index == 0:  # front, left half: looks along +x; image right is the robot's right (−y)
        axis, right, down = np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), np.array([0, 0, -1.0])
        centre = ((w / 2 - 1) / 2, (h - 1) / 2)
    else:  # rear, right half: looks along −x; image right is the robot's left (+y)
        axis, right, down = np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, -1.0])
        centre = (w / 2 + (w / 2 - 1) / 2, (h - 1) / 2)
    z = np.array([0, 0, 1.0])
    axis, right, down = (rotate(v, z, d_yaw) for v in (axis, right, down))
    right, down = (rotate(v, axis, d_roll) for v in (right, down))
    return centre, h / 2 * radius_scale, math.radians(fov_deg) / 2, axis, right, down


def to_fisheye(lens, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where direction(s) ``d`` (..., 3) land in the image of ``lens`` (equidistant)."""
    (cx, cy), radius, half, axis, right, down = lens
    x, y, z = d @ right, d @ down, d @ axis
    theta = np.arctan2(np.hypot(x, y), z)
    s = radius * theta / half / np.maximum(np.hypot(x, y), 1e-12)
    return cx + s * x, cy + s * y


def from_fisheye(lens, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    (cx, cy), radius, half, axis, right, down = lens
    dx, dy = px - cx, py - cy
    r = np.hypot(dx, dy)
    theta = r / radius * half
    k = np.sin(theta) / np.maximum(r, 1e-12)
    return (k * dx)[..., None] * right + (k * dy)[..., None] * down + np.cos(theta)[..., None] * axis


def render(scene, lenses, frame=FRAME, mount_yaw=0.0, vignetting=(1.0,)) -> np.ndarray:
    """The dual-fisheye BGR frame of ``scene(yaw, lat) -> (..., 3)``; black outside the circles."""
    w, h = frame
    py, px = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.zeros((h, w, 3))
    for k, lens in enumerate(lenses):
        (cx, cy), radius = lens[0], lens[1]
        half = (px >= w / 2) if k else (px < w / 2)
        inside = half & (np.hypot(px - cx, py - cy) <= radius)
        d = from_fisheye(lens, px[inside], py[inside])
        yaw = np.arctan2(d[:, 1], d[:, 0]) + mount_yaw  # camera frame → robot frame
        lat = np.arcsin(np.clip(d[:, 2], -1, 1))
        rho = np.hypot(px[inside] - cx, py[inside] - cy) / radius
        out[inside] = scene(yaw, lat) * np.polynomial.polynomial.polyval(rho, vignetting)[:, None]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def band_angles(band: BandGeometry) -> tuple[np.ndarray, np.ndarray]:
    """The design's convention, spelled out: yaw(u) = π − 2π(u + 0.5)/W; square pixels."""
    u = np.arange(band.width)
    v = band.row_start + np.arange(band.height)
    yaw = np.pi - 2 * np.pi * (u + 0.5) / band.width
    lat = np.pi / 2 - (v + 0.5) * 2 * np.pi / band.width
    return np.meshgrid(yaw, lat)


def textured_scene(yaw: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Smooth colour waves on the sphere (no seam at ±π), plus finer texture."""
    d = np.stack([np.cos(lat) * np.cos(yaw), np.cos(lat) * np.sin(yaw), np.sin(lat)], axis=-1)
    n = np.array([[0.3, 0.9, 0.3], [0.8, -0.2, 0.55], [-0.5, 0.4, 0.77]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    coarse = np.sin(5.0 * (d @ n.T) + np.array([0.0, 1.0, 2.0]))
    fine = np.sin(17.0 * (d @ n[[1, 2, 0]].T))
    finer = np.sin(40.0 * (d @ n[[2, 0, 1]].T))  # a 9° wavelength: 25 band columns
    return 128 + 70 * coarse + 25 * fine + 20 * finer


def marker_scene(yaw0: float, sigma_rad: float = math.radians(1.5)):
    def scene(yaw: np.ndarray, lat: np.ndarray) -> np.ndarray:
        c = np.cos(lat) * np.cos(yaw - yaw0)  # cosine of the angle to the marker (on the horizon)
        ang = np.arccos(np.clip(c, -1, 1))
        return (20 + 235 * np.exp(-0.5 * (ang / sigma_rad) ** 2))[..., None] * np.ones(3)

    return scene


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * math.log10(255**2 / max(mse, 1e-12))


def seam_columns(band: BandGeometry, half_width_rad: float = math.radians(20)) -> np.ndarray:
    yaw = np.pi - 2 * np.pi * (np.arange(band.width) + 0.5) / band.width
    return (np.abs(np.abs(yaw) - np.pi / 2) < half_width_rad)


def report(label: str, got: np.ndarray, want: np.ndarray, band: BandGeometry = BAND) -> tuple[float, float, float]:
    seam = seam_columns(band)
    figures = psnr(got, want), psnr(got[:, ~seam], want[:, ~seam]), psnr(got[:, seam], want[:, seam])
    print(f"{label}: PSNR {figures[0]:.1f} dB (outside seams {figures[1]:.1f}, in seams {figures[2]:.1f})")
    return figures


@pytest.fixture(scope="module")
def truth() -> np.ndarray:
    return np.clip(np.rint(textured_scene(*band_angles(BAND))), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------------------


def test_ideal_air_round_trip(truth):
    frame = render(textured_scene, [true_lens(0), true_lens(1)])
    band = FisheyeStitcher(Calibration(), FRAME, BAND)(frame)
    assert band.shape == (250, 1000, 3) and band.dtype == np.uint8
    whole, outside, seams = report("ideal", band, truth)
    # A half-pixel error anywhere in the maps costs ~8 dB here; the seams blend two
    # lenses near their circles' edges and get the same tolerance.
    assert outside > 51.0
    assert seams > 50.0


def test_vignetting_is_compensated_through_the_calibration(truth):
    v = (1.0, 0.0, -0.25, 0.0, -0.12)  # the rim at 63 % of the centre's brightness
    frame = render(textured_scene, [true_lens(0), true_lens(1)], vignetting=v)
    plain = FisheyeStitcher(Calibration(), FRAME, BAND)(frame)
    cal = Calibration(lenses=(Lens("front", vignetting=v), Lens("rear", yaw_rad=math.pi, vignetting=v)))
    stitcher = FisheyeStitcher(cal, FRAME, BAND)
    fixed = stitcher(frame)
    _, _, seams_plain = report("vignetted, not compensated", plain, truth)
    whole, outside, seams = report("vignetted, compensated", fixed, truth)
    assert outside > 48.0 and seams > 47.0
    assert seams > seams_plain + 20.0  # the rims are where vignetting bites
    # the fixed-point fast path is the float formula, to rounding
    diff = np.abs(stitcher.reference(frame).astype(int) - fixed)
    assert diff.max() <= 3 and diff.mean() < 0.5, (diff.max(), diff.mean())


def test_vignetting_fitted_from_a_flat_field_with_calibrate(tmp_path):
    import cv2

    v = (1.0, 0.0, -0.3, 0.0, -0.1)
    flat = render(lambda yaw, lat: np.full(yaw.shape + (3,), 230.0), [true_lens(0), true_lens(1)], vignetting=v)
    cv2.imwrite(str(tmp_path / "flat.png"), flat)
    assert calibrate.main(["vignetting", str(tmp_path / "flat.png"), "--out", str(tmp_path / "cal.json")]) == 0
    cal = Calibration.load(tmp_path / "cal.json")
    rho = np.linspace(0, 0.98, 50)
    for lens in cal.lenses:
        fitted = np.polynomial.polynomial.polyval(rho, lens.vignetting)
        assert np.abs(fitted - np.polynomial.polynomial.polyval(rho, v)).max() < 0.01
    assert cal.lenses[1].yaw_rad == pytest.approx(math.pi)  # the rest of the calibration is kept


def control_points(true_rear, n: int = 24, width: int = 1024, seed: int = 1) -> ControlPoints:
    """What a user would mark: scene points in both overlaps, seen through the true lenses,
    located in the unwarped images of the *nominal* model (which is what those images show)."""
    rng = np.random.default_rng(seed)
    side = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    yaw = side * np.pi / 2 + rng.uniform(-0.15, 0.15, n)
    lat = rng.uniform(-0.7, 0.7, n)
    d = np.stack([np.cos(lat) * np.cos(yaw), np.cos(lat) * np.sin(yaw), np.sin(lat)], axis=1)
    pairs = []
    nominal = [true_lens(0), true_lens(1)]
    seen = [to_fisheye(true_lens(0), d), to_fisheye(true_rear, d)]
    for k in range(2):
        dn = from_fisheye(nominal[k], *seen[k])
        lam = np.arctan2(dn[:, 1], dn[:, 0]) - (0.0 if k == 0 else np.pi)
        lam = np.mod(lam + np.pi, 2 * np.pi) - np.pi
        la = np.arcsin(np.clip(dn[:, 2], -1, 1))
        pairs.append(np.stack([(np.pi - lam) * width / (2 * np.pi) - 0.5, (np.pi / 2 - la) * width / (2 * np.pi) - 0.5], 1))
    return ControlPoints(width, tuple((tuple(f), tuple(r)) for f, r in zip(pairs[0].tolist(), pairs[1].tolist())))


@pytest.mark.parametrize("model", ["affine", "homography"])
def test_misalignment_is_corrected_by_a_fitted_calibration(truth, tmp_path, model):
    rear = true_lens(1, d_yaw=math.radians(1.5), d_roll=math.radians(1.0), radius_scale=1.01)
    frame = render(textured_scene, [true_lens(0), rear])
    naive = FisheyeStitcher(Calibration(), FRAME, BAND)(frame)
    _, _, seams_naive = report("misaligned, default calibration", naive, truth)

    # The user's path: points file → `calibrate fit` → calibration file → the service loads it.
    control_points(rear).save(tmp_path / "points.json")
    out = tmp_path / "calibration.json"
    assert calibrate.main(["fit", str(tmp_path / "points.json"), "--model", model, "--out", str(out)]) == 0
    cal = Calibration.load(out)
    assert cal.lenses[0].warp == ((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0))  # the front is the reference
    fixed = FisheyeStitcher(cal, FRAME, BAND)(frame)
    _, outside, seams = report(f"misaligned, fitted {model} calibration", fixed, truth)
    assert seams > seams_naive + 15.0
    # Fitted on the overlap, the warp is only close to the lens's error at the rear lens's centre.
    assert seams > 46.0 and outside > 40.0


def test_fit_residuals_drop_and_bad_points_are_refused():
    rear = true_lens(1, d_yaw=math.radians(2.0))
    pts = control_points(rear, n=12)
    cal, rep = fit_warps(Calibration(), pts, reference="midpoint")
    assert np.median(rep.before_deg) == pytest.approx(2.0, abs=0.3)
    assert rep.after_deg.max() < 0.1
    assert cal.lenses[0].warp != cal.lenses[1].warp  # both moved half way
    with pytest.raises(CalibrationError, match="at least 3"):
        fit_warps(Calibration(), ControlPoints(1024, pts.pairs[:2]))
    with pytest.raises(CalibrationError, match="at least 4"):
        fit_warps(Calibration(), ControlPoints(1024, pts.pairs[:3]), model="homography")


# ---------------------------------------------------------------------------------------
# Conventions
# ---------------------------------------------------------------------------------------


def marker_column(band: np.ndarray) -> float:
    """Circular centroid of the brightest column region."""
    profile = band.astype(np.float64).mean(axis=(0, 2))
    profile = np.clip(profile - np.median(profile), 0, None)
    w = band.shape[1]
    ang = 2 * np.pi * np.arange(w) / w
    c = np.angle(np.sum(profile * np.exp(1j * ang)))
    return float(np.mod(c, 2 * np.pi) * w / (2 * np.pi))


@pytest.mark.parametrize("mount_yaw", [0.0, 0.5])
@pytest.mark.parametrize("where,psi", [("front", 0.0), ("left", math.pi / 2), ("right", -math.pi / 2), ("behind", math.pi)])
def test_a_marker_at_yaw_psi_lands_at_the_column_facing_psi(where, psi, mount_yaw):
    frame_size, band = (736, 368), BandGeometry(800, 200)
    # A camera whose front lens faces robot yaw `mount_yaw` sees the robot-frame scene rotated.
    frame = render(marker_scene(psi), [true_lens(0, frame_size), true_lens(1, frame_size)], frame_size, mount_yaw)
    got = FisheyeStitcher(Calibration(yaw_offset_rad=mount_yaw), frame_size, band)(frame)
    u = marker_column(got)
    err = abs(math.remainder(column_yaw(u, band.width) - psi, 2 * math.pi))
    assert err < SECTOR / 20, f"{where}: marker at column {u:.1f} faces {column_yaw(u, band.width):.3f} rad, not {psi:.3f}"
    if where == "behind":  # split across the two edges
        assert got[:, :5].max() > 200 and got[:, -5:].max() > 200


def test_default_calibration_describes_an_ideal_air():
    cal = Calibration().for_frame(3008, 1504)
    front, rear = cal.lenses
    assert front.centre_px == (751.5, 751.5) and rear.centre_px == (2255.5, 751.5)
    assert front.radius_px == rear.radius_px == 752
    assert front.fov_rad == pytest.approx(math.radians(210))
    left_front = np.array([math.cos(0.8), math.sin(0.8), 0.0])
    x, y, _ = front.project(left_front)
    assert x < front.centre_px[0] and y == pytest.approx(front.centre_px[1])  # left of centre
    x, y, _ = front.project(np.array([math.cos(0.3), 0.0, math.sin(0.3)]))
    assert y < front.centre_px[1]  # image up = world up
    x, _, _ = rear.project(np.array([-math.cos(0.8), math.sin(0.8), 0.0]))
    assert x > rear.centre_px[0]  # the rear lens looks back: the robot's left is on its right
    # the test's forward model and the service's agree on every pixel position
    d = from_fisheye(true_lens(0, (3008, 1504)), np.array([100.0, 700.0, 1400.0]), np.array([751.5, 80.0, 1200.0]))
    px, py, _ = front.project(d)
    assert np.allclose(px, [100, 700, 1400]) and np.allclose(py, [751.5, 80, 1200])


def test_equirect_input_is_resampled_with_the_yaw_offset():
    band = BandGeometry(800, 200)
    pano = np.clip(np.rint(textured_scene(*band_angles(BandGeometry(800, 400, 0)))), 0, 255).astype(np.uint8)
    assert np.abs(EquirectResampler((800, 400), band)(pano).astype(int) - pano[100:300]).max() <= 1
    # a recorded band (4:1, latitude ±45°) plays back as itself
    same = pano[100:300].copy()
    assert np.abs(EquirectResampler((800, 200), band)(same).astype(int) - same).max() <= 1
    # a camera whose front faces robot yaw +0.5 rad: its centre column lands at the column facing +0.5
    marker = np.zeros((400, 800, 3), np.uint8)
    marker[190:210, 398:402] = 255
    got = EquirectResampler((800, 400), band, yaw_offset_rad=0.5)(marker)
    assert abs(column_yaw(marker_column(got), 800) - 0.5) < SECTOR / 20


def test_wrong_frames_are_refused_and_the_renderer_round_trips(truth):
    st = FisheyeStitcher(Calibration(), FRAME, BAND)
    with pytest.raises(FrameSizeError):
        st(np.zeros((100, 200, 3), np.uint8))
    with pytest.raises(FrameSizeError):
        st(np.zeros((736, 1472, 3), np.float32))
    # the service's own renderer (benchmarks, demos) is the stitcher's inverse
    pano = np.clip(np.rint(textured_scene(*band_angles(BandGeometry(1000, 500, 0)))), 0, 255).astype(np.uint8)
    frame = render_dual_fisheye(pano, Calibration(), FRAME)
    assert psnr(st(frame), truth) > 35.0


def test_the_band_is_remapped_in_tiles_that_cover_it_exactly():
    # a band whose sides are no multiple of the tile: partial tiles at the right and the bottom
    band = BandGeometry(1030, 270)
    assert band.width % TILE and band.height % TILE
    v = (1.0, 0.0, -0.25, 0.0, -0.12)
    cal = Calibration(lenses=(Lens("front", vignetting=v), Lens("rear", yaw_rad=math.pi, vignetting=v)))
    frame = render(textured_scene, [true_lens(0), true_lens(1)], vignetting=v)
    stitcher = FisheyeStitcher(cal, FRAME, band)
    out = np.full(band.shape, 255, np.uint8)  # a pixel no tile wrote would stay white
    assert stitcher(frame, out) is out
    diff = np.abs(stitcher.reference(frame).astype(int) - out)
    assert diff.max() <= 3 and diff.mean() < 0.5, (diff.max(), diff.mean())
    assert np.array_equal(stitcher(frame), out)  # without ``out``: a new band, the same pixels
    with pytest.raises(ValueError, match="the band is"):
        stitcher(frame, np.empty((band.height, band.width + 1, 3), np.uint8))


def test_calibration_file_round_trip_scaling_and_errors(tmp_path):
    cal = Calibration(
        lenses=(
            Lens("front", centre_px=(751.5, 751.5), radius_px=750.0, vignetting=(1.0, 0.0, -0.2)),
            Lens("rear", centre_px=(2255.5, 752.5), radius_px=748.0, yaw_rad=math.pi, roll_rad=0.01,
                 warp=((1.0, 0.0, 0.01), (0.0, 1.0, 0.0))),
        ),
        yaw_offset_rad=0.1,
        frame_size_px=(3008, 1504),
    )
    cal.save(tmp_path / "cal.json")
    back = Calibration.load(tmp_path / "cal.json")
    assert back == cal
    small = back.for_frame(1472, 736)  # the same camera in its small mode
    assert small.lenses[0].centre_px == pytest.approx(((751.5 + 0.5) * 1472 / 3008 - 0.5,) * 2)
    assert small.lenses[1].radius_px == pytest.approx(748.0 * 1472 / 3008)
    # a file may hold only what differs from the ideal Air
    (tmp_path / "partial.json").write_text(json.dumps({"lenses": [{"vignetting": [1, 0, -0.3]}, {}]}))
    part = Calibration.load(tmp_path / "partial.json").for_frame(1472, 736)
    assert part.lenses[1].yaw_rad == pytest.approx(math.pi) and part.lenses[1].centre_px == (1103.5, 367.5)
    for obj, field in [
        ({"lenses": [{"radius_px": -3}, {}]}, "radius_px"),
        ({"lenses": [{}, {"vignetting": [1, -2]}]}, "vignetting"),
        ({"lenses": [{"warp": [[0, 0, 0], [0, 0, 0]]}, {}]}, "warp"),
        ({"lenses": [{"focal": 3}, {}]}, "focal"),
        ({"yaw_offset_rad": "north"}, "yaw_offset_rad"),
        ({"lenses": [{}]}, "lenses"),
    ]:
        (tmp_path / "bad.json").write_text(json.dumps(obj))
        with pytest.raises(CalibrationError, match=field):
            Calibration.load(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid"):
        Calibration.load(tmp_path / "broken.json")
    with pytest.raises(CalibrationError, match="another aspect"):
        cal.for_frame(2000, 1500)
    pytest.importorskip("yaml")
    cal.save(tmp_path / "cal.yaml")
    assert Calibration.load(tmp_path / "cal.yaml") == cal


def test_calibrate_commands_unwarp_and_stitch_a_frame(tmp_path, capsys):
    import cv2

    frame = render(textured_scene, [true_lens(0), true_lens(1)])
    cv2.imwrite(str(tmp_path / "frame.png"), frame)
    assert calibrate.main(["unwarp", str(tmp_path / "frame.png"), "--out", str(tmp_path / "cal"), "--width", "512"]) == 0
    front, rear = (cv2.imread(str(tmp_path / "cal" / f"{n}.png")) for n in ("front", "rear"))
    assert front.shape == rear.shape == (256, 512, 3)
    # each unwarped image is the scene around its lens's axis, in lens-local angles
    lam, lat = band_angles(BandGeometry(512, 256, 0))
    for img, axis_yaw in ((front, 0.0), (rear, math.pi)):
        want = np.clip(np.rint(textured_scene(lam + axis_yaw, lat)), 0, 255)
        core = np.abs(lam) < math.radians(80)
        assert psnr(img[core], want[core]) > 40.0
    assert ControlPoints.load(tmp_path / "cal" / "points.json").pairs == ()  # a template to fill in
    assert calibrate.main(["fit", str(tmp_path / "cal" / "points.json"), "--out", str(tmp_path / "c.json")]) == 2
    assert "no control-point pairs" in capsys.readouterr().err
    assert calibrate.main(["stitch", str(tmp_path / "frame.png"), "--out", str(tmp_path / "band.png"), "--width", "800", "--height", "200"]) == 0
    assert cv2.imread(str(tmp_path / "band.png")).shape == (200, 800, 3)
    assert calibrate.main(["stitch", str(tmp_path / "nope.png"), "--out", str(tmp_path / "b.png")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_the_blend_ramp_spans_its_width_and_no_more():
    from services.camera.stitch import blend_weights, default_blend_width

    width = 0.2
    m1 = np.full(7, 0.3)
    m0 = m1 + np.array([-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3])
    w0, w1 = blend_weights(m0, m1, width)
    # 0.5 on the seam (equal margins), linear in the margin difference, reaching 0 and 1 at ±width
    assert w0.tolist() == pytest.approx([0.0, 0.0, 0.25, 0.5, 0.75, 1.0, 1.0])
    assert (w0 + w1).tolist() == pytest.approx([1.0] * 7)
    # The default ramp is the whole overlap: mean field of view − π.
    cal = Calibration()
    fov = (cal.lenses[0].fov_rad + cal.lenses[1].fov_rad) / 2
    assert default_blend_width(cal) == pytest.approx(fov - math.pi)
    # In a stitched band the blended area grows with the ramp's width.
    narrow = FisheyeStitcher(Calibration(blend_width_rad=0.02), FRAME, BAND).overlap_fraction
    wide = FisheyeStitcher(Calibration(blend_width_rad=default_blend_width(cal)), FRAME, BAND).overlap_fraction
    assert 0.0 < narrow < 0.5 * wide
