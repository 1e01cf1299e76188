"""``reflexnav up``: every service as its own process, on one machine.

The launcher holds a zenoh session in router mode on one loopback endpoint
(default ``tcp/127.0.0.1:7447``): no installed router, no multicast. Each
service is started as ``python -m services.<name> --connect <endpoint>``,
its output streamed with a ``name |`` prefix. The launcher also keeps the
current instruction and e-stop state for late joiners, so a service that
restarts picks them up even when no other holder is alive.

Ctrl-C (SIGINT) or SIGTERM stops every service (SIGTERM, then SIGKILL after
``stop_timeout_s``); a service that dies on its own stops the rest, and the
launcher exits non-zero. The router stops last: after its children, and
after any other service still connected to it has left (at most
``ROUTER_DRAIN_S``), so a service manager that stops everything at once
still gets the base's last zero to the robot. Children get SIGTERM from the
kernel if the launcher itself dies (Linux ``PR_SET_PDEATHSIG``), so none is
orphaned.
"""

from __future__ import annotations

import asyncio
import ctypes
import logging
import os
import shlex
import signal
import sys
from dataclasses import dataclass, field

from typing import Any

from common.bus import Bus, TokenSet, ZenohBus
from common.cliparse import EXIT_USAGE
from common.estop import LatchedEStop
from common.instruction import CurrentInstruction
from common.keys import Keys
from common.service import instance_id
from common.zconfig import DEFAULT_ENDPOINT, BusConfigError, BusOptions, check_endpoint, zenoh_config

log = logging.getLogger("launcher")

SERVICES = ("camera", "clip", "detic", "fusion", "base")
#: Services ``--services`` may name: the default set and the simulator (``reflexnav demo`` starts it in the camera's place).
KNOWN_SERVICES = SERVICES + ("sim",)
DEFAULT_LISTEN = DEFAULT_ENDPOINT
#: Bytes of a child's output relayed at a time; a longer line is relayed in pieces, never lost.
PUMP_CHUNK = 64 * 1024
#: When a service dies while the system is still starting, how long the others that are still starting may take to
#: either get ready or exit with their own reason (each scorer's hint when its weights are missing offline).
STARTING_GRACE_S = 20.0
#: Once told to stop (and its own children stopped), how long the router keeps routing while services are still
#: connected to it, so that those stopping at the same moment get their last messages (the base's zero) through.
ROUTER_DRAIN_S = 1.0


@dataclass(frozen=True)
class LaunchPlan:
    """What ``reflexnav up`` starts and where."""

    listen: str = DEFAULT_LISTEN
    services: tuple[str, ...] = SERVICES
    namespace: str = ""
    #: Extra command-line arguments per service name.
    extra_args: dict[str, tuple[str, ...]] = field(default_factory=dict)
    stop_timeout_s: float = 4.0
    #: Each child's zenoh config file, ``{service}`` replaced by its name ("" = none: the bus flags only).
    child_zenoh_config: str = ""

    def __post_init__(self) -> None:
        unknown = [s for s in self.services if s not in KNOWN_SERVICES]
        if unknown:
            raise BusConfigError(f"--services: unknown service(s) {', '.join(unknown)}; known: {', '.join(KNOWN_SERVICES)}")
        unknown = [s for s in self.extra_args if s not in KNOWN_SERVICES]
        if unknown:
            raise BusConfigError(f"--args: unknown service(s) {', '.join(unknown)}; known: {', '.join(KNOWN_SERVICES)}")
        check_endpoint(self.listen, "--listen")
        if self.child_zenoh_config:
            for name in self.services:
                path = self.child_zenoh_config.replace("{service}", name)
                if not os.path.isfile(path):
                    raise BusConfigError(f"--child-zenoh-config: no such file for {name}: {path}")

    @property
    def child_endpoint(self) -> str:
        """Where the children connect: the router's endpoint, with a wildcard host made loopback."""
        proto, _, rest = self.listen.partition("/")
        for anyhost in ("0.0.0.0:", "[::]:"):
            if rest.startswith(anyhost):
                rest = ("127.0.0.1:" if anyhost == "0.0.0.0:" else "[::1]:") + rest[len(anyhost):]
        return f"{proto}/{rest}"

    def command(self, name: str) -> list[str]:
        cmd = [sys.executable, "-m", f"services.{name}", "--zenoh-mode", "client", "--connect", self.child_endpoint]
        if self.child_zenoh_config:
            cmd += ["--zenoh-config", self.child_zenoh_config.replace("{service}", name)]
        if self.namespace:
            cmd += ["--namespace", self.namespace]
        return cmd + list(self.extra_args.get(name, ()))


