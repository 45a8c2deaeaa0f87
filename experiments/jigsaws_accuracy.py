"""Kinematics-only accuracy on JIGSAWS, one change at a time: which steps lift the causal models.

Every step adds one change to the recipe so far (the STEPS table below) and is
measured with ``stise evaluate --protocol louo`` (leave one user out over the users the folder
holds; on the sample B, C, D) for NA and the LSTM and TCN baselines, causal, with the same budget
(``--max-steps`` predictor updates), for ``--seeds`` (default 0, 1, 2; the committed table has 10). The recipe, every step that raised NA's causal
accuracy, is then scored for StiseNet too (its budget in P1 updates, so 6x the updates of NA
under the 1:5 schedule). Every causal run is read both ways (``stise evaluate``): windowed, the
paper's reading (table ``causal``), and streamed with its state carried over the whole trial
(table ``causal (stream)``). The sample has no
users to spare for validation, so the steps are chosen on the held-out users' scores: the
recipe's numbers are optimistic by that selection, which the per-step tables let a reader judge. Each cell is the mean ± std over seeds of the split-mean (per-trial
averaged) metric; ``pooled`` is the accuracy over the pooled test frames of every split.

    python experiments/jigsaws_accuracy.py --jigsaws /path/to/JIGSAWS/Suturing --out runs/jig-acc

``--jigsaws`` defaults to ``$STISE_JIGSAWS_SAMPLE/Suturing``, else ``data/jigsaws-sample/Suturing``.
Every evaluation resumes when the script is run again; OUT/results.{json,md} are rewritten from the
finished evaluations and copied to experiments/results/jigsaws_accuracy.*.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from eval.seeds import machine, paired_difference

#: The JIGSAWS Suturing folder read when --jigsaws is not given.
DEFAULT_JIGSAWS = Path(os.environ.get("STISE_JIGSAWS_SAMPLE",
                                      Path(__file__).resolve().parents[1] / "data" / "jigsaws-sample"), "Suturing")

#: (name, what changes, TrainConfig fields added to the recipe so far). A step is kept in the recipe
#: when it raises NA's causal accuracy (mean over seeds) above the best step kept so far.
STEPS: list[tuple[str, str, dict]] = [
    ("paper", "the paper's windows: 2 s (t_obs 20) per frame, both PSMs (26 features), dataset z-score", {}),
    ("all-arms", "every manipulator block: MTMs and PSMs (52 features)", {"kin_source": "all"}),
    ("causal-centre", "each feature minus its running mean over the trial so far", {"kin_center": "causal"}),
    ("wide-kin", "NA's kinematic extractor as wide as the baselines (n_kin 40 -> 64 units; the LSTM and TCN have 64)",
     {"model": {"n_kin": 64}}),
    ("augment", "training kinematics perturbed: per-window gain and offset and per-frame noise, each std 0.2 "
     "(z units)", {"kin_noise": 0.2, "kin_scale": 0.2, "kin_offset": 0.2}),
    ("context", "4 s windows (t_obs 40): twice the context per frame, for training and the windowed reading",
     {"model": {"t_obs": 40}}),
    ("balance", "class-balanced state loss: each frame weighted by (N / (C n_c)) ** 0.5 of its gesture's training "
     "frequency", {"class_balance": 0.5}),
    ("lr", "learning rate 3e-3 instead of 1e-3 (the value that lifted every model in the simulated held-out-"
     "technique study, seeds-lr3.md)", {"model": {"lr": 3e-3}}),
    ("all-arms-again", "every manipulator block again, on the recipe so far (the first try came before centring, "
     "the wider extractor and augmentation; the baselines gained 7 to 11 points from it there)", {"kin_source": "all"}),
]
#: Scored at every step / only at the last one.
MODELS = ("na", "lstm", "tcn")
FINAL_MODELS = ("na", "stisenet", "lstm", "tcn")
METRICS = ("accuracy", "accuracy_pooled", "edit", "f1@10", "f1@25", "f1@50")


def _merge(config: dict, delta: dict) -> dict:
    """The recipe so far with a step's fields added (its ``model`` fields merged into the recipe's)."""
    merged = {**config, **delta}
    if "model" in config and "model" in delta:
        merged["model"] = {**config["model"], **delta["model"]}
    return merged


def _evaluate(uri: str, out: Path, config: dict, models, settings, steps: int, seed: int, *,
              protocol: str = "louo", modalities: str | None = None) -> tuple[dict, float]:
    """One ``stise evaluate`` (resumed when done before) and its wall time (s), kept from the call that finished it.

    It runs as its own process (``python -m stisebench.cli``), so that seeds can run side by side.
    ``protocol`` and ``modalities`` (``--modalities``; None: the data's default) go to the command
    line."""
    out.parent.mkdir(parents=True, exist_ok=True)
    timing = out.parent / f"{out.name}.wall.json"
    cfg = out.parent / f"{out.name}.config.json"
    cfg.write_text(json.dumps(config, indent=1))
    cmd = ["evaluate", "--data", uri, "--protocol", protocol, "--models", ",".join(models),
           *(["--modalities", modalities] if modalities else []),
           "--settings", ",".join(settings), "--max-steps", str(steps), "--seed", str(seed),
           "--config", str(cfg), "--out", str(out), "--no-progress"]
    print("$ stise " + " ".join(cmd), flush=True)
    finished_before = (out / "results.json").exists() and timing.exists()
    start = time.perf_counter()
    log = out.parent / f"{out.name}.log"
    with open(log, "a") as f:
        if subprocess.run([sys.executable, "-m", "stisebench.cli", *cmd], stdout=f, stderr=subprocess.STDOUT).returncode:
            raise SystemExit(f"failed: stise {' '.join(cmd)} (log: {log})")
    wall = json.loads(timing.read_text())["wall_s"] if timing.exists() else 0.0
    if not finished_before:  # every call that trained adds its share (a killed call's share is lost)
        wall += time.perf_counter() - start
        timing.write_text(json.dumps({"wall_s": round(wall, 1)}))
    return json.loads((out / "results.json").read_text()), wall


def _evaluate_seeds(uri: str, folder: Path, config: dict, models, steps: int, seeds, workers: int,
                    result: dict) -> list[dict]:
    """:func:`_evaluate` for every seed, ``workers`` at a time; adds their wall times to ``result``."""
    with ThreadPoolExecutor(workers) as pool:
        done = list(pool.map(lambda seed: _evaluate(uri, folder / f"seed-{seed}", config, models, ("causal",),
                                                    steps, seed), seeds))
    result["wall_s"] += sum(wall for _, wall in done)
    return [res for res, _ in done]


def _summary(results: list[dict]) -> dict:
    """setting -> model -> metric -> [mean, std] over seeds (each seed's split mean)."""
    table: dict = {}
    for res in results:
        for t in res["tables"]:
            for row in t["rows"]:
                cell = table.setdefault(t["setting"], {}).setdefault(row["model"], {})
                for m in METRICS:
                    cell.setdefault(m, []).append(row[m])
    return {s: {model: {m: [round(float(np.mean(v)), 2), round(float(np.std(v)), 2)] for m, v in cells.items()}
                for model, cells in by_model.items()} for s, by_model in table.items()}


#: The recipe's paired comparisons (first minus second, seed by seed).
PAIRS = (("na", "tcn"), ("na", "lstm"), ("stisenet", "na"), ("stisenet", "tcn"), ("stisenet", "lstm"))


def _per_seed_accuracy(results: list[dict]) -> dict:
    """setting -> model -> the split-mean accuracy of each seed's evaluation, in seed order."""
    acc: dict = {}
    for res in results:
        for t in res["tables"]:
            for row in t["rows"]:
                acc.setdefault(t["setting"], {}).setdefault(row["model"], []).append(row["accuracy"])
    return acc


def _paired(results: list[dict]) -> dict:
    """setting -> "a − b" -> :func:`eval.seeds.paired_difference` of the split-mean accuracies, for PAIRS."""
    return {setting: {f"{a} − {b}": paired_difference(by[a], by[b]) for a, b in PAIRS if a in by and b in by}
            for setting, by in _per_seed_accuracy(results).items()}


def _markdown(result: dict) -> str:
    lines = [f"# JIGSAWS kinematics-only accuracy, step by step (users {', '.join(result['users'])})", "",
             f"`{result['command']}`", "",
             f"Leave-one-user-out, {result['max_steps']} predictor updates per run, seeds {result['seeds']}; "
             "mean ± std over seeds of the split mean (per test trial, then over trials, then over splits); "
             "pooled: correct / labelled frames over every split's test trials. "
             f"Wall time {result['wall_s'] / 60:.1f} min, summed over the evaluations ({result.get('workers', 1)} "
             f"side by side), on {result['machine']}.", ""]
    def table(summary):
        rows = []
        for setting, by_model in summary.items():
            rows += [f"{setting}:", "", "| model | accuracy | pooled | edit | F1@10 | F1@25 | F1@50 |",
                     "|---|---|---|---|---|---|---|"]
            rows += [f"| {model} | " + " | ".join(f"{cell[m][0]:.1f} ± {cell[m][1]:.1f}" for m in METRICS) + " |"
                     for model, cell in by_model.items()]
            rows.append("")
        return rows
    for step in result["steps"]:
        kept = "kept in the recipe" if step["kept"] else "not kept: NA's causal accuracy did not rise"
        gain = step.get("na_gain")
        paired = "" if gain is None else (
            f" NA minus the recipe before this step, paired by seed: {gain['difference']:+.1f} ± "
            f"{gain['difference_std']:.1f} (95 % CI {gain['ci_low']:+.1f} to {gain['ci_high']:+.1f}; higher on "
            f"{gain['positive']} / {gain['n']} seeds).")
        lines += [f"## {step['name']}: {step['change']}", "",
                  f"TrainConfig: `{json.dumps(step['config'])}` ({kept}).{paired}", "", *table(step["summary"])]
    if "recipe" in result:
        lines += [f"## The recipe (step {result['recipe']['step']}), every model", "",
                  f"TrainConfig: `{json.dumps(result['recipe']['config'])}`; StiseNet's budget is counted in "
                  "P1 updates, equal to the others'.", "", *table(result["recipe"]["summary"])]
        for setting, pairs in result["recipe"].get("paired", {}).items():
            lines += [f"Accuracy differences, paired by seed ({setting}):", "",
                      "| difference | mean ± std | 95 % CI | seeds positive |", "|---|---|---|---|"]
            lines += [f"| {name} | {d['difference']:+.1f} ± {d['difference_std']:.1f} | {d['ci_low']:+.1f} to "
                      f"{d['ci_high']:+.1f} | {d['positive']} / {d['n']} |" for name, d in pairs.items()]
            lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jigsaws", default=str(DEFAULT_JIGSAWS), help=f"JIGSAWS task folder (default {DEFAULT_JIGSAWS})")
    ap.add_argument("--out", default="runs/jigsaws-accuracy")
    ap.add_argument("--max-steps", type=int, default=600, help="predictor updates of every run")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--workers", type=int, default=1, help="seeds evaluated side by side (one process each)")
    ap.add_argument("--only", default=None, help="comma-separated step names to run (default every step); a step "
                    "left out is not added to the recipe that later steps build on")
    args = ap.parse_args()
    if not Path(args.jigsaws, "kinematics").is_dir():
        print(f"error: --jigsaws {args.jigsaws} is not a JIGSAWS task folder (no kinematics/); pass your copy's "
              "Suturing folder, or set STISE_JIGSAWS_SAMPLE to the folder that holds it", file=sys.stderr)
        raise SystemExit(2)
    out, uri, seeds = Path(args.out), f"jigsaws:{args.jigsaws}", [int(s) for s in args.seeds.split(",")]
    chosen = set(args.only.split(",")) if args.only else {name for name, *_ in STEPS}
    config: dict = {}
    result = {"users": [], "max_steps": args.max_steps, "seeds": seeds, "steps": [], "wall_s": 0.0, "workers": args.workers,
              "machine": machine(),
              "command": "python experiments/jigsaws_accuracy.py " + " ".join(sys.argv[1:])}
    best, best_step, best_per_seed = -1.0, None, None
    for name, change, delta in STEPS:
        step_config = _merge(config, delta)
        if name not in chosen:
            continue
        runs = _evaluate_seeds(uri, out / name, step_config, MODELS, args.max_steps, seeds, args.workers, result)
        result["users"] = [s.split("=")[-1] for s in runs[0]["splits"]]
        summary = _summary(runs)
        per_seed = _per_seed_accuracy(runs)["causal"]["na"]
        gain = paired_difference(per_seed, best_per_seed) if best_per_seed is not None and len(seeds) > 1 else None
        kept = summary["causal"]["na"]["accuracy"][0] > best
        if kept:
            best, best_step, config, best_per_seed = summary["causal"]["na"]["accuracy"][0], name, step_config, per_seed
        result["steps"].append({"name": name, "change": change, "config": step_config, "kept": kept,
                                "summary": summary, "na_per_seed": per_seed, "na_gain": gain})
    if best_step is not None:  # the recipe: StiseNet too (the kept step's runs are reused)
        runs = _evaluate_seeds(uri, out / best_step, config, FINAL_MODELS, args.max_steps, seeds, args.workers, result)
        result["recipe"] = {"step": best_step, "config": config, "summary": _summary(runs)}
        if len(seeds) > 1:
            result["recipe"]["paired"] = _paired(runs)
    text = _markdown(result)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=1))
    (out / "results.md").write_text(text)
    results_dir = Path(__file__).parent / "results"
    (results_dir / "jigsaws_accuracy.json").write_text(json.dumps(result, indent=1))
    (results_dir / "jigsaws_accuracy.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
