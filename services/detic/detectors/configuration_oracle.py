"""Settings of the ``oracle`` detector (``--detector oracle``, flags ``--oracle-*``).

A simulation stand-in, not a model: it turns the simulator's ground truth
into boxes (services/detic/detectors/oracle.py, docs/sim.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from common.settings import Settings, setting


@dataclass(frozen=True)
class OracleDetectorConfig(Settings):
    miss_rate: float = setting(
        0.0, "probability that a visible object is missed in a frame (independently)", min=0.0, max=1.0
    )
    wrong_label_rate: float = setting(
        0.0, "probability that a detection carries a random other vocabulary name", min=0.0, max=1.0
    )
    flicker_rate: float = setting(
        0.0,
        "per frame, probability that an object's detected/missed state flips (misses come in runs)",
        min=0.0,
        max=1.0,
    )
    min_pixels: int = setting(100, "an object showing fewer pixels than this is not detected", min=0, max=10**7)
    seed: int = setting(0, "seed of the noise", min=0, max=2**32 - 1)
