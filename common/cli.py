"""The ``reflexnav`` command: run the system and talk to it.

    reflexnav up                       start every service over an embedded router
    reflexnav router                   only the router, for services started elsewhere
    reflexnav say "Go to the kitchen"  publish an instruction (--stop to stop)
    reflexnav status                   live services, and rate and age of every key
    reflexnav estop                    engage the latched e-stop (--release to lift it)

and the commands the services register (``reflexnav --help`` lists them),
e.g. ``reflexnav calibrate`` from the camera service. A service adds one
with an entry point in the ``reflexnav.commands`` group naming a
:class:`Command`; ``common`` never imports a service.

Every command but ``up`` is a zenoh client of ``tcp/127.0.0.1:7447`` unless
told otherwise (the bus flags of ``--help``), and fails at once with a clear
message when nothing is there. A mistake in a flag or an environment value
is one line naming it, with exit status 2.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import logging
import sys
import time
from importlib import metadata
from typing import Any, Sequence

from common.bus import BusUnavailable, Traffic, ZenohBus
from common.cliparse import EXIT_USAGE, Command, Parser, positive_number, usage_error
from common.instruction import next_instruction_id
from common.keys import Keys
from common.launcher import (
    DEFAULT_LISTEN,
    SERVICES,
    LaunchPlan,
    RouterUnavailable,
    merge_args,
    parse_extra_args,
    registered_profiles,
    router_options,
    up,
)
from common.log import add_log_arguments, log_options, setup_logging
from common.messages import MAX_LABEL_CHARS, MODES, EStop, Instruction, MessageError, Velocity, peek_header
from common.zconfig import BusConfigError, add_bus_arguments, bus_options_from_args, init_zenoh_log, zenoh_config

log = logging.getLogger("reflexnav")

#: Entry-point group of the subcommands services add.
COMMANDS_GROUP = "reflexnav.commands"


def registered_commands() -> dict[str, Command]:
    """The subcommands services registered, by name (a broken entry is skipped with a warning)."""
    found: dict[str, Command] = {}
    for ep in metadata.entry_points(group=COMMANDS_GROUP):
        try:
            command = ep.load()
        except Exception as exc:  # a broken optional command must not take the whole CLI down
            log.warning("cannot load command %s (%s: %s)", ep.name, type(exc).__name__, exc)
            continue
        found[command.name] = command
    return found


def _client_bus(args: argparse.Namespace) -> tuple[ZenohBus, str]:
    """The command's bus, from the options and config ``main`` validated."""
    opts = args.bus_options
    return ZenohBus(args.bus_config, keys=Keys(opts.namespace), describe=opts.describe()), opts.describe()


# -- say ----------------------------------------------------------------------------------
def _who(key: str) -> str:
    """``held/<service>/<instance>/<what>`` (under any namespace) as ``service on instance``."""
    *_, service, instance, _what = key.split("/")
    return f"{service} {instance}"