#: Entry-point group of the launch profiles services add (``reflexnav up --profile NAME``).
PROFILES_GROUP = "reflexnav.profiles"


@dataclass(frozen=True)
class LaunchProfile:
    """A named system for ``reflexnav up --profile NAME``: which services, with which arguments.

    A service package registers one with an entry point in the ``reflexnav.profiles`` group (the
    simulator's ``sim``), so ``common`` never needs to know the service's flags. ``--services``
    and ``--args`` given with the profile still apply: the services replace the profile's, the
    arguments come after its own (a later flag wins).
    """

    name: str
    help: str
    services: tuple[str, ...]
    args: dict[str, tuple[str, ...]] = field(default_factory=dict)


def registered_profiles() -> dict[str, LaunchProfile]:
    """The launch profiles services registered, by name (a broken entry is skipped with a warning)."""
    from importlib import metadata

    found: dict[str, LaunchProfile] = {}
    for ep in metadata.entry_points(group=PROFILES_GROUP):
        try:
            profile = ep.load()
        except Exception as exc:  # a broken optional profile must not take `up` down
            log.warning("cannot load launch profile %s (%s: %s)", ep.name, type(exc).__name__, exc)
            continue
        found[profile.name] = profile
    return found


def merge_args(*layers: dict[str, tuple[str, ...]]) -> dict[str, tuple[str, ...]]:
    """Per-service arguments, each layer's after the previous ones'."""
    out: dict[str, tuple[str, ...]] = {}
    for layer in layers:
        for name, words in layer.items():
            out[name] = out.get(name, ()) + tuple(words)
    return out


def parse_extra_args(items: list[str]) -> dict[str, tuple[str, ...]]:
    """``["clip=--max-rate-hz 5", ...]`` to ``{"clip": ("--max-rate-hz", "5")}``; BusConfigError names a bad one."""
    out: dict[str, tuple[str, ...]] = {}
    for item in items:
        name, sep, rest = item.partition("=")
        if not sep:
            raise BusConfigError(f"--args {item!r}: expected SERVICE=ARGS, e.g. clip='--max-rate-hz 5'")
        try:
            words = tuple(shlex.split(rest))
        except ValueError as exc:
            raise BusConfigError(f"--args {item!r}: {exc}") from None
        out[name.strip()] = out.get(name.strip(), ()) + words
    return out


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


async def _stream(name: str, stream: asyncio.StreamReader) -> None:
    """Relay a child's output line by line with a ``name |`` prefix, whatever the line lengths.

    Reads in chunks rather than ``readline()``, whose 64 KiB limit would end
    the pump (and lose the child's later output) at the first long line; a
    line longer than a chunk is relayed in pieces, the prefix only at its start.
    """
    prefix = f"{name:<7}| ".encode()
    out = sys.stdout.buffer
    at_line_start = True
    while chunk := await stream.read(PUMP_CHUNK):
        pieces = chunk.split(b"\n")
        for i, piece in enumerate(pieces):
            last = i == len(pieces) - 1
            if last and not piece:
                break  # the chunk ended with a newline
            if at_line_start:
                out.write(prefix)
            out.write(piece)
            if last:
                at_line_start = False
            else:
                out.write(b"\n")
                at_line_start = True
        out.flush()
    if not at_line_start:
        out.write(b"\n")
        out.flush()


