"""One way, for every service and CLI command, to say how to reach the bus.

Flags (``--mode``, ``--connect``, ``--listen``, ``--[no-]multicast-scouting``,
``--zenoh-config FILE``, ``--cfg KEY:VALUE``, ``--namespace``) override the
environment (``REFLEXNAV_MODE``, ``REFLEXNAV_CONNECT`` and
``REFLEXNAV_LISTEN`` as comma-separated endpoints, ``REFLEXNAV_ZENOH_CONFIG``,
``REFLEXNAV_NAMESPACE``), which overrides the defaults: a client of the
router that ``reflexnav up`` holds on ``tcp/127.0.0.1:7447``, multicast
scouting off, so nothing leaves the machine unless asked to.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from typing import Any, Mapping

from common.keys import validate_namespace

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")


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

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: {self.mode!r} is not one of {MODES}")
        for ep in self.connect + self.listen:
            if "/" not in ep:
                raise ValueError(f"endpoint {ep!r}: expected PROTOCOL/ADDRESS, e.g. {DEFAULT_ENDPOINT}")
        for item in self.cfg:
            if ":" not in item:
                raise ValueError(f"--cfg {item!r}: expected KEY:VALUE")
        object.__setattr__(self, "namespace", validate_namespace(self.namespace))


def add_bus_arguments(parser: argparse.ArgumentParser, mode_flag: str = "--mode") -> None:
    """Add the bus flags; every service and CLI command calls this.

    ``reflexnav say`` passes ``mode_flag="--zenoh-mode"`` because its
    ``--mode`` is the fusion mode of the instruction.
    """
    g = parser.add_argument_group("zenoh bus")
    g.add_argument(
        mode_flag, dest="zenoh_mode", choices=MODES, help="zenoh session mode (default: client, or $REFLEXNAV_MODE)"
    )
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
    g.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config file, applied before the flags")
    g.add_argument(
        "--cfg",
        action="append",
        default=[],
        metavar="KEY:VALUE",
        help="raw zenoh config override, VALUE in JSON5, repeatable",
    )
    g.add_argument("--namespace", help="robot namespace prefix for every key (default: none, or $REFLEXNAV_NAMESPACE)")


def _split(value: str | None) -> tuple[str, ...] | None:
    if value is None:
        return None
    return tuple(v.strip() for v in value.split(",") if v.strip())


def bus_options_from_args(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> BusOptions:
    """Merge flags over environment over defaults."""
    env = os.environ if env is None else env
    defaults = BusOptions()
    connect = tuple(args.connect) if args.connect else _split(env.get("REFLEXNAV_CONNECT"))
    listen = tuple(args.listen) if args.listen else _split(env.get("REFLEXNAV_LISTEN"))
    return BusOptions(
        mode=args.zenoh_mode or env.get("REFLEXNAV_MODE") or defaults.mode,
        connect=defaults.connect if connect is None else connect,
        listen=defaults.listen if listen is None else listen,
        multicast_scouting=bool(args.multicast_scouting),
        config_file=args.zenoh_config or env.get("REFLEXNAV_ZENOH_CONFIG") or None,
        cfg=tuple(args.cfg or ()),
        namespace=args.namespace if args.namespace is not None else env.get("REFLEXNAV_NAMESPACE", ""),
    )


def zenoh_config(opts: BusOptions) -> Any:
    """Build the ``zenoh.Config`` for ``opts``.

    A client fails to open while its router is unreachable; services retry
    that (see ``ZenohBus(open_retry=True)``), and once open a client
    reconnects by itself after a router restart.
    """
    import zenoh

    conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(opts.mode))
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(opts.multicast_scouting))
    for item in opts.cfg:
        key, value = item.split(":", 1)
        conf.insert_json5(key.strip(), value.strip())
    return conf


def loopback_options(port: int, *, mode: str = "peer", listen: bool = False, connect_ports: tuple[int, ...] = ()) -> BusOptions:
    """Options for tests and the launcher: loopback only, no scouting."""
    return BusOptions(
        mode=mode,
        connect=tuple(f"tcp/127.0.0.1:{p}" for p in connect_ports),
        listen=(f"tcp/127.0.0.1:{port}",) if listen else (),
        multicast_scouting=False,
    )
