"""The same evaluation over several seeds: means with intervals, and paired differences.

One training run's held-out score is a draw: on this test bed a model's held-out-technique
accuracy moves by 10 to 20 points from one seed to the next (experiments/results/seeds.md), so a
table of one seed, or of the mean of three, can put any model first. :func:`evaluate_seeds` runs
:func:`eval.evaluate.evaluate` once per seed (the seed sets every run's initialisation, data order
and validation draw; the splits stay those given) and summarises, per table (setting):

- per model, the mean ± std over seeds of each seed's split-mean score, and the half-width of the
  95 % confidence interval of that mean (Student's t, n - 1 degrees of freedom; :func:`mean_ci`);
- per model against the ``reference`` model, the **paired** difference of accuracy (the same seed:
  the same data order and splits), its mean ± std, 95 % interval and how many seeds it is
  positive on (:func:`paired_difference`). An interval that contains 0 means the seeds cannot tell
  the two models apart.

Output folder::

    OUT/
      seed-<s>/            one evaluate() folder per seed (results.json, results.md, runs/...), resumable
      results.json         {"seeds", "reference", "protocol", "splits", "models", "max_steps", "budget_unit",
                            "averaging", "tables": [TABLE, ...]}
      results.md           the same in Markdown

``TABLE = {"setting", "title", "rows": [ROW, ...], "paired": [PAIR, ...]}``, with
``ROW = {"model", "<metric>", "<metric>_std", "<metric>_ci" for every metric of eval.metrics.METRICS,
"per_seed": [accuracy of each seed]}`` (``<metric>_ci``: the interval's half-width; null for one seed) and
``PAIR = {"model", "reference", "difference", "difference_std", "ci_low", "ci_high", "positive", "n"}``
(accuracy points). The per-seed folders keep every run, so a study can be widened by rerunning with
more seeds: the finished ones are read back.

Examples
--------
>>> mean_ci([60.0, 62.0, 64.0])
[62.0, 1.63, 4.97]
>>> paired_difference([66.0, 70.0, 61.0], [65.0, 66.0, 63.0])["positive"]
2
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy import stats

from eval.metrics import METRICS
from eval.shift import default_reference
from generators.fileio import atomic_write_text

__all__ = ["SEED_AVERAGING", "evaluate_seeds", "machine", "mean_ci", "paired_difference", "summarise_seeds", "to_markdown"]

SEED_AVERAGING = ("per seed: per test trial, then mean over trials, then mean over splits; then mean ± std over "
                  "seeds, and the 95 % confidence interval of that mean (Student's t)")


def machine() -> str:
    """What ran an experiment, for its results: cores, CPU model, torch's CPU kernels and OMP_NUM_THREADS.

    The same seed gives the same arrays on one machine, not across machines: torch's float kernels
    differ with the CPU (AVX2 against AVX-512 code), and training amplifies the last bits, so runs
    are paired by seed only within one results file, or between files made on the same machine.

    Examples
    --------
    >>> machine().split(" ")[1:3]
    ['CPU', 'cores']
    """
    import os
    import platform

    import torch

    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        names = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                 if line.startswith("model name")]
        model = names[0] if names else model
    return (f"{os.cpu_count()} CPU cores ({model}, torch {torch.__version__} "
            f"{torch.backends.cpu.get_cpu_capability()} kernels), OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")


def mean_ci(values: Sequence[float]) -> list[float]:
    """``[mean, std, half-width of the 95 % confidence interval of the mean]``, rounded to 2 decimals.

    The std is the population std (as the evaluation tables give over splits); the interval uses
    the sample std and Student's t with n - 1 degrees of freedom, None for a single value.
    """
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        raise ValueError("mean_ci of no values")
    half = round(float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size)), 2) if v.size > 1 else None
    return [round(float(v.mean()), 2), round(float(v.std()), 2), half]


def paired_difference(a: Sequence[float], b: Sequence[float]) -> dict:
    """``a - b`` seed by seed: ``{"difference", "difference_std", "ci_low", "ci_high", "positive", "n"}``.

    Raises ``ValueError`` when the two do not have one value per seed each.
    """
    if len(a) != len(b) or not len(a):
        raise ValueError(f"paired difference of {len(a)} and {len(b)} values: give one per seed on both sides")
    d = np.subtract(a, b, dtype=float)
    mean, std, half = mean_ci(d)
    low, high = (None, None) if half is None else (round(mean - half, 2), round(mean + half, 2))
    return {"difference": mean, "difference_std": std, "ci_low": low, "ci_high": high,
            "positive": int((d > 0).sum()), "n": int(d.size)}


def summarise_seeds(per_seed: Sequence[dict], seeds: Sequence[int], reference: str | None = None) -> dict:
    """The seed tables (module notes) from one :func:`eval.evaluate.evaluate` result per seed.

    Parameters
    ----------
    per_seed : sequence of dict
        What ``evaluate`` returned (its results.json) for each seed, in the order of ``seeds``.
    seeds : sequence of int
    reference : str, optional
        The model every other one is paired against; default ``"na"`` where it is a row, else the
        first NA row (``"na:kin"`` ...), else the first row of each table
        (:func:`eval.shift.default_reference`).
    """
    if len(per_seed) != len(seeds) or not seeds:
        raise ValueError(f"{len(per_seed)} results for {len(seeds)} seeds: give one evaluation per seed")
    first = per_seed[0]
    tables = []
    for table in first["tables"]:
        setting = table["setting"]
        by_seed = [{r["model"]: r for r in next(t for t in res["tables"] if t["setting"] == setting)["rows"]}
                   for res in per_seed]
        models = [r["model"] for r in table["rows"]]
        rows = []
        for model in models:
            row: dict = {"model": model}
            for m in METRICS:
                row[m], row[f"{m}_std"], row[f"{m}_ci"] = mean_ci([s[model][m] for s in by_seed])
            row["per_seed"] = [round(s[model]["accuracy"], 2) for s in by_seed]
            rows.append(row)
        ref = reference if reference is not None else default_reference(models)
        paired = []
        if ref in models:
            paired = [{"model": f"{m} − {ref}", "reference": ref,
                       **paired_difference([s[m]["accuracy"] for s in by_seed], [s[ref]["accuracy"] for s in by_seed])}
                      for m in models if m != ref]
        tables.append({"setting": setting, "title": f"{setting}, over {len(seeds)} seeds", "rows": rows,
                       "paired": paired})
    keep = ("protocol", "split_source", "splits", "models", "max_steps", "budget_unit", "val_fraction")
    names = [r["model"] for r in first["tables"][0]["rows"]] if first["tables"] else []
    used = reference if reference is not None else (default_reference(names) if names else None)
    return {"seeds": list(seeds), "reference": used, **{k: first[k] for k in keep if k in first},
            "averaging": SEED_AVERAGING, "tables": tables}


def evaluate_seeds(trials, splits, base_config, out: str | Path, seeds: Sequence[int], *,
                   reference: str | None = None, progress: bool = True, **kwargs) -> dict:
    """:func:`eval.evaluate.evaluate` once per seed into ``OUT/seed-<s>``, then the seed tables; resumable.

    Parameters
    ----------
    trials, splits, base_config
        As for :func:`eval.evaluate.evaluate`; each seed's runs use ``base_config`` with its ``seed``
        replaced (and so draw their own validation trials where ``val_fraction`` > 0).
    out : str or Path
    seeds : sequence of int
        Distinct seeds, at least one.
    reference : str, optional
        See :func:`summarise_seeds`; must be one of the models evaluated.
    progress : bool
    **kwargs
        Passed to ``evaluate`` (models, settings, max_steps, budget_unit, val_fraction, predictors ...).

    Returns
    -------
    dict
        What OUT/results.json holds (module notes).
    """
    from eval.evaluate import MODELS, evaluate

    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {seeds}: give distinct seeds, at least one")
    names = list(kwargs.get("models", MODELS)) + list(kwargs.get("predictors") or {})
    if reference is not None and reference not in names:
        raise ValueError(f"reference model {reference!r} is not evaluated; use one of {', '.join(names)}")
    out = Path(out)
    per_seed = []
    for seed in seeds:
        if progress:
            print(f"seed {seed} ({len(per_seed) + 1} of {len(seeds)}) -> {out / f'seed-{seed}'}", flush=True)
        per_seed.append(evaluate(trials, splits, replace(base_config, seed=seed), out / f"seed-{seed}",
                                 progress=progress, **kwargs))
    result = summarise_seeds(per_seed, seeds, reference)
    if "cotrain" in per_seed[0]:  # the same data and share for every seed; each seed's validation draw moves the mix
        reached = [r["cotrain"]["reached"] for r in per_seed]
        result["cotrain"] = {**per_seed[0]["cotrain"],
                             "reached": [min(r[0] for r in reached), max(r[1] for r in reached)]}
    atomic_write_text(out / "results.json", json.dumps(result, indent=1))
    atomic_write_text(out / "results.md", to_markdown(result))
    return result


def to_markdown(result: dict) -> str:
    """Per setting: the models' mean ± std over seeds with the 95 % interval, then the paired differences."""
    seeds = result["seeds"]
    lines = [f"# Evaluation over {len(seeds)} seeds: {result.get('protocol', '')} "
             f"({len(result.get('splits', []))} splits, {result.get('max_steps')} "
             f"{'P1 updates' if result.get('budget_unit') == 'p1' else 'updates'} per run)", "",
             f"Seeds: {', '.join(map(str, seeds))}. Averaging: {result['averaging']}. Each seed's own tables: "
             "seed-<s>/results.md.", ""]
    if result.get("cotrain"):
        from eval.evaluate import cotraining_line

        lines += [cotraining_line(result["cotrain"]), ""]
    for table in result["tables"]:
        lines += [f"## {table['title']}", "",
                  "| model | " + " | ".join(METRICS) + " | accuracy 95 % CI | accuracy per seed |",
                  "|---|" + "---|" * (len(METRICS) + 2)]
        for row in table["rows"]:
            acc, half = row["accuracy"], row["accuracy_ci"]
            ci = "—" if half is None else f"{acc - half:.1f} – {acc + half:.1f}"
            lines.append(f"| {row['model']} | " + " | ".join(f"{row[m]:.1f} ± {row[m + '_std']:.1f}" for m in METRICS)
                         + f" | {ci} | " + ", ".join(f"{a:.1f}" for a in row["per_seed"]) + " |")
        if table["paired"]:
            lines += ["", "| paired accuracy difference (same seed) | mean ± std | 95 % CI | seeds positive |",
                      "|---|---|---|---|"]
            for p in table["paired"]:
                ci = "—" if p["ci_low"] is None else f"{p['ci_low']:+.1f} – {p['ci_high']:+.1f}"
                lines.append(f"| {p['model']} | {p['difference']:+.1f} ± {p['difference_std']:.1f} | {ci} | "
                             f"{p['positive']} / {p['n']} |")
        lines.append("")
    return "\n".join(lines)
