"""``python -m services.camera calibrate``: make and check a calibration file.

    calibrate unwarp FRAME --out DIR       each lens's unwarped image (DIR/front.png, DIR/rear.png)
                                           and a control-point template (DIR/points.json)
    calibrate fit POINTS --out FILE        fit the alignment warps to the marked pairs and write
                                           the calibration (JSON, or YAML with PyYAML)
    calibrate vignetting FLAT --out FILE   fit each lens's vignetting polynomial to a flat-field frame
                                           (an evenly lit white surface) and write the calibration
    calibrate stitch FRAME --out BAND.png  stitch one frame with a calibration, to look at the seams

FRAME is an image (or the first frame of a video) from the camera, e.g. saved
from ``frames/fisheye`` or with ``ffmpeg -f v4l2 -input_format mjpeg
-video_size 3008x1504 -i /dev/video0 -frames:v 1 frame.jpg``. Each command
takes ``--calibration FILE`` to start from (default: an ideal Insta360 Air).
The walk-through is in docs/camera.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from common.cliparse import Command, Parser
from services.camera.align import MODELS, REFERENCES, ControlPoints, fit_warps, unwarp
from services.camera.calibration import LENS_NAMES, Calibration, CalibrationError, fit_vignetting
from services.camera.stitch import BandGeometry, band_maker


class CalibrateError(RuntimeError):
    """A user-facing failure: printed as one line, exit status 2."""


def read_frame(path: str) -> np.ndarray:
    """An image file, or a video's first frame, as BGR."""
    if not Path(path).is_file():
        raise CalibrateError(f"{path}: no such file")
    frame = cv2.imread(path, cv2.IMREAD_COLOR)
    if frame is None:
        cap = cv2.VideoCapture(path)
        ok, frame = cap.read()
        cap.release()
        if not ok or frame is None:
            raise CalibrateError(f"{path}: neither an image nor a video OpenCV can read")
    return frame


def _calibration(args: argparse.Namespace) -> Calibration:
    return Calibration.load(args.calibration) if args.calibration else Calibration()


