"""Shared fixtures. Rendering is headless (MUJOCO_GL=egl unless set).

Tests of real data read the JIGSAWS sample through :func:`jigsaws_suturing`: the folder named by
``$STISE_JIGSAWS_SAMPLE``, or ``<repo>/data/jigsaws-sample`` (git-ignored; put or link a copy
there), holding ``Suturing/``. Without it they skip, and the reason names the variable.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: The folder that holds the JIGSAWS sample's ``Suturing/`` task folder.
JIGSAWS_SAMPLE = Path(os.environ.get("STISE_JIGSAWS_SAMPLE", REPO / "data" / "jigsaws-sample"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def jigsaws_suturing() -> Path:
    """The JIGSAWS sample's ``Suturing`` folder; skips the test when it is absent."""
    suturing = JIGSAWS_SAMPLE / "Suturing"
    if not suturing.is_dir():
        pytest.skip(f"JIGSAWS sample not found at {suturing}: set STISE_JIGSAWS_SAMPLE to the folder "
                    f"that holds Suturing/")
    return suturing
