"""Camera sources: spec parsing, image folders, video files, missing devices, bad files, retries."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from common.clock import Backoff
from services.camera.configuration_sources import ImagesConfig, UvcConfig, VideoConfig
from services.camera.sources import (
    Grabber,
    ImageSource,
    Jpeg,
    SourceContext,
    SourceEnded,
    SourceError,
    UvcSource,
    VideoSource,
    make_source,
    parse_source,
    precheck_source,
)

CTX = SourceContext()


def flat(value: int, size=(64, 32)) -> np.ndarray:
    return np.full((size[1], size[0], 3), value, np.uint8)


def pixels(frame) -> np.ndarray:
    """What a source read, as BGR pixels: a compressed frame decoded the way the camera service does."""
    if isinstance(frame, Jpeg):
        return cv2.imdecode(np.frombuffer(bytes(frame.data), np.uint8), cv2.IMREAD_COLOR)
    return frame


def write_video(path, values, fps=10.0, size=(64, 32)) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    for v in values:
        writer.write(flat(v, size))
    writer.release()


@pytest.mark.parametrize(
    "spec,expected",
    [
        ("synthetic", ("synthetic", "")),
        ("uvc:0", ("uvc", "0")),
        ("uvc:/dev/video2", ("uvc", "/dev/video2")),
        ("video:rec.mp4", ("video", "rec.mp4")),
        ("images:frames/*.jpg", ("images", "frames/*.jpg")),
        ("frames/*.png", ("images", "frames/*.png")),
        ("one.jpg", ("images", "one.jpg")),
        ("recording.mkv", ("video", "recording.mkv")),
    ],
)
def test_source_specs(spec, expected):
    assert parse_source(spec) == expected


def test_bad_specs_say_what_is_accepted():
    with pytest.raises(ValueError, match="unknown kind 'usb'.*synthetic, uvc, video, images"):
        parse_source("usb:0")
    with pytest.raises(ValueError, match="empty source"):
        parse_source(" ")


def test_image_folder_in_name_order_looping_and_skipping_bad_files(tmp_path, caplog):
    for name, v in [("b.png", 20), ("a.png", 10), ("c.png", 30)]:
        cv2.imwrite(str(tmp_path / name), flat(v))
    (tmp_path / "bb.png").write_bytes(b"\x89PNG garbage")
    (tmp_path / "notes.txt").write_text("not an image")
    src = make_source(str(tmp_path), ImagesConfig(rate_hz=5.0))
    assert isinstance(src, ImageSource) and src.period_s == pytest.approx(0.2)
    src.open()
    assert [int(pixels(src.read())[0, 0, 0]) for _ in range(7)] == [10, 20, 30, 10, 20, 30, 10]
    assert any("does not decode" in r.getMessage() and "bb.png" in str(r.fields) for r in caplog.records)
    glob_src = ImageSource(ImagesConfig(), str(tmp_path / "[ac].png"), CTX)
    glob_src.open()
    assert [int(pixels(glob_src.read())[0, 0, 0]) for _ in range(3)] == [10, 30, 10]


def test_image_sources_that_cannot_work(tmp_path):
    with pytest.raises(SourceError, match="no such folder or file"):
        ImageSource(ImagesConfig(), str(tmp_path / "missing"), CTX).open()
    with pytest.raises(SourceError, match="no image files"):
        ImageSource(ImagesConfig(), str(tmp_path), CTX).open()
    (tmp_path / "x.jpg").write_bytes(b"garbage")
    src = ImageSource(ImagesConfig(), str(tmp_path), CTX)
    src.open()
    with pytest.raises(SourceError, match="none of its 1 image file"):
        src.read()


def test_video_file_plays_at_its_rate_then_ends_or_loops(tmp_path):
    path = tmp_path / "rec.avi"
    write_video(path, [40, 80, 120, 160, 200], fps=10.0)
    src = make_source(str(path))
    assert isinstance(src, VideoSource)
    src.open()
    assert src.period_s == pytest.approx(0.1)
    first = src.read()
    assert isinstance(first, Jpeg)  # an MJPEG video is handed over still compressed
    values = [int(pixels(f)[:, :, 0].mean()) for f in [first] + [src.read() for _ in range(4)]]
    assert values == sorted(values) and abs(values[0] - 40) < 8 and abs(values[-1] - 200) < 8
    with pytest.raises(SourceEnded, match="ended after 5 frames"):
        src.read()
    src.close()
    looping = VideoSource(VideoConfig(loop=True, rate_hz=25.0), str(path), CTX)
    looping.open()
    assert looping.period_s == pytest.approx(0.04)
    values = [int(pixels(looping.read())[:, :, 0].mean()) for _ in range(7)]
    assert abs(values[5] - 40) < 8 and abs(values[6] - 80) < 8  # back at the start
    looping.close()


def test_unreadable_and_missing_video_files(tmp_path):
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"this is not a video" * 100)
    with pytest.raises(SourceError, match="garbage.mp4: (not a video|no decodable frame)"):
        VideoSource(VideoConfig(), str(garbage), CTX).open()
    with pytest.raises(SourceError, match="no such file"):
        VideoSource(VideoConfig(), str(tmp_path / "missing.mp4"), CTX).open()


def test_precheck_refuses_what_cannot_work_before_anything_opens(tmp_path):
    with pytest.raises(SourceError, match="no such file"):
        precheck_source(str(tmp_path / "missing.mp4"))
    with pytest.raises(SourceError, match="no image files"):
        precheck_source(f"images:{tmp_path}")
    precheck_source("uvc:/dev/video-reflexnav-missing")  # a device may appear later: retried, not refused
    cv2.imwrite(str(tmp_path / "a.png"), flat(10))
    precheck_source(f"images:{tmp_path}")


def test_missing_device_is_a_clear_error():
    src = make_source("uvc:/dev/video-reflexnav-missing")
    assert isinstance(src, UvcSource) and src.live
    with pytest.raises(SourceError, match="no such device /dev/video-reflexnav-missing.*2e1a:1000"):
        src.open()
    with pytest.raises(SourceError, match="/dev/video97"):
        UvcSource(UvcConfig(), "97", CTX).open()


class FlakyDevice:
    """A live source that fails to open ``fail_opens`` times, then drops out after ``frames_per_session``."""

    name, live, period_s, kind, order = "flaky", True, None, "fisheye", "bgr"

    def __init__(self, fail_opens: int, frames_per_session: int) -> None:
        self.fail_opens, self.frames_per_session = fail_opens, frames_per_session
        self.opens = self.closes = 0
        self._left = 0
        self._gate = threading.Semaphore(0)

    def open(self) -> None:
        self.opens += 1
        if self.opens <= self.fail_opens:
            raise SourceError("flaky: not there")
        self._left = self.frames_per_session

    def read(self) -> np.ndarray:
        if self._left == 0:
            raise SourceError("flaky: unplugged")
        self._left -= 1
        return flat(self.opens)

    def close(self) -> None:
        self.closes += 1


def test_grabber_retries_a_live_device_and_delivers_after_it_comes_back():
    dev = FlakyDevice(fail_opens=2, frames_per_session=3)
    got, failed = [], []
    done = threading.Event()

    def deliver(g):
        got.append(g)
        if len(got) == 6:
            done.set()

    with Grabber(dev, deliver, failed.append, backoff=Backoff(0.005, 0.02)) as grabber:
        assert done.wait(5.0), f"only {len(got)} frames"
    assert not failed
    # two failed opens, a session of 3 frames, an unplug, a reopen, 3 more
    assert dev.opens >= 4 and [int(g.image[0, 0, 0]) for g in got] == [3, 3, 3, 4, 4, 4]
    assert [g.index for g in got] == list(range(1, 7))
    assert all(b.stamp_ns >= a.stamp_ns for a, b in zip(got, got[1:]))
    assert grabber.open_attempts >= 4


def test_grabber_reports_a_file_source_error_once_and_stops(tmp_path):
    failed = []
    done = threading.Event()
    src = ImageSource(ImagesConfig(), str(tmp_path / "nothing-here"), CTX)
    grabber = Grabber(src, lambda g: None, lambda e: (failed.append(e), done.set()))
    with grabber:
        assert done.wait(5.0)
    assert len(failed) == 1 and isinstance(failed[0], SourceError) and "no such folder" in str(failed[0])
    assert grabber.open_attempts == 1
