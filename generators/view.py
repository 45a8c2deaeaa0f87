"""Look at an episode: a Rerun recording (``stise view``) or an MP4 with the state (``stise export video``).

The Rerun recording holds, on the timelines ``frame`` and ``sim_time``:

- ``world/camera``: the endoscope's pose (camera -> world) and pinhole (OpenCV axes), with
  ``rgb``, ``mask`` (a segmentation image with the class names) and ``depth`` (metres);
- ``world/tooltips/psm_*``: every tooltip's 3-D trajectory (static) and current position;
- ``world/needle``: the needle's position;
- ``kinematics/<arm>/<field>``, ``events/<name>`` and ``state``: scalar plots; ``state_log``: a text
  line at every state change.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from generators.extras import require
from generators.preview import PALETTE, video

MASK_COLOURS = {0: (0, 0, 0), 1: (200, 110, 110), 2: (40, 220, 60), 3: (40, 90, 240), 4: (250, 240, 60),
                5: (220, 40, 220)}


def _episode(path: str | Path):
    """(episode folder, meta, zarr group, dataset header) for an episode folder."""
    import zarr

    ep = Path(path)
    if not (ep / "meta.json").exists() or not (ep / "data.zarr").exists():
        raise FileNotFoundError(f"{ep} is not an episode folder (DATASET/episodes/<id> with meta.json and data.zarr)")
    head = ep.parent.parent / "dataset.json"
    header = json.loads(head.read_text()) if head.exists() else {}
    return ep, json.loads((ep / "meta.json").read_text()), zarr.open_group(str(ep / "data.zarr"), mode="r"), header


def log_episode(path: str | Path, out: str | Path | None = None, spawn: bool = False) -> Path | None:
    """Write (or stream) a Rerun recording of one episode; returns the .rrd path when saving.

    One function because every part logs to the one recording stream and shares its time columns
    (``frame``, ``sim_time``) and the episode's arrays; split up, each part would take all of them
    as arguments while doing little more than one ``rec.log`` or ``rec.send_columns`` call.
    """
    rr = require("rerun", "view", "for stise view")

    ep, meta, g, header = _episode(path)
    rec = rr.RecordingStream("stisebench", recording_id=f"{ep.parent.parent.name}/{ep.name}")
    if spawn:
        rec.spawn()
    target = None
    if out is not None or not spawn:
        target = Path(out) if out is not None else ep / "episode.rrd"
        target.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(target))
    T = int(meta["n_frames"])
    frames = np.arange(T)
    t = g["time"][:]
    times = [rr.TimeColumn("frame", sequence=frames), rr.TimeColumn("sim_time", duration=t)]

    classes = {int(k): v for k, v in header.get("mask_classes", {}).items()} or \
        {0: "background", 1: "tissue", 2: "psm_left", 3: "psm_right", 4: "needle", 5: "thread"}
    rec.log("world/camera/mask", rr.AnnotationContext(
        [rr.AnnotationInfo(id=k, label=v, color=MASK_COLOURS.get(k, (128, 128, 128))) for k, v in classes.items()]),
        static=True)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    cols = meta["kinematics_columns"]
    kin = g["kinematics"][:]
    for arm in ("psm_left", "psm_right"):
        p = kin[:, [cols.index(f"{arm}.pos_{c}") for c in "xyz"]]
        colour = MASK_COLOURS[2 if arm == "psm_left" else 3]
        rec.log(f"world/tooltips/{arm}/path", rr.LineStrips3D([p], colors=[colour], radii=0.0002), static=True)
        rec.send_columns(f"world/tooltips/{arm}/now", indexes=times,
                         columns=rr.Points3D.columns(positions=p).partition(np.ones(T, int)))
    for c, name in enumerate(cols):
        arm, _, field = name.partition(".")
        rec.send_columns(f"kinematics/{arm}/{field}", indexes=times, columns=rr.Scalars.columns(scalars=kin[:, c]))
    events = g["events"][:]
    for e, name in enumerate(meta.get("event_names", [])):
        rec.send_columns(f"events/{name}", indexes=times, columns=rr.Scalars.columns(scalars=events[:, e]))
    state = g["state"][:]
    rec.send_columns("state", indexes=times, columns=rr.Scalars.columns(scalars=state.astype(np.float64)))
    names = meta.get("state_names", [])
    needle = g["needle_pose"][:, :3]
    rec.send_columns("world/needle", indexes=times,
                     columns=rr.Points3D.columns(positions=needle).partition(np.ones(T, int)))

    K, Tcw = g["camera_K"][:], g["camera_T_world"][:]
    rgb = g["rgb"] if "rgb" in g else None
    mask = g["mask"] if "mask" in g else None
    depth = g["depth"] if "depth" in g else None
    h, w = (rgb or mask or depth).shape[1:3]
    for i in range(T):
        rec.set_time("frame", sequence=i)
        rec.set_time("sim_time", duration=float(t[i]))
        R, tr = Tcw[i, :3, :3], Tcw[i, :3, 3]
        rec.log("world/camera", rr.Transform3D(translation=-R.T @ tr, mat3x3=R.T))
        rec.log("world/camera", rr.Pinhole(image_from_camera=K[i], resolution=[w, h],
                                           camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.02))
        if rgb is not None:
            rec.log("world/camera/rgb", rr.Image(rgb[i]))
        if mask is not None:
            rec.log("world/camera/mask", rr.SegmentationImage(mask[i]))
        if depth is not None:
            rec.log("world/camera/depth", rr.DepthImage(np.asarray(depth[i], np.float32), meter=1.0))
        if i == 0 or state[i] != state[i - 1]:
            label = names[state[i]] if 0 <= state[i] < len(names) else "unlabelled"
            colour = tuple(int(c) for c in PALETTE[state[i]]) if 0 <= state[i] < len(PALETTE) else None
            rec.log("state_log", rr.TextLog(label, color=colour))
    rec.flush()
    if target is not None:
        rec.disconnect()
    return target


def export_video(path: str | Path, out: str | Path) -> Path:
    """Write an MP4 of an episode's RGB with the state (and active events) overlaid."""
    ep, meta, g, _ = _episode(path)
    if "rgb" not in g:
        raise ValueError(f"{ep} has no rgb array to make a video from")
    arrays = {k: g[k][:] for k in ("rgb", "state", "time", "events")}
    return video(arrays, out, fps=float(meta["fps"]), event_names=meta.get("event_names"))
