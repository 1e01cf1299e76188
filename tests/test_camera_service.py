"""The camera service: settings, main() on the in-memory bus, and the process over real zenoh."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time

import cv2
import numpy as np
import pytest

from common.messages import Frame, encode_jpeg
from common.settings import SettingsError
from services.camera import service
from services.camera.calibration import Calibration
from services.camera.configuration_sources import ImagesConfig
from services.camera.service import Settings
from services.camera.sources import Grabbed, Jpeg
from services.camera.stitch import render_dual_fisheye
from services.camera.synthetic import SyntheticBand
from tests.helpers import Proc, free_port, memory_pair, router_bus, wait_for

SMALL = dict(width=400, height=100)


def fisheye_frames(folder, n: int = 3, size=(736, 368)) -> None:
    """A few dual-fisheye frames of a synthetic scene, as JPEG files (what a recording gives)."""
    pano = SyntheticBand(800, 400).render(0.0)[:, :, ::-1]
    for i in range(n):
        frame = render_dual_fisheye(np.roll(pano, 40 * i, axis=1), Calibration(), size)
        cv2.imwrite(str(folder / f"frame{i:02d}.jpg"), frame)


@contextlib.asynccontextmanager
async def running(settings: Settings):
    """main() on one memory bus; yields (the other bus's received frames, the task)."""
    async with memory_pair() as (cam, viewer):
        got: list[Frame] = []
        viewer.tap(viewer.keys.frames_equirect, lambda key, payload: got.append(Frame.decode(payload)))
        task = asyncio.create_task(service.main(settings, cam))
        try:
            yield got, task
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, SystemExit):
                await task


def test_settings_are_validated_with_the_field_named():
    assert Settings().source == "synthetic"  # what `reflexnav up` runs on a machine without a camera
    assert Settings().band().row_start == 250
    with pytest.raises(SettingsError, match="source: .*unknown kind 'usb'"):
        Settings(source="usb:0")
    with pytest.raises(SettingsError, match="band rows 600..1099 outside"):
        Settings(band_row_start=600)
    with pytest.raises(SettingsError, match="input"):
        Settings(input="cubemap")
    with pytest.raises(SettingsError, match="max_rate_hz"):
        Settings(max_rate_hz=0.0)


async def test_image_folder_to_bands_and_a_wrong_sized_frame_is_skipped(tmp_path, caplog):
    fisheye_frames(tmp_path)
    cv2.imwrite(str(tmp_path / "frame01b.jpg"), np.zeros((100, 100, 3), np.uint8))  # the odd one out
    caplog.set_level(logging.INFO, logger="camera")
    settings = Settings(
        source=f"images:{tmp_path}", source_config=ImagesConfig(rate_hz=200.0), max_rate_hz=200.0, encoding="jpeg", **SMALL
    )
    async with running(settings) as (got, task):
        await wait_for(lambda: len(got) >= 8 or task.done(), 20.0, "8 bands")
        assert not task.done()
    f = got[0]
    assert (f.width, f.height, f.encoding) == (400, 100, "jpeg") and f.image().shape == (100, 400, 3)
    assert f.source == f"images:{tmp_path}"
    assert [g.seq for g in got[:8]] == list(range(8))
    assert all(b.stamp_ns >= a.stamp_ns for a, b in zip(got, got[1:]))
    skipped = [r for r in caplog.records if r.getMessage() == "frame skipped"]
    assert skipped and "(100, 100, 3)" in str(skipped[0].fields)
    # the stitched band holds the synthetic scene: its sectors differ in colour
    means = f.image().reshape(100, 8, 50, 3).mean(axis=(0, 2))
    assert np.ptp(means, axis=0).max() > 60


async def test_synthetic_default_and_the_rate_cap():
    settings = Settings(max_rate_hz=40.0, **SMALL)
    async with running(settings) as (got, task):
        await wait_for(lambda: len(got) >= 10, 20.0, "10 synthetic bands")
        t0 = time.monotonic()
        n0 = len(got)
        await asyncio.sleep(0.5)
        rate = (len(got) - n0) / (time.monotonic() - t0)
    assert got[0].encoding == "rgb8" and got[0].image().shape == (100, 400, 3)
    assert rate < 40.0 * 1.25


