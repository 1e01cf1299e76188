"""The ``reflexnav`` command: run the system and talk to it.

    reflexnav up                       start every service over an embedded router
    reflexnav router                   only the router, for services started elsewhere
    reflexnav say "Go to the kitchen"  publish an instruction (--stop to stop)
    reflexnav status                   live services, and rate and age of every key
    reflexnav estop                    engage the latched e-stop (--release to lift it)
    reflexnav calibrate ...            make and check the camera's calibration file
                                       (the same as python -m services.camera calibrate)

Every command but ``up`` is a zenoh client of ``tcp/127.0.0.1:7447`` unless
told otherwise (the bus flags of ``--help``), and fails at once with a clear
message when nothing is there.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import logging
import sys
import time
from typing import Sequence

import msgpack

from common.bus import BusUnavailable, Traffic, ZenohBus
from common.instruction import next_instruction_id
from common.keys import Keys
from common.launcher import DEFAULT_LISTEN, SERVICES, LaunchPlan, parse_extra_args, up
from common.log import setup_logging
from common.messages import MAX_LABEL_CHARS, MODES, EStop, Instruction
from common.zconfig import BusOptions, add_bus_arguments, bus_options_from_args, zenoh_config

log = logging.getLogger("reflexnav")


def _client_bus(args: argparse.Namespace) -> tuple[ZenohBus, BusOptions]:
    opts = bus_options_from_args(args)
    return ZenohBus(zenoh_config(opts), keys=Keys(opts.namespace), describe=", ".join(opts.connect)), opts


# -- say ----------------------------------------------------------------------------------
async def say(args: argparse.Namespace) -> int:
    text = "" if args.stop else " ".join(args.text).strip()
    if not text and not args.stop:
        print("reflexnav say: give an instruction, or --stop", file=sys.stderr)
        return 2
    bus, _ = _client_bus(args)
    async with bus:
        key = bus.keys.cmd_instruction
        known = [r.msg for r in await bus.query(key, Instruction.decode, timeout_s=args.timeout_s)]
        ins = Instruction(
            id=next_instruction_id(known, time.time_ns()), text=text, stamp_ns=time.time_ns(), mode=args.mode or ""
        )
        bus.put(key, ins)
        # Confirm: ask the holders (clip, detic, fusion, the launcher) what they now hold.
        holders = 0
        deadline = time.monotonic() + args.timeout_s
        while time.monotonic() < deadline:
            replies = await bus.query(key, Instruction.decode, timeout_s=args.timeout_s)
            holders = sum(1 for r in replies if r.msg.id == ins.id)
            if holders:
                break
            await asyncio.sleep(0.05)
    what = "stop" if ins.is_stop else repr(ins.text)
    if holders:
        print(f"instruction {ins.id}: {what} (held by {holders} process{'es' if holders != 1 else ''})")
        return 0
    print(f"instruction {ins.id}: {what} published, but no service confirmed it", file=sys.stderr)
    return 1


# -- estop --------------------------------------------------------------------------------
def _estop_reason(raw: str) -> str:
    if len(raw) > MAX_LABEL_CHARS:
        raise argparse.ArgumentTypeError(f"at most {MAX_LABEL_CHARS} characters, got {len(raw)}")
    return raw


async def estop(args: argparse.Namespace) -> int:
    """Engage (or ``--release``) the latched e-stop and confirm who holds it.

    The state with the newest ``stamp_ns`` wins at every holder (base,
    fusion, the launcher). It is re-published until a holder reports
    exactly this state, so a sample lost while the session settles cannot
    leave the robot running.
    """
    engaged = not args.release
    bus, _ = _client_bus(args)
    async with bus:
        key = bus.keys.cmd_estop
        state = EStop(stamp_ns=time.time_ns(), engaged=engaged, reason=args.reason)
        holders = 0
        deadline = time.monotonic() + args.timeout_s
        while True:
            bus.put(key, state, Traffic.CONTROL)
            replies = await bus.query(key, EStop.decode, timeout_s=min(0.5, args.timeout_s))
            holders = sum(1 for r in replies if r.msg == state)
            if holders or time.monotonic() >= deadline:
                break
            await asyncio.sleep(0.05)
    what = "engaged" if engaged else "released"
    if holders:
        print(f"e-stop {what} (held by {holders} process{'es' if holders != 1 else ''})")
        return 0
    print(f"e-stop {what}: published, but no service confirmed it", file=sys.stderr)
    return 1


# -- status -------------------------------------------------------------------------------
def _stamp_of(payload: bytes) -> int | None:
    try:
        obj = msgpack.unpackb(payload, raw=False, max_map_len=64, max_array_len=100_000)
    except Exception:
        return None
    stamp = obj.get("stamp_ns") if isinstance(obj, dict) else None
    return stamp if isinstance(stamp, int) else None


async def status(args: argparse.Namespace) -> int:
    bus, opts = _client_bus(args)
    stats: dict[str, list] = collections.defaultdict(lambda: [0, 0, None])  # count, bytes, last stamp

    def on_sample(key: str, payload: bytes) -> None:
        s = stats[key]
        s[0] += 1
        s[1] += len(payload)
        s[2] = _stamp_of(payload)

    async with bus:
        # A raw wildcard subscription: status reads every key without decoding whole messages.
        undeclare = bus.tap(bus.keys.key("**"), on_sample)
        tokens = await bus.alive(bus.keys.health_all, timeout_s=1.0)
        t0 = time.monotonic()
        await asyncio.sleep(args.duration_s)
        elapsed = time.monotonic() - t0
        undeclare()
    now = time.time_ns()
    print(f"bus: {', '.join(opts.connect)}  namespace: {opts.namespace or '-'}")
    print(f"\nservices ({len(tokens)} live):")
    for token in tokens:
        *_, service, instance = token.split("/")
        print(f"  {service:<10} {instance}")
    print(f"\nkeys over {elapsed:.1f} s:")
    print(f"  {'key':<28} {'rate_hz':>8} {'age_ms':>9} {'kB/msg':>8}")
    for key in sorted(stats):
        count, nbytes, stamp = stats[key]
        age = f"{(now - stamp) / 1e6:9.0f}" if stamp else f"{'-':>9}"
        print(f"  {key:<28} {count / elapsed:8.1f} {age} {nbytes / count / 1e3:8.1f}")
    if not stats:
        print("  (nothing published)")
    return 0


# -- up -----------------------------------------------------------------------------------
async def run_up(args: argparse.Namespace) -> int:
    services = tuple(s.strip() for s in args.services.split(",") if s.strip())
    plan = LaunchPlan(
        listen=args.listen,
        services=services,
        namespace=args.namespace or "",
        extra_args=parse_extra_args(args.args),
    )
    return await up(plan)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reflexnav", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log-level", default="INFO")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("up", help="start every service over an embedded zenoh router")
    p.add_argument("--listen", default=DEFAULT_LISTEN, help=f"router endpoint (default {DEFAULT_LISTEN})")
    p.add_argument("--services", default=",".join(SERVICES), help="comma-separated services to start")
    p.add_argument("--namespace", default="", help="robot namespace for every key")
    p.add_argument(
        "--args",
        action="append",
        default=[],
        metavar="SERVICE=ARGS",
        help="extra arguments for one service, e.g. --args camera='--max-rate-hz 5' (repeatable)",
    )
    p.set_defaults(run=run_up)

    p = sub.add_parser("router", help="only the router (and the latched instruction/e-stop), e.g. on the robot")
    p.add_argument("--listen", default=DEFAULT_LISTEN, help=f"router endpoint (default {DEFAULT_LISTEN})")
    p.add_argument("--namespace", default="", help="robot namespace for every key")
    p.set_defaults(run=run_up, services="", args=[])

    p = sub.add_parser("say", help="publish an instruction on cmd/instruction")
    p.add_argument("text", nargs="*", help="the instruction, e.g. 'Go to the kitchen'")
    p.add_argument("--stop", action="store_true", help="publish the empty instruction: stop")
    p.add_argument("--mode", choices=MODES, help="fusion mode for this instruction (default: fusion's own)")
    p.add_argument("--timeout-s", type=float, default=1.0, help="how long to wait for holders to answer")
    add_bus_arguments(p, mode_flag="--zenoh-mode")
    p.set_defaults(run=say)

    p = sub.add_parser("estop", help="engage the latched e-stop on cmd/estop (--release to lift it)")
    p.add_argument("--release", action="store_true", help="release the e-stop instead of engaging it")
    p.add_argument("--reason", default="", type=_estop_reason, help="why, shown in the holders' logs")
    p.add_argument("--timeout-s", type=float, default=2.0, help="how long to wait for a holder to confirm")
    add_bus_arguments(p)
    p.set_defaults(run=estop)

    # Parsed by services.camera.calibrate (see main); listed here for --help.
    sub.add_parser("calibrate", help="make and check the camera's calibration file (see 'reflexnav calibrate --help')")

    p = sub.add_parser("status", help="list live services and the rate and age of every key")
    p.add_argument("--duration-s", type=float, default=2.0, help="how long to listen")
    add_bus_arguments(p)
    p.set_defaults(run=status)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["calibrate"]:
        # Its own parser, shared with `python -m services.camera calibrate`; needs no bus.
        from services.camera import calibrate

        return calibrate.main(argv[1:], prog="reflexnav calibrate")
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        return asyncio.run(args.run(args))
    except BusUnavailable as exc:
        print(f"reflexnav {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