async def _confirmed(bus: ZenohBus, key: str, decoder: Any, ok: Any, timeout_s: float, again: Any = None) -> list[str]:
    """Ask ``key`` (an acting service's ``held/...``) until an answer satisfies ``ok``; who answered so.

    ``again`` (if given) runs before every round: the e-stop is re-published until it is confirmed.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if again is not None:
            again()
        replies = await bus.query(key, decoder, timeout_s=min(0.5, timeout_s))
        who = sorted(_who(r.key) for r in replies if ok(r.msg))
        if who or time.monotonic() >= deadline:
            return who
        await asyncio.sleep(0.05)


async def say(args: argparse.Namespace) -> int:
    """Publish an instruction and confirm it from fusion, the one service that drives by it.

    Its id is larger than every id the robot's holders report (and than the
    clock in ms): those holders refuse an id far beyond theirs, and only the
    robot's holders may answer the query (docs/deploy.md), so no other
    process can hand out an id that locks this command out.
    """
    text = "" if args.stop else " ".join(args.text).strip()
    if not text and not args.stop:
        print("reflexnav say: give an instruction, or --stop", file=sys.stderr)
        return EXIT_USAGE
    bus, _ = _client_bus(args)
    async with bus:
        key = bus.keys.cmd_instruction
        known = [r.msg for r in await bus.query(key, Instruction.decode, timeout_s=args.timeout_s)]
        ins = Instruction(id=next_instruction_id(known, time.time_ns()), text=text, stamp_ns=time.time_ns(), mode=args.fusion_mode or "")
        bus.put(key, ins)
        who = await _confirmed(
            bus, bus.keys.held_by("fusion", "instruction"), Instruction.decode, lambda m: m.id == ins.id, args.timeout_s
        )
    what = "stop" if ins.is_stop else repr(ins.text)
    if who:
        print(f"instruction {ins.id}: {what} (held by {', '.join(who)})")
        return 0
    print(
        f"instruction {ins.id}: {what} published, but fusion did not confirm it (is fusion running? `reflexnav status`)",
        file=sys.stderr,
    )
    return 1


# -- estop --------------------------------------------------------------------------------
def _estop_reason(raw: str) -> str:
    if len(raw) > MAX_LABEL_CHARS:
        raise argparse.ArgumentTypeError(f"at most {MAX_LABEL_CHARS} characters, got {len(raw)}")
    return raw


async def estop(args: argparse.Namespace) -> int:
    """Engage (or ``--release``) the latched e-stop and confirm it from the base, the one service that obeys it.

    It is re-published until the base reports exactly this state, so a
    sample lost while the session settles cannot leave the robot running.
    """
    engaged = not args.release
    bus, _ = _client_bus(args)
    async with bus:
        key = bus.keys.cmd_estop
        state = EStop(stamp_ns=time.time_ns(), engaged=engaged, reason=args.reason)
        who = await _confirmed(
            bus, bus.keys.held_by("base", "estop"), EStop.decode, lambda m: m == state, args.timeout_s,
            again=lambda: bus.put(key, state, Traffic.CONTROL),
        )  # fmt: skip
    what = "engaged" if engaged else "released"
    if who:
        print(f"e-stop {what} (held by {', '.join(who)})")
        return 0
    print(f"e-stop {what}: published, but the base did not confirm it (is the base running? `reflexnav status`)", file=sys.stderr)
    return 1


# -- status -------------------------------------------------------------------------------
def _stamp_of(payload: bytes) -> int | None:
    header = peek_header(payload)
    stamp = header.get("stamp_ns") if header is not None else None
    return stamp if isinstance(stamp, int) else None


def _shm_text(shm: Any) -> str:
    """A service's shared-memory counts for status: ``off``, or written into it, fallen back to the network, received."""
    if shm is None:
        return "off"
    if not isinstance(shm, dict) or not all(isinstance(shm.get(k), int) for k in ("written", "fallbacks", "received")):
        return "-"
    return f"out {shm['written']}, fallback {shm['fallbacks']}, in {shm['received']}"


def _held_text(held: list[tuple[str, bytes]], live: set[str]) -> tuple[str, str]:
    """What fusion drives by and what the base obeys, from their ``held/...`` answers, for status."""
    instruction = "none yet" if "fusion" in live else "- (fusion is not running)"
    estop = "none yet" if "base" in live else "- (the base is not running)"
    for key, payload in sorted(held):
        try:
            if key.endswith("/instruction"):
                ins = Instruction.decode(payload)
                instruction = f"{ins.id}: {'stop' if ins.is_stop else repr(ins.text)}" + (f" (mode {ins.mode})" if ins.mode else "")
            elif key.endswith("/estop"):
                state = EStop.decode(payload)
                estop = ("ENGAGED" if state.engaged else "released") + (f" ({state.reason!r})" if state.reason else "")
        except MessageError:
            continue
    return instruction, estop


def _reason_of(payload: bytes | None) -> str:
    """Fusion's latest decision, from the last ``cmd/velocity`` seen."""
    if payload is None:
        return "- (no cmd/velocity seen)"
    try:
        v = Velocity.decode(payload)
    except MessageError:
        return "- (undecodable)"
    return f"{v.reason}" + (f", mode {v.mode}" if v.mode else "") + f" (v {v.linear_x_mps:.2f} m/s, w {v.angular_z_radps:.2f} rad/s)"


