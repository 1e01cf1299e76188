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

A replay never moves the robot by accident. The control keys (``cmd/velocity``,
``cmd/estop``, ``cmd/instruction`` under any namespace, and the robot's
``cmd_vel`` on either ROS bridge) are left out unless ``--keys`` names one
exactly (``--keys cmd/estop``; a wildcard does not count); an e-stop
release is never restamped; only channels whose topic is one concrete key
are replayed (a ``**`` topic would reach every key); and a file whose CRCs
fail is refused before anything is published. Each key left out is said
once, with its reason, and counted at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import logging
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

from common.bus import BusUnavailable, Traffic, ZenohBus
from common.cliparse import Command, Parser, check_output, positive_number, usage_error
from common.keys import Keys
from common.log import add_log_arguments, log_options, setup_logging
from common.service import _run
from common.zconfig import BusConfigError, add_bus_arguments, bus_options_from_args, init_zenoh_log, zenoh_config

log = logging.getLogger("replay")

#: Payloads waiting for the writer thread; beyond this a message is dropped (counted) instead of queued.
MAX_PENDING = 512
#: How long a replay waits for the subscribers of its keys to be known before the first message (s): a key
#: nobody listens to costs at most this once.
MATCH_WAIT_S = 2.0


def _key_expr(raw: str) -> str:
    import zenoh

    try:
        return str(zenoh.KeyExpr(raw))
    except zenoh.ZError as exc:
        raise argparse.ArgumentTypeError(f"{raw!r} is not a zenoh key expression ({exc})") from None


def _common(parser: Parser, keys_help: str = "zenoh key expression under the namespace (default: **, every key)") -> None:
    parser.add_argument("--keys", type=_key_expr, default="**", help=keys_help)
    add_bus_arguments(parser)
    add_log_arguments(parser, formats=False)


def _run_bus(prog: str, coro) -> int:  # type: ignore[no-untyped-def]
    """Run a command's coroutine; no router is one line and exit status 2, as for ``reflexnav say``."""
    try:
        return _run(coro)
    except BusUnavailable as exc:
        usage_error(prog, str(exc))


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

    async with bus:  # first: without a router there is no file to leave behind
        with open(out, "wb") as f:
            recorder = McapRecorder(f)

            def write() -> None:
                while (item := pending.get()) is not None:
                    key, t, payload = item
                    recorder.add(key, t, payload)
                    counts[key] += 1

            writer = threading.Thread(target=write, name="mcap writer", daemon=True)
            writer.start()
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
    check_output(prog, "--out", args.out)
    bus, pattern = _bus(parser, args)
    return _run_bus(prog, record(bus, pattern, args.out, args.duration_s))


# -- replay -------------------------------------------------------------------------------------
def refusal(key: str, pattern: str) -> str | None:
    """Why ``key`` of a recording is not replayed under ``--keys`` ``pattern`` (namespaced), or None.

    Not a concrete key (services.recorder.mcapio.key_refusal), or a control
    key that ``pattern`` does not name exactly.
    """
    from services.recorder.mcapio import is_control, key_refusal

    problem = key_refusal(key)
    if problem is None and is_control(key) and key != pattern:
        problem = f"a control key (it moves the robot): name it exactly to replay it (--keys {key})"
    return problem


def plan(channels: Sequence[str], pattern: str) -> tuple[list[str], dict[str, str]]:
    """The recording's keys that ``pattern`` selects, split into those replayed and those left out (with why)."""
    from common.keys import key_matches

    replayed, left_out = [], {}
    for key in channels:
        if not key_matches(pattern, key):
            continue
        why = refusal(key, pattern)
        if why is None:
            replayed.append(key)
        else:
            left_out[key] = why
    return replayed, left_out


