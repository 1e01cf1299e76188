"""``reflexnav record`` and ``reflexnav replay`` (registered as ``reflexnav.commands`` entry points).

    reflexnav record --out run.mcap [--keys PATTERN] [--duration-s N]
    reflexnav replay run.mcap [--rate 1.0] [--keys PATTERN] [--restamp]

Recording taps every key under the namespace (``--keys``, a zenoh key
expression, default ``**``) without decoding anything; a writer thread puts
the payloads into the MCAP file as they arrived (services.recorder.mcapio),
so a slow disk drops messages (counted, reported) rather than stalling
zenoh. It stops at ``--duration-s`` or Ctrl-C and prints what it wrote.

Replay publishes the recorded payloads on their keys at the recorded pace
(``--rate 2`` twice as fast), so a run on the real robot feeds the scorers
and fusion at a desk; ``--keys frames/equirect --restamp`` replays the
camera alone, for live scorers and fusion to decide again. ``--restamp``
maps every message's stamps onto the replay's clock (the first message is
stamped now, the rest keep their spacing, divided by ``--rate``): fusion
uses a score only while its frame is fresh by its stamp (docs/design.md),
so without it a recording replayed into fusion gives ``stale`` commands
only. The ROS bridges' messages keep their own header stamps (a base
bridge replayed into should read them with ``--stamp-from receive``).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

from common.bus import Traffic, ZenohBus
from common.cliparse import Command, Parser, positive_number, usage_error
from common.keys import Keys
from common.log import add_log_arguments, log_options, setup_logging
from common.service import _run
from common.zconfig import BusConfigError, add_bus_arguments, bus_options_from_args, init_zenoh_log, zenoh_config

#: Payloads waiting for the writer thread; beyond this a message is dropped (counted) instead of queued.
MAX_PENDING = 512
#: Keys that control the robot: replayed with control traffic (express, real-time priority) like the originals.
CONTROL_SUFFIXES = ("cmd/velocity", "cmd/estop", "cmd/instruction")


def _key_expr(raw: str) -> str:
    import zenoh

    try:
        return str(zenoh.KeyExpr(raw))
    except zenoh.ZError as exc:
        raise argparse.ArgumentTypeError(f"{raw!r} is not a zenoh key expression ({exc})") from None


def _common(parser: Parser) -> None:
    parser.add_argument("--keys", type=_key_expr, default="**", help="zenoh key expression under the namespace (default: **, every key)")
    add_bus_arguments(parser)
    add_log_arguments(parser, formats=False)


def _bus(parser: Parser, args: argparse.Namespace) -> tuple[ZenohBus, str]:
    try:
        options = bus_options_from_args(args)
        config = zenoh_config(options)
        level, _ = log_options(args)
    except (BusConfigError, ValueError) as exc:
        usage_error(parser.prog, str(exc))
    setup_logging(level)
    init_zenoh_log()
    keys = Keys(options.namespace)
    return ZenohBus(config, keys=keys, describe=options.describe(), shm=options.shm), keys.key(args.keys)


# -- record -------------------------------------------------------------------------------------
async def record(bus: ZenohBus, pattern: str, out: Path, duration_s: float | None) -> int:
    from services.recorder.mcapio import McapRecorder

    pending: queue.Queue = queue.Queue(MAX_PENDING)
    counts: collections.Counter[str] = collections.Counter()
    dropped = [0]
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)

    def on_sample(key: str, payload: bytes) -> None:  # zenoh's thread: hand over, never block
        try:
            pending.put_nowait((key, time.time_ns(), payload))
        except queue.Full:
            dropped[0] += 1

    with open(out, "wb") as f:
        recorder = McapRecorder(f)

        def write() -> None:
            while (item := pending.get()) is not None:
                key, t, payload = item
                recorder.add(key, t, payload)
                counts[key] += 1

        writer = threading.Thread(target=write, name="mcap writer", daemon=True)
        writer.start()
        async with bus:
            undeclare = bus.tap(pattern, on_sample)
            print(f"recording {pattern} to {out}; Ctrl-C to stop", file=sys.stderr)
            try:
                await asyncio.wait_for(stop.wait(), duration_s)
            except TimeoutError:
                pass
            undeclare()
        pending.put(None)
        await asyncio.to_thread(writer.join)
        recorder.finish()
    total = sum(counts.values())
    print(f"wrote {total} messages on {len(counts)} keys to {out} ({out.stat().st_size / 1e6:.1f} MB); dropped {dropped[0]}")
    for key in sorted(counts):
        print(f"  {key:<40} {counts[key]:>7}")
    return 0


def record_main(argv: Sequence[str], prog: str) -> int:
    parser = Parser(prog=prog, description=__doc__)
    parser.add_argument("--out", required=True, type=Path, help="the MCAP file to write")
    parser.add_argument("--duration-s", type=positive_number(86400), default=None, help="stop after this long (default: Ctrl-C)")
    _common(parser)
    args = parser.parse_args(argv)
    if args.out.is_dir() or not args.out.parent.is_dir():
        usage_error(prog, f"--out {args.out}: not a file in an existing folder")
    bus, pattern = _bus(parser, args)
    return _run(record(bus, pattern, args.out, args.duration_s))


# -- replay -------------------------------------------------------------------------------------
async def replay(bus: ZenohBus, path: Path, pattern: str, rate: float, restamp: bool = False) -> int:
    from services.recorder.mcapio import read
    from services.recorder.mcapio import restamp as restamped

    counts: collections.Counter[str] = collections.Counter()
    async with bus:
        publishers: dict[str, object] = {}
        await asyncio.sleep(0.5)  # let subscribers' declarations reach us before the first message
        t0_wall, t0_log = time.monotonic(), None
        t0_now = time.time_ns()

        def shift(stamp_ns: int) -> int:  # the recording's wall clock onto ours (--restamp)
            return t0_now + round((stamp_ns - t0_log) / rate)

        for item in read(path, pattern):
            if t0_log is None:
                t0_log = item.log_time_ns
            due = t0_wall + (item.log_time_ns - t0_log) / 1e9 / rate
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            pub = publishers.get(item.key)
            if pub is None:
                traffic = Traffic.CONTROL if item.key.endswith(CONTROL_SUFFIXES) else Traffic.DATA
                pub = publishers[item.key] = bus.publisher(item.key, traffic)
            pub.put(restamped(item.key, item.payload, shift) if restamp else item.payload)  # type: ignore[attr-defined]
            counts[item.key] += 1
        await asyncio.sleep(0.2)  # let the last ones leave before the session closes
    print(f"replayed {sum(counts.values())} messages on {len(counts)} keys from {path} at rate {rate}"
          + (", restamped" if restamp else ""))  # fmt: skip
    return 0


def replay_main(argv: Sequence[str], prog: str) -> int:
    parser = Parser(prog=prog, description=__doc__)
    parser.add_argument("recording", type=Path, help="an MCAP file written by reflexnav record")
    parser.add_argument("--rate", type=positive_number(1000, "times the recorded pace"), default=1.0,
                        help="playback speed: 1 the recorded pace, 2 twice as fast (at most 1000)")  # fmt: skip
    parser.add_argument("--restamp", action="store_true",
                        help="stamp the messages on this clock, as if recorded now (for replaying into fusion)")  # fmt: skip
    _common(parser)
    args = parser.parse_args(argv)
    if not args.recording.is_file():
        usage_error(prog, f"{args.recording}: no such file")
    try:
        from services.recorder.mcapio import summary

        summary(args.recording)
    except Exception as exc:
        usage_error(prog, f"{args.recording}: not an MCAP recording ({type(exc).__name__}: {exc})")
    bus, pattern = _bus(parser, args)
    return _run(replay(bus, args.recording, pattern, args.rate, args.restamp))


RECORD = Command("record", "write every key of a run (or --keys PATTERN) to an MCAP file", record_main)
REPLAY = Command("replay", "publish an MCAP recording back on its keys at the recorded pace", replay_main)
