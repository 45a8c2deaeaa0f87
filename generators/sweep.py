"""One-factor sweeps: the same trials rendered at every level of one nuisance factor.

Every level's dataset has the same episodes (ids, task seeds, so the same trajectories and
labels); only the swept factor's value differs. Each factor draws from its own random stream,
so every other nuisance value is bit-identical across levels.

Output::

    OUT/
      sweep.json          factor(s), levels, and each level's dataset folder (relative)
      nominal/            the dataset with the factor at its nominal value (unless --no-nominal)
      <factor>=<level>/   one dataset per level
"""

from __future__ import annotations

import json
from pathlib import Path

from generators.dataset import check_executor, write_dataset
from generators.fileio import DataError, atomic_write_text
from generators.spec import DatasetSpec, SpecError


def _label(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "_".join(_label(v) for v in value)
    return str(value)


def _level_spec(spec: DatasetSpec, factor: str | None, value) -> DatasetSpec:
    d = spec.to_dict()
    nuis = dict(d.get("nuisance", {}))
    if factor is not None:
        nuis[factor] = value
    d["nuisance"] = nuis
    return DatasetSpec.from_dict(d)


def run_sweep(spec: DatasetSpec, out: str | Path, *, factor: str | None = None, levels: list | None = None,
              severities: list[int] | None = None, all_factors: bool = False, severity: int | None = None,
              factors: list[str] | None = None, nominal: bool = True, workers: int = 1, executor: str = "local",
              progress: bool = True) -> Path:
    """Generate a sweep; see the module docstring. Every level is validated before anything is written.

    Parameters
    ----------
    factor : str
        The factor to sweep (e.g. ``"light.intensity"``), with `levels` (values) or `severities` (1..5).
    all_factors : bool
        Sweep every factor instead, at one `severity` or at each of `severities` (one dataset per
        factor and severity, folder ``<factor>=s<severity>``).
    factors : list of str, optional
        Like `all_factors`, for these factors only.
    nominal : bool
        Also generate the clean baseline (every swept factor at its nominal value).
    """
    from generators import nuisance as nz

    out = Path(out)
    entries: list[tuple[str, str | None, object]] = []  # (folder, factor, value)
    if all_factors or factors is not None:
        if factor is not None or levels:
            raise SpecError("--all-factors takes --severity or --severities, not --factor/--levels")
        names = list(nz.FACTORS) if all_factors else list(factors)
        unknown = [n for n in names if n not in nz.FACTORS]
        if unknown or not names:
            raise SpecError(f"unknown factor(s) {unknown}; factors: {', '.join(nz.FACTORS)}" if unknown
                            else "no factor to sweep; name at least one")
        if severity is not None and severities:
            raise SpecError("give --severity S or --severities 1,3,5, not both")
        chosen = list(severities) if severities else [severity] if severity is not None else []
        if not chosen:
            raise SpecError("--all-factors needs --severity S or --severities 1,3,5 (1..5)")
        bad = [s for s in chosen if not (isinstance(s, int) and 1 <= s <= 5)]
        if bad:
            raise SpecError(f"severity {bad[0]} out of range: severities are 1..5")
        entries += [(f"{name}=s{s}", name, {"severity": s}) for name in names for s in chosen]
    else:
        if factor is None:
            raise SpecError("give --factor NAME with --levels or --severities, or --all-factors --severity S")
        if factor not in nz.FACTORS:
            raise SpecError(f"unknown factor {factor!r}; factors: {', '.join(nz.FACTORS)}")
        if bool(levels) == bool(severities):
            raise SpecError("give exactly one of --levels (values) or --severities (1..5)")
        if levels:
            nz.validate_levels(factor, levels)
            entries += [(f"{factor}={_label(v)}", factor, v) for v in levels]
        else:
            for s in severities:
                if not 1 <= int(s) <= 5:
                    raise SpecError(f"severity {s} out of range: severities are 1..5")
            entries += [(f"{factor}=s{int(s)}", factor, {"severity": int(s)}) for s in severities]
    specs = [(folder, name, value, _level_spec(spec, name, value)) for folder, name, value in entries]
    if nominal:
        swept = {name for _, name, _ in entries}
        base = spec.to_dict()
        base["nuisance"] = {k: v for k, v in base.get("nuisance", {}).items() if k not in swept}
        specs.insert(0, ("nominal", None, "nominal", DatasetSpec.from_dict(base)))

    check_executor(workers, executor)
    out.mkdir(parents=True, exist_ok=True)
    manifest = {
        "factor": "*" if all_factors else list(factors) if factors is not None else factor,
        "levels": [{"name": name, "value": value, "dataset": folder} for folder, name, value, _ in specs],
        "base_spec": spec.to_dict(),
    }
    atomic_write_text(out / "sweep.json", json.dumps(manifest, indent=1))
    for folder, _, _, level_spec in specs:
        write_dataset(level_spec, out / folder, workers=workers, executor=executor, progress=progress)
    return out


def load_sweep(path: str | Path) -> dict:
    """Read ``sweep.json``, checking the sweep is whole; dataset paths are returned absolute.

    Raises
    ------
    DataError
        ``sweep.json`` is unreadable, a level's dataset folder (or its ``dataset.json``) is
        missing, or a level lacks episodes another level has (a sweep interrupted before that
        level was finished): the message names the level's folder and says to rerun the sweep.
    """
    from generators.format import read_json

    path = Path(path)
    manifest = read_json(path / "sweep.json", DataError, "sweep manifest")
    levels = manifest.get("levels") if isinstance(manifest, dict) else None
    if not isinstance(levels, list) or not all(isinstance(lv, dict) and "dataset" in lv for lv in levels):
        raise DataError(f"{path / 'sweep.json'} lists no levels (no \"levels\": [{{\"dataset\": ...}}]); "
                        f"rerun `stise sweep --out {path}` to rewrite it")
    first = None
    for level in levels:
        folder = path / level["dataset"]
        if not (folder / "dataset.json").is_file():
            raise DataError(f"{folder}: level {level['dataset']!r} of the sweep {path} is missing; rerun the same "
                            f"`stise sweep` command to finish the sweep")
        ids = _episode_ids(folder)
        if first is None:
            first = (folder, ids)
        elif ids != first[1]:
            lacking, where = (first[1] - ids, folder) if first[1] - ids else (ids - first[1], first[0])
            raise DataError(f"{where}: level of the sweep {path} lacks episode(s) {sorted(lacking)[:3]} that "
                            f"another level has; rerun the same `stise sweep` command to finish the sweep")
        level["dataset"] = str(folder)
    return manifest


def _episode_ids(dataset: Path) -> set[str]:
    """The episode ids of a dataset's index.jsonl (a torn line from a kill is ignored, as the writer does)."""
    index = dataset / "index.jsonl"
    ids = set()
    for line in (index.read_text().splitlines() if index.is_file() else []):
        try:
            ids.add(json.loads(line)["id"])
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
    return ids
