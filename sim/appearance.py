"""Procedural tissue appearance: a mottled surface with optional fat patches and blood.

The texture is an RGB image modulating the tissue material's base colour (MuJoCo multiplies
material ``rgba`` by the texture), so the base colour stays a cheap per-episode parameter
while the pattern is part of the compiled model.

Examples
--------
>>> img = tissue_texture_image(TissueTexture(seed=3, fat_patches=2, blood=0.5))
>>> img.shape, img.dtype
((256, 256, 3), dtype('uint8'))
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class TissueTexture:
    """Parameters of the procedural tissue texture.

    Attributes
    ----------
    seed : int
        Seed of the pattern (its own generator; nothing global).
    size : int
        Texture edge in pixels.
    mottling : float
        Contrast of the multi-scale brightness noise, 0 = flat.
    vessels : float
        Density of thin darker vessel lines, 0 = none.
    fat_patches : int
        Number of pale yellow fat patches.
    blood : float
        Amount of dark red blood staining, 0 = none, 1 = heavy.
    """

    seed: int = 0
    size: int = 256
    mottling: float = 0.25
    vessels: float = 0.3
    fat_patches: int = 0
    blood: float = 0.0

    def __post_init__(self) -> None:
        if self.size < 8 or self.size > 2048:
            raise ValueError(f"TissueTexture.size must be in 8..2048, got {self.size}")
        if self.mottling < 0 or self.vessels < 0 or self.fat_patches < 0 or not 0 <= self.blood <= 1:
            raise ValueError("TissueTexture: mottling, vessels, fat_patches >= 0 and blood in [0, 1]")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _noise(rng: np.random.Generator, size: int, octaves: int = 4) -> np.ndarray:
    """Smooth multi-octave value noise in [-1, 1], shape (size, size)."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 4 * 2 ** o
        grid = rng.uniform(-1, 1, (cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    return np.clip(out / total, -1, 1)


def tissue_texture_image(spec: TissueTexture) -> np.ndarray:
    """The texture image (size, size, 3) uint8, near white so the material colour shows through.

    Each feature (mottling, vessels, fat, blood) draws from its own child generator of `seed`, so
    changing one feature's amount leaves the others' patterns where they were.
    """
    rng_mottle, rng_vessels, rng_fat, rng_blood = (np.random.default_rng([spec.seed, k]) for k in range(4))
    n = spec.size
    img = np.ones((n, n, 3), np.float32)
    img *= (1.0 + spec.mottling * 0.5 * _noise(rng_mottle, n))[..., None]
    if spec.vessels > 0:
        lines = np.zeros((n, n), np.float32)
        for _ in range(int(round(12 * spec.vessels))):
            pts = np.cumsum(rng_vessels.normal(0, n / 25, (12, 2)), axis=0) + rng_vessels.uniform(0, n, 2)
            cv2.polylines(lines, [pts.astype(np.int32)], False, 1.0, thickness=max(1, n // 180))
        lines = cv2.GaussianBlur(lines, (0, 0), max(0.6, n / 300))
        img *= (1.0 - 0.35 * lines)[..., None] * np.array([1.0, 0.8, 0.8], np.float32) + \
            (1 - (1.0 - 0.35 * lines))[..., None] * np.array([0.0, 0.1, 0.1], np.float32)
    for _ in range(spec.fat_patches):
        blob = np.zeros((n, n), np.float32)
        c = tuple(int(v) for v in rng_fat.uniform(0.1 * n, 0.9 * n, 2))
        axes = tuple(int(v) for v in rng_fat.uniform(0.04 * n, 0.12 * n, 2))
        cv2.ellipse(blob, c, axes, float(rng_fat.uniform(0, 180)), 0, 360, 1.0, -1)
        blob = cv2.GaussianBlur(blob, (0, 0), n / 60) * (0.7 + 0.3 * (_noise(rng_fat, n, 3) > -0.2))
        fat = np.array([1.35, 1.45, 1.0], np.float32)  # towards pale yellow on a pink base
        img = img * (1 - blob[..., None]) + fat * blob[..., None]
    if spec.blood > 0:
        stain = np.clip(_noise(rng_blood, n, 3) - (1.0 - 0.8 * spec.blood), 0, None)
        stain = np.clip(stain / max(1e-6, stain.max()), 0, 1) * spec.blood
        blood = np.array([0.55, 0.12, 0.12], np.float32)
        img = img * (1 - stain[..., None]) + blood * stain[..., None]
    return np.clip(img / 1.5 * 255, 0, 255).astype(np.uint8)


def png_bytes(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img[..., ::-1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
