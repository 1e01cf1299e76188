"""Run the benchmarks: ``python -m benchmarks [NAME ...] [--quick]``.

With no name, every benchmark whose module does not set ``IN_DEFAULT_RUN =
False``: the 10-minute soak (``soak``) and the CUDA one (``gpu``, run by
``benchmarks/gpu.sh``) are run by name only.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from pathlib import Path

from benchmarks.common import report


def available() -> list[str]:
    here = Path(__file__).resolve().parent
    return sorted(m.name[len("bench_") :] for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))


def default() -> list[str]:
    return [n for n in available() if getattr(importlib.import_module(f"benchmarks.bench_{n}"), "IN_DEFAULT_RUN", True)]


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("names", nargs="*", help=f"benchmarks to run, of {', '.join(available())} (default: all but those run by name only)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats, for a smoke run")
    args = parser.parse_args()
    names = args.names or default()
    unknown = set(names) - set(available())
    if unknown:
        parser.error(f"unknown benchmark(s): {', '.join(sorted(unknown))}")
    for name in names:
        module = importlib.import_module(f"benchmarks.bench_{name}")
        report(name, module.run(quick=args.quick))
    return 0


if __name__ == "__main__":
    sys.exit(main())
