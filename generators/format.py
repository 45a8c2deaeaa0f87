"""The on-disk dataset format (version 1): its schema, its header and index records, and the checked
reads of the files a user names.

Layout::

    DATASET/
      dataset.json        format_version, generator version, resolved spec, schema, vocabularies, fps
      index.jsonl         one line per finished episode (id, split, technique, surgeon, seed,
                          n_frames, every sampled nuisance value under flat dotted keys)
      episodes/<id>/
        meta.json         the episode's resolved parameters and seeds
        data.zarr         the arrays of :data:`SCHEMA`

Writing a dataset is :func:`generators.dataset.write_dataset`'s; reading one is
:func:`stisenet.data.open_dataset`'s. Both take the format's facts from here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from generators.spec import DatasetSpec

FORMAT_VERSION = 1
#: Bumped whenever the same spec would give different arrays, so that resuming never mixes episodes
#: of two generator versions in one dataset. 0.2.0: the thread has 8 links, not 16. 0.3.0: frames
#: are rendered in batches of tiles, which moves a few anti-aliased edge pixels. 0.4.0: sensor noise
#: draws its normal deviates by inverse transform from 16-bit integers, defocus blurs in 8 bits,
#: glare centres are drawn on 8-bit luminance, and trajectories slerp through MuJoCo (1e-15 moves).
#: 0.5.0: kinematic style (motion speed, reach, offset, tremor, grip habits; the surgeon.variation
#: factor) and gripper angles that go negative when the closed jaws squeeze. 0.6.0: stronger
#: severity levels for 14 factors (the sweeps' levels 1..5 move further from nominal, so that
#: severity 5 costs a model that reads what the factor changes; random ranges are unchanged). 0.7.0: stronger
#: levels for camera.motion, image.glare, image.blur, image.motion_blur and kinematics.bias (the five
#: factors whose severity 5 fell short of the 10-point bar while their levels could still grow).
GENERATOR_VERSION = "0.7.0"

#: Arrays of an episode's data.zarr: dtype, shape (T frames, H x W image), unit, meaning.
SCHEMA: dict[str, dict[str, str]] = {
    "rgb": {"dtype": "uint8", "shape": "(T, H, W, 3)", "unit": "", "meaning": "endoscope image, after image nuisances"},
    "mask": {"dtype": "uint8", "shape": "(T, H, W)", "unit": "class id",
             "meaning": "0 background, 1 tissue, 2 left instrument, 3 right instrument, 4 needle, 5 thread"},
    "depth": {"dtype": "float16", "shape": "(T, H, W)", "unit": "m", "meaning": "distance along the optical axis"},
    "kinematics": {"dtype": "float32", "shape": "(T, K)", "unit": "see kinematics_columns",
                   "meaning": "38 JIGSAWS-layout PSM columns, then named extras"},
    "events": {"dtype": "uint8", "shape": "(T, E)", "unit": "0/1", "meaning": "see event_names"},
    "state": {"dtype": "int16", "shape": "(T,)", "unit": "state id", "meaning": "S1..S11 as 0..10, -1 unlabelled"},
    "time": {"dtype": "float64", "shape": "(T,)", "unit": "s", "meaning": "simulation time of the frame"},
    "camera_K": {"dtype": "float64", "shape": "(T, 3, 3)", "unit": "px", "meaning": "pinhole intrinsics, OpenCV"},
    "camera_T_world": {"dtype": "float64", "shape": "(T, 4, 4)", "unit": "m",
                       "meaning": "world -> camera, OpenCV axes (x right, y down, z forward)"},
    "needle_pose": {"dtype": "float64", "shape": "(T, 7)", "unit": "m, quaternion wxyz",
                    "meaning": "needle body pose in the world frame (ground truth)"},
}
#: The image arrays of :data:`SCHEMA`, which a spec may leave out (``image.modalities``).
IMAGE_ARRAYS = ("rgb", "mask", "depth")


def dataset_header(spec: DatasetSpec) -> dict:
    """The contents of ``dataset.json`` for a dataset of `spec`."""
    from generators.states import STATES
    from sim.recorder import EVENT_NAMES, kinematics_columns
    from sim.render import MASK_CLASSES

    return {
        "format_version": FORMAT_VERSION,
        "generator_version": GENERATOR_VERSION,
        "spec": spec.to_dict(),
        "schema": SCHEMA,
        "fps": spec.trials.fps,
        "states": [{"id": s.id, "code": s.code, "name": s.name, "mean_duration": s.mean_duration,
                    "jigsaws": s.jigsaws} for s in STATES],
        "state_names": [f"{s.code} {s.name}" for s in STATES],
        "event_names": list(EVENT_NAMES),
        "kinematics_columns": kinematics_columns(),
        "mask_classes": {str(k): v for k, v in MASK_CLASSES.items()},
        "image": {"width": spec.image.width, "height": spec.image.height, "modalities": list(spec.image.modalities)},
    }


def index_line(meta: dict) -> dict:
    """The ``index.jsonl`` record of an episode, from its ``meta.json``."""
    from generators import nuisance as nz

    line = {k: meta[k] for k in ("id", "split", "technique", "surgeon", "seed", "n_frames")}
    line.update(nz.flatten(meta["nuisance"]))
    return line


def jsonable(x):
    """`x` with numpy arrays and scalars turned into lists and Python numbers, keys into strings."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def read_json(path: str | Path, error: type[Exception], what: str):
    """The JSON in a file the user named, or `error` (each layer passes its own) with a one-line
    message: ``<what> <path> not found`` or ``<what> <path> is not valid JSON (line L: ...)``."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path} not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise error(f"{what} {path} is not valid JSON (line {e.lineno}: {e.msg})") from None


def read_header(root: str | Path, error: type[Exception]) -> dict:
    """The ``dataset.json`` of the dataset at `root`, checked: the folder exists, the header parses,
    and its format version is :data:`FORMAT_VERSION`. Otherwise raises `error` (each layer passes its
    own error type) with a one-line message that names the fix."""
    root = Path(root)
    if not root.is_dir():
        raise error(f"dataset {root} not found; generate one with `stise generate --out {root}`")
    head = root / "dataset.json"
    if not head.is_file():
        raise error(f"{root} has no dataset.json: not a StiseBench dataset (or generation never started)")
    try:
        header = json.loads(head.read_text())
    except json.JSONDecodeError as e:
        raise error(f"{head} is corrupt (line {e.lineno}: {e.msg}); regenerate the dataset") from None
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise error(f"{root} is format version {version!r}; this StiseBench reads version {FORMAT_VERSION}")
    return header
