"""One way, for every service and CLI command, to say how to reach the bus.

Flags (``--zenoh-mode``, ``--connect``, ``--listen``,
``--[no-]multicast-scouting``, ``--zenoh-config FILE``, ``--cfg KEY:VALUE``,
``--namespace``) override the environment (``REFLEXNAV_ZENOH_MODE``,
``REFLEXNAV_CONNECT`` and ``REFLEXNAV_LISTEN`` as comma-separated endpoints,
``REFLEXNAV_ZENOH_CONFIG``, ``REFLEXNAV_NAMESPACE``), which overrides the
defaults: a client of the router that ``reflexnav up`` holds on
``tcp/127.0.0.1:7447``, multicast scouting off, so nothing leaves the machine
unless asked to.

:func:`zenoh_config` builds the ``zenoh.Config`` and is called while the
command line is parsed, so a missing or malformed config file, a ``--cfg``
that zenoh refuses, or a malformed endpoint is a :class:`BusConfigError`
naming the flag, before anything connects.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from common.keys import validate_namespace
from common.settings import parse_bool

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")
#: The largest message a session accepts unless its config file or --cfg says otherwise: a 3000x1500 raw
#: fisheye frame (13.5 MB) passes, a 200 MB flood does not (zenoh's own default is 1 GiB).
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
_ZENOH_DEFAULT_MAX_MESSAGE = 1 << 30
#: How a session retries its connect endpoints (a client's router gone, then back), unless its config says:
#: every 0.25 s, then every 0.5 s, so services are back within 1 s of the router's return (zenoh's own
#: default backs off to several seconds: measured 4.2 s).
CONNECT_RETRY = "{period_init_ms: 250, period_max_ms: 500, period_increase_factor: 2}"
#: Zenoh's own log filter when RUST_LOG is unset: its errors only (a service waiting for its router
#: would otherwise print zenoh's warning at every retry). RUST_LOG=warn shows why a TLS session was refused.
ZENOH_LOG_DEFAULT = "error"


class BusConfigError(ValueError):
    """A bus flag, variable or config file zenoh cannot use; the message names it."""


@dataclass(frozen=True)
class BusOptions:
    """Where and how a process joins the zenoh network."""

    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: str | None = None
    #: Raw ``KEY:VALUE`` overrides, VALUE in JSON5 (e.g. ``transport/shared_memory/enabled:false``).
    cfg: tuple[str, ...] = ()
    namespace: str = ""
    #: Large payloads (frames) through zenoh shared memory where the subscriber shares this host.
    shm: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise BusConfigError(f"--zenoh-mode: {self.mode!r} is not one of {', '.join(MODES)}")
        for flag, endpoints in (("--connect", self.connect), ("--listen", self.listen)):
            for ep in endpoints:
                check_endpoint(ep, flag)
        for item in self.cfg:
            if ":" not in item:
                raise BusConfigError(f"--cfg {item!r}: expected KEY:VALUE, e.g. 'transport/shared_memory/enabled:false'")
        try:
            object.__setattr__(self, "namespace", validate_namespace(self.namespace))
        except ValueError as exc:
            raise BusConfigError(f"--namespace: {exc}") from None

    def describe(self) -> str:
        """Where this process meets the bus, for logs and messages."""
        where = ", ".join(self.connect + self.listen)
        if self.config_file:
            where = f"{where} ({self.config_file})" if where else f"the endpoints of {self.config_file}"
        return where or "scouting"


_ENDPOINT = re.compile(r"^[a-z][a-z0-9+-]*/\S+$")


def check_endpoint(endpoint: str, flag: str) -> str:
    """``endpoint`` if it has zenoh's PROTOCOL/ADDRESS shape, else a BusConfigError naming ``flag``."""
    if not _ENDPOINT.match(endpoint):
        raise BusConfigError(f"{flag} {endpoint!r}: expected PROTOCOL/ADDRESS, e.g. {DEFAULT_ENDPOINT}")
    return endpoint


