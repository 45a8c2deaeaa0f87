"""How many seeds does the held-out-technique comparison need? StiseNet, NO and NA over 10 seeds.

The recipe search (experiments/recipes.py) compares StiseNet with its ablations on 3 seeds. With
the vertical technique held out, one model's accuracy moves by 10 to 20 points from one seed to
the next, so 3 seeds can put either model ahead. This experiment runs the same comparison (the
``invariance`` preset, held-out technique, kinematics and events, 300 P1 updates, the default
recipe) on ``--seeds`` (default 10), causal and non-causal, and reports:

- mean ± std over seeds and the 95 % confidence interval of the mean (Student's t);
- the paired differences (same seed: same data order and feature-extractor start) StiseNet - NA,
  NO - NA and StiseNet - NO, their 95 % intervals and how many seeds each is positive on;
- over every 3-seed subset of the seeds, how often the paper's order StiseNet > NO > NA comes out
  and the range of StiseNet - NA: what a 3-seed experiment could have reported;
- per held-out technique, mean ± std;
- causal only, the diagnostic "E only" model: NO with every adversarial and reconstruction weight
  at 0 (beta = gamma = delta = 0), i.e. NA with the encoder E between H and M.

    python experiments/seeds.py --out runs/seeds --workers 2

``--data`` reads a finished ``invariance`` dataset (e.g. runs/recipes/data) instead of generating
OUT/data.

``--jigsaws PATH`` runs the real-data comparison of experiments/jigsaws_accuracy.py the same way
instead: leave one user out over the users PATH holds, kinematics only, causal (windowed and
streamed), 600 updates (P1 updates for StiseNet), the recipe that experiment chose (read from
experiments/results/jigsaws_accuracy.json), for StiseNet, NA and the LSTM and TCN baselines. Its
3-seed claim is the real-data target: NA and StiseNet both above both baselines.

    python experiments/seeds.py --jigsaws /path/to/JIGSAWS/Suturing --out runs/seeds-jigsaws --workers 2

``--config FILE`` (a TrainConfig JSON; its ``model`` fields merge into the recipe's), ``--models``
and ``--settings`` vary the comparison; with ``--config`` the results go to
``<stem>-<config file name>.*`` (no E-only runs then, nor with ``--models``); give such a run its own ``--out``.

Every evaluation resumes when the script is run again; OUT/results.{json,md} are rewritten from
the finished evaluations and copied to experiments/results/seeds.* (seeds_jigsaws.* with
``--jigsaws``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from eval.seeds import machine, mean_ci  # [mean, std, 95 % half-width]; `stise evaluate --seeds` uses the same
from jigsaws_accuracy import _evaluate, _merge  # experiments/jigsaws_accuracy.py: one `stise evaluate` as a process
from stisenet.config import RECIPES

#: The diagnostic: NO with beta = gamma = delta = 0 (L_M alone), so P1 differs from NA only by E.
E_ONLY = RECIPES["default"] | {"beta": 0.0, "gamma": 0.0, "delta": 0.0}


def _paper_order(acc: dict) -> tuple[bool, float]:
    """The invariance target on 3 seeds' means: (StiseNet > NO > NA, StiseNet - NA)."""
    return acc["stisenet"] > acc["no"] > acc["na"], acc["stisenet"] - acc["na"]


def _above_baselines(acc: dict) -> tuple[bool, float]:
    """The real-data target on 3 seeds' means: (NA and StiseNet above LSTM and TCN, StiseNet - NA)."""
    return min(acc["na"], acc["stisenet"]) > max(acc["lstm"], acc["tcn"]), acc["stisenet"] - acc["na"]


#: The two comparisons: the models, the settings run and the tables read, the paired differences,
#: and the claim tested on every 3-seed subset (``claim(means) -> (holds, StiseNet - NA)``), with
#: the StiseNet - NA margin the target asks for (``gap_target``; None: none).
STUDIES = {
    "sim": {"models": ("stisenet", "no", "na"), "settings": ("causal", "non-causal"),
            "tables": ("causal", "non-causal"), "protocol": "held_out_technique", "modalities": "kin,evt",
            "steps": 300, "pairs": (("stisenet", "na"), ("no", "na"), ("stisenet", "no"), ("E only", "na")),
            "claim": _paper_order, "claim_models": ("stisenet", "no", "na"), "claim_text": "StiseNet > NO > NA",
            "gap_target": 3, "stem": "seeds"},
    "jigsaws": {"models": ("stisenet", "na", "lstm", "tcn"), "settings": ("causal",),
                "tables": ("causal", "causal (stream)"), "protocol": "louo", "modalities": None, "steps": 600,
                "pairs": (("na", "tcn"), ("na", "lstm"), ("stisenet", "tcn"), ("stisenet", "na")),
                "claim": _above_baselines, "claim_models": ("stisenet", "na", "lstm", "tcn"),
                "claim_text": "NA and StiseNet above both LSTM and TCN", "gap_target": None,
                "stem": "seeds_jigsaws"},
}


