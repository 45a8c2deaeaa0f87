"""Opening data sources as sequences of :class:`~stisenet.trial.Trial`.

``open_dataset(uri)`` accepts

- a StiseBench dataset folder (format version 1, written by ``stise generate``),
- ``jigsaws:PATH``, a JIGSAWS task folder such as ``.../Suturing``, and
- ``generic:PATH``, a private dataset in the plain CSV layout of :mod:`stisenet.generic`.

Per-frame arrays (kinematics, states, events) are read when the trial is opened; images
(``rgb``, ``mask``) and the other zarr arrays are read lazily, on access.

Examples
--------
>>> ds = open_dataset("runs/data/tiny")                        # doctest: +SKIP
>>> train = open_dataset("runs/data/tiny", split="train",
...                      where={"technique": "left_to_right"})  # doctest: +SKIP
>>> trial = train[0]; trial.kinematics.shape, trial.rgb.shape    # doctest: +SKIP
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from generators.format import read_header  # the dataset format's owner checks its header
from stisenet.trial import Trial


class DatasetError(ValueError):
    """A dataset is missing, corrupt or of another format version; the message names the fix."""


class Dataset(Sequence):
    """The episodes of one dataset folder, as Trials (lazy images), after filtering.

    Attributes
    ----------
    root : Path
    header : dict
        ``dataset.json``.
    index : list of dict
        The ``index.jsonl`` records of the selected episodes.
    """

    def __init__(self, root: Path, header: dict, index: list[dict]):
        self.root, self.header, self.index = root, header, index

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        return self._trial(self.index[i])

    @property
    def ids(self) -> list[str]:
        return [r["id"] for r in self.index]

    def episode_dir(self, episode_id: str) -> Path:
        return self.root / "episodes" / episode_id

    def arrays(self, episode_id: str):
        """The episode's zarr group (every array of the schema, read lazily)."""
        import zarr

        path = self.episode_dir(episode_id) / "data.zarr"
        try:
            return zarr.open_group(str(path), mode="r")
        except Exception as e:  # zarr raises several types for a broken store
            raise DatasetError(f"episode {episode_id}: cannot open {path} ({e}); regenerate it "
                               f"(delete the episode folder and rerun stise generate)") from None

    def _trial(self, rec: dict) -> Trial:
        eid = rec["id"]
        meta_path = self.episode_dir(eid) / "meta.json"
        if not meta_path.exists():
            raise DatasetError(f"episode {eid} is listed in index.jsonl but {meta_path} is missing; "
                               f"rerun stise generate on the same spec to repair the dataset")
        meta = json.loads(meta_path.read_text())
        g = self.arrays(eid)
        try:
            kin = np.asarray(g["kinematics"][:], np.float32)
            state = np.asarray(g["state"][:], np.int64)
            events = np.asarray(g["events"][:], np.uint8)
        except KeyError as e:
            raise DatasetError(f"episode {eid}: array {e} missing from data.zarr; regenerate the episode") from None
        keys = set(g.array_keys())
        trial_meta = dict(meta, fps=float(meta["fps"]))
        return Trial(
            id=eid, kinematics=kin, state=state, events=events, meta=trial_meta,
            kinematics_columns=list(self.header["kinematics_columns"]),
            state_names=list(self.header["state_names"]),
            event_names=list(self.header["event_names"]),
            rgb_loader=(lambda: np.asarray(self.arrays(eid)["rgb"][:])) if "rgb" in keys else None,
            mask_loader=(lambda: np.asarray(self.arrays(eid)["mask"][:])) if "mask" in keys else None,
        )


def _read_index(path: Path) -> list[dict]:
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            raise DatasetError(f"{path}, line {n}: not valid JSON; rerun stise generate to rebuild the index") from None
    return out


def open_dataset(uri: str | Path, *, split: str | Sequence[str] | None = None,
                 where: dict | None = None) -> Sequence[Trial]:
    """Open a data source as a sequence of Trials.

    Parameters
    ----------
    uri : str or Path
        A dataset folder of ours, ``jigsaws:PATH`` or ``generic:PATH``.
    split : str or list of str, optional
        Keep only episodes of these splits (``train``, ``val``, ``test``).
    where : dict, optional
        Keep only episodes whose index fields equal the given values (a list means any of them),
        e.g. ``{"technique": "left_to_right", "surgeon": ["surgeon_a", "surgeon_b"]}``.

    Raises
    ------
    DatasetError
        Missing folder, missing or unreadable ``dataset.json``, another format version, an index
        line whose episode is missing, or an unknown filter field.
    """
    uri = str(uri)
    if uri.startswith("jigsaws:"):
        from stisenet.jigsaws import read_jigsaws

        trials = read_jigsaws(uri[len("jigsaws:"):])
        if split is not None:
            raise DatasetError("JIGSAWS has no stored splits; use eval.protocols (e.g. leave_one_surgeon_out)")
        return _filter_trials(trials, None, where)
    if uri.startswith("generic:"):
        from stisenet.generic import read_generic

        return _filter_trials(read_generic(uri[len("generic:"):]), split, where)
    root = Path(uri)
    header = read_header(root, DatasetError)
    index_path = root / "index.jsonl"
    index = _read_index(index_path) if index_path.exists() else []
    for rec in index:
        if not (root / "episodes" / rec["id"]).is_dir():
            raise DatasetError(f"index.jsonl lists episode {rec['id']} but episodes/{rec['id']} is missing; "
                               f"rerun stise generate on the same spec to repair the dataset")
    index = _select(index, split, where)
    return Dataset(root, header, index)


def _matches(value, wanted) -> bool:
    return value in wanted if isinstance(wanted, (list, tuple, set)) else value == wanted


def _select(index: list[dict], split, where) -> list[dict]:
    if split is not None:
        splits = [split] if isinstance(split, str) else list(split)
        index = [r for r in index if r.get("split") in splits]
    for key, wanted in (where or {}).items():
        if index and key not in index[0]:
            raise DatasetError(f"unknown index field {key!r}; fields: {sorted(index[0])}")
        index = [r for r in index if _matches(r.get(key), wanted)]
    return index


def _filter_trials(trials: list[Trial], split, where) -> list[Trial]:
    if split is not None:
        splits = [split] if isinstance(split, str) else list(split)
        trials = [t for t in trials if t.meta.get("split") in splits]
    for key, wanted in (where or {}).items():
        trials = [t for t in trials if _matches(t.meta.get(key), wanted)]
    return trials
