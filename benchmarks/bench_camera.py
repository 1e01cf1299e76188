"""Camera: stitching, JPEG encoding and the whole service path, on one core.

Figures (each a median over repeated runs after warm-up, ``cv2.setNumThreads(1)``):

* stitch alone, 3008x1504, 2176x1088 (the default mode) and 1472x736 dual fisheye → 2000x500 band, with a
  calibration that has vignetting and alignment warps (all four steps);
* encoding the band: JPEG q90 (across hosts) and rgb8 (one host);
* the service from source to publish: read a JPEG frame from disk (as
  OpenCV decodes the camera's MJPEG), stitch, encode, wrap in a Frame and
  put it on a zenoh publisher whose subscriber sits behind a router in the
  same process (zenoh's own I/O threads are not pinned).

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
from services.camera.service import Pipeline, Settings, encode_band
from services.camera.configuration_sources import ImagesConfig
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

    stitched = FisheyeStitcher(cal, INPUTS[0], band)(frames[INPUTS[0]])
    size_kb = len(encode_band(stitched, "jpeg", 90)) / 1e3
    t = median_time_s(lambda: encode_band(stitched, "jpeg", 90), repeats=repeats)
    rows += _rows("JPEG encode q90 2000x500", t, f"{size_kb:.0f} kB per band")
    t = median_time_s(lambda: encode_band(stitched, "rgb8", 90), repeats=repeats)
    rows += _rows("rgb8 encode 2000x500 (BGR->RGB, bytes)", t, "3000 kB per band")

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
    client = ZenohBus(zenoh_config(BusOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",))), keys=Keys())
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
                for encoding in ("rgb8", "jpeg"):
                    settings = Settings(source=f"images:{path}", encoding=encoding)
                    pipeline = Pipeline(settings, realistic_calibration(), source.name, "fisheye")
                    seq = [0]

                    def one() -> None:
                        frame = pipeline.process(Grabbed(source.read(), 0, seq[0]), seq[0])
                        assert frame is not None
                        pub.put(frame)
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
                    note = f"MJPEG-like JPEG source; {delivered}/{repeats + 3} delivered through the router"
                    rows += _rows(f"service {size[0]}x{size[1]} file -> {encoding} publish", t, note)
                source.close()
    return rows
