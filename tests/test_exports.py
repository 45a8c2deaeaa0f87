"""LeRobot and MS-TCN exports: read back and compared with the dataset, the documented schema, bad input."""

import json

import numpy as np
import pytest

from generators.dataset import write_dataset
from generators.spec import load_spec
from generators.export_lerobot import CODEBASE_VERSION, IMAGE_KEY, export_lerobot, task_prompt
from generators.export_mstcn import BACKGROUND, export_mstcn, grid_colour_features, read_mstcn
from generators.styles import TECHNIQUES
from stisebench.cli import main
from stisenet.data import open_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(load_spec(preset="tiny"), tmp_path_factory.mktemp("data") / "tiny", progress=False)


@pytest.fixture(scope="module")
def trials(dataset):
    return {t.id: t for t in open_dataset(dataset)}


@pytest.fixture(scope="module")
def lerobot(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "tiny"
    assert main(["export", "lerobot", "--data", str(dataset), "--out", str(out), "--no-progress"]) == 0
    return out


# -- MS-TCN / ASFormer -----------------------------------------------------------------------------

def test_mstcn_round_trip_kinematics_and_labels(dataset, trials, tmp_path):
    out = tmp_path / "mstcn"
    assert main(["export", "mstcn", "--data", str(dataset), "--out", str(out), "--no-progress"]) == 0
    header = json.loads((dataset / "dataset.json").read_text())
    mapping = (out / "mapping.txt").read_text()
    assert mapping.endswith("\n")
    names = [line.split()[1] for line in mapping.split("\n")[:-1]]
    assert [int(line.split()[0]) for line in mapping.split("\n")[:-1]] == list(range(len(names)))
    assert len(names) == len(header["state_names"]) + 1 and names[-1] == BACKGROUND
    assert names[0] == "S1_reaching_for_the_needle" and all(len(n.split()) == 1 for n in names)
    # as MS-TCN's and ASFormer's batch_gen.py read it
    train = read_mstcn(out, "train")
    assert sorted(train) == sorted(trials) and read_mstcn(out, "test") == {}
    assert (out / "splits" / "test.split1.bundle").read_text() == ""
    for tid, (feats, labels) in train.items():
        t = trials[tid]
        assert "." not in tid and feats.dtype == np.float32 and feats.shape == (t.kinematics.shape[1], len(t.state))
        np.testing.assert_array_equal(feats, t.kinematics.T)
        np.testing.assert_array_equal(labels, np.where(t.state >= 0, t.state, len(names) - 1))
        gt = (out / "groundTruth" / f"{tid}.txt").read_text()
        assert gt.endswith("\n") and len(gt.split("\n")[:-1]) == len(t.state)
    summary = json.loads((out / "export.json").read_text())
    assert summary["features_dim"] == len(header["kinematics_columns"]) and summary["classes"] == names
    assert summary["splits"]["train"] == sorted(trials)


def test_mstcn_visual_features_are_cell_mean_colours(dataset, trials, tmp_path):
    out = export_mstcn(dataset, tmp_path / "vis", features="visual", grid=4)
    for tid, (feats, _) in read_mstcn(out).items():
        rgb = trials[tid].rgb
        t, h, w, _ = rgb.shape
        cells = rgb.reshape(t, 4, h // 4, 4, w // 4, 3).astype(np.float64).mean(axis=(2, 4)) / 255.0
        assert feats.shape == (48, t)
        np.testing.assert_allclose(feats, cells.reshape(t, -1).T, atol=1e-6)
    assert json.loads((out / "export.json").read_text())["features_dim"] == 48


def test_grid_features_need_cells_of_at_least_a_pixel():
    with pytest.raises(ValueError, match="smaller than the 8x8"):
        grid_colour_features(np.zeros((1, 4, 4, 3), np.uint8), 8)


# -- LeRobot ---------------------------------------------------------------------------------------

def _parquet(path):
    import pyarrow.parquet as pq

    return pq.read_table(path)


def test_lerobot_info_json_fields(lerobot, dataset, trials):
    info = json.loads((lerobot / "meta" / "info.json").read_text())
    header = json.loads((dataset / "dataset.json").read_text())
    n = sum(len(t.state) for t in trials.values())
    assert info["codebase_version"] == CODEBASE_VERSION == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, n, len(TECHNIQUES))
    assert info["fps"] == 10 and info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    f = info["features"]
    assert f["observation.state"] == {"dtype": "float32", "shape": [57], "names": header["kinematics_columns"]}
    assert f[IMAGE_KEY]["dtype"] == "video" and f[IMAGE_KEY]["shape"] == [64, 64, 3]
    assert f[IMAGE_KEY]["info"]["video.codec"] == "h264" and f[IMAGE_KEY]["info"]["video.fps"] == 10
    assert f["events"]["names"] == header["event_names"]
    for key in ("surgical_state", "technique", "frame_index", "episode_index", "index", "task_index"):
        assert f[key] == {"dtype": "int64", "shape": [1], "names": None}
    assert info["stise"]["state_names"] == header["state_names"] and info["stise"]["techniques"] == list(TECHNIQUES)


def test_lerobot_parquet_columns_dtypes_and_values(lerobot, trials):
    import pyarrow as pa

    episodes = _parquet(lerobot / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in episodes] == [0, 1, 2]
    start = 0
    for e in episodes:
        t = trials[e["episode_id"]]
        table = _parquet(lerobot / f"data/chunk-000/file-{e['episode_index']:03d}.parquet")
        s = table.schema
        assert s.field("observation.state").type == pa.list_(pa.float32(), 57)
        assert s.field("events").type == pa.list_(pa.int64(), 2)
        assert s.field("timestamp").type == pa.float32()
        for key in ("surgical_state", "technique", "frame_index", "episode_index", "index", "task_index"):
            assert s.field(key).type == pa.int64()
        assert IMAGE_KEY not in s.names
        n = len(t.state)
        assert (e["length"], e["dataset_from_index"], e["dataset_to_index"]) == (n, start, start + n)
        assert e["tasks"] == [task_prompt(t.meta["technique"])] and e["split"] == "train"
        assert e[f"videos/{IMAGE_KEY}/from_timestamp"] == 0.0 and e[f"videos/{IMAGE_KEY}/to_timestamp"] == n / 10
        col = table.to_pydict()
        np.testing.assert_array_equal(np.array(col["observation.state"], np.float32), t.kinematics)
        np.testing.assert_array_equal(col["surgical_state"], t.state)
        np.testing.assert_array_equal(np.array(col["events"]), t.events)
        np.testing.assert_array_equal(col["index"], start + np.arange(n))
        np.testing.assert_allclose(col["timestamp"], np.arange(n) / 10, atol=1e-6)
        assert set(col["technique"]) == set(col["task_index"]) == {list(TECHNIQUES).index(t.meta["technique"])}
        start += n


def test_lerobot_tasks_and_stats(lerobot, trials):
    import pandas as pd

    tasks = pd.read_parquet(lerobot / "meta" / "tasks.parquet")
    assert list(tasks.index) == [task_prompt(t) for t in TECHNIQUES]
    assert tasks["task_index"].tolist() == list(range(len(TECHNIQUES)))
    stats = json.loads((lerobot / "meta" / "stats.json").read_text())
    kin = np.concatenate([t.kinematics for t in trials.values()]).astype(np.float64)
    s = stats["observation.state"]
    np.testing.assert_allclose(s["mean"], kin.mean(0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(s["q50"], np.quantile(kin, 0.5, axis=0), rtol=1e-6, atol=1e-9)
    assert s["count"] == [len(kin)]
    img = stats[IMAGE_KEY]
    assert set(img) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert np.array(img["mean"]).shape == (3, 1, 1)
    rgb = np.concatenate([t.rgb for t in trials.values()]) / 255.0
    np.testing.assert_allclose(np.array(img["mean"]).ravel(), rgb.mean(axis=(0, 1, 2)), atol=1e-9)


def test_lerobot_videos_decode_to_the_frames(lerobot, trials):
    import imageio_ffmpeg

    episodes = _parquet(lerobot / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    for e in episodes:
        rgb = trials[e["episode_id"]].rgb
        reader = imageio_ffmpeg.read_frames(str(lerobot / f"videos/{IMAGE_KEY}/chunk-000/file-{e['episode_index']:03d}.mp4"))
        meta = next(reader)
        frames = np.stack([np.frombuffer(b, np.uint8).reshape(64, 64, 3) for b in reader])
        assert tuple(meta["size"]) == (64, 64) and meta["fps"] == 10
        assert frames.shape == rgb.shape
        assert np.abs(frames.astype(int) - rgb).mean() < 6  # H.264 at CRF 18, 4:2:0


def test_lerobot_dataset_reads_the_export(lerobot, trials):
    pytest.importorskip("lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("stisebench/tiny", root=lerobot)
    assert len(ds) == sum(len(t.state) for t in trials.values()) and ds.num_episodes == 3
    item = ds[5]
    first = trials[sorted(trials)[0]]
    np.testing.assert_array_equal(item["observation.state"].numpy(), first.kinematics[5])
    assert tuple(item[IMAGE_KEY].shape) == (3, 64, 64) and int(item["surgical_state"]) == first.state[5]


# -- bad input -------------------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", ["lerobot", "mstcn"])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(fmt, dataset, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["export", fmt, "--data", str(tmp_path / "missing"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not found" in err and not out.exists()
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert main(["export", fmt, "--data", str(dataset), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not empty" in err and sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    assert main(["export", fmt, "--out", str(tmp_path / "o2")]) == 2
    assert "give --data" in capsys.readouterr().err


@pytest.mark.parametrize("fmt", ["lerobot", "mstcn"])
def test_a_failed_export_leaves_nothing_behind(fmt, dataset, tmp_path, monkeypatch):
    import generators.export_common as common

    def broken(ep, required=()):
        raise common.ExportError(f"episode {ep.id}: broken")

    monkeypatch.setattr(f"generators.export_{fmt}.episode_arrays", broken)
    export = export_lerobot if fmt == "lerobot" else export_mstcn
    (tmp_path / "out").mkdir()  # an empty folder may be given, and stays
    with pytest.raises(common.ExportError, match="broken"):
        export(dataset, tmp_path / "out")
    assert [p.name for p in tmp_path.iterdir()] == ["out"] and not any((tmp_path / "out").iterdir())
