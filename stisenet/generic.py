"""A plain layout for private datasets of the RIOUS+ / HERNIA-20 kind, with its reader and writer.

Real robot-assisted-surgery recordings usually come as per-trial tables of kinematics and system
events, a video, and state annotations. This layout stores exactly that, in CSV files any tool can
write::

    ROOT/
      dataset.json             {"name": str, "fps": float,
                                "state_names": [str, ...],          # state id i = state_names[i]
                                "kinematics_columns": [str, ...],   # optional: checked against the CSVs
                                "event_names": [str, ...]}          # optional; [] or absent: no events
      trials.csv               trial_id,surgeon[,technique][,split]    (header row; one row per trial)
      trials/<trial_id>/
        kinematics.csv         header = column names; one row per frame, floats (units as documented
                               by the dataset; ours: metres, radians, seconds)
        events.csv             optional; header = event names; one row per frame, 0 or 1
        states.csv             header start,end,state: 0-based frame indices, end inclusive, state a
                               name from state_names; frames no row covers are unlabelled (-1)
        video.mp4 | video.avi  optional; read lazily through OpenCV, one frame per kinematics row

``open_dataset("generic:ROOT")`` reads it. Errors name the file and the 1-based line.

Examples
--------
>>> trials = read_generic("/data/hernia20")            # doctest: +SKIP
>>> write_generic(trials, "/tmp/copy", fps=10.0)       # doctest: +SKIP
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from generators.fileio import DataError
from stisenet.trial import Trial


class GenericFormatError(DataError):
    """A file of the generic layout is malformed; the message names the file and the line."""


def _rows(path: Path) -> tuple[list[str], list[list[str]]]:
    if not path.exists():
        raise GenericFormatError(f"{path}: missing")
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise GenericFormatError(f"{path}, line 1: empty file; write its header row (and one row per "
                                 f"{'state span' if path.name == 'states.csv' else 'frame'})")
    return [c.strip() for c in rows[0]], rows[1:]


def _floats(path: Path, width: int | None = None) -> tuple[list[str], np.ndarray]:
    header, rows = _rows(path)
    out = np.empty((len(rows), len(header)), np.float32)
    for n, row in enumerate(rows, 2):
        if len(row) != len(header):
            raise GenericFormatError(f"{path}, line {n}: {len(row)} values, the header has {len(header)}")
        try:
            out[n - 2] = [float(v) for v in row]
        except ValueError:
            raise GenericFormatError(f"{path}, line {n}: a value is not a number") from None
        if not np.isfinite(out[n - 2]).all():
            column = int(np.flatnonzero(~np.isfinite(out[n - 2]))[0])
            raise GenericFormatError(f"{path}, line {n}: non-finite value {row[column].strip()!r} in column "
                                     f"{header[column]!r}; replace it with a number")
    return header, out


def _video_loader(path: Path, n_frames: int):
    def load() -> np.ndarray:
        import cv2

        cap = cv2.VideoCapture(str(path))
        frames = []
        while len(frames) < n_frames:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame[..., ::-1])
        cap.release()
        if len(frames) != n_frames:
            raise GenericFormatError(f"{path}: {len(frames)} video frames for {n_frames} kinematics rows")
        return np.stack(frames)
    return load


def read_generic(root: str | Path) -> list[Trial]:
    """Read every trial of a generic-layout dataset (see the module docstring)."""
    root = Path(root)
    head = root / "dataset.json"
    if not head.exists():
        raise GenericFormatError(f"{head}: missing (is {root} a generic-layout dataset?)")
    try:
        info = json.loads(head.read_text())
        fps, state_names = float(info["fps"]), list(info["state_names"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise GenericFormatError(f"{head}: needs JSON with fps and state_names ({e})") from None
    event_names = list(info.get("event_names") or [])
    header, rows = _rows(root / "trials.csv")
    if header[:2] != ["trial_id", "surgeon"]:
        raise GenericFormatError(f"{root / 'trials.csv'}, line 1: the header must start trial_id,surgeon")
    lookup = {name: i for i, name in enumerate(state_names)}
    trials = []
    for n, row in enumerate(rows, 2):
        rec = dict(zip(header, (c.strip() for c in row)))
        if len(row) != len(header) or not rec.get("trial_id"):
            raise GenericFormatError(f"{root / 'trials.csv'}, line {n}: expected {len(header)} fields")
        tdir = root / "trials" / rec["trial_id"]
        cols, kin = _floats(tdir / "kinematics.csv")
        if info.get("kinematics_columns") and cols != list(info["kinematics_columns"]):
            raise GenericFormatError(f"{tdir / 'kinematics.csv'}, line 1: columns differ from dataset.json")
        T = len(kin)
        events = None
        if event_names:
            ecols, ev = _floats(tdir / "events.csv")
            if ecols != event_names or len(ev) != T:
                raise GenericFormatError(f"{tdir / 'events.csv'}: needs columns {event_names} and {T} rows")
            events = ev.astype(np.uint8)
        state = np.full(T, -1, np.int64)
        sh, srows = _rows(tdir / "states.csv")
        if sh != ["start", "end", "state"]:
            raise GenericFormatError(f"{tdir / 'states.csv'}, line 1: the header must be start,end,state")
        for m, (start, end, name) in enumerate(srows, 2):
            try:
                a, b = int(start), int(end)
            except ValueError:
                raise GenericFormatError(f"{tdir / 'states.csv'}, line {m}: start and end must be integers") from None
            if not 0 <= a <= b < T:
                raise GenericFormatError(f"{tdir / 'states.csv'}, line {m}: frames {a}..{b} outside the trial's "
                                         f"0..{T - 1}; correct the span (0-based, end inclusive)")
            if name.strip() not in lookup:
                raise GenericFormatError(f"{tdir / 'states.csv'}, line {m}: unknown state {name!r}")
            state[a:b + 1] = lookup[name.strip()]
        video = next((p for p in (tdir / "video.mp4", tdir / "video.avi") if p.exists()), None)
        meta = {"surgeon": rec["surgeon"], "technique": rec.get("technique") or None, "fps": fps,
                "split": rec.get("split") or None, "source": "generic", "dataset": info.get("name")}
        trials.append(Trial(id=rec["trial_id"], kinematics=kin, state=state, events=events, meta=meta,
                            kinematics_columns=cols, state_names=state_names, event_names=event_names,
                            rgb_loader=_video_loader(video, T) if video else None))
    return trials


def write_generic(trials: Sequence[Trial], root: str | Path, *, name: str = "export",
                  fps: float | None = None, video: bool = False) -> Path:
    """Write Trials in the generic layout (e.g. a generated dataset, to test a private pipeline)."""
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise GenericFormatError(f"{root} is not empty; choose a new folder")
    if not trials:
        raise GenericFormatError("no trials to write")
    first = trials[0]
    (root / "trials").mkdir(parents=True, exist_ok=True)
    info = {"name": name, "fps": fps or first.meta["fps"], "state_names": list(first.state_names),
            "kinematics_columns": list(first.kinematics_columns), "event_names": list(first.event_names)}
    (root / "dataset.json").write_text(json.dumps(info, indent=1))
    with open(root / "trials.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial_id", "surgeon", "technique", "split"])
        for t in trials:
            w.writerow([t.id, t.meta["surgeon"], t.meta.get("technique") or "", t.meta.get("split") or ""])
    for t in trials:
        d = root / "trials" / t.id
        d.mkdir()
        np.savetxt(d / "kinematics.csv", t.kinematics, delimiter=",", fmt="%.9g",
                   header=",".join(t.kinematics_columns), comments="")
        if t.events is not None and t.event_names:
            np.savetxt(d / "events.csv", t.events, delimiter=",", fmt="%d", header=",".join(t.event_names),
                       comments="")
        with open(d / "states.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["start", "end", "state"])
            s = t.state
            edges = np.flatnonzero(np.diff(s)) + 1
            for a, b in zip(np.r_[0, edges], np.r_[edges, len(s)]):
                if s[a] >= 0:
                    w.writerow([int(a), int(b - 1), t.state_names[s[a]]])
        if video and t.has_rgb:
            import cv2

            rgb = t.rgb
            out = cv2.VideoWriter(str(d / "video.avi"), cv2.VideoWriter_fourcc(*"MJPG"), float(info["fps"]),
                                  (rgb.shape[2], rgb.shape[1]))
            for frame in rgb:
                out.write(np.ascontiguousarray(frame[..., ::-1]))
            out.release()
    return root
