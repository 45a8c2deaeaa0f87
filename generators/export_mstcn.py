"""Export a generated dataset in the layout of MS-TCN (Farha & Gall, 2019) and ASFormer (Yi et al., 2021).

``export_mstcn(DATA, OUT)`` writes::

    OUT/
      features/<trial>.npy           float32, shape (D, T): one column of D features per frame
      groundTruth/<trial>.txt        T lines, the class name of every frame
      mapping.txt                    "<id> <name>" lines, ids 0..C-1
      splits/train.split1.bundle     "<trial>.txt" lines: the dataset's train episodes
      splits/test.split1.bundle      the test episodes
      splits/val.split1.bundle       the validation episodes (neither tool reads it)
      export.json                    features, D, class names, trial -> episode, split of every trial

which is what both repositories' ``batch_gen.py`` and ``main.py`` read: copy ``OUT`` to
``data/<name>/`` of either and run ``python main.py --dataset <name> --split 1`` after setting
``features_dim`` in ``main.py`` to ``D`` (it is 2048, I3D's width, there; ``export.json`` holds ``D``).
Every file, the bundles included, ends with a newline, as their loaders drop the last split item.

Decisions
---------
Trials
    A trial is named by its episode id (``ep00000``): no dots (the loaders cut the name at the
    first ``.``) and no spaces.
Classes
    The dataset's states in id order, named by code and name joined by ``_``
    (``S1_reaching_for_the_needle``): ``mapping.txt`` is split on whitespace, so names hold none.
    Unlabelled frames (state -1) get one more class, ``background``, with the last id (11 for the
    eleven states); it is always listed, so ids do not depend on the data. Drop it in evaluation if
    only the states count.
Features
    ``kinematics`` (default): every kinematics column of the dataset in ``dataset.json`` order, as
    recorded (no normalisation), ``D = K``. ``visual``: a training-free descriptor of the RGB
    frame, its mean colour over a ``grid`` x ``grid`` raster of cells, scaled to [0, 1],
    ``D = 3 grid^2`` (feature ``3 (r grid + c) + channel`` is cell row r, column c). For learnt
    features, compute them yourself and write them over ``features/`` (any D).
Splits
    From each episode's split in the dataset: train -> ``train.split1.bundle``, test ->
    ``test.split1.bundle``, val -> ``val.split1.bundle``. A split with no episode gives an empty file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from generators.export_common import Episode, ExportError, check_out, episode_arrays, open_episodes, write_folder

__all__ = ["BACKGROUND", "FEATURES", "class_names", "export_mstcn", "grid_colour_features", "read_mstcn"]

#: Class of unlabelled frames (state -1); the last id of mapping.txt.
BACKGROUND = "background"
#: Feature kinds of :func:`export_mstcn`.
FEATURES = ("kinematics", "visual")
_SPLITS = ("train", "test", "val")


def class_names(state_names: list[str]) -> list[str]:
    """MS-TCN class names: the states as ``<code>_<name words>``, then :data:`BACKGROUND`.

    Examples
    --------
    >>> class_names(["S1 reaching for the needle", "S11 adjusting endoscope"])
    ['S1_reaching_for_the_needle', 'S11_adjusting_endoscope', 'background']
    """
    return ["_".join(name.split()) for name in state_names] + [BACKGROUND]


def grid_colour_features(rgb: np.ndarray, grid: int = 8) -> np.ndarray:
    """Mean colour of every cell of a `grid` x `grid` raster, per frame, in [0, 1].

    Parameters
    ----------
    rgb : ndarray of uint8, shape (T, H, W, 3)
    grid : int
        Cells per side; H and W must be at least `grid`. Cell edges are ``floor(i H / grid)``.

    Returns
    -------
    ndarray of float32, shape (3 grid^2, T)
    """
    rgb = np.asarray(rgb)
    t, h, w = rgb.shape[:3]
    if h < grid or w < grid:
        raise ExportError(f"images of {w}x{h} pixels are smaller than the {grid}x{grid} feature grid")
    rows = (np.arange(grid + 1) * h) // grid
    cols = (np.arange(grid + 1) * w) // grid
    cells = np.empty((t, grid, grid, 3), np.float64)
    for i in range(grid):
        for j in range(grid):
            block = rgb[:, rows[i]:rows[i + 1], cols[j]:cols[j + 1]].astype(np.float64)
            cells[:, i, j] = block.mean(axis=(1, 2))
    return (cells.reshape(t, -1) / 255.0).T.astype(np.float32)


def _features(ep: Episode, features: str, grid: int, n_cols: int) -> tuple[np.ndarray, np.ndarray]:
    """(features (D, T) float32, states (T,) int64) of one episode."""
    g, keys = episode_arrays(ep, ("kinematics", "state", "rgb") if features == "visual" else ("kinematics", "state"))
    state = np.asarray(g["state"][:], np.int64)
    if features == "kinematics":
        kin = np.asarray(g["kinematics"][:], np.float32)
        if kin.ndim != 2 or kin.shape[1] != n_cols or len(kin) != len(state):
            raise ExportError(f"episode {ep.id}: kinematics {kin.shape} / state {state.shape} do not match "
                              f"the dataset's {n_cols} columns; regenerate it")
        return np.ascontiguousarray(kin.T), state
    feats = grid_colour_features(g["rgb"][:], grid)
    if feats.shape[1] != len(state):
        raise ExportError(f"episode {ep.id}: {feats.shape[1]} images but {len(state)} states; regenerate it")
    return feats, state


def export_mstcn(data: str | Path, out: str | Path, *, features: str = "kinematics", grid: int = 8,
                 progress: bool = False) -> Path:
    """Write dataset `data` in the MS-TCN / ASFormer layout into `out` (see the module notes).

    Parameters
    ----------
    data : str or Path
        A dataset folder of ours (format version 1).
    out : str or Path
        Output folder; must not exist or be empty.
    features : {"kinematics", "visual"}
        What ``features/<trial>.npy`` holds.
    grid : int
        Cells per side of the ``visual`` descriptor (:func:`grid_colour_features`).
    progress : bool
        Show a progress bar over episodes.

    Returns
    -------
    Path
        `out`.

    Raises
    ------
    ExportError
        Missing or unfinished dataset, unknown `features`, no RGB for ``visual``, ``out`` not new
        or empty. Nothing is written then.
    """
    data, out = Path(data), Path(out)
    if features not in FEATURES:
        raise ExportError(f"--features must be one of {', '.join(FEATURES)}, got {features!r}")
    if not isinstance(grid, int) or grid < 1:
        raise ExportError(f"the feature grid must be a positive integer, got {grid!r}")
    header, episodes = open_episodes(data, required=("split",))
    if features == "visual" and "rgb" not in header["image"]["modalities"]:
        raise ExportError("the dataset has no rgb images for --features visual; use --features kinematics")
    check_out(out)
    bad = [ep for ep in episodes if ep.meta["split"] not in _SPLITS]
    if bad:
        raise ExportError(f"episode {bad[0].id} has split {bad[0].meta['split']!r}, not one of {', '.join(_SPLITS)}; "
                          f"regenerate it")
    bundles = {s: [f"{ep.id}.txt" for ep in episodes if ep.meta["split"] == s] for s in _SPLITS}
    names = class_names(header["state_names"])
    n_cols = len(header["kinematics_columns"])
    dim = n_cols if features == "kinematics" else 3 * grid * grid
    from tqdm import tqdm

    def write(tmp: Path) -> None:
        for sub in ("features", "groundTruth", "splits"):
            (tmp / sub).mkdir()
        for ep in tqdm(episodes, desc="export mstcn", unit="ep", disable=not progress):
            feats, state = _features(ep, features, grid, n_cols)
            np.save(tmp / "features" / f"{ep.id}.npy", feats)
            labels = np.where(state >= 0, state, len(names) - 1)
            (tmp / "groundTruth" / f"{ep.id}.txt").write_text("".join(names[k] + "\n" for k in labels))
        (tmp / "mapping.txt").write_text("".join(f"{i} {n}\n" for i, n in enumerate(names)))
        for split, files in bundles.items():
            (tmp / "splits" / f"{split}.split1.bundle").write_text("".join(f + "\n" for f in files))
        summary = {"data": str(data.resolve()), "features": features, "features_dim": dim,
                   "grid": grid if features == "visual" else None, "classes": names, "background": BACKGROUND,
                   "splits": {s: [f.removesuffix(".txt") for f in v] for s, v in bundles.items()},
                   "kinematics_columns": header["kinematics_columns"] if features == "kinematics" else None}
        (tmp / "export.json").write_text(json.dumps(summary, indent=1))

    write_folder(out, write)
    return out


def read_mstcn(root: str | Path, split: str = "train") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Read an export back as MS-TCN's ``batch_gen.py`` does: trial -> (features (D, T), class ids (T,)).

    The trials are those of ``splits/<split>.split1.bundle``; class ids come from ``mapping.txt``.
    """
    root = Path(root)
    mapping = {}
    for line in (root / "mapping.txt").read_text().split("\n")[:-1]:
        mapping[line.split()[1]] = int(line.split()[0])
    out = {}
    for vid in (root / "splits" / f"{split}.split1.bundle").read_text().split("\n")[:-1]:
        feats = np.load(root / "features" / (vid.split(".")[0] + ".npy"))
        content = (root / "groundTruth" / vid).read_text().split("\n")[:-1]
        out[vid.split(".")[0]] = (feats, np.array([mapping[c] for c in content], np.int64))
    return out