async def status(args: argparse.Namespace) -> int:
    """Live and ready services, what the robot drives by (instruction, e-stop, fusion's reason), every key's rate."""
    bus, where = _client_bus(args)
    stats: dict[str, list] = collections.defaultdict(lambda: [0, 0, None])  # count, bytes, last stamp
    last_velocity: list[bytes] = []

    def on_sample(key: str, payload: bytes) -> None:
        s = stats[key]
        s[0] += 1
        s[1] += len(payload)
        s[2] = _stamp_of(payload)
        if key == bus.keys.cmd_velocity:
            last_velocity[:] = [payload]

    async with bus:
        # A raw wildcard subscription: status reads every key without decoding whole messages.
        undeclare = bus.tap(bus.keys.key("**"), on_sample)
        tokens, ready, counters, held = await asyncio.gather(
            bus.alive(bus.keys.health_all, timeout_s=1.0),
            bus.alive(bus.keys.ready_all, timeout_s=1.0),
            bus.query_raw(bus.keys.stats_all, 1.0),
            bus.query_raw(bus.keys.held_all, 1.0),
        )
        counters = {key: peek_header(payload) or {} for key, payload in counters}
        t0 = time.monotonic()
        await asyncio.sleep(args.duration_s)
        elapsed = time.monotonic() - t0
        undeclare()
    now = time.time_ns()
    ready_ids = {tuple(t.split("/")[-2:]) for t in ready}
    live = {token.split("/")[-2] for token in tokens}
    instruction, estop_state = _held_text(held, live)
    print(f"bus: {where}  namespace: {bus.keys.namespace or '-'}")
    print(f"instruction: {instruction}")
    print(f"e-stop:      {estop_state}")
    print(f"fusion:      {_reason_of(last_velocity[0] if last_velocity else None)}")
    print(f"\nservices ({len(tokens)} live, {len(ready_ids)} ready):")
    print(f"  {'service':<10} {'instance':<28} {'state':<8} {'shared memory':<32} dropped")
    for token in tokens:
        *_, service, instance = token.split("/")
        counts = next((c for k, c in counters.items() if k.endswith(f"/{service}/{instance}")), {})
        dropped = counts.get("dropped")
        if isinstance(dropped, dict):
            total = sum(v for v in dropped.values() if isinstance(v, int))
            where = ", ".join(f"{k} {v}" for k, v in sorted(dropped.items())[:4])
            text = f"{total}" + (f" ({where})" if where else "")
        else:
            text = "-"
        state = "ready" if (service, instance) in ready_ids else "starting"
        held = counts.get("instruction")  # a scorer's report: the id it scores for (it answers no query for it)
        if isinstance(held, dict) and held:
            text += f"; scoring for instruction {', '.join(str(i) for i in sorted(set(held.values())))}"
        print(f"  {service:<10} {instance:<28} {state:<8} {_shm_text(counts.get('shm', '-')):<32} {text}")
    print(f"\nkeys over {elapsed:.1f} s:")
    print(f"  {'key':<28} {'rate_hz':>8} {'age_ms':>9} {'kB/msg':>8}")
    for key in sorted(stats):
        count, nbytes, stamp = stats[key]
        age = f"{(now - stamp) / 1e6:9.0f}" if stamp else f"{'-':>9}"
        print(f"  {key:<28} {count / elapsed:8.1f} {age} {nbytes / count / 1e3:8.1f}")
    if not stats:
        print("  (nothing published)")
    ready_names = {service for service, _ in ready_ids}
    missing = [name for name in args.require if name not in ready_names]
    if missing:
        what = ", ".join(f"{n} ({'live, still starting' if n in live else 'not live'})" for n in missing)
        print(f"reflexnav status: not ready: {what}", file=sys.stderr)
        return 1
    return 0


def _service_names(raw: str) -> list[str]:
    names = [n.strip() for n in raw.split(",") if n.strip()]
    for name in names:
        if not name.replace("_", "").replace("-", "").isalnum():
            raise argparse.ArgumentTypeError(f"{name!r} is not a service name")
    return names


# -- up -----------------------------------------------------------------------------------
async def run_up(args: argparse.Namespace) -> int:
    return await up(args.plan, args.router_options, args.router_config)


def _prepare_up(args: argparse.Namespace) -> None:
    """Validate ``up``/``router`` flags while parsing (one line, exit 2): services, --args, the bus.

    The router listens on ``--listen``, else on the config file's first listen
    endpoint, else on the default loopback one.
    """
    listen = args.listen[-1] if args.listen else _file_listen(args.zenoh_config) or DEFAULT_LISTEN
    profile = registered_profiles()[args.profile] if getattr(args, "profile", None) else None
    if args.services is not None:
        services = tuple(s.strip() for s in args.services.split(",") if s.strip())
    else:
        services = profile.services if profile is not None else SERVICES
    extra = merge_args(profile.args if profile is not None else {}, parse_extra_args(args.args))
    args.plan = LaunchPlan(
        listen=listen, services=services, namespace=args.namespace or "", extra_args=extra,
        child_zenoh_config=getattr(args, "child_zenoh_config", "") or "",
    )  # fmt: skip
    args.router_options = router_options(args.plan, bus_options_from_args(args, defaults=router_options(args.plan)))
    args.router_config = zenoh_config(args.router_options)


