"""The generic CSV layout for private datasets: round trip, open_dataset, clear errors."""

import numpy as np
import pytest

from generators.dataset import write_dataset
from generators.spec import load_spec
from stisenet.data import open_dataset
from stisenet.generic import GenericFormatError, read_generic, write_generic


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("generic")
    data = root / "data"
    write_dataset(load_spec(preset="tiny", overrides={"trials": {"techniques": ["left_to_right", "right_to_left"]},
                                                      "image": {"width": 32, "height": 32}}), data, progress=False)
    trials = list(open_dataset(data))
    write_generic(trials, root / "generic", name="tiny", video=True)
    return trials, root / "generic"


def test_round_trip(exported):
    trials, root = exported
    back = open_dataset(f"generic:{root}")
    assert [t.id for t in back] == [t.id for t in trials]
    for a, b in zip(trials, back):
        np.testing.assert_allclose(a.kinematics, b.kinematics, rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.events, b.events)
        assert b.meta["surgeon"] == a.meta["surgeon"] and b.meta["technique"] == a.meta["technique"]
        assert b.rgb.shape == a.rgb.shape  # MJPG is lossy: shape and frame count, not values
    assert len(open_dataset(f"generic:{root}", where={"technique": "right_to_left"})) == 1


def test_errors_name_the_file_and_line(exported, tmp_path):
    import shutil

    _, root = exported
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    states = next((bad / "trials").iterdir()) / "states.csv"
    states.write_text("start,end,state\n0,5,S99 nothing\n")
    with pytest.raises(GenericFormatError, match=r"states.csv, line 2: unknown state"):
        read_generic(bad)
    states.write_text("start,end,state\n0,100000,S1 reaching for the needle\n")
    with pytest.raises(GenericFormatError, match=r"line 2: frames 0..100000 outside"):
        read_generic(bad)
    kin = states.parent / "kinematics.csv"
    lines = kin.read_text().splitlines()
    kin.write_text("\n".join(lines[:3] + ["1,2,3"] + lines[4:]) + "\n")
    with pytest.raises(GenericFormatError, match=r"kinematics.csv, line 4: 3 values"):
        read_generic(bad)
    with pytest.raises(GenericFormatError, match="not empty"):
        write_generic(open_dataset(f"generic:{root}"), root)
