"""Timing and reporting helpers shared by the benchmarks."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

RESULTS = Path(__file__).resolve().parent / "results"


@dataclass
class Row:
    """One measured figure: ``value`` in ``unit``; ``note`` says how it was measured."""

    name: str
    value: float
    unit: str
    note: str = ""


def median_time_s(fn: Callable[[], object], *, repeats: int = 20, warmup: int = 3) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def device_description() -> dict[str, object]:
    info: dict[str, object] = {
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            info["cuda_device"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return info


def report(name: str, rows: list[Row]) -> None:
    """Print ``rows`` as a table and write them with the device to results/<name>.json."""
    width = max(len(r.name) for r in rows) if rows else 10
    print(f"\n== {name} ==")
    for r in rows:
        print(f"  {r.name:<{width}}  {r.value:>12.3f} {r.unit:<8} {r.note}")
    RESULTS.mkdir(exist_ok=True)
    out = {"benchmark": name, "device": device_description(), "rows": [asdict(r) for r in rows]}
    (RESULTS / f"{name}.json").write_text(json.dumps(out, indent=2))