class Launcher:
    def __init__(self, plan: LaunchPlan) -> None:
        self.plan = plan
        self.children: dict[str, asyncio.subprocess.Process] = {}
        self._pumps: list[asyncio.Task[None]] = []
        #: When every service started here became ready (loop time), once it has.
        self.ready_at: float | None = None

    async def _spawn(self, name: str) -> None:
        # The router's own config and endpoints are not the children's: each child joins as a client.
        env = {k: v for k, v in os.environ.items() if k not in ("REFLEXNAV_ZENOH_CONFIG", "REFLEXNAV_LISTEN")}
        env["PYTHONUNBUFFERED"] = "1"
        proc = await asyncio.create_subprocess_exec(
            *self.plan.command(name),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            env=env,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops the children in order
        )
        assert proc.stdout is not None
        self._pumps.append(asyncio.create_task(_stream(name, proc.stdout)))
        self.children[name] = proc
        log.info("started", extra={"fields": {"service": name, "pid": proc.pid}})

    async def stop(self) -> None:
        """SIGTERM every child, SIGKILL what is left after the timeout."""
        alive = [p for p in self.children.values() if p.returncode is None]
        for proc in alive:
            try:
                proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        if alive:
            _done, pending = await asyncio.wait(
                [asyncio.create_task(p.wait()) for p in alive], timeout=self.plan.stop_timeout_s
            )
            for proc in alive:
                if proc.returncode is None:
                    log.warning("killing", extra={"fields": {"pid": proc.pid}})
                    proc.kill()
                    await proc.wait()
        if self._pumps:
            await asyncio.wait(self._pumps, timeout=1.0)

    async def run(self, bus: Bus, stop: asyncio.Event, ready: TokenSet | None = None, estop: LatchedEStop | None = None) -> int:
        for name in self.plan.services:
            await self._spawn(name)
        if not self.children:
            log.info("router only: no service started; Ctrl-C to stop")
        waits = {asyncio.create_task(p.wait()): name for name, p in self.children.items()}
        stopper = asyncio.create_task(stop.wait())
        watcher = asyncio.create_task(self._announce_ready(ready, estop)) if ready is not None and self.children else None
        done, _ = await asyncio.wait([stopper, *waits], return_when=asyncio.FIRST_COMPLETED)
        status = 0
        failed = [task for task in done if task in waits]
        if failed:
            status = 1
            for task in failed:
                log.error("service exited unexpectedly", extra={"fields": {"service": waits[task], "returncode": task.result()}})
            if ready is not None and not self.ready_at and any(task.result() == EXIT_USAGE for task in failed):
                # A mistake while starting (exit 2: no weights offline, a missing file): let every other service
                # that is still starting get ready or fail with its own reason (each scorer its hint) first.
                await self._let_starting_services_finish(ready, stop)
            others = ",".join(n for n, p in self.children.items() if p.returncode is None) or "-"
            log.error("stopping the others", extra={"fields": {"services": others}})
        stopper.cancel()
        if watcher is not None:
            watcher.cancel()
        await self.stop()
        return status

    def _ready_names(self, ready: TokenSet) -> set[str]:
        return {token.split("/")[-2] for token in ready.members}

    async def _announce_ready(self, ready: TokenSet, estop: LatchedEStop | None) -> None:
        """One line once every service started here is ready (a scorer: its model loaded), and the e-stop if engaged."""
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        wanted = set(self.children)
        while not wanted <= self._ready_names(ready):
            await asyncio.sleep(0.1)
        self.ready_at = loop.time()
        log.info(f"system ready: {', '.join(self.plan.services)} ({self.ready_at - t0:.1f} s)")
        if estop is not None and estop.engaged:
            state = estop.state
            log.warning(
                "the e-stop is engaged: the robot holds still; `reflexnav estop --release` to drive",
                extra={"fields": {"reason": repr(state.reason if state else "")}},
            )

    async def _let_starting_services_finish(self, ready: TokenSet, stop: asyncio.Event) -> None:
        """Until every child has either exited or become ready (at most ``STARTING_GRACE_S``, or Ctrl-C)."""
        deadline = asyncio.get_running_loop().time() + STARTING_GRACE_S
        while not stop.is_set() and asyncio.get_running_loop().time() < deadline:
            ready_names = self._ready_names(ready)
            starting = [n for n, p in self.children.items() if p.returncode is None and n not in ready_names]
            if not starting:
                return
            await asyncio.sleep(0.1)


