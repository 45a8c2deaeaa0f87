"""Export a generated dataset as a LeRobotDataset (format ``v3.0``, as written by lerobot 0.4).

``export_lerobot(DATA, OUT)`` writes::

    OUT/
      meta/info.json                                     codebase_version v3.0, fps, features, paths, splits
      meta/stats.json                                    min, max, mean, std, count, q01 ... q99 per feature
      meta/tasks.parquet                                 one task (prompt) per suturing technique
      meta/episodes/chunk-000/file-000.parquet           one row per episode: length, frame range, files
      data/chunk-CCC/file-FFF.parquet                    the frames of episode 1000 C + F
      videos/observation.images.endoscope/chunk-CCC/file-FFF.mp4   its RGB video (H.264, yuv420p)

which ``lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=OUT)`` opens. Each episode
has its own data file and video file, so every video starts at timestamp 0.

Frame features (columns of the data files)
------------------------------------------
``observation.state``
    float32 (K,): the dataset's kinematics, every column; ``names`` lists them.
``observation.images.endoscope``
    video (H, W, 3): the RGB endoscope image (in the MP4, not in the parquet).
``surgical_state``
    int64: the state id (``S1`` .. ``S11`` as 0 .. 10), -1 for unlabelled frames.
``events``
    int64 (E,): the 0/1 event flags; ``names`` lists them (``camera_follow``, ``clutch``).
``technique``
    int64: the episode's suturing technique, an index into ``info["stise"]["techniques"]``; equal
    to ``task_index``, since the tasks are the techniques in the same order.
``timestamp`` (float32, ``frame_index / fps``), ``frame_index``, ``episode_index``, ``index``
(over the whole dataset), ``task_index``: LeRobot's own.

Decisions
---------
Episodes and splits
    Episodes are numbered train first, then val, then test, each in episode-id order, so that
    ``info["splits"]`` gives every split as a range ``"start:stop"`` of episode indices, as LeRobot
    writes them. The episode rows also hold ``episode_id``, ``split`` and ``surgeon``.
Vocabularies
    ``info["stise"]`` holds the state names, event names, techniques, kinematics columns and
    the source dataset (LeRobot ignores keys it does not know).
Video
    H.264 at CRF 18, a key frame every 2 frames (LeRobot's GOP, for fast random access),
    4:2:0 chroma: lossy, a few grey levels from the source. Width and height must be even.
Statistics
    Over all frames of all episodes, as LeRobot's ``stats.json`` (exact quantiles). Image statistics
    are per channel, scaled to [0, 1], of shape (3, 1, 1). Per-episode statistics are not written.
No ``action``
    The data set is for state estimation, not control; nothing is written as ``action``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from generators.export_common import Episode, ExportError, check_out, episode_arrays, open_episodes, write_folder

__all__ = ["CODEBASE_VERSION", "IMAGE_KEY", "export_lerobot", "feature_schema", "task_prompt"]

#: LeRobot dataset format written.
CODEBASE_VERSION = "v3.0"
#: The video feature of the RGB image.
IMAGE_KEY = "observation.images.endoscope"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
VIDEO_CRF, VIDEO_GOP = 18, 2
_SPLIT_ORDER = ("train", "val", "test")


def task_prompt(technique: str) -> str:
    """The LeRobot task (prompt) of a technique.

    Examples
    --------
    >>> task_prompt("left_to_right")
    'suture the incision, left to right'
    """
    return f"suture the incision, {technique.replace('_', ' ')}"


def feature_schema(header: dict, fps: int) -> dict:
    """The ``features`` of ``info.json`` for a dataset with header (``dataset.json``) `header`."""
    h, w = header["image"]["height"], header["image"]["width"]
    scalar = {"shape": [1], "names": None}
    return {
        "observation.state": {"dtype": "float32", "shape": [len(header["kinematics_columns"])],
                              "names": list(header["kinematics_columns"])},
        IMAGE_KEY: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                    "info": {"video.height": h, "video.width": w, "video.codec": "h264",
                             "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                             "video.channels": 3, "has_audio": False}},
        "surgical_state": {"dtype": "int64", **scalar},
        "events": {"dtype": "int64", "shape": [len(header["event_names"])], "names": list(header["event_names"])},
        "technique": {"dtype": "int64", **scalar},
        "timestamp": {"dtype": "float32", **scalar},
        "frame_index": {"dtype": "int64", **scalar},
        "episode_index": {"dtype": "int64", **scalar},
        "index": {"dtype": "int64", **scalar},
        "task_index": {"dtype": "int64", **scalar},
    }


def _fps(episodes: list[Episode]) -> int:
    rates = {float(ep.meta["fps"]) for ep in episodes}
    if len(rates) != 1:
        raise ExportError(f"episodes have frame rates {sorted(rates)}; LeRobot needs one rate a dataset")
    fps = rates.pop()
    if fps != int(fps) or fps < 1:
        raise ExportError(f"LeRobot needs a whole frame rate, the dataset has {fps} Hz; regenerate at an integer fps")
    return int(fps)


def _order(episodes: list[Episode]) -> tuple[list[Episode], dict[str, str]]:
    """Episodes train, val, test (each in id order) and the splits as index ranges."""
    bad = [ep for ep in episodes if ep.meta["split"] not in _SPLIT_ORDER]
    if bad:
        raise ExportError(f"episode {bad[0].id} has split {bad[0].meta['split']!r}, not one of "
                          f"{', '.join(_SPLIT_ORDER)}; regenerate it")
    ordered, splits = [], {}
    for split in _SPLIT_ORDER:
        these = [ep for ep in episodes if ep.meta["split"] == split]
        if these:
            splits[split] = f"{len(ordered)}:{len(ordered) + len(these)}"
            ordered += these
    return ordered, splits


def _check_dataset(header: dict, episodes: list[Episode]) -> None:
    from generators.styles import TECHNIQUES

    if "rgb" not in header["image"]["modalities"]:
        raise ExportError("the dataset has no rgb images; LeRobot's video feature needs them "
                          "(regenerate with image.modalities including rgb)")
    h, w = header["image"]["height"], header["image"]["width"]
    if h % 2 or w % 2:
        raise ExportError(f"images of {w}x{h} pixels: H.264 4:2:0 video needs even sizes; regenerate with even ones")
    unknown = sorted({ep.meta["technique"] for ep in episodes} - set(TECHNIQUES))
    if unknown:
        raise ExportError(f"techniques {unknown} are not StiseBench techniques; regenerate the dataset")


def export_lerobot(data: str | Path, out: str | Path, *, progress: bool = False) -> Path:
    """Write dataset `data` as a LeRobotDataset (v3.0) into `out` (see the module notes).

    Parameters
    ----------
    data : str or Path
        A dataset folder of ours (format version 1) with RGB images.
    out : str or Path
        Output folder, the LeRobotDataset ``root``; must not exist or be empty.
    progress : bool
        Show a progress bar over episodes.

    Returns
    -------
    Path
        `out`.

    Raises
    ------
    ExportError
        Missing or unfinished dataset, no RGB, odd image sizes, a non-integer frame rate, ``out``
        not new or empty. Nothing is written then.
    """
    from generators.styles import TECHNIQUES

    data, out = Path(data), Path(out)
    header, episodes = open_episodes(data, required=("fps", "split", "technique", "surgeon"))
    _check_dataset(header, episodes)
    fps = _fps(episodes)
    check_out(out)
    episodes, splits = _order(episodes)
    features = feature_schema(header, fps)
    techniques = list(TECHNIQUES)
    from tqdm import tqdm

    def write(tmp: Path) -> None:
        rows, stats = [], _Stats()
        start = 0
        for index, ep in enumerate(tqdm(episodes, desc="export lerobot", unit="ep", disable=not progress)):
            frames = _episode_frames(ep, header, index, start, techniques.index(ep.meta["technique"]), fps)
            n = len(frames["timestamp"])
            chunk, file = divmod(index, CHUNKS_SIZE)
            _write_parquet(tmp / DATA_PATH.format(chunk_index=chunk, file_index=file), frames, features)
            rgb = frames.pop("rgb")
            _write_video(tmp / VIDEO_PATH.format(video_key=IMAGE_KEY, chunk_index=chunk, file_index=file), rgb, fps)
            stats.add(frames, rgb)
            rows.append(_episode_row(ep, index, start, n, fps, task_prompt(ep.meta["technique"])))
            start += n
        _write_meta(tmp, header, data, features, splits, techniques, fps, rows, stats.result())

    write_folder(out, write)
    return out


def _episode_frames(ep: Episode, header: dict, index: int, start: int, technique: int, fps: int) -> dict:
    """The frame columns of one episode (and its ``rgb``), as numpy arrays."""
    g, _ = episode_arrays(ep, ("kinematics", "state", "events", "rgb"))
    kin = np.asarray(g["kinematics"][:], np.float32)
    state = np.asarray(g["state"][:], np.int64)
    events = np.asarray(g["events"][:], np.int64)
    rgb = np.asarray(g["rgb"][:])
    n = len(state)
    shapes_ok = (kin.shape == (n, len(header["kinematics_columns"])) and events.shape == (n, len(header["event_names"]))
                 and rgb.shape == (n, header["image"]["height"], header["image"]["width"], 3))
    if not shapes_ok or n == 0:
        raise ExportError(f"episode {ep.id}: array shapes disagree with dataset.json "
                          f"(kinematics {kin.shape}, events {events.shape}, rgb {rgb.shape}); regenerate it")
    frame = np.arange(n, dtype=np.int64)
    return {"observation.state": kin, "surgical_state": state, "events": events,
            "technique": np.full(n, technique, np.int64), "timestamp": (frame / fps).astype(np.float32),
            "frame_index": frame, "episode_index": np.full(n, index, np.int64), "index": start + frame,
            "task_index": np.full(n, technique, np.int64), "rgb": rgb}


def _column(values: np.ndarray, dtype: str):
    import pyarrow as pa

    values = np.ascontiguousarray(values, dtype=np.dtype(dtype))
    if values.ndim == 1:
        return pa.array(values)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _write_parquet(path: Path, frames: dict, features: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    names = [k for k, f in features.items() if f["dtype"] != "video"]
    table = pa.table({k: _column(frames[k], features[k]["dtype"]) for k in names})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _write_video(path: Path, rgb: np.ndarray, fps: int) -> None:
    import imageio_ffmpeg

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = rgb.shape[1:3]
    writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                         quality=None, macro_block_size=1, ffmpeg_log_level="error",
                                         output_params=["-crf", str(VIDEO_CRF), "-g", str(VIDEO_GOP)])
    writer.send(None)  # start ffmpeg
    try:
        for frame in rgb:
            writer.send(np.ascontiguousarray(frame))
    finally:
        writer.close()


def _episode_row(ep: Episode, index: int, start: int, n: int, fps: int, task: str) -> dict:
    chunk, file = divmod(index, CHUNKS_SIZE)
    v = f"videos/{IMAGE_KEY}"
    return {"episode_index": index, "tasks": [task], "length": n,
            "data/chunk_index": chunk, "data/file_index": file,
            "dataset_from_index": start, "dataset_to_index": start + n,
            f"{v}/chunk_index": chunk, f"{v}/file_index": file,
            f"{v}/from_timestamp": 0.0, f"{v}/to_timestamp": n / fps,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            "episode_id": ep.id, "split": ep.meta["split"], "surgeon": ep.meta["surgeon"]}


def _write_meta(tmp: Path, header: dict, data: Path, features: dict, splits: dict, techniques: list[str],
                fps: int, rows: list[dict], stats: dict) -> None:
    """info.json, stats.json, tasks.parquet and the episodes file."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = tmp / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), tmp / EPISODES_PATH)
    tasks = pd.DataFrame({"task_index": np.arange(len(techniques), dtype=np.int64)},
                         index=pd.Index([task_prompt(t) for t in techniques], name="task"))
    tasks.to_parquet(meta / "tasks.parquet")
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": "stisebench_psm_pair",
        "total_episodes": len(rows), "total_frames": sum(r["length"] for r in rows),
        "total_tasks": len(techniques), "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps, "splits": splits,
        "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features,
        "stise": {"source": str(data.resolve()), "state_names": list(header["state_names"]),
                  "unlabelled_state": -1, "event_names": list(header["event_names"]), "techniques": techniques,
                  "kinematics_columns": list(header["kinematics_columns"])},
    }
    (meta / "info.json").write_text(json.dumps(info, indent=2))
    (meta / "stats.json").write_text(json.dumps(stats, indent=2))


