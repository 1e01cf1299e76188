"""The skeleton every service shares: parse, configure, open the bus, run, stop.

A service module provides ``Settings`` (a :class:`common.settings.Settings`)
and ``async def main(settings, bus)``; its ``__main__.py`` calls
:func:`run_service`. This module owns what is the same everywhere:

* the flags (bus flags, the service's settings, ``--log-level``,
  ``--log-format``) and their environment variables;
* the zenoh session (a client of ``reflexnav up``'s router unless told
  otherwise), retried until the router is there;
* the liveliness token ``health/<service>/<instance>`` while running, and
  ``ready/<service>/<instance>`` once it is ready: at once, or, for a
  service whose start takes a while (a scorer loading its model), when it
  calls :func:`declare_ready`;
* shutdown on SIGINT/SIGTERM: ``main`` is cancelled (its ``finally`` blocks
  run, e.g. the base commanding zero), the session is closed, and if that
  takes longer than ``shutdown_timeout_s`` the process exits anyway, so it
  never hangs; a second SIGINT exits at once, a repeated SIGTERM (a service
  manager and the launcher both asking) does not cut the shutdown short.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import re
import signal
import socket
import sys
import threading
from typing import Any, Awaitable, Callable, Sequence

import msgpack

from common.bus import Bus, ZenohBus
from common.cliparse import Parser, usage_error
from common.keys import Keys
from common.log import add_log_arguments, log_options, setup_logging
from common.settings import Settings, SettingsError
from common.zconfig import BusConfigError, BusOptions, add_bus_arguments, bus_options_from_args, init_zenoh_log, zenoh_config

log = logging.getLogger("reflexnav.service")

Main = Callable[[Any, Bus], Awaitable[None]]
SHUTDOWN_TIMEOUT_S = 5.0


def instance_id() -> str:
    """A token-safe id for this process: host and pid."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


def build_parser(name: str, settings_cls: type[Settings], description: str | None) -> argparse.ArgumentParser:
    parser = Parser(prog=f"python -m services.{name}", description=description)
    settings_cls.add_arguments(parser, f"{name} settings (env REFLEXNAV_{name.upper()}_<NAME>)")
    add_bus_arguments(parser)
    add_log_arguments(parser)
    return parser


def parse_service_args(
    name: str, settings_cls: type[Settings], argv: Sequence[str] | None = None, description: str | None = None
) -> tuple[Settings, BusOptions, Any, argparse.Namespace]:
    """Flags and environment to (settings, bus options, zenoh config, args); a mistake exits 2 with one line."""
    parser = build_parser(name, settings_cls, description)
    args = parser.parse_args(argv)
    try:
        settings = settings_cls.from_args(args, env_prefix=f"REFLEXNAV_{name.upper()}_")
        bus_options = bus_options_from_args(args)
        settings.check_places(bus_options.namespace)
        config = zenoh_config(bus_options)
        args.log_level, args.log_format = log_options(args)
    except (SettingsError, BusConfigError, ValueError) as exc:
        usage_error(parser.prog, str(exc))
    return settings, bus_options, config, args


def stats_of(bus: Bus) -> dict[str, Any]:
    """A service's ``stats/<service>/<id>`` answer: dropped payloads per key, shared memory, and its reports."""
    out: dict[str, Any] = {"dropped": dict(bus.dropped), "shm": bus.shm_counts()}
    for name, report in list(bus.reports.items()):
        try:
            out[name] = report()
        except Exception as exc:  # noqa: BLE001 (a report must never break the answer)
            out[name] = f"{type(exc).__name__}"
    return out


def declare_ready(bus: Bus, name: str) -> None:
    """Announce that service ``name`` (this process) is ready: ``ready/<name>/<instance>`` until the bus closes."""
    bus.declare_token(bus.keys.ready(name, instance_id()))


def run_service(
    name: str,
    settings_cls: type[Settings],
    main: Main,
    argv: Sequence[str] | None = None,
    description: str | None = None,
    *,
    ready_at_start: bool = True,
) -> int:
    """Entry point of ``python -m services.<name>``; returns the exit status.

    ``ready_at_start=False``: ``main`` calls :func:`declare_ready` itself once it is (a scorer, its model loaded).
    """
    settings, bus_options, config, args = parse_service_args(name, settings_cls, argv, description)
    setup_logging(args.log_level, args.log_format)
    init_zenoh_log()
    return _run(serve(name, settings, main, bus_options, config, ready_at_start=ready_at_start))


def _run(coro: Awaitable[int]) -> int:
    try:
        import uvloop
    except ImportError:  # optional speed-up; asyncio's loop works the same
        return asyncio.run(coro)  # type: ignore[arg-type]
    return uvloop.run(coro)  # type: ignore[arg-type]


async def serve(
    name: str, settings: Settings, main: Main, bus_options: BusOptions, config: Any = None, *, ready_at_start: bool = True
) -> int:
    """Run ``main`` on a zenoh bus until it returns or a signal arrives."""
    slog = logging.getLogger(name)
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    stopping = threading.Event()

    def on_signal(signum: int) -> None:
        if stopping.is_set():
            # A second Ctrl-C: the user means it. A second SIGTERM is not: a service manager that signals
            # every process of the service (systemd's control group) reaches a child of `reflexnav up` once
            # itself and once through the launcher, and exiting then would skip the base's last zero.
            # The shutdown under way goes on, bounded by the timer below.
            if signum == signal.SIGINT:
                os._exit(128 + signum)
            return
        stopping.set()
        slog.info("stopping", extra={"fields": {"signal": signal.Signals(signum).name}})
        # Never hang at exit: whatever blocks shutdown, leave after the timeout.
        timer = threading.Timer(SHUTDOWN_TIMEOUT_S, lambda: os._exit(3))
        timer.daemon = True
        timer.start()
        task.cancel()

    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, on_signal, signum)

    keys = Keys(bus_options.namespace)
    where = bus_options.describe()
    bus = ZenohBus(
        config if config is not None else zenoh_config(bus_options), keys=keys, open_retry=True, describe=where,
        shm=bus_options.shm,
    )
    try:
        async with bus:
            bus.declare_token(keys.health(name, instance_id()))
            if ready_at_start:
                declare_ready(bus, name)
            stats_key = keys.stats(name, instance_id())
            bus.serve(stats_key, lambda: [(stats_key, msgpack.packb(stats_of(bus)))])
            slog.info("started", extra={"fields": {"mode": bus_options.mode, "bus": where, "ns": keys.namespace or "-"}})
            await main(settings, bus)
            slog.info("finished")
            return 0
    except asyncio.CancelledError:
        if stopping.is_set():
            slog.info("stopped")
            return 0
        raise
    except Exception:
        slog.exception("crashed")
        return 1


def service_main(name: str, settings_cls: type[Settings], main: Main, doc: str | None, *, ready_at_start: bool = True) -> None:
    """What a service's ``__main__.py`` calls.

    Once the service has stopped (its bus closed, the robot told zero), the
    process exits at once: a model call still running in a worker thread
    (a Detic band takes seconds on a CPU) would otherwise hold the exit until
    it ends, as Python joins those threads at shutdown.
    """
    status = run_service(name, settings_cls, main, description=doc, ready_at_start=ready_at_start)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
