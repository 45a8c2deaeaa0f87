"""Shared fixtures. Rendering is headless (MUJOCO_GL=egl unless set)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
JIGSAWS_SAMPLE = Path(os.environ.get("STISE_JIGSAWS_SAMPLE", REPO.parent / "shared" / "data" / "jigsaws-sample"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