async def test_missing_device_publishes_nothing_and_keeps_retrying(caplog):
    caplog.set_level(logging.INFO, logger="camera")
    settings = Settings(source="uvc:/dev/video-reflexnav-missing", retry_max_s=0.05, **SMALL)
    retries = lambda: [r for r in caplog.records if r.getMessage() == "cannot open camera source; retrying"]  # noqa: E731
    async with running(settings) as (got, task):
        await wait_for(lambda: len(retries()) >= 3, 10.0, "three retries")
        assert not task.done() and got == []
    assert "no such device" in str(retries()[0].fields)
    delays = [r.fields["retry_in_s"] for r in retries()]
    assert delays[:3] == [0.05, 0.05, 0.05]  # capped by retry_max_s


async def stops_with(settings: Settings) -> SystemExit:
    """Run main() until it stops; it must stop by SystemExit (a one-line error, exit status 1).

    Awaited directly, not as a task: asyncio lets a SystemExit raised in a
    task escape the event loop, as it does in the real process.
    """
    async with memory_pair() as (cam, viewer):
        got: list[bytes] = []
        viewer.tap(viewer.keys.frames_equirect, lambda key, payload: got.append(payload))
        with pytest.raises(SystemExit) as exc:
            async with asyncio.timeout(10.0):
                await service.main(settings, cam)
    assert got == []
    return exc.value


async def test_unreadable_file_stops_with_a_clear_error(tmp_path, caplog):
    path = tmp_path / "recording.mp4"
    path.write_bytes(b"\x00garbage" * 64)
    caplog.set_level(logging.ERROR, logger="camera")
    assert (await stops_with(Settings(source=str(path), **SMALL))).code == 1
    (error,) = [r for r in caplog.records if r.levelno == logging.ERROR]
    reason = error.fields["reason"]
    assert "recording.mp4" in reason and ("not a video" in reason or "no decodable frame" in reason)


def test_missing_file_or_empty_folder_is_refused_with_the_settings(tmp_path):
    # Before the bus: `python -m services.camera --source /nonexistent.mp4` exits 2 at once, never waits for zenoh.
    with pytest.raises(SettingsError, match="source: video:.*recording.mp4: no such file"):
        Settings(source=str(tmp_path / "recording.mp4"))
    with pytest.raises(SettingsError, match="source: images:.*no image files"):
        Settings(source=f"images:{tmp_path}")
    with pytest.raises(SettingsError, match="calibration: no such file"):
        Settings(calibration=str(tmp_path / "cal.json"))


