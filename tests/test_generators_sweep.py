"""One-factor sweeps, the Rerun view and the video export."""

import json

import numpy as np
import pytest

from generators.spec import SpecError, load_spec
from generators.sweep import load_sweep, run_sweep
from stisebench.cli import main
from stisenet.data import open_dataset

ONE_EPISODE = {"trials": {"techniques": ["left_to_right"], "surgeons": ["surgeon_c"]}}


def arrays(path):
    ds = open_dataset(path)
    return {eid: {k: ds.arrays(eid)[k][:] for k in ds.arrays(eid).array_keys()} for eid in ds.ids}


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweeps")
    spec = load_spec(preset="tiny", overrides=ONE_EPISODE)
    light = run_sweep(spec, root / "light", factor="light.intensity", levels=[0.5, 1.5], progress=False)
    cam = run_sweep(spec, root / "cam", factor="camera.pose", severities=[4], progress=False)
    return load_sweep(light), load_sweep(cam)


def test_visual_sweep_changes_only_rgb(sweeps):
    light, _ = sweeps
    assert [lv["dataset"].rsplit("/", 1)[1] for lv in light["levels"]] == \
        ["nominal", "light.intensity=0.5", "light.intensity=1.5"]
    levels = [arrays(lv["dataset"]) for lv in light["levels"]]
    assert [sorted(a) for a in levels] == [sorted(levels[0])] * 3  # same episode ids
    for eid in levels[0]:
        for key in ("kinematics", "state", "events", "mask", "depth", "time", "camera_K", "camera_T_world",
                    "needle_pose"):
            for other in levels[1:]:
                assert levels[0][eid][key].tobytes() == other[eid][key].tobytes(), key
        means = [a[eid]["rgb"].mean() for a in levels]
        assert means[1] < means[0] < means[2]  # dimmer, nominal, brighter


def test_camera_sweep_changes_masks_not_kinematics(sweeps):
    _, cam = sweeps
    nominal, moved = (arrays(lv["dataset"]) for lv in cam["levels"])
    for eid in nominal:
        for key in ("kinematics", "state", "events", "needle_pose"):
            assert nominal[eid][key].tobytes() == moved[eid][key].tobytes(), key
        assert not np.array_equal(nominal[eid]["mask"], moved[eid]["mask"])
        assert not np.array_equal(nominal[eid]["camera_T_world"], moved[eid]["camera_T_world"])


def test_other_nuisance_values_are_identical_across_levels(sweeps):
    light, _ = sweeps
    index = [[json.loads(l) for l in open(f"{lv['dataset']}/index.jsonl")] for lv in light["levels"]]
    for recs in zip(*index):
        keys = set(recs[0]) - {"light.intensity"}
        for r in recs[1:]:
            assert {k: r[k] for k in keys} == {k: recs[0][k] for k in keys}
    assert [r[0]["light.intensity"] for r in index] == [1.0, 0.5, 1.5]


def test_bad_sweeps_are_refused_before_writing(tmp_path):
    spec = load_spec(preset="tiny", overrides=ONE_EPISODE)
    with pytest.raises(SpecError, match="unknown factor"):
        run_sweep(spec, tmp_path / "a", factor="light.flicker", levels=[1.0])
    with pytest.raises(ValueError):
        run_sweep(spec, tmp_path / "b", factor="light.intensity", levels=[-3.0])
    with pytest.raises(SpecError, match="severity"):
        run_sweep(spec, tmp_path / "c", factor="light.intensity", severities=[0])
    with pytest.raises(SpecError, match="exactly one"):
        run_sweep(spec, tmp_path / "d", factor="light.intensity")
    assert not any((tmp_path / n).exists() for n in "abcd")


def test_view_writes_a_rerun_recording(sweeps, tmp_path, capsys):
    light, _ = sweeps
    ep = f"{light['levels'][0]['dataset']}/episodes/ep00000"
    out = tmp_path / "ep.rrd"
    assert main(["view", ep, "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"RRF2"
    assert main(["view", str(tmp_path), "--out", str(out)]) == 2
    assert "not an episode folder" in capsys.readouterr().err


def test_export_video(sweeps, tmp_path):
    import imageio.v2 as imageio

    light, _ = sweeps
    ep = f"{light['levels'][0]['dataset']}/episodes/ep00000"
    out = tmp_path / "ep.mp4"
    assert main(["export", "video", ep, "--out", str(out)]) == 0
    reader = imageio.get_reader(out)
    n = sum(1 for _ in reader)
    assert n == json.loads(open(f"{ep}/meta.json").read())["n_frames"]


def test_preview_command_writes_a_trial_a_strip_and_a_video(tmp_path, capsys):
    import cv2

    out = tmp_path / "preview"
    assert main(["preview", "--out", str(out), "--technique", "right_to_left", "--size", "64",
                 "--duration-scale", "0.2", "--seed", "3"]) == 0
    strip = cv2.imread(str(out / "strip.png"))
    assert strip is not None and strip.shape[1] >= 6 * 64
    assert (out / "preview.mp4").stat().st_size > 1000
    ds = open_dataset(out / "dataset")
    assert len(ds) == 1 and ds[0].meta["technique"] == "right_to_left"
    assert "strip:" in capsys.readouterr().out