def add_bus_arguments(parser: argparse.ArgumentParser, *, mode: bool = True, connect: bool = True) -> None:
    """Add the bus flags; every service and CLI command calls this.

    ``mode=False`` leaves out ``--zenoh-mode`` (the router of ``reflexnav
    up`` is always a router).
    """
    g = parser.add_argument_group("zenoh bus")
    if mode:
        g.add_argument(
            "--zenoh-mode", choices=MODES, help="zenoh session mode (default: client, or $REFLEXNAV_ZENOH_MODE)"
        )
    if connect:
        g.add_argument(
            "--connect",
            action="append",
            metavar="ENDPOINT",
            help=f"endpoint to connect to, repeatable (default: {DEFAULT_ENDPOINT}, or $REFLEXNAV_CONNECT)",
        )
    g.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, repeatable ($REFLEXNAV_LISTEN)"
    )
    g.add_argument(
        "--multicast-scouting",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="discover peers by UDP multicast (default: off)",
    )
    g.add_argument(
        "--zenoh-config", metavar="FILE", help="zenoh JSON5 config file, applied before the flags ($REFLEXNAV_ZENOH_CONFIG)"
    )
    g.add_argument(
        "--cfg",
        action="append",
        default=[],
        metavar="KEY:VALUE",
        help="raw zenoh config override, VALUE in JSON5, repeatable",
    )
    g.add_argument("--namespace", help="robot namespace prefix for every key (default: none, or $REFLEXNAV_NAMESPACE)")
    g.add_argument(
        "--shm",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="frames through zenoh shared memory to subscribers on this host; --no-shm: the network only "
        "(default: on, or $REFLEXNAV_SHM)",
    )


def _split(value: str | None) -> tuple[str, ...] | None:
    if value is None:
        return None
    return tuple(v.strip() for v in value.split(",") if v.strip())


def bus_options_from_args(
    args: argparse.Namespace, env: Mapping[str, str] | None = None, *, defaults: BusOptions | None = None
) -> BusOptions:
    """Merge flags over environment over ``defaults``; raises BusConfigError."""
    env = os.environ if env is None else env
    defaults = defaults or BusOptions()
    given_connect = getattr(args, "connect", None)
    # REFLEXNAV_CONNECT is the --connect flag's variable: a command without the flag (`reflexnav up`, whose
    # router would otherwise dial the address a shell exported for the client commands, often its own) ignores it.
    connect = (
        tuple(given_connect) if given_connect
        else _split(env.get("REFLEXNAV_CONNECT")) if hasattr(args, "connect") else None
    )  # fmt: skip
    listen = tuple(args.listen) if args.listen else _split(env.get("REFLEXNAV_LISTEN"))
    mode = getattr(args, "zenoh_mode", None) or env.get("REFLEXNAV_ZENOH_MODE") or defaults.mode
    config_file = args.zenoh_config or env.get("REFLEXNAV_ZENOH_CONFIG") or None
    shm = getattr(args, "shm", None)
    if shm is None and "REFLEXNAV_SHM" in env:
        try:
            shm = parse_bool(env["REFLEXNAV_SHM"])
        except ValueError:
            raise BusConfigError(f"environment variable REFLEXNAV_SHM={env['REFLEXNAV_SHM']!r}: expected true or false") from None
    if config_file is not None and not Path(config_file).expanduser().is_file():
        raise BusConfigError(f"--zenoh-config {config_file}: no such file")
    if connect is None:  # a config file's own endpoints stand unless a flag or variable names others
        connect = () if config_file else defaults.connect
    return BusOptions(
        mode=mode,
        connect=connect,
        listen=defaults.listen if listen is None else listen,
        multicast_scouting=defaults.multicast_scouting if args.multicast_scouting is None else args.multicast_scouting,
        config_file=config_file,
        cfg=tuple(args.cfg or ()),
        namespace=args.namespace if args.namespace is not None else env.get("REFLEXNAV_NAMESPACE", ""),
        shm=defaults.shm if shm is None else shm,
    )


def zenoh_reason(exc: BaseException) -> str:
    """zenoh's error text without its Rust source location and wrapper noise."""
    text = str(exc)
    text = re.sub(r"\s+at /\S+:\d+\.?$", "", text.strip())
    match = re.search(r'msg: "(.*?)", location', text, re.S)
    if match:
        text = match.group(1)
    return " ".join(text.replace("\\n", " ").split())


