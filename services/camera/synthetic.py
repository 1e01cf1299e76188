"""A synthetic equirectangular band, for demos and tests without a camera.

Each sector of the band gets its own colour and a label-like texture, and a
white marker sweeps slowly around the robot, so every consumer sees frames
that change over time and differ by direction.
"""

from __future__ import annotations

import math

import numpy as np


class SyntheticBand:
    """Renders ``height x width`` RGB bands; ``render(t_s)`` is cheap (one copy)."""

    def __init__(self, width: int = 2000, height: int = 500, n_split: int = 8, period_s: float = 20.0) -> None:
        self.width, self.height, self.period_s = width, height, period_s
        u = np.arange(width)
        sector = (u * n_split) // width
        hue = sector / n_split
        rgb = np.stack(
            [0.5 + 0.5 * np.cos(2 * math.pi * (hue + k / 3)) for k in range(3)], axis=-1
        )  # width x 3 in [0, 1]
        shade = 0.6 + 0.4 * np.linspace(1, 0, height)[:, None, None]
        stripes = 0.85 + 0.15 * np.sign(np.sin(u / 7.0))[None, :, None]
        self._base = (255 * rgb[None, :, :] * shade * stripes).clip(0, 255).astype(np.uint8)
        self._marker_w = max(1, width // 100)

    def render(self, t_s: float) -> np.ndarray:
        img = self._base.copy()
        centre = int((t_s / self.period_s) % 1.0 * self.width)
        cols = np.arange(centre - self._marker_w, centre + self._marker_w) % self.width
        img[self.height // 3 : 2 * self.height // 3, cols] = 255
        return img
