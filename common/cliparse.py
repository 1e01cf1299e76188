"""The command-line parser every reflexnav command uses.

A user's mistake (a flag, an environment value, a file) is one line on
stderr that names it and what is accepted, and exit status 2: never a
traceback, never a page of usage. ``--version`` works on every command.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Callable, NoReturn, Sequence

#: Exit status of a usage error (argparse's, and every reflexnav command's).
EXIT_USAGE = 2


def version() -> str:
    try:
        return metadata.version("reflexnav")
    except metadata.PackageNotFoundError:  # running from a checkout that was never installed
        return "0+unknown"


def positive_number(most: float, unit: str = "") -> Callable[[str], float]:
    """An argparse type: a number in (0, ``most``], ``unit`` (e.g. "seconds") named in its messages."""

    def parse(raw: str) -> float:
        try:
            value = float(raw)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{raw!r} is not a number" + (f" of {unit}" if unit else "")) from None
        if not 0 < value <= most:
            raise argparse.ArgumentTypeError(f"{raw} is outside (0, {most:g}]" + (f" {unit}" if unit else ""))
        return value

    return parse


def usage_error(prog: str, message: str) -> NoReturn:
    """Print ``prog: message`` as one line and exit with status 2."""
    line = " ".join(message.split())
    print(f"{prog}: {line}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)


def output_problem(path: Path, *, folder: bool = False) -> str | None:
    """Why a command could not write its output at ``path``, or None when it can.

    Asked before the command runs, so that a run never ends in a traceback
    over its output (``--out /proc/x``, ``--out /dev/full``). A file: its
    folder must exist and take a new file (a probe file is created there and
    removed), and a file already there must be a regular, writable one (a
    device is refused). With ``folder``: a folder that may not exist yet;
    its nearest existing ancestor must take a new file. Nothing is left
    behind either way.
    """
    path = Path(path)
    if folder:
        if path.exists() and not path.is_dir():
            return "not a folder"
        where = path
        while not where.exists() and where != where.parent:
            where = where.parent
        if not where.is_dir():
            return f"{where} is not a folder"
    else:
        if path.is_dir():
            return "a folder, not a file"
        where = path.parent
        if not where.is_dir():
            return f"no folder {where}"
        if path.exists() and not path.is_file():
            return "not a regular file"
    try:
        with tempfile.NamedTemporaryFile(dir=where, prefix=".reflexnav-probe-") as probe:
            probe.write(b"\0")
            probe.flush()
    except OSError as exc:
        return f"cannot write in {where} ({exc.strerror or type(exc).__name__})"
    if not folder and path.exists() and not os.access(path, os.W_OK):
        return "not writable"
    return None


def check_output(prog: str, flag: str, path: Path, *, folder: bool = False) -> None:
    """:func:`usage_error` naming ``flag`` and ``path`` unless the output can be written there."""
    problem = output_problem(path, folder=folder)
    if problem:
        usage_error(prog, f"{flag} {path}: {problem}")


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with one-line errors and ``--version``."""

    def __init__(self, *args, add_version: bool = True, **kwargs) -> None:  # type: ignore[no-untyped-def]
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)
        if add_version:
            self.add_argument("--version", action="version", version=f"%(prog)s {version()}")

    def error(self, message: str) -> NoReturn:
        usage_error(self.prog, f"{message} (see --help)")


@dataclass(frozen=True)
class Command:
    """A subcommand a service adds to ``reflexnav`` (entry-point group ``reflexnav.commands``).

    ``reflexnav <name> ARGS`` runs ``main(ARGS, "reflexnav <name>")``, which
    parses its own arguments (with :class:`Parser`) and returns the exit status.
    """

    name: str
    help: str
    main: Callable[[Sequence[str], str], int]
