"""``reflexnav view``: watch a run live in Rerun, or save it to an .rrd file.

    reflexnav view                         # a Rerun viewer window (needs a display)
    reflexnav view --out run.rrd           # record instead of showing
    reflexnav view --headless              # no display: save to reflexnav-view.rrd (or --out PATH)
    reflexnav view --scene basic           # also draw the simulated room from above

It subscribes to every key of the namespace latest-only, so it never slows
the pipeline: when drawing lags, it skips to the newest message of each key
and says every few seconds how many it skipped. What is drawn where:
services.view.viewer. Ends at Ctrl-C or ``--duration-s``.
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from common.bus import BusUnavailable, ZenohBus
from common.cliparse import Command, Parser, check_output, positive_number, usage_error
from common.keys import Keys
from common.log import RateLimitedLog, add_log_arguments, log_options, setup_logging
from common.keys import SIM_TRUTH
from common.messages import Detections, Frame, Instruction, Scores, SimTruth, Velocity
from common.service import _run
from common.zconfig import BusConfigError, add_bus_arguments, bus_options_from_args, init_zenoh_log, zenoh_config

log = logging.getLogger("view")
DEFAULT_SAVE = "reflexnav-view.rrd"
#: How often a lagging viewer says how much it skipped.
DROP_REPORT_S = 5.0


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform == "darwin"


async def view(
    bus: ZenohBus, rec: Any, scene: Any, duration_s: float | None, begin: Callable[[], None] = lambda: None
) -> int:
    """Draw the bus into ``rec`` until ``duration_s`` or a signal; ``begin()`` (save, or spawn the viewer) once
    the bus is open."""
    from services.view.viewer import ViewLogger

    logger = ViewLogger(rec, scene)
    keys = bus.keys
    feeds: list[tuple[str, Any, Callable[[Any], None]]] = [
        (keys.frames_equirect, Frame.decode, logger.frame),
        (keys.key(SIM_TRUTH), SimTruth.decode, logger.truth),
        (keys.scores_clip, Scores.decode, lambda m: logger.scores(m, "clip")),
        (keys.scores_detic, Scores.decode, lambda m: logger.scores(m, "detic")),
        (keys.detections_detic, Detections.decode, logger.detections),
        (keys.cmd_velocity, Velocity.decode, logger.velocity),
        (keys.cmd_instruction, Instruction.decode, logger.instruction),
    ]
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    drops = RateLimitedLog(log, interval_s=DROP_REPORT_S)
    consumed: dict[str, int] = {}
    subs = []

    async def pump(name: str, sub: Any, draw: Callable[[Any], None]) -> None:
        consumed[name] = 0
        reported = 0
        async for got in sub:
            try:
                draw(got.msg)
            except Exception as exc:  # one odd message must not end the view
                log.warning("could not draw", extra={"fields": {"key": got.key, "error": f"{type(exc).__name__}: {exc}"}})
            consumed[name] += 1
            skipped = sub.received - consumed[name]
            if skipped > reported:  # it skipped more since the last time it said so
                reported = skipped
                drops.warning(name, "the viewer lags: it skipped to the newest messages", key=name, skipped=skipped)
            await asyncio.sleep(0)

    async with bus:
        begin()  # only now: without a router there is no file to leave behind, no window to close
        tasks = []
        for key, decode, draw in feeds:
            sub = bus.subscribe_latest(key, decode, fetch_current=(key == keys.cmd_instruction))
            subs.append(sub)
            tasks.append(asyncio.create_task(pump(key, sub, draw)))
        print(f"viewing {keys.key('**')}; Ctrl-C to stop", file=sys.stderr)
        try:
            await asyncio.wait_for(stop.wait(), duration_s)
        except TimeoutError:
            pass
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    skipped = sum(sub.received for sub in subs) - sum(consumed.values())
    print(f"viewed {sum(consumed.values())} messages, skipped {max(skipped, 0)} to keep up")
    return 0


def main(argv: Sequence[str], prog: str) -> int:
    parser = Parser(prog=prog, description=__doc__)
    parser.add_argument("--out", type=Path, metavar="FILE.rrd", help="record to this file instead of opening a viewer")
    parser.add_argument("--headless", action="store_true", help=f"no display: save (to --out, or {DEFAULT_SAVE})")
    parser.add_argument("--scene", help="draw this simulated scene from above (a shipped name or a file)")
    parser.add_argument("--duration-s", type=positive_number(86400), default=None, help="stop after this long (default: Ctrl-C)")
    add_bus_arguments(parser)
    add_log_arguments(parser, formats=False)
    args = parser.parse_args(argv)
    try:
        options = bus_options_from_args(args)
        config = zenoh_config(options)
        level, _ = log_options(args)
    except (BusConfigError, ValueError) as exc:
        usage_error(prog, str(exc))
    save = args.out or (Path(DEFAULT_SAVE) if args.headless or not has_display() else None)
    if save is not None:
        check_output(prog, "--out", save)
    scene = None
    if args.scene:
        from services.sim.scene import SceneError, load_scene

        try:
            scene = load_scene(args.scene)
        except SceneError as exc:
            usage_error(prog, f"--scene: {exc}")
    try:
        import rerun as rr
    except ImportError:
        usage_error(prog, "needs rerun-sdk: pip install 'reflexnav[view]'")
    setup_logging(level)
    init_zenoh_log()
    from services.view.viewer import blueprint

    rec = rr.RecordingStream("reflexnav", recording_id=f"reflexnav-{int(time.time())}")

    def begin() -> None:
        if save is not None:
            rec.save(str(save), default_blueprint=blueprint())
            print(f"saving the view to {save}", file=sys.stderr)
            return
        # The viewer is the ``rerun`` executable rerun-sdk installs beside this Python; Rerun looks for it
        # in PATH only, which need not hold the virtual environment's bin (``.venv/bin/reflexnav view``).
        here = str(Path(sys.executable).parent)
        if shutil.which("rerun") is None and shutil.which("rerun", path=here):
            os.environ["PATH"] = here + os.pathsep + os.environ.get("PATH", "")
        rec.spawn(default_blueprint=blueprint())

    bus = ZenohBus(config, keys=Keys(options.namespace), describe=options.describe(), shm=options.shm)
    try:
        return _run(view(bus, rec, scene, args.duration_s, begin))
    except BusUnavailable as exc:
        usage_error(prog, str(exc))
    finally:
        rec.flush()  # everything logged reaches the file (or the viewer) before the process ends


COMMAND = Command("view", "watch a run in Rerun (--out/--headless: to an .rrd file)", main)
