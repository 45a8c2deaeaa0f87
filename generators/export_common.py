"""What every exporter of a generated dataset shares: reading its episodes, checking the output
folder, and writing the export atomically.

The exporters (:mod:`generators.jigsaws_export`, :mod:`generators.export_lerobot`,
:mod:`generators.export_mstcn`) all

1. open the dataset with :func:`open_episodes` (a one-line :class:`ExportError` for a missing,
   foreign or unfinished dataset),
2. check ``out`` with :func:`check_out` (new or empty, and creatable), before any work, and
3. write everything into a temporary sibling folder that :func:`write_folder` renames into place,
   so that a failed export leaves nothing behind.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from generators.fileio import atomic_write

__all__ = ["Episode", "ExportError", "check_out", "episode_arrays", "open_episodes", "write_folder"]


class ExportError(ValueError):
    """The dataset or the output folder cannot be used; the one-line message says how to fix it."""


@dataclass
class Episode:
    """One finished episode of a dataset: its id, ``meta.json`` and folder."""

    id: str
    meta: dict
    path: Path


def _index_ids(data: Path) -> list[str]:
    index_path = data / "index.jsonl"
    ids = []
    if index_path.is_file():
        for n, line in enumerate(index_path.read_text().splitlines(), 1):
            if line.strip():
                try:
                    ids.append(json.loads(line)["id"])
                except (json.JSONDecodeError, KeyError, TypeError):
                    raise ExportError(f"{index_path}, line {n}: not an index record; "
                                      f"rerun stise generate to rebuild it") from None
    if not ids:
        raise ExportError(f"{data} holds no finished episodes; run stise generate on it first")
    return sorted(ids)


def open_episodes(data: str | Path, required: Iterable[str] = ("surgeon", "fps")) -> tuple[dict, list[Episode]]:
    """The header (``dataset.json``) and the finished episodes of dataset `data`, in id order.

    Parameters
    ----------
    data : str or Path
        A dataset folder (format version 1).
    required : iterable of str
        Keys every episode's ``meta.json`` must have.

    Raises
    ------
    ExportError
        The folder is missing or not a dataset of this format version, it holds no finished
        episode, or an episode listed in ``index.jsonl`` is incomplete or corrupt.
    """
    from generators.format import read_header

    data = Path(data)
    header = read_header(data, ExportError)
    episodes = []
    for eid in _index_ids(data):
        path = data / "episodes" / eid
        meta_path = path / "meta.json"
        if not meta_path.is_file() or not (path / "data.zarr").exists():
            raise ExportError(f"episode {eid} is listed in index.jsonl but incomplete on disk; "
                              f"rerun stise generate on the same spec to repair the dataset")
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError:
            raise ExportError(f"{meta_path} is corrupt; regenerate episode {eid}") from None
        for key in required:
            if key not in meta:
                raise ExportError(f"{meta_path} lacks {key!r}; regenerate episode {eid}")
        episodes.append(Episode(eid, meta, path))
    return header, episodes


def episode_arrays(ep: Episode, required: Iterable[str] = ("kinematics", "state")):
    """The episode's zarr group (read lazily) and the names of its arrays.

    Raises
    ------
    ExportError
        The store cannot be opened or lacks one of the `required` arrays.
    """
    import zarr

    try:
        g = zarr.open_group(str(ep.path / "data.zarr"), mode="r")
        keys = set(g.array_keys())
    except Exception as e:  # zarr raises several types for a broken store
        raise ExportError(f"episode {ep.id}: cannot open its data.zarr ({e}); regenerate it") from None
    for key in required:
        if key not in keys:
            raise ExportError(f"episode {ep.id}: array {key!r} missing from data.zarr; regenerate it")
    return g, keys


def check_out(out: str | Path) -> None:
    """Refuse an output folder that exists and is not empty, is a file, or cannot be created."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise ExportError(f"output {out} exists and is not a folder; choose another --out")
        if any(out.iterdir()):
            raise ExportError(f"output {out} exists and is not empty; choose a new or empty --out")
    parent = out.resolve().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise ExportError(f"cannot create {out}: {parent} is not writable; choose another --out")


def write_folder(out: str | Path, write: Callable[[Path], object]) -> None:
    """Create folder `out` atomically: ``write(tmp)`` fills a fresh temporary sibling folder,
    which then replaces the absent or empty `out`; on any failure nothing is left behind.

    Call :func:`check_out` first, so that bad input fails before any work is done.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def fill(tmp: Path) -> None:
        tmp.mkdir()
        write(tmp)

    atomic_write(out, fill)