class RouterUnavailable(RuntimeError):
    """The router cannot start (its port in use, an address not on this machine); the message says which."""


def router_options(plan: LaunchPlan, base: BusOptions | None = None) -> BusOptions:
    """The launcher's own session: a router on ``plan.listen``, the rest of ``base`` (config file, --cfg) kept."""
    base = base or BusOptions(connect=())
    return BusOptions(
        mode="router",
        connect=base.connect if base.connect != BusOptions().connect else (),
        listen=(plan.listen,),
        multicast_scouting=base.multicast_scouting,
        config_file=base.config_file,
        cfg=base.cfg,
        namespace=plan.namespace,
        shm=base.shm,
    )


def _router_problem(listen: str, exc: BaseException) -> str:
    text = str(exc)
    if "Address already in use" in text:
        return f"{listen} is in use: another `reflexnav up`, `reflexnav router` or zenoh router listens there (pick another port with --listen)"
    if "Cannot assign requested address" in text or "Can not create a new TCP listener" in text:
        return f"cannot listen on {listen}: that address is not on this machine"
    return f"cannot start the router on {listen}: {text.split(' at /')[0]}"


async def up(plan: LaunchPlan, options: BusOptions | None = None, config: Any = None) -> int:
    """Run the router and the services until Ctrl-C or a service dies; RouterUnavailable if it cannot listen."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    keys = Keys(plan.namespace)
    options = options or router_options(plan)
    bus = ZenohBus(config if config is not None else zenoh_config(options), keys=keys, describe=plan.listen)
    try:
        await bus.__aenter__()
    except Exception as exc:
        raise RouterUnavailable(_router_problem(plan.listen, exc)) from None
    try:
        # Hold the latched state for late joiners, whoever else is alive.
        CurrentInstruction(bus)
        estop = LatchedEStop(bus)
        own = keys.health("launcher", instance_id())
        bus.declare_token(own)
        bus.declare_token(keys.ready("launcher", instance_id()))
        clients = bus.watch_tokens(keys.health_all)
        ready = bus.watch_tokens(keys.ready_all, resync_s=1.0)
        log.info("router up", extra={"fields": {"listen": plan.listen, "services": ",".join(plan.services)}})
        status = await Launcher(plan).run(bus, stop, ready, estop)
        await _drain(clients, own, ROUTER_DRAIN_S)
        return status
    finally:
        await bus.close()


async def _drain(clients: TokenSet, own: str, timeout_s: float) -> None:
    """Keep routing, at most ``timeout_s``, until no service is connected any more: the router stops last.

    A service manager stops every process at once (``reflexnav router`` and the services beside it, or a
    whole control group): the base's last zero goes through this router to the robot's bridge, so the
    router waits for the services that are leaving before it closes.
    """
    deadline = asyncio.get_running_loop().time() + timeout_s
    while clients.members - {own} and asyncio.get_running_loop().time() < deadline:
        await asyncio.sleep(0.005)
    left = sorted(t.split("/")[-2] for t in clients.members - {own})
    if left:
        log.info("router closing with services still connected", extra={"fields": {"services": ",".join(left)}})