def _file_listen(config_file: str | None) -> str | None:
    """The first listen endpoint of a zenoh config file, if it names one."""
    import json

    if not config_file:
        return None
    import zenoh

    try:
        endpoints = json.loads(zenoh.Config.from_file(config_file).get_json("listen/endpoints"))
    except Exception:  # a broken file is reported where the config is built
        return None
    if isinstance(endpoints, dict):  # per-mode endpoints: {router: [...], peer: [...]}
        endpoints = endpoints.get("router", [])
    return endpoints[0] if isinstance(endpoints, list) and endpoints and isinstance(endpoints[0], str) else None


_positive_seconds = positive_number(3600, "seconds")


def build_parser(commands: dict[str, Command] | None = None) -> argparse.ArgumentParser:
    parser = Parser(prog="reflexnav", description=__doc__)
    add_log_arguments(parser, formats=False)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for name, what, services in (
        ("up", "start every service over an embedded zenoh router", ",".join(SERVICES)),
        ("router", "only the router (and the latched instruction/e-stop), e.g. on the robot", ""),
    ):
        p = sub.add_parser(name, help=what, description=what)
        if name == "up":
            profiles = registered_profiles()
            p.add_argument(
                "--profile", choices=sorted(profiles), metavar="NAME",
                help="a named system: " + "; ".join(f"{n}: {pr.help}" for n, pr in sorted(profiles.items()))
                + " (--services and --args still apply)",
            )  # fmt: skip
            p.add_argument("--services", default=None, help=f"comma-separated services to start (default: {services})")
            p.add_argument(
                "--args",
                action="append",
                default=[],
                metavar="SERVICE=ARGS",
                help="extra arguments for one service, e.g. --args camera='--max-rate-hz 5' (repeatable)",
            )
            p.add_argument(
                "--child-zenoh-config", default="", metavar="PATTERN",
                help="each service's zenoh config file, {service} replaced by its name, "
                "e.g. deploy/zenoh/robot-{service}.json5 (a secured robot, docs/deploy.md)",
            )
        else:
            p.set_defaults(services="", args=[])
        add_bus_arguments(p, mode=False, connect=False)
        p.set_defaults(run=run_up, prepare=_prepare_up)

    p = sub.add_parser("say", help="publish an instruction on cmd/instruction")
    p.add_argument("text", nargs="*", help="the instruction, e.g. 'Go to the kitchen'")
    p.add_argument("--stop", action="store_true", help="publish the empty instruction: stop")
    p.add_argument("--fusion-mode", choices=MODES, help="fusion mode for this instruction (default: fusion's own)")
    p.add_argument("--timeout-s", type=_positive_seconds, default=1.0, help="how long to wait for holders to answer")
    add_bus_arguments(p)
    p.set_defaults(run=say)

    p = sub.add_parser("estop", help="engage the latched e-stop on cmd/estop (--release to lift it)")
    p.add_argument("--release", action="store_true", help="release the e-stop instead of engaging it")
    p.add_argument("--reason", default="", type=_estop_reason, help="why, shown in the holders' logs")
    p.add_argument("--timeout-s", type=_positive_seconds, default=2.0, help="how long to wait for a holder to confirm")
    add_bus_arguments(p)
    p.set_defaults(run=estop)

    p = sub.add_parser(
        "status", help="live and ready services, the instruction, the e-stop, fusion's latest reason, and every key's rate"
    )
    p.add_argument("--duration-s", type=_positive_seconds, default=2.0, help="how long to listen")
    p.add_argument(
        "--require", type=_service_names, default=[], metavar="SERVICE[,SERVICE]",
        help="exit 1 unless these services are ready: a scorer once its model is loaded, the others once started "
        "(a container healthcheck: --require fusion --duration-s 0.1)",
    )
    add_bus_arguments(p)
    p.set_defaults(run=status)

    for command in (commands or {}).values():
        sub.add_parser(command.name, help=command.help, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = registered_commands()
    first = next((a for a in argv if not a.startswith("-")), None)
    if first in commands:
        # A service's command parses its own arguments (and its own --help).
        i = argv.index(first)
        return commands[first].main(argv[:i] + argv[i + 1 :], f"reflexnav {first}")
    parser = build_parser(commands)
    args = parser.parse_args(argv)
    try:
        level, _ = log_options(args)
        if hasattr(args, "prepare"):
            args.prepare(args)
        else:  # refuse a bad bus flag before connecting
            args.bus_options = bus_options_from_args(args)
            args.bus_config = zenoh_config(args.bus_options)
    except (BusConfigError, ValueError) as exc:
        usage_error(f"reflexnav {args.command}", str(exc))
    setup_logging(level)
    init_zenoh_log()
    try:
        return asyncio.run(args.run(args))
    except (BusUnavailable, RouterUnavailable) as exc:
        print(f"reflexnav {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