def unreachable_hint(config: Any, probe_s: float = 0.5) -> str:
    """What to check when a client could not open its session with ``config``, in a few words.

    A plain ``tcp/`` endpoint that accepts a TCP connection all the same is
    not a plain zenoh router: most likely a secured one, which takes only
    ``tls/`` (one quick connection attempt per endpoint tells).
    """
    import socket

    try:
        endpoints = json.loads(config.get_json("connect/endpoints"))
    except Exception:  # noqa: BLE001 (only a hint)
        endpoints = []
    if isinstance(endpoints, dict):  # per-mode endpoints
        endpoints = [e for v in endpoints.values() if isinstance(v, list) for e in v]
    endpoints = [e for e in endpoints if isinstance(e, str)]
    for ep in endpoints:
        match = re.match(r"^tcp/\[?([^\]]+?)\]?:(\d+)$", ep.split("#")[0])
        if not match:
            continue
        try:
            with socket.create_connection((match.group(1), int(match.group(2))), timeout=probe_s):
                pass
        except OSError:
            continue
        return (f"something listens at {ep[4:]} but is not a plain tcp zenoh router: a secured router takes only "
                "tls/ endpoints, with this process's certificate (docs/deploy.md)")  # fmt: skip
    if endpoints and all(e.startswith(("tls/", "quic/")) for e in endpoints):
        return "is the router running there, and does it accept this certificate? (RUST_LOG=warn shows zenoh's reason)"
    return "is `reflexnav up` (or a zenoh router) running?"


def zenoh_config(opts: BusOptions) -> Any:
    """Build the ``zenoh.Config`` for ``opts``; raises BusConfigError naming the flag zenoh refused.

    A client fails to open while its router is unreachable; services retry
    that (see ``ZenohBus(open_retry=True)``), and once open a client
    reconnects by itself after a router restart.
    """
    import zenoh

    try:
        conf = zenoh.Config.from_file(str(Path(opts.config_file).expanduser())) if opts.config_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise BusConfigError(f"--zenoh-config {opts.config_file}: {zenoh_reason(exc)}") from None

    def insert(flag: str, key: str, value: str) -> None:
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as exc:
            raise BusConfigError(f"{flag}: {zenoh_reason(exc)}") from None

    insert("--zenoh-mode", "mode", json.dumps(opts.mode))
    if opts.connect:
        insert("--connect", "connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        insert("--listen", "listen/endpoints", json.dumps(list(opts.listen)))
    insert("--multicast-scouting", "scouting/multicast/enabled", json.dumps(opts.multicast_scouting))
    if not opts.shm:  # the network only: nor zenoh's own copy of large messages into shared memory
        insert("--no-shm", "transport/shared_memory/enabled", "false")
    if json.loads(conf.get_json("connect/retry")) is None:
        insert("--zenoh-config", "connect/retry", CONNECT_RETRY)
    if json.loads(conf.get_json("transport/link/rx/max_message_size")) == _ZENOH_DEFAULT_MAX_MESSAGE:
        insert("--zenoh-config", "transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    for item in opts.cfg:
        key, value = item.split(":", 1)
        insert(f"--cfg {item!r}", key.strip(), value.strip())
    return conf


def init_zenoh_log() -> None:
    """zenoh's own log at ``$RUST_LOG``, else its errors only (zenoh's examples do the same)."""
    import zenoh

    try:
        zenoh.init_log_from_env_or(ZENOH_LOG_DEFAULT)
    except Exception:  # already initialised in this process (tests open many sessions)
        pass


def loopback_options(port: int, *, mode: str = "peer", listen: bool = False, connect_ports: tuple[int, ...] = ()) -> BusOptions:
    """Options for tests and the launcher: loopback only, no scouting."""
    return BusOptions(
        mode=mode,
        connect=tuple(f"tcp/127.0.0.1:{p}" for p in connect_ports),
        listen=(f"tcp/127.0.0.1:{port}",) if listen else (),
        multicast_scouting=False,
    )