def _per_seed(results: list[dict], setting: str) -> dict:
    """model -> {"accuracy": [per seed split mean], "splits": {split: [per seed]}} for one setting."""
    out: dict = {}
    for res in results:
        table = next(t for t in res["tables"] if t["setting"] == setting)
        for row in table["rows"]:
            out.setdefault(row["model"], {"accuracy": [], "splits": {}})["accuracy"].append(row["accuracy"])
        for s in table["per_split"]:
            out[s["model"]]["splits"].setdefault(s["split"].split("=")[-1], []).append(s["accuracy"])
    return out


def _analyse(per_seed: dict, study: dict) -> dict:
    """The statistics of the module docstring for one setting's per-seed accuracies."""
    models = {m: {"accuracy": mean_ci(v["accuracy"]), "per_seed": [round(a, 2) for a in v["accuracy"]],
                  "splits": {s: mean_ci(a) for s, a in v["splits"].items()}} for m, v in per_seed.items()}
    out = {"models": models, "pairs": {}}
    for a, b in study["pairs"]:
        if a in per_seed and b in per_seed:
            d = np.subtract(per_seed[a]["accuracy"], per_seed[b]["accuracy"])
            out["pairs"][f"{a} − {b}"] = {"difference": mean_ci(d), "positive": int((d > 0).sum()), "n": len(d)}
    if not all(m in per_seed for m in study["claim_models"]):
        return out
    acc = {m: np.asarray(per_seed[m]["accuracy"]) for m in study["models"]}
    subsets = list(itertools.combinations(range(len(acc["na"])), 3))
    claims = [study["claim"]({m: float(a[list(s)].mean()) for m, a in acc.items()}) for s in subsets]
    gap = [g for _, g in claims]
    out["three_seed_subsets"] = {"n": len(subsets), "claim": study["claim_text"],
                                 "holds": int(sum(h for h, _ in claims)),
                                 "stisenet_minus_na": [round(min(gap), 2), round(max(gap), 2)]}
    if study["gap_target"] is not None:
        out["three_seed_subsets"]["stisenet_3_above_na"] = int(sum(g >= study["gap_target"] for g in gap))
    return out


def _cell(stat) -> str:
    return f"{stat[0]:.1f} ± {stat[1]:.1f}"