async def test_a_video_that_ends_stops_the_service_with_a_clear_error(tmp_path, caplog):
    writer = cv2.VideoWriter(str(tmp_path / "short.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (736, 368))
    for _ in range(3):
        writer.write(np.full((368, 736, 3), 90, np.uint8))
    writer.release()
    caplog.set_level(logging.ERROR, logger="camera")
    async with memory_pair() as (cam, viewer):
        got: list[bytes] = []
        viewer.tap(viewer.keys.frames_equirect, lambda key, payload: got.append(payload))
        with pytest.raises(SystemExit):
            async with asyncio.timeout(10.0):
                await service.main(Settings(source=f"video:{tmp_path / 'short.avi'}", max_rate_hz=100.0, **SMALL), cam)
    assert 1 <= len(got) <= 3
    assert caplog.records[-1].getMessage() == "camera source ended"
    assert "ended after 3 frames" in caplog.records[-1].fields["reason"]


async def test_bad_calibration_file_stops_with_its_field_named(tmp_path, caplog):
    (tmp_path / "cal.json").write_text('{"lenses": [{"fov_rad": -1}, {}]}')
    caplog.set_level(logging.ERROR, logger="camera")
    fisheye_frames(tmp_path)
    await stops_with(Settings(source=str(tmp_path), calibration=str(tmp_path / "cal.json"), **SMALL))
    assert "fov_rad" in caplog.records[-1].fields["reason"]


# ---------------------------------------------------------------------------------------
# The process over real zenoh
# ---------------------------------------------------------------------------------------


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.parametrize("case", ["synthetic-rgb8", "images-jpeg"])
async def test_service_publishes_bands_at_the_requested_rate_over_zenoh(tmp_path, case):
    rate_hz = 8.0
    if case == "synthetic-rgb8":
        args, size, encoding = ["--max-rate-hz", str(rate_hz)], (2000, 500), "rgb8"  # the defaults otherwise
    else:
        fisheye_frames(tmp_path)
        args = ["--source", f"images:{tmp_path}", "--images-rate-hz", "30", "--encoding", "jpeg", "--max-rate-hz", str(rate_hz), "--width", "800", "--height", "200"]
        size, encoding = (800, 200), "jpeg"
    port = free_port()
    arrivals: list[tuple[float, Frame]] = []
    lock = threading.Lock()

    def on_payload(key: str, payload: bytes) -> None:
        frame = Frame.decode(payload)
        with lock:
            arrivals.append((time.monotonic(), frame))

    async with router_bus(port) as bus:
        bus.tap(bus.keys.frames_equirect, on_payload)
        proc = Proc.service("camera", port, *args)
        try:
            await wait_for(lambda: len(arrivals) >= 1 or not proc.alive(), 30.0, "the first band")
            assert proc.alive()
            # 32 bands: well past a dozen, so a camera that stalls after a few frames cannot pass.
            await wait_for(lambda: len(arrivals) >= 32 or not proc.alive(), 30.0, "32 bands")
        finally:
            proc.stop()
        assert proc.popen.returncode == 0, proc.output()
    with lock:
        window = arrivals[2:]  # past start-up
    frames = [f for _, f in window]
    assert {(f.width, f.height, f.encoding) for f in frames} == {(*size, encoding)}
    assert frames[-1].image().shape == (size[1], size[0], 3)
    rate = (len(window) - 1) / (window[-1][0] - window[0][0])
    stamps = np.diff([f.stamp_ns for f in frames]) / 1e9
    print(f"{case}: {rate:.1f} bands/s received, median stamp interval {np.median(stamps) * 1e3:.0f} ms")
    assert 0.5 * rate_hz < rate < 1.25 * rate_hz
    assert np.median(stamps) > 0.8 / rate_hz  # the cap holds at the source's clock too
    gaps = np.diff([t for t, _ in window])
    assert gaps.max() < 4.0 / rate_hz, f"a {gaps.max():.2f} s gap: the stream stalled"  # steady, not bursts


def _red_and_blue(order: str) -> np.ndarray:
    """A band whose left half is red and right half blue, its channels in ``order``."""
    rgb = np.zeros((SMALL["height"], SMALL["width"], 3), np.uint8)
    rgb[:, : SMALL["width"] // 2] = (220, 30, 30)
    rgb[:, SMALL["width"] // 2 :] = (30, 30, 220)
    return rgb if order == "rgb" else np.ascontiguousarray(rgb[:, :, ::-1])


@pytest.mark.parametrize("encoding", ["raw", "jpeg"])
@pytest.mark.parametrize("source", ["bgr", "rgb", "compressed"])
def test_every_encoding_keeps_the_sources_channel_order(encoding, source):
    """Red stays red: a BGR source (OpenCV), an RGB one (synthetic) and a JPEG source, raw or JPEG on the wire."""
    if source == "compressed":
        grabbed = Grabbed(Jpeg(encode_jpeg(_red_and_blue("rgb"), "rgb", 95)), 1, 0, order="bgr")  # decodes to RGB
    else:
        grabbed = Grabbed(_red_and_blue(source), 1, 0, order=source)
    settings = Settings(encoding=encoding, **SMALL)
    pipeline = service.Pipeline(settings, Calibration(), "test", "band")
    frame = Frame.decode(pipeline.process(grabbed, seq=1))
    assert frame.encoding == {"raw": "bgr8" if source == "bgr" else "rgb8", "jpeg": "jpeg"}[encoding]
    image = frame.image().astype(int)  # RGB
    left, right = image[:, 20:180].reshape(-1, 3).mean(axis=0), image[:, 220:380].reshape(-1, 3).mean(axis=0)
    assert left[0] > left[2] + 150 and right[2] > right[0] + 150, (left, right)
    fisheye = Frame.decode(pipeline.fisheye(grabbed, seq=1)).image().astype(int)  # frames/fisheye: JPEG of the source
    assert fisheye[:, 20:180, 0].mean() > fisheye[:, 20:180, 2].mean() + 150
