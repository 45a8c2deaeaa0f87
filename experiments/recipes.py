"""The adversarial recipe search: which schedule and loss weights make StiseNet beat its ablations.

Data: the ``invariance`` preset (45 short sutures, 3 techniques x 5 surgeons x 3, every nuisance
factor random). Protocol: held-out technique (``stise evaluate --protocol held_out_technique``: 3
splits, each technique's 15 trials the test set once). Every run: causal, kinematics and events
(``--modalities kin,evt``: the fused model reads little from its 64x64 video, see
experiments/results/vision.md, and the kinematic encoder is where the CPU budget goes),
``--max-steps`` predictor (P1) updates, 3 seeds. NA and NO are trained beside the recipes at the
same P1 budget.

Recipes (StiseNetConfig fields over the defaults; ``stisenet.config.RECIPES["paper"]`` is the
first):

- ``paper``: 1:5 alternation, gamma = delta = 1 (the loss weights the paper does not give);
- ``1:1``, ``5:1``: other P1:P2 ratios;
- ``warm-up``: half the budget P1-only (L_M and L_R), then the paper's 1:5;
- ``g0.1-d0.1``, ``g0.1-d1``, ``g1-d0.1``: the loss weights gamma (disentanglers) and delta (D) in {0.1, 1};
- ``reversal``: gradient reversal in place of alternation (one joint update per batch).

Then the best recipe (the highest mean causal accuracy over seeds; no other criterion) is run
with NO (the same recipe without D), and StiseNet, NO and NA again non-causal: the target table of
the invariance issue (StiseNet > NO > NA, causal and non-causal).

    python experiments/recipes.py --out runs/recipes

Rerunning resumes every evaluation; OUT/results.{json,md} are rewritten and copied to
experiments/results/recipes.*. Set ``OMP_NUM_THREADS=1`` to share 2 cores with another job.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from eval.seeds import machine
from stisebench.cli import main as stise
from stisenet.config import RECIPES

PAPER = RECIPES["paper"]


def recipes(budget: int) -> list[tuple[str, str, dict]]:
    """(name, what it is, StiseNetConfig fields) of every recipe searched, at a budget of ``budget`` P1 updates."""
    return [
        ("paper", "1:5 alternation, γ = δ = 1", PAPER),
        ("1:1", "1:1 alternation", PAPER | {"p2_steps": 1}),
        ("5:1", "5:1 alternation", PAPER | {"p1_steps": 5, "p2_steps": 1}),
        ("warm-up", f"{budget // 2} P1-only updates, then 1:5", PAPER | {"warmup_steps": budget // 2}),
        ("g0.1-d0.1", "1:5, γ = δ = 0.1", PAPER | {"gamma": 0.1, "delta": 0.1}),
        ("g0.1-d1", "1:5, γ = 0.1, δ = 1", PAPER | {"gamma": 0.1}),
        ("g1-d0.1", "1:5, γ = 1, δ = 0.1", PAPER | {"delta": 0.1}),
        ("reversal", "gradient reversal, γ = δ = 1", PAPER | {"adversary": "reversal"}),
    ]


METRICS = ("accuracy", "edit", "f1@10", "f1@25", "f1@50")
SETTINGS = ("causal", "non-causal")  # the windowed tables; "causal (stream)" stays in the per-seed results.json


def _run(argv: list[str]) -> None:
    print("$ stise " + " ".join(argv), flush=True)
    if stise(argv) != 0:
        raise SystemExit(f"failed: stise {' '.join(argv)}")


TABLES_ONLY = False  # --tables-only: read every finished evaluation back, run nothing


def _evaluate(data: Path, out: Path, model: dict, models: str, settings: str, steps: int, seed: int) -> tuple[dict, float]:
    """One ``stise evaluate`` (resumed when done before) and its wall time (s), kept from the call that finished it."""
    out.parent.mkdir(parents=True, exist_ok=True)
    timing, cfg = out.parent / f"{out.name}.wall.json", out.parent / f"{out.name}.config.json"
    finished_before = (out / "results.json").exists() and timing.exists()
    if TABLES_ONLY:
        if not finished_before:
            raise SystemExit(f"--tables-only: {out} is not finished; run without it")
        return json.loads((out / "results.json").read_text()), json.loads(timing.read_text())["wall_s"]
    cfg.write_text(json.dumps({"model": model}, indent=1))
    start = time.perf_counter()
    _run(["evaluate", "--data", str(data), "--protocol", "held_out_technique", "--models", models,
          "--modalities", "kin,evt", "--settings", settings, "--max-steps", str(steps), "--seed", str(seed),
          "--config", str(cfg), "--out", str(out), "--no-progress"])
    wall = json.loads(timing.read_text())["wall_s"] if timing.exists() else 0.0
    if not finished_before:
        wall += time.perf_counter() - start
        timing.write_text(json.dumps({"wall_s": round(wall, 1)}))
    return json.loads((out / "results.json").read_text()), wall


def _stat(values) -> list[float]:
    return [round(float(np.mean(values)), 2), round(float(np.std(values)), 2)]


def _measure(result: dict, data: Path, folder: Path, model: dict, models: str, settings: str, steps: int,
             seeds) -> dict:
    """Per setting and model: every metric's [mean, std] over seeds (of the mean over splits), the updates made."""
    per_seed = []
    for seed in seeds:
        res, wall = _evaluate(data, folder / f"seed-{seed}", model, models, settings, steps, seed)
        per_seed.append(res)
        result["wall_s"] += wall
    out: dict = {}
    for table in per_seed[0]["tables"]:
        setting = table["setting"]
        if setting not in SETTINGS:
            continue
        rows = [{r["model"]: r for t in res["tables"] if t["setting"] == setting for r in t["rows"]} for res in per_seed]
        splits = [{(s["model"], s["split"]): s["accuracy"] for t in res["tables"] if t["setting"] == setting
                   for s in t["per_split"]} for res in per_seed]
        names = list(dict.fromkeys(split for _, split in splits[0]))
        out[setting] = {m: {k: _stat([r[m][k] for r in rows]) for k in METRICS}
                        | {"per_seed_accuracy": [round(r[m]["accuracy"], 2) for r in rows],
                           "per_split_accuracy": {n: _stat([s[(m, n)] for s in splits]) for n in names},
                           "updates": int(rows[0][m]["updates"]), "p1_updates": int(rows[0][m]["p1_updates"])}
                        for m in rows[0]}
    return out


