"""One-factor sweeps, the Rerun view and the video export."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO
from generators.fileio import DataError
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


def test_sigkill_during_a_sweep_then_rerun_equals_an_uninterrupted_one(sweeps, tmp_path):
    """kill -9 once the nominal level is finished: the sweep reads as unfinished (naming the level), and
    rerunning the same command gives the fixture's uninterrupted levels, array for array (a level's
    dataset depends on the spec and its value only, so one level of the fixture's two is enough)."""
    light, _ = sweeps
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(ONE_EPISODE))
    out = tmp_path / "light"
    cmd = [sys.executable, "-m", "stisebench.cli", "sweep", "--preset", "tiny", "--config", str(spec), "--out",
           str(out), "--factor", "light.intensity", "--levels", "0.5", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=REPO, start_new_session=True, stdout=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "nominal" / "episodes" / "ep00000").is_dir():
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "light.intensity=0.5" / "episodes" / "ep00000").exists(), "the kill came too late"
    with pytest.raises(DataError, match=r"light\.intensity=0\.5.*rerun the same `stise sweep` command"):
        load_sweep(out)
    subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    again = load_sweep(out)
    assert again["base_spec"] == light["base_spec"]
    assert [lv["dataset"].rsplit("/", 1)[1] for lv in again["levels"]] == ["nominal", "light.intensity=0.5"]
    for whole, rerun in zip(light["levels"][:2], again["levels"]):
        a, b = arrays(whole["dataset"]), arrays(rerun["dataset"])
        assert a.keys() == b.keys()
        for eid in a:
            assert a[eid].keys() == b[eid].keys()
            for key in a[eid]:
                assert a[eid][key].tobytes() == b[eid][key].tobytes(), (rerun["dataset"], key)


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