class _Stats:
    """LeRobot's statistics over every frame: numeric columns kept whole, images as uint8 histograms."""

    def __init__(self) -> None:
        self.columns: dict[str, list[np.ndarray]] = {}
        self.hist = np.zeros((3, 256), np.int64)
        self.frames = 0

    def add(self, frames: dict, rgb: np.ndarray) -> None:
        self.frames += len(rgb)
        for key, values in frames.items():
            self.columns.setdefault(key, []).append(np.asarray(values, np.float64).reshape(len(values), -1))
        for c in range(3):
            self.hist[c] += np.bincount(rgb[..., c].reshape(-1), minlength=256)

    def result(self) -> dict:
        out = {}
        for key, parts in self.columns.items():
            v = np.concatenate(parts)
            stats = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": [len(v)]}
            stats.update({f"q{round(q * 100):02d}": np.quantile(v, q, axis=0) for q in QUANTILES})
            out[key] = {k: np.asarray(s).tolist() for k, s in stats.items()}
        out[IMAGE_KEY] = self._image()
        return out

    def _image(self) -> dict:
        levels = np.arange(256) / 255.0
        n = self.hist.sum(1)
        mean = (self.hist * levels).sum(1) / n
        std = np.sqrt((self.hist * (levels - mean[:, None]) ** 2).sum(1) / n)
        cdf = np.cumsum(self.hist, 1) / n[:, None]
        stats = {"min": [levels[np.flatnonzero(h)[0]] for h in self.hist],
                 "max": [levels[np.flatnonzero(h)[-1]] for h in self.hist], "mean": mean, "std": std}
        stats.update({f"q{round(q * 100):02d}": [levels[np.searchsorted(c, q)] for c in cdf] for q in QUANTILES})
        out = {k: np.asarray(s, np.float64).reshape(3, 1, 1).tolist() for k, s in stats.items()}
        out["count"] = [self.frames]
        return out
