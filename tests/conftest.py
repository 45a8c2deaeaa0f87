"""Shared fixtures. Rendering is headless (MUJOCO_GL=egl unless set).

Tests of real data read the JIGSAWS sample through :func:`jigsaws_suturing`: the folder named by
``$STISE_JIGSAWS_SAMPLE``, else the first of ``<repo>/data/jigsaws-sample`` (git-ignored; put or
link a copy there) and ``<repo>/../shared/data/jigsaws-sample`` (a data folder kept beside the
clone) that exists, holding ``Suturing/``. Without it they skip, and the reason names the variable.
"""

import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: The folder that holds the JIGSAWS sample's ``Suturing/`` task folder.
_SAMPLE_DEFAULTS = (REPO / "data" / "jigsaws-sample", REPO.parent / "shared" / "data" / "jigsaws-sample")
JIGSAWS_SAMPLE = Path(os.environ.get("STISE_JIGSAWS_SAMPLE")
                      or next((p for p in _SAMPLE_DEFAULTS if p.is_dir()), _SAMPLE_DEFAULTS[0]))


def fake_jigsaws(root: Path) -> Path:
    """A two-trial JIGSAWS ``Suturing`` folder under `root` (users B and C, 90 frames of noise, G1 then G2)."""
    task = root / "Suturing"
    (task / "kinematics" / "AllGestures").mkdir(parents=True)
    (task / "transcriptions").mkdir()
    rng = np.random.default_rng(0)
    for name in ("Suturing_B001", "Suturing_C001"):
        np.savetxt(task / "kinematics" / "AllGestures" / f"{name}.txt", rng.normal(size=(90, 76)), fmt="%.4f")
        (task / "transcriptions" / f"{name}.txt").write_text("1 45 G1\n46 90 G2\n")
    return task


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Each module starts with torch on one thread, as the modules' own ``set_num_threads(1)`` means: the
    kill-and-resume tests compare this process's floats with those of a subprocess run with
    ``OMP_NUM_THREADS=1``, and a library that sets OpenMP's thread count (a bare ``import umap`` does;
    ``generators.extras.require`` puts it back) must not carry over from an earlier module."""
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


@pytest.fixture(scope="session")
def jigsaws_suturing() -> Path:
    """The JIGSAWS sample's ``Suturing`` folder; skips the test when it is absent."""
    suturing = JIGSAWS_SAMPLE / "Suturing"
    if not suturing.is_dir():
        pytest.skip(f"JIGSAWS sample not found at {suturing}: set STISE_JIGSAWS_SAMPLE to the folder "
                    f"that holds Suturing/")
    return suturing
