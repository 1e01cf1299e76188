#!/usr/bin/env python3
"""A PNG of ``reflexnav view`` at one moment of a recorded run, rendered by Rerun's own viewer.

    .venv/bin/python scripts/view-snapshot.py run.mcap --scene basic --out docs/view.png [--at 12.5]

``run.mcap`` is a recording made with ``reflexnav record`` (every key; the
frames may be ``--encoding jpeg`` to keep it small). Its messages up to
``--at`` seconds after the first one (default: mid-way through the commands
that drove the robot forward) go through the view's own drawing code
(services.view.viewer.ViewLogger, as ``reflexnav view`` draws them live)
into a temporary .rrd with the view's layout (panels collapsed), and the
Rerun viewer (the ``rerun`` of rerun-sdk) opens it and saves a screenshot
(``rerun --screenshot-to``), scaled to ``--width``.

The viewer needs a display and a GPU or a software renderer: with no
``DISPLAY`` this starts a virtual X server (``Xvfb``; on Debian ``apt-get
install xvfb mesa-vulkan-drivers`` gives Xvfb and the llvmpipe Vulkan
driver the viewer renders with), and stops it afterwards.

One detail: a viewer opening a file puts its time cursor at the start of the
recording. So everything but the time series (``plots/*``) is logged at one
instant before the first message, in the order it came (the newest wins),
and the time series at their own times: at the cursor the band, bars,
heading and room show the state at ``--at``, and the plots show the run up
to it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.keys import SIM_TRUTH  # noqa: E402
from common.messages import MESSAGE_FOR_KEY  # noqa: E402
from services.recorder.mcapio import read  # noqa: E402


def decoded(path: Path) -> Iterator[tuple[int, str, Any]]:
    """(log time ns, key name without namespace, message) of every reflexnav message in the recording."""
    names = sorted(MESSAGE_FOR_KEY, key=len, reverse=True)
    for item in read(path):
        name = next((n for n in names if item.key == n or item.key.endswith("/" + n)), None)
        if name is None:
            continue  # the ROS bridges' keys: the view draws the bus's own messages
        try:
            yield item.log_time_ns, name, MESSAGE_FOR_KEY[name].decode(item.payload)
        except Exception:  # a payload that does not decode is skipped, as the view skips it
            continue


def default_at(messages: list[tuple[int, str, Any]]) -> float:
    """Mid-way through the commands that drove forward (else those that tracked), in s from the start."""
    t0 = messages[0][0]
    commands = [(t, m) for t, name, m in messages if name == "cmd/velocity"]
    for keep in (lambda m: m.reason == "track" and m.linear_x_mps > 0, lambda m: m.reason == "track"):
        chosen = [t for t, m in commands if keep(m)]
        if chosen:
            return (chosen[len(chosen) // 2] - t0) / 1e9
    return (messages[-1][0] - t0) / 1e9 / 2


def write_rrd(messages: list[tuple[int, str, Any]], at_s: float, scene: Any, out: Path) -> int:
    """The view of ``messages`` up to ``at_s`` as an .rrd (see the module docstring); returns how many were drawn."""
    import rerun as rr

    from services.view.viewer import ViewLogger, blueprint

    class Snapshot(ViewLogger):
        def __init__(self, rec: Any, scene: Any, pin_ns: int) -> None:
            self.pin_ns = self.stamp_ns = pin_ns
            super().__init__(rec, scene)

        def _at(self, stamp_ns: int) -> None:
            self.stamp_ns = stamp_ns

        def log(self, path: str, entity: Any, *, static: bool = False) -> None:
            t = self.stamp_ns if path.startswith("plots/") else self.pin_ns
            self.rr.set_time("time", timestamp=t / 1e9, recording=self.rec)
            super().log(path, entity, static=static)

    t0 = messages[0][0]
    until = t0 + int(at_s * 1e9)
    kept = [m for m in messages if m[0] <= until]
    stamps = [getattr(m, "stamp_ns", None) or getattr(m, "frame_stamp_ns", 0) for _, _, m in kept]
    pin = min(s for s in stamps if s > 0) - 1_000_000
    rec = rr.RecordingStream("reflexnav", recording_id="reflexnav-view-snapshot")
    rec.save(str(out), default_blueprint=blueprint(collapse_panels=True))
    view = Snapshot(rec, scene, pin)
    draw = {
        "frames/equirect": view.frame, SIM_TRUTH: view.truth, "scores/clip": lambda m: view.scores(m, "clip"),
        "scores/detic": lambda m: view.scores(m, "detic"), "detections/detic": view.detections,
        "cmd/velocity": view.velocity, "cmd/instruction": view.instruction,
    }  # fmt: skip
    n = 0
    for _, name, msg in kept:
        if name in draw:
            draw[name](msg)
            n += 1
    rec.flush()
    rec.disconnect()
    return n


def rerun_binary() -> str:
    try:
        import rerun_cli  # the viewer binary rerun-sdk ships

        path = Path(rerun_cli.__file__).parent / "rerun"
        if path.is_file():
            return str(path)
    except ImportError:
        pass
    found = shutil.which("rerun", path=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    if not found:
        sys.exit("view-snapshot: no rerun viewer (pip install 'reflexnav[view]')")
    return found


@contextlib.contextmanager
def display() -> Iterator[str]:
    """$DISPLAY, or a virtual X server started for the screenshot and stopped after it."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        sys.exit("view-snapshot: no DISPLAY and no Xvfb (Debian: apt-get install xvfb mesa-vulkan-drivers)")
    number = next(n for n in range(99, 200) if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists())
    # A screen much larger than the window: the pointer starts at the screen's centre, outside the window,
    # so no tooltip shows in the screenshot.
    proc = subprocess.Popen([xvfb, f":{number}", "-screen", "0", "7000x4400x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 20
        while not Path(f"/tmp/.X11-unix/X{number}").exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                sys.exit(f"view-snapshot: Xvfb :{number} did not start")
            time.sleep(0.1)
        yield f":{number}"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def screenshot(rrd: Path, png: Path, window: tuple[int, int], width: int, timeout_s: float) -> None:
    from PIL import Image

    raw = png.with_suffix(".raw.png")
    with tempfile.TemporaryDirectory() as home, display() as where:
        # RUST_LOG=error: the viewer turns its warnings (a software renderer, a container) into toasts on screen
        env = dict(os.environ, DISPLAY=where, RERUN_ANALYTICS="0", HOME=home, XDG_RUNTIME_DIR=home, RUST_LOG="error")
        cmd = [rerun_binary(), "--screenshot-to", str(raw), "--window-size", f"{window[0]}x{window[1]}", str(rrd)]
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
    if done.returncode != 0 or not raw.is_file():
        sys.exit(f"view-snapshot: the viewer failed (status {done.returncode}):\n{done.stderr[-3000:]}")
    with Image.open(raw) as image:
        height = round(image.height * width / image.width)
        image.convert("RGB").resize((width, height), Image.LANCZOS).save(png, optimize=True)
    raw.unlink()


def main() -> int:
    p = argparse.ArgumentParser(prog="scripts/view-snapshot.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("recording", type=Path, help="an MCAP file written by reflexnav record")
    p.add_argument("--out", type=Path, default=Path("view.png"), help="the PNG to write (default: view.png)")
    p.add_argument("--scene", default=None, help="the simulated scene of the run, drawn from above (basic, advanced, a file)")
    p.add_argument("--at", type=float, default=None, help="seconds after the first message (default: mid-way through driving)")
    p.add_argument("--window", default="1280x800", help="the viewer's window, in points (default: 1280x800)")
    p.add_argument("--width", type=int, default=1600, help="the PNG's width in pixels, scaled from the viewer's (default: 1600)")
    p.add_argument("--keep-rrd", type=Path, default=None, help="also keep the snapshot's .rrd here")
    p.add_argument("--timeout-s", type=float, default=300.0, help="how long the viewer may take (default: 300)")
    a = p.parse_args()
    try:
        window = tuple(int(v) for v in a.window.lower().split("x"))
        assert len(window) == 2 and min(window) > 0 and a.width > 0
    except (ValueError, AssertionError):
        p.error(f"--window {a.window!r} / --width {a.width}: expected WIDTHxHEIGHT and a positive width")
    scene = None
    if a.scene:
        from services.sim.scene import load_scene

        scene = load_scene(a.scene)
    messages = list(decoded(a.recording))
    if not messages:
        sys.exit(f"view-snapshot: {a.recording}: no reflexnav messages")
    at_s = default_at(messages) if a.at is None else a.at
    with tempfile.TemporaryDirectory() as tmp:
        rrd = a.keep_rrd or Path(tmp) / "snapshot.rrd"
        n = write_rrd(messages, at_s, scene, rrd)
        screenshot(rrd, a.out, window, a.width, a.timeout_s)
    print(f"view-snapshot: {n} messages up to {at_s:.1f} s of {a.recording} drawn; Rerun's viewer wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
