"""Named random streams: one independent ``numpy.random.Generator`` per (seed, name).

Changing how many numbers one stream draws never changes another stream's numbers, so a
nuisance factor can be swept while the trajectory (and every other factor) stays bit-identical.

Examples
--------
>>> a = stream(7, "task").normal(size=3)
>>> b = stream(7, "task").normal(size=3)
>>> bool((a == b).all()), bool((a == stream(7, "light.intensity").normal(size=3)).any())
(True, False)
"""

from __future__ import annotations

import zlib

import numpy as np


def stream(seed: int, name: str) -> np.random.Generator:
    """The generator for stream `name` of episode seed `seed` (a stable function of both)."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seeds are non-negative integers, got {seed!r}")
    key = zlib.crc32(name.encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(key,)))