def _write_image(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise CalibrateError(f"{path}: cannot write (unknown image extension?)")


def cmd_unwarp(args: argparse.Namespace) -> int:
    frame = read_frame(args.frame)
    cal = _calibration(args)
    out = Path(args.out)
    for k, name in enumerate(LENS_NAMES):
        _write_image(out / f"{name}.png", unwarp(frame, cal, k, args.width))
    template = {
        "image_width": args.width,
        "help": (
            "Mark the same scene point in front.png and rear.png, in the overlaps near the left and right "
            "quarters of each image, on both sides and at several heights; pixel coordinates (x right, y down)."
        ),
        "pairs": [],
    }
    points = out / "points.json"
    if not points.exists():
        points.write_text(json.dumps(template, indent=2) + "\n")
    print(f"wrote {out / 'front.png'}, {out / 'rear.png'} ({args.width}x{args.width // 2}) and {points}")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    cal = _calibration(args)
    points = ControlPoints.load(args.points)
    fitted, report = fit_warps(cal, points, model=args.model, reference=args.reference)
    fitted.save(args.out)
    print(report.summary())
    for i, (b, a) in enumerate(zip(report.before_deg, report.after_deg)):
        print(f"  pair {i:3d}: {b:7.3f} deg -> {a:7.3f} deg")
    print(f"wrote {args.out}")
    return 0


def cmd_vignetting(args: argparse.Namespace) -> int:
    frame = read_frame(args.frame)
    cal = _calibration(args)
    resolved = cal.for_frame(frame.shape[1], frame.shape[0])
    lenses = []
    for lens, placed in zip(cal.lenses, resolved.lenses):
        coeffs = fit_vignetting(frame, placed, degree=args.degree)
        rim = float(np.polynomial.polynomial.polyval(0.98, coeffs))
        print(f"{lens.name}: V(rho) = {' '.join(f'{c:+.4f}' for c in coeffs)} (rim at {rim:.0%} of the centre)")
        lenses.append(dataclasses.replace(lens, vignetting=coeffs))
    cal.replace(lenses=tuple(lenses)).save(args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_stitch(args: argparse.Namespace) -> int:
    frame = read_frame(args.frame)
    cal = _calibration(args)
    band = BandGeometry(args.width, args.height, None if args.row_start < 0 else args.row_start)
    maker = band_maker(args.input, cal, (frame.shape[1], frame.shape[0]), band, args.yaw_offset_rad)
    _write_image(Path(args.out), maker(frame))
    print(f"wrote {args.out} ({band.width}x{band.height}, rows {band.row_start}..{band.row_start + band.height - 1})")  # type: ignore[operator]
    return 0


def build_parser(prog: str = "python -m services.camera calibrate") -> argparse.ArgumentParser:
    parser = Parser(prog=prog, description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    def with_calibration(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
        p.add_argument("--calibration", metavar="FILE", help="calibration to start from (default: an ideal Insta360 Air)")
        return p

    p = with_calibration(sub.add_parser("unwarp", help="each lens's unwarped image, to mark control points in"))
    p.add_argument("frame", help="a dual-fisheye frame (image, or a video's first frame)")
    p.add_argument("--out", default="calibration", help="folder for front.png, rear.png, points.json (default: calibration)")
    p.add_argument("--width", type=int, default=2048, help="width of the unwarped images (height = width/2)")
    p.set_defaults(run=cmd_unwarp)

    p = with_calibration(sub.add_parser("fit", help="fit the alignment warps and write the calibration"))
    p.add_argument("points", help="control points JSON (see 'unwarp')")
    p.add_argument("--out", required=True, help="calibration file to write (.json, or .yaml with PyYAML)")
    p.add_argument("--model", choices=MODELS, default="affine", help="warp per lens (default: affine)")
    p.add_argument(
        "--reference", choices=REFERENCES, default="front",
        help="front: warp only the rear lens onto the front (Ho & Budagavi); midpoint: both half way",
    )
    p.set_defaults(run=cmd_fit)

    p = with_calibration(sub.add_parser("vignetting", help="fit the vignetting polynomials to a flat-field frame"))
    p.add_argument("frame", help="a dual-fisheye frame of an evenly lit white surface filling both circles")
    p.add_argument("--out", required=True, help="calibration file to write")
    p.add_argument("--degree", type=int, default=4, help="polynomial degree in the normalised radius (default 4)")
    p.set_defaults(run=cmd_vignetting)

    p = with_calibration(sub.add_parser("stitch", help="stitch one frame, to check a calibration"))
    p.add_argument("frame", help="a dual-fisheye frame (or, with --input equirect, a panorama)")
    p.add_argument("--out", required=True, help="image to write, e.g. band.png")
    p.add_argument("--input", choices=("fisheye", "equirect"), default="fisheye")
    p.add_argument("--width", type=int, default=2000, help="band width (default 2000)")
    p.add_argument("--height", type=int, default=500, help="band height (default 500)")
    p.add_argument("--row-start", type=int, default=-1, help="first panorama row of the band (-1: centred)")
    p.add_argument("--yaw-offset-rad", type=float, default=0.0, help="added to the calibration's yaw_offset_rad")
    p.set_defaults(run=cmd_stitch)
    return parser


def main(argv: Sequence[str] | None = None, prog: str = "python -m services.camera calibrate") -> int:
    args = build_parser(prog).parse_args(argv)
    try:
        return args.run(args)
    except (CalibrateError, CalibrationError, ValueError) as exc:
        print(f"calibrate {args.command}: {exc}", file=sys.stderr)
        return 2


#: ``reflexnav calibrate`` (registered in pyproject.toml's ``reflexnav.commands`` entry points).
COMMAND = Command("calibrate", "make and check the camera's calibration file (python -m services.camera calibrate)", main)

if __name__ == "__main__":
    sys.exit(main())
