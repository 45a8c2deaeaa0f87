"""Writing a dataset (format version 1, :mod:`generators.format`): :func:`write_dataset`.

An episode becomes visible only when complete (:mod:`generators.episode`). ``index.jsonl`` is
rebuilt from the finished episodes' ``meta.json`` at every start, so a run killed at any point
resumes by rerunning the same command, and the result equals an uninterrupted run (same spec +
seed -> identical arrays).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path

from generators.episode import EpisodeJob
from generators.executors import run_local, run_ray
from generators.extras import require
from generators.fileio import atomic_write_text
from generators.format import dataset_header, index_line
from generators.spec import DatasetSpec, EpisodePlan, SpecError, plan_episodes

def check_executor(workers: int, executor: str) -> None:
    """Refuse a bad ``--workers`` / ``--executor`` (or Ray not installed) before anything is written."""
    if workers < 1:
        raise SpecError(f"--workers must be >= 1, got {workers}")
    if executor not in ("local", "ray"):
        raise SpecError(f"--executor must be local or ray, got {executor!r}")
    if executor == "ray":
        require("ray", "ray", "for --executor ray")


def write_dataset(spec: DatasetSpec, out: str | Path, *, workers: int = 1, executor: str = "local",
                  ray_address: str | None = None, progress: bool = True,
                  plans: list[EpisodePlan] | None = None) -> Path:
    """Generate (or finish) the dataset of `spec` in `out`; returns `out`.

    Parameters
    ----------
    workers : int
        Worker processes (local) or CPUs asked of Ray.
    executor : {"local", "ray"}
        ``local``: this process for one worker, else a process pool on this machine
        (:func:`~generators.executors.run_local`); ``ray``: Ray tasks (a local Ray started here,
        or the cluster at `ray_address`), for generation that outgrows one machine.
    plans : list of EpisodePlan, optional
        Episodes to generate instead of ``plan_episodes(spec)`` (sweeps pass theirs).
    """
    check_executor(workers, executor)
    plans = plan_episodes(spec) if plans is None else plans
    out = Path(out)
    prepare_output(out, dataset_header(spec))
    done = finished_index(out)
    write_index(out, done.values())
    todo = [p for p in plans if p.id not in done]
    spec_d = spec.to_dict()
    jobs = [EpisodeJob(spec_d, dataclasses.asdict(p), str(out)) for p in todo]
    from tqdm import tqdm

    bar = tqdm(total=len(plans), initial=len(plans) - len(todo), desc=f"generate {out.name}", unit="ep",
               disable=not progress)
    lines = run_ray(jobs, workers, ray_address) if executor == "ray" else run_local(jobs, workers)
    try:
        for line in lines:
            done[line["id"]] = line
            with open(out / "index.jsonl", "a") as f:
                f.write(json.dumps(line) + "\n")
            bar.update(1)
    finally:
        bar.close()
    write_index(out, done.values())
    return out


def prepare_output(out: Path, header: dict) -> None:
    """Create or check the output folder (and write its ``dataset.json``); writes nothing on the
    failure paths, which raise :class:`~generators.spec.SpecError`."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise SpecError(f"output {out} exists and is not a folder; choose another --out")
        existing = out / "dataset.json"
        if existing.exists():
            old = json.loads(existing.read_text())
            if old.get("spec") != header["spec"] or old.get("format_version") != header["format_version"]:
                raise SpecError(f"{out} holds a dataset with a different spec; choose another --out or delete it")
            if old.get("generator_version") != header["generator_version"]:
                raise SpecError(f"{out} was written by generator {old.get('generator_version')}, this is "
                                f"{header['generator_version']}: resuming would mix the two; choose another --out "
                                f"or delete it")
        elif any(not p.name.startswith(".dataset.json.tmp") and not (p.name == "episodes" and not any(p.iterdir()))
                 for p in out.iterdir()):  # what a kill inside this function leaves is resumed
            raise SpecError(f"{out} is not empty and holds no dataset; choose an empty or new --out")
    else:
        parent = out.resolve().parent
        while not parent.exists():
            parent = parent.parent
        if not os.access(parent, os.W_OK) or not parent.is_dir():
            raise SpecError(f"cannot create {out}: {parent} is not writable; choose another --out")
    try:
        (out / "episodes").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SpecError(f"cannot create {out}: {e.strerror}; choose another --out") from None
    atomic_write_text(out / "dataset.json", json.dumps(header, indent=1))


def finished_index(out: Path) -> dict[str, dict]:
    """Index lines of the finished episodes on disk, by id; removes stale temporary folders."""
    eps = Path(out) / "episodes"
    lines = {}
    for d in sorted(eps.iterdir()) if eps.exists() else []:
        if d.name.startswith(".tmp-"):
            shutil.rmtree(d, ignore_errors=True)
        elif (d / "meta.json").exists():
            lines[d.name] = index_line(json.loads((d / "meta.json").read_text()))
    return lines


def write_index(out: Path, lines: Iterable[dict]) -> None:
    """``index.jsonl`` of `lines`, sorted by id, written atomically."""
    atomic_write_text(Path(out) / "index.jsonl",
                      "".join(json.dumps(line) + "\n" for line in sorted(lines, key=lambda l: l["id"])))
