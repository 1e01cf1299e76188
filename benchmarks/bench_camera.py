"""Camera: stitching, JPEG encoding and the whole service path, on one core.

Figures (each a median over repeated runs after warm-up, ``cv2.setNumThreads(1)``):

* stitch alone, 3008x1504, 2176x1088 (the default mode) and 1472x736 dual fisheye → 2000x500 band, with a
  calibration that has vignetting and alignment warps (all four steps);
* decoding the camera's 3008x1504 MJPEG frame: libjpeg-turbo through
  simplejpeg (accurate, and fast DCT + upsampling, with the PSNR between
  them) against OpenCV's ``imdecode``, same run;
* encoding the band: JPEG q90 (across hosts), and the raw payload (one host:
  the band written straight into the bytes that travel, so only the header);
* the service from source to publish: a JPEG frame as the camera hands it
  over (still compressed), decoded, stitched into the payload, and put on a
  zenoh publisher whose subscriber sits behind a router in the same process
  (zenoh's own I/O threads are not pinned).

The scene is a synthetic panorama with texture, looked at through the
service's own lens model (``render_dual_fisheye``).
"""

from __future__ import annotations

import asyncio
import math
import tempfile
import threading
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import Row, median_time_s
from services.camera.calibration import Calibration, Lens
from common.messages import FrameBuffer, encode_jpeg
from services.camera.configuration_sources import ImagesConfig
from services.camera.service import Pipeline, Settings
from services.camera.sources import Grabbed, ImageSource, SourceContext
from services.camera.stitch import BandGeometry, FisheyeStitcher, render_dual_fisheye
from services.camera.synthetic import SyntheticBand

INPUTS = ((3008, 1504), (2176, 1088), (1472, 736))
SERVICE_INPUTS = ((3008, 1504), (2176, 1088))


def scene_panorama(width: int = 2000) -> np.ndarray:
    """A 2:1 BGR panorama: the synthetic sectors plus smooth noise, so JPEG has texture to chew."""
    base = SyntheticBand(width, width // 2).render(3.0)[:, :, ::-1].astype(np.float32)
    noise = cv2.GaussianBlur(np.random.default_rng(0).normal(0, 60, base.shape).astype(np.float32), (0, 0), 2.0)
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def realistic_calibration() -> Calibration:
    vignetting = (1.0, 0.0, -0.2, 0.0, -0.1)
    warp = ((1.002, 0.0, 0.004), (0.01, 0.998, -0.002), (0.0, 0.0, 1.0))
    return Calibration(
        lenses=(Lens("front", vignetting=vignetting), Lens("rear", yaw_rad=math.pi, vignetting=vignetting, warp=warp))
    )


def _decode_rows(frame: np.ndarray, repeats: int) -> list[Row]:
    import simplejpeg

    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 90])
    data = buf.tobytes()
    h, w = frame.shape[:2]
    out = np.empty((h, w, 3), np.uint8)
    accurate = lambda: simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=out)  # noqa: E731
    fast = lambda: simplejpeg.decode_jpeg(data, colorspace="RGB", fastdct=True, fastupsample=True, buffer=out)  # noqa: E731
    t_cv = median_time_s(lambda: cv2.imdecode(buf, cv2.IMREAD_COLOR), repeats=repeats)
    t_acc = median_time_s(accurate, repeats=repeats)
    t_fast = median_time_s(fast, repeats=repeats)
    a = simplejpeg.decode_jpeg(data, colorspace="RGB").astype(np.float64)
    b = simplejpeg.decode_jpeg(data, colorspace="RGB", fastdct=True, fastupsample=True).astype(np.float64)
    psnr = 10 * math.log10(255.0**2 / max(float(np.mean((a - b) ** 2)), 1e-12))
    note = f"{w}x{h} q90, {len(data) / 1e3:.0f} kB"
    return [
        *_rows(f"MJPEG decode {w}x{h}, OpenCV imdecode", t_cv, note),
        *_rows(f"MJPEG decode {w}x{h}, libjpeg-turbo accurate", t_acc, note),
        *_rows(f"MJPEG decode {w}x{h}, libjpeg-turbo fast DCT+upsampling", t_fast, f"{note}; {psnr:.1f} dB vs accurate"),
        Row("MJPEG decode: OpenCV / libjpeg-turbo fast", t_cv / t_fast, "x", "same run, same frame"),
    ]


def _rows(name: str, seconds: float, note: str) -> list[Row]:
    return [Row(f"{name}: ms/frame", seconds * 1e3, "ms", note), Row(f"{name}: frames/s", 1.0 / seconds, "fps", note)]