def _cell(stat: list[float]) -> str:
    return f"{stat[0]:.1f} ± {stat[1]:.1f}"


def _splits(result: dict) -> list[str]:
    return list(result["references"]["causal"]["na"]["per_split_accuracy"])


def _markdown(result: dict) -> str:
    lines = ["# The adversarial recipe search (held-out technique, kinematics + events)", "",
             f"`{result['command']}`", "",
             f"Data: {result['data']}. Held-out technique (3 splits), {result['max_steps']} P1 (predictor) updates per "
             f"run, seeds {result['seeds']}; mean ± std over seeds of the mean over splits. Windowed reading. "
             f"Wall time {result['wall_s'] / 60:.1f} min on {result['machine']}.", "",
             "## Search (causal)", "",
             "| recipe | what | updates | StiseNet accuracy | edit | F1@10 | F1@50 | vs NA |",
             "|---|---|---|---|---|---|---|---|"]
    na = result["references"]["causal"]["na"]["accuracy"][0]
    for r in result["search"]:
        c = r["summary"]["causal"]["stisenet"]
        lines.append(f"| {r['name']} | {r['what']} | {int(c['updates'])} | " + " | ".join(
            _cell(c[m]) for m in ("accuracy", "edit", "f1@10", "f1@50")) + f" | {c['accuracy'][0] - na:+.1f} |")
    for model in ("no", "na"):
        c = result["references"]["causal"][model]
        lines.append(f"| ({model.upper()}, paper recipe) | | {int(c['updates'])} | " + " | ".join(
            _cell(c[m]) for m in ("accuracy", "edit", "f1@10", "f1@50")) + f" | {c['accuracy'][0] - na:+.1f} |")
    lines += ["", "Accuracy per held-out technique (causal; mean ± std over seeds):", "",
              "| recipe | " + " | ".join(n.split("=")[-1] for n in _splits(result)) + " |",
              "|---|" + "---|" * len(_splits(result))]
    rows = [(r["name"], r["summary"]["causal"]["stisenet"]) for r in result["search"]]
    rows += [(f"({m.upper()}, paper recipe)", result["references"]["causal"][m]) for m in ("no", "na")]
    for name, c in rows:
        lines.append(f"| {name} | " + " | ".join(_cell(c["per_split_accuracy"][n]) for n in _splits(result)) + " |")
    final = result.get("final")
    if final:
        lines += ["", f"## The best recipe, `{final['recipe']}`, against its ablations", "",
                  "| setting | model | updates | accuracy | edit | F1@10 | F1@25 | F1@50 |", "|---|---|---|---|---|---|---|---|"]
        for setting, models in final["summary"].items():
            for model, c in models.items():
                lines.append(f"| {setting} | {model} | {int(c['updates'])} | " + " | ".join(_cell(c[m]) for m in METRICS)
                             + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/recipes")
    ap.add_argument("--max-steps", type=int, default=300, help="P1 updates of every run")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-final", action="store_true", help="stop after the search")
    ap.add_argument("--tables-only", action="store_true", help="rebuild the tables from finished evaluations")
    args = ap.parse_args()
    global TABLES_ONLY
    TABLES_ONLY = args.tables_only
    out, seeds = Path(args.out), [int(s) for s in args.seeds.split(",")]
    out.mkdir(parents=True, exist_ok=True)
    result = {"data": "invariance preset (every nuisance random)", "max_steps": args.max_steps, "seeds": seeds,
              "search": [], "wall_s": 0.0, "machine": machine(),
              "command": "python experiments/recipes.py " + " ".join(a for a in sys.argv[1:] if a != "--tables-only")}
    data = out / "data"
    start = time.perf_counter()
    if not TABLES_ONLY:
        _run(["generate", "--preset", "invariance", "--out", str(data), "--workers", str(args.workers),
              "--no-progress"])
    generation = out / "generate.wall.json"  # kept from the call that made the data
    if not generation.exists():
        generation.write_text(json.dumps({"wall_s": round(time.perf_counter() - start, 1)}))
    result["wall_s"] += json.loads(generation.read_text())["wall_s"]
    result["references"] = _measure(result, data, out / "references", PAPER, "no,na", "causal", args.max_steps, seeds)
    for name, what, model in recipes(args.max_steps):
        summary = _measure(result, data, out / "search" / name, model, "stisenet", "causal", args.max_steps, seeds)
        result["search"].append({"name": name, "what": what, "model": model, "summary": summary})
        (out / "results.json").write_text(json.dumps(result, indent=1))  # what is done so far
    best = max(result["search"], key=lambda r: r["summary"]["causal"]["stisenet"]["accuracy"][0])
    if not args.no_final:  # causal StiseNet and NA are the search's and the references' runs
        no = _measure(result, data, out / "final-causal", best["model"], "no", "causal", args.max_steps, seeds)
        non_causal = _measure(result, data, out / "final-non-causal", best["model"], "stisenet,no,na", "non-causal",
                              args.max_steps, seeds)
        causal = {"stisenet": best["summary"]["causal"]["stisenet"], "no": no["causal"]["no"],
                  "na": result["references"]["causal"]["na"]}
        result["final"] = {"recipe": best["name"], "model": best["model"],
                           "summary": {"causal": causal, **non_causal}}
    text = _markdown(result)
    (out / "results.json").write_text(json.dumps(result, indent=1))
    (out / "results.md").write_text(text)
    results_dir = Path(__file__).parent / "results"
    (results_dir / "recipes.json").write_text(json.dumps(result, indent=1))
    (results_dir / "recipes.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