def _markdown(result: dict) -> str:
    seeds = result["seeds"]
    lines = [f"# How many seeds does the {result['comparison']} comparison need?", "",
             f"`{result['command']}`", "",
             f"Data: {result['data']}. {result['protocol']}, {result['max_steps']} P1 (predictor) updates per run, "
             f"{result['recipe']}, seeds {seeds[0]}..{seeds[-1]} ({len(seeds)}). Each seed's number is the mean over "
             "the splits. mean ± std over seeds, and the 95 % confidence interval of the mean (t). Wall time "
             f"{result['wall_s'] / 60:.1f} min summed over the evaluations ({result['workers']} side by side on "
             f"{result['machine']}).", ""]
    for setting, a in result["settings"].items():
        splits = list(next(iter(a["models"].values()))["splits"])
        lines += [f"## {setting}", "", "| model | accuracy | 95 % CI of the mean | " + " | ".join(splits) + " |",
                  "|---|---|---|" + "---|" * len(splits)]
        for m, c in a["models"].items():
            acc = c["accuracy"]
            lines.append(f"| {m} | {_cell(acc)} | {acc[0] - acc[2]:.1f} – {acc[0] + acc[2]:.1f} | "
                         + " | ".join(_cell(c["splits"][s]) for s in splits) + " |")
        lines += ["", "| paired difference (same seed) | mean ± std | 95 % CI | seeds positive |", "|---|---|---|---|"]
        for name, p in a["pairs"].items():
            d = p["difference"]
            lines.append(f"| {name} | {d[0]:+.1f} ± {d[1]:.1f} | {d[0] - d[2]:+.1f} – "
                         f"{d[0] + d[2]:+.1f} | {p['positive']} / {p['n']} |")
        sub = a.get("three_seed_subsets")
        if sub:
            lines += ["", f"Over the {sub['n']} subsets of 3 of these seeds: {sub['claim']} in "
                          f"{sub['holds']}; StiseNet − NA from {sub['stisenet_minus_na'][0]:+.1f} to "
                          f"{sub['stisenet_minus_na'][1]:+.1f} points"
                          + (f"; StiseNet at least 3 points above NA in {sub['stisenet_3_above_na']}"
                             if "stisenet_3_above_na" in sub else "") + "."]
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/seeds")
    ap.add_argument("--data", help="a finished invariance-preset dataset (default: generate OUT/data)")
    ap.add_argument("--jigsaws", help="a JIGSAWS task folder: run the real-data comparison instead (module notes)")
    ap.add_argument("--seeds", default=",".join(map(str, range(10))))
    ap.add_argument("--max-steps", type=int, help="P1 updates of every run (default 300 in sim, 600 on JIGSAWS)")
    ap.add_argument("--workers", type=int, default=1, help="seeds evaluated side by side (one process each)")
    ap.add_argument("--config", help="TrainConfig JSON merged over the recipe (results: <stem>-<its name>.*)")
    ap.add_argument("--models", help="comma-separated models (default: the comparison's)")
    ap.add_argument("--settings", help="causal and/or non-causal (default: the comparison's)")
    args = ap.parse_args()
    out, seeds = Path(args.out), [int(s) for s in args.seeds.split(",")]
    if len(seeds) < 3:
        raise SystemExit(f"--seeds {args.seeds}: give at least 3 seeds (the analysis takes 3-seed subsets)")
    if args.jigsaws and args.data:
        raise SystemExit("--data and --jigsaws: give one (--data is the simulated dataset, --jigsaws the real one)")
    if args.jigsaws and not Path(args.jigsaws, "kinematics").is_dir():
        raise SystemExit(f"--jigsaws {args.jigsaws} is not a JIGSAWS task folder (no kinematics/); pass its Suturing "
                         "folder")
    study = dict(STUDIES["jigsaws" if args.jigsaws else "sim"])
    default_runs = not (args.config or args.models)  # the E-only diagnostic goes with the default comparison only
    if args.models:
        study["models"] = tuple(args.models.split(","))
    if args.settings:
        study["settings"] = tuple(args.settings.split(","))
        study["tables"] = tuple(t for t in study["tables"] if t.split(" ")[0] in study["settings"])
    if args.config:
        study["stem"] += "-" + Path(args.config).stem
    steps = args.max_steps or study["steps"]
    out.mkdir(parents=True, exist_ok=True)
    result = {"max_steps": steps, "seeds": seeds, "workers": args.workers, "wall_s": 0.0,
              "machine": machine(), "command": "python experiments/seeds.py " + " ".join(sys.argv[1:])}
    if args.jigsaws:
        recipe = json.loads((Path(__file__).parent / "results" / "jigsaws_accuracy.json").read_text())["recipe"]
        config, uri = recipe["config"], f"jigsaws:{args.jigsaws}"
        result |= {"comparison": "JIGSAWS", "data": f"JIGSAWS {Path(args.jigsaws).name} at {args.jigsaws}",
                   "protocol": "Leave one user out, kinematics only, causal (windowed and streamed)",
                   "recipe": f"jigsaws_accuracy.py's recipe (step {recipe['step']!r}: {json.dumps(config)})"}
    else:
        config, uri = {"model": RECIPES["default"]}, str(_sim_data(args, out, result))
        result |= {"comparison": "held-out-technique", "data": "invariance preset (every nuisance random)",
                   "protocol": "Held-out technique (3 splits), kinematics + events, windowed reading",
                   "recipe": "the default recipe"}
    if args.config:
        extra = json.loads(Path(args.config).read_text())
        config = _merge(config, extra)
        result["recipe"] += f", with {json.dumps(extra)}"
    jobs = [(out / "compare" / f"seed-{s}", config, study["models"], study["settings"], s) for s in seeds]
    if not args.jigsaws and default_runs:
        jobs += [(out / "e-only" / f"seed-{s}", {"model": E_ONLY}, ("no",), ("causal",), s) for s in seeds]
    with ThreadPoolExecutor(args.workers) as pool:
        done = list(pool.map(lambda j: _evaluate(uri, j[0], j[1], j[2], j[3], steps, j[4],
                                                 protocol=study["protocol"], modalities=study["modalities"]), jobs))
    result["wall_s"] = round(result["wall_s"] + sum(wall for _, wall in done), 1)
    compare, e_only = [r for r, _ in done[:len(seeds)]], [r for r, _ in done[len(seeds):]]
    per_seed = {t: _per_seed(compare, t) for t in study["tables"]}
    if e_only:
        per_seed["causal"]["E only"] = _per_seed(e_only, "causal")["no"]
    result["settings"] = {t: _analyse(per_seed[t], study) for t in study["tables"]}
    text = _markdown(result)
    (out / "results.json").write_text(json.dumps(result, indent=1))
    (out / "results.md").write_text(text)
    results_dir = Path(__file__).parent / "results"
    (results_dir / f"{study['stem']}.json").write_text(json.dumps(result, indent=1))
    (results_dir / f"{study['stem']}.md").write_text(text)
    print(text)


def _sim_data(args, out: Path, result: dict) -> Path:
    """The invariance dataset: ``--data``, or OUT/data generated (resumed) with its wall time added to ``result``."""
    if args.data:
        return Path(args.data)
    data, generation = out / "data", out / "generate.wall.json"  # the wall time kept from the call that made it
    start = time.perf_counter()
    cmd = ["generate", "--preset", "invariance", "--out", str(data), "--workers", "2", "--no-progress"]
    if subprocess.run([sys.executable, "-m", "stisebench.cli", *cmd]).returncode:
        raise SystemExit(f"failed: stise {' '.join(cmd)}")
    if not generation.exists():
        generation.write_text(json.dumps({"wall_s": round(time.perf_counter() - start, 1)}))
    result["wall_s"] += json.loads(generation.read_text())["wall_s"]
    return data


if __name__ == "__main__":
    main()