def run(quick: bool) -> list[Row]:
    cv2.setNumThreads(1)
    repeats = 10 if quick else 60
    pano = scene_panorama()
    cal = realistic_calibration()
    band = BandGeometry()
    frames = {size: render_dual_fisheye(pano, cal, size) for size in set(INPUTS + SERVICE_INPUTS)}
    rows: list[Row] = []
    out = np.empty(band.shape, np.uint8)

    for size in INPUTS:
        stitcher = FisheyeStitcher(cal, size, band)
        t = median_time_s(lambda: stitcher(frames[size], out), repeats=repeats * 2, warmup=5)
        note = f"{stitcher.overlap_fraction:.0%} of the band blended; vignetting + warps"
        rows += _rows(f"stitch {size[0]}x{size[1]} -> 2000x500", t, note)
    plain = FisheyeStitcher(Calibration(), INPUTS[0], band)
    t = median_time_s(lambda: plain(frames[INPUTS[0]], out), repeats=repeats * 2, warmup=5)
    rows += _rows("stitch 3008x1504 -> 2000x500, no vignetting", t, "ideal Air calibration: no gain multiply")

    rows += _decode_rows(frames[INPUTS[0]], repeats)
    stitched = FisheyeStitcher(cal, INPUTS[0], band)(frames[INPUTS[0]])
    size_kb = len(encode_jpeg(stitched, "bgr", 90)) / 1e3
    t = median_time_s(lambda: encode_jpeg(stitched, "bgr", 90), repeats=repeats)
    rows += _rows("JPEG encode q90 2000x500", t, f"{size_kb:.0f} kB per band")
    buffer = FrameBuffer(band.width, band.height, "bgr8")
    np.copyto(buffer.pixels, stitched)
    t = median_time_s(lambda: buffer.seal(seq=1, stamp_ns=1, source="bench"), repeats=repeats)
    rows.append(Row("raw payload 2000x500: seal (header only)", t * 1e3, "ms", "the band is written in place by the stitch"))

    rows += asyncio.run(_service_path(frames, repeats))
    return rows


async def _service_path(frames: dict[tuple[int, int], np.ndarray], repeats: int) -> list[Row]:
    """Source → publish per frame, over a real router on loopback (imports stay in the benchmark)."""
    from common.bus import ZenohBus
    from common.keys import Keys
    from common.zconfig import BusOptions, loopback_options, zenoh_config

    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    router = ZenohBus(zenoh_config(loopback_options(port, mode="router", listen=True)), keys=Keys())
    client = ZenohBus(zenoh_config(BusOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",))), keys=Keys(), shm=True)
    received = [0]
    lock = threading.Lock()

    def count(key: str, payload: bytes) -> None:
        with lock:
            received[0] += 1

    rows: list[Row] = []
    async with router, client:
        router.tap(router.keys.frames_equirect, count)
        pub = client.publisher(client.keys.frames_equirect)
        with tempfile.TemporaryDirectory() as tmp:
            for size in SERVICE_INPUTS:
                path = Path(tmp) / f"fisheye_{size[0]}.jpg"
                cv2.imwrite(str(path), frames[size], [cv2.IMWRITE_JPEG_QUALITY, 90])
                source = ImageSource(ImagesConfig(), str(path), SourceContext())
                source.open()
                for encoding in ("raw", "jpeg"):
                    settings = Settings(source=f"images:{path}", encoding=encoding)
                    pipeline = Pipeline(settings, realistic_calibration(), source.name, "fisheye")
                    seq = [0]

                    def one() -> None:
                        payload = pipeline.process(Grabbed(source.read(), 0, seq[0], source.order), seq[0])
                        assert payload is not None
                        pub.put(payload)
                        seq[0] += 1

                    one()  # builds the maps
                    deadline = asyncio.get_running_loop().time() + 10.0
                    while received[0] == 0 and asyncio.get_running_loop().time() < deadline:
                        one()  # until zenoh has routed the subscription
                        await asyncio.sleep(0.05)
                    await asyncio.sleep(0.2)  # let the routing frames land before counting
                    with lock:
                        before = received[0]
                    t = median_time_s(one, repeats=repeats, warmup=3)
                    await asyncio.sleep(0.2)
                    with lock:
                        delivered = received[0] - before
                    note = f"JPEG frames as the camera hands them over; {delivered}/{repeats + 3} delivered through the router"
                    rows += _rows(f"service {size[0]}x{size[1]} file -> {encoding} publish", t, note)
                source.close()
    return rows
