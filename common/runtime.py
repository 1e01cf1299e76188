"""Where a model runs: one spelling of ``--device``, ``--threads`` and ``--precision`` for every scorer.

:class:`RuntimeSettings` is the base both scorers' settings extend, so the
three flags are validated and documented once:

* ``device``: ``auto`` (CUDA when torch sees a GPU, else the CPU), ``cpu``,
  ``cuda``, ``cuda:N`` or ``mps``;
* ``threads``: CPU threads torch may use (0 = torch's default);
* ``precision``: ``auto`` (fp16 on CUDA, fp32 elsewhere), ``fp32``, ``fp16``
  (CUDA only), ``bf16``, ``int8`` (CPU only: dynamic int8 quantisation of the
  image tower's weights, activations quantised per batch, the same meaning in
  every runtime). A backend that cannot run the asked precision says so when
  it loads.

torch is imported by the resolving functions only, so settings and
``--help`` stay light.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from common.settings import Settings, SettingsError, setting

DEVICE_PATTERN = re.compile(r"^(auto|cpu|mps|cuda(:\d+)?)$")
PRECISIONS = ("auto", "fp32", "fp16", "bf16", "int8")


@dataclass(frozen=True)
class RuntimeSettings(Settings):
    device: str = setting("auto", "torch device: auto (CUDA if present), cpu, cuda, cuda:N or mps")
    threads: int = setting(0, "CPU threads torch may use (0 = torch's default)", min=0, max=1024)
    precision: str = setting(
        "auto", "model precision: auto = fp16 on CUDA, fp32 elsewhere; int8 = dynamic int8 weights (CPU)", choices=PRECISIONS
    )

    def check(self) -> None:
        if not DEVICE_PATTERN.match(self.device):
            raise SettingsError(f"device: {self.device!r} is not one of auto, cpu, mps, cuda, cuda:N")
        # ``auto`` is resolved when the model loads, where resolve_precision checks the pair again.
        problem = None if self.device == "auto" else precision_problem(self.precision, self.device)
        if problem:
            raise SettingsError(f"precision: {problem}")


def precision_problem(precision: str, device: str) -> str | None:
    """Why ``precision`` cannot run on the resolved ``device`` (fp16 needs CUDA, int8 the CPU), or None."""
    if precision == "fp16" and not device.startswith("cuda"):
        return f"fp16 needs a CUDA device, not {device} (use fp32 or bf16)"
    if precision == "int8" and device != "cpu":
        return f"int8 runs on the CPU, not {device} (use --device cpu, or fp16 on CUDA)"
    return None


def resolve_device(device: str, precision: str = "auto") -> str:
    """``auto`` → ``cpu`` for int8 (it runs nowhere else), else ``cuda`` when torch sees a GPU, else ``cpu``;
    anything else as given (validated)."""
    if not DEVICE_PATTERN.match(device):
        raise ValueError(f"device {device!r}: expected auto, cpu, mps, cuda or cuda:N")
    if device != "auto":
        return device
    if precision == "int8":
        return "cpu"
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_precision(precision: str, device: str) -> str:
    """``auto`` → ``fp16`` on a CUDA device, ``fp32`` elsewhere; ValueError for fp16 off CUDA, int8 off the CPU."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    if precision == "auto":
        return "fp16" if device.startswith("cuda") else "fp32"
    problem = precision_problem(precision, device)
    if problem:
        raise ValueError(f"precision {problem}")
    return precision


def torch_dtype(precision: str) -> Any:
    """The torch dtype of a resolved precision (int8 has none: it quantises weights, activations stay float32)."""
    import torch

    if precision == "int8":
        raise ValueError("precision int8 is dynamic quantisation of the weights, not a torch dtype")
    return {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}[precision]


def apply_threads(threads: int) -> None:
    """Set torch's CPU thread count (0 leaves torch's default)."""
    if threads:
        import torch

        torch.set_num_threads(threads)
