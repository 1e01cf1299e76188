"""Settings of the ``oracle`` CLIP backend (``--clip-backend oracle``, flags ``--oracle-*``).

A simulation stand-in, not a model: it scores sectors from the simulator's
ground truth (services/clip/oracle.py, docs/sim.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from common.settings import Settings, SettingsError, setting
from services.detic.sbert import DEFAULT_MODEL


@dataclass(frozen=True)
class OracleClipConfig(Settings):
    max_objects: int = setting(3, "objects named in a sector's description, largest in the sector first", min=0, max=64)
    min_pixels: int = setting(
        150, "an object showing fewer pixels inside a sector is not named there", min=0, max=10**7
    )
    min_region_share: float = setting(
        0.45, "a region is named when at least this fraction of the sector's columns look into it", min=0.0, max=1.0
    )
    empty_description: str = setting("wall", "the description of a sector that shows no region and no object")
    noise_std: float = setting(
        0.0, "Gaussian noise added to every similarity s_i (seeded), to mimic CLIP's", min=0.0, max=1.0
    )
    seed: int = setting(0, "seed of the noise", min=0, max=2**32 - 1)
    sbert_model: str = setting(DEFAULT_MODEL, "Sentence-BERT model that embeds descriptions and instructions")

    def check(self) -> None:
        if not self.empty_description.strip():
            raise SettingsError("empty_description: must not be empty")
