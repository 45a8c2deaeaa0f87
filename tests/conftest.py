"""Shared fixtures. Rendering is headless (MUJOCO_GL=egl unless set)."""

import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
JIGSAWS_SAMPLE = Path(os.environ.get("STISE_JIGSAWS_SAMPLE", REPO.parent / "shared" / "data" / "jigsaws-sample"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Each module starts with torch on one thread, as the modules' own ``set_num_threads(1)`` means: UMAP
    (numba), run by earlier modules, resets OpenMP's thread count, and the kill-and-resume tests compare
    this process's floats with those of a subprocess run with ``OMP_NUM_THREADS=1``."""
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """A dataset of ours for training tests: 6 one-throw episodes at 32x32 with rgb and mask
    (4 train, 1 val, 1 test). Shared by every module: read it, or copy it before changing it."""
    from generators.dataset import write_dataset
    from generators.spec import load_spec

    spec = load_spec(preset="tiny", overrides={
        "trials": {"per_combination": 2}, "image": {"width": 32, "height": 32, "modalities": ["rgb", "mask"]},
        "splits": {"by": "random", "val": 0.2, "test": 0.2}})
    out = tmp_path_factory.mktemp("data") / "tiny"
    write_dataset(spec, out, progress=False)
    splits = [json.loads(line)["split"] for line in (out / "index.jsonl").read_text().splitlines()]
    assert sorted(splits) == ["test", "train", "train", "train", "train", "val"]
    return out