async def replay(bus: ZenohBus, path: Path, pattern: str, rate: float, restamp: bool = False,
                 channels: Sequence[str] = ()) -> int:  # fmt: skip
    """Publish the recording at its pace; ``channels``: its keys, when its summary lists them (declared first)."""
    from services.recorder.mcapio import is_control, is_estop_release, read
    from services.recorder.mcapio import restamp as restamped

    counts: collections.Counter[str] = collections.Counter()
    left_out: collections.Counter[str] = collections.Counter()
    reasons: dict[str, str | None] = {}
    kept_stamps = 0  # e-stop releases, which are never restamped

    def reason(key: str) -> str | None:
        if key not in reasons:
            why = reasons[key] = refusal(key, pattern)
            if why is not None:
                log.warning("left out", extra={"fields": {"key": repr(key[:120]), "reason": why}})
        return reasons[key]

    async with bus:
        publishers: dict[str, object] = {}

        def publisher(key: str):  # type: ignore[no-untyped-def]
            pub = publishers.get(key)
            if pub is None:
                pub = publishers[key] = bus.publisher(key, Traffic.CONTROL if is_control(key) else Traffic.DATA)
            return pub

        for key in plan(channels, pattern)[0]:
            publisher(key)
        # The subscribers' declarations reach a new session a moment after it opens: wait until each key has
        # one (bounded, for a key nobody listens to), so that the first messages are not lost.
        await asyncio.gather(*(pub.wait_matched(MATCH_WAIT_S) for pub in publishers.values()))  # type: ignore[attr-defined]
        t0_wall, t0_log = time.monotonic(), None
        t0_now = time.time_ns()

        def shift(stamp_ns: int) -> int:  # the recording's wall clock onto ours (--restamp)
            return t0_now + round((stamp_ns - t0_log) / rate)

        for item in read(path, pattern):
            if reason(item.key) is not None:
                left_out[item.key] += 1
                continue
            if t0_log is None:
                t0_log = item.log_time_ns
            due = t0_wall + (item.log_time_ns - t0_log) / 1e9 / rate
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            payload = item.payload
            if restamp:
                payload = restamped(item.key, item.payload, shift)
                kept_stamps += is_estop_release(item.key, item.payload)
            if item.key not in publishers:  # a key the file's summary did not list: declared (and waited on) now
                await publisher(item.key).wait_matched(MATCH_WAIT_S)
            publishers[item.key].put(payload)  # type: ignore[attr-defined]
            counts[item.key] += 1
        await bus.flush()  # the last ones leave before the session closes
    line = f"replayed {sum(counts.values())} messages on {len(counts)} keys from {path} at rate {rate}"
    if restamp:
        line += ", restamped" + (f" (not the {kept_stamps} e-stop release(s): they keep their stamps)" if kept_stamps else "")
    if left_out:
        line += f"; left out {sum(left_out.values())} messages on {len(left_out)} keys"
    print(line)
    return 0


def replay_main(argv: Sequence[str], prog: str) -> int:
    parser = Parser(prog=prog, description=__doc__)
    parser.add_argument("recording", type=Path, help="an MCAP file written by reflexnav record")
    parser.add_argument("--rate", type=positive_number(1000, "times the recorded pace"), default=1.0,
                        help="playback speed: 1 the recorded pace, 2 twice as fast (at most 1000)")  # fmt: skip
    parser.add_argument("--restamp", action="store_true",
                        help="stamp the messages on this clock, as if recorded now (for replaying into fusion); "
                             "an e-stop release keeps its recorded stamp")  # fmt: skip
    _common(parser, "zenoh key expression under the namespace (default: **, every key but the control keys "
                    "cmd/velocity, cmd/estop, cmd/instruction and the robot's cmd_vel: those only when named "
                    "exactly, e.g. --keys cmd/estop)")  # fmt: skip
    args = parser.parse_args(argv)
    if not args.recording.is_file():
        usage_error(prog, f"{args.recording}: no such file")
    from services.recorder.mcapio import CorruptRecording, summary, verify

    try:
        channels = list(summary(args.recording))
    except Exception as exc:
        usage_error(prog, f"{args.recording}: not an MCAP recording ({type(exc).__name__}: {exc})")
    try:
        checked = verify(args.recording)
    except CorruptRecording as exc:
        usage_error(prog, f"{args.recording}: corrupt, not replayed ({exc})")
    if not checked:
        print(f"{prog}: {args.recording} carries no CRCs: a corrupt message in it cannot be detected", file=sys.stderr)
    bus, pattern = _bus(parser, args)
    replayed, left_out = plan(channels, pattern)
    if channels and not replayed:
        why = "; ".join(f"{key[:60]!r}: {reason}" for key, reason in list(left_out.items())[:2])
        usage_error(prog, f"{args.recording}: nothing to replay under --keys {args.keys}" + (f" ({why})" if why else ""))
    return _run_bus(prog, replay(bus, args.recording, pattern, args.rate, args.restamp, channels))


RECORD = Command("record", "write every key of a run (or --keys PATTERN) to an MCAP file", record_main)
REPLAY = Command("replay", "publish an MCAP recording back on its keys at the recorded pace", replay_main)
