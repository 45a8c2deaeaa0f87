"""Sim-pretraining then real fine-tuning on JIGSAWS, against training from scratch.

Leave-one-user-out over the JIGSAWS users available (the sample: B, C, D), so each model
trains on two users (the low-data setting of the issue) and is tested on the third; a second
setting trains on a single user and tests on the other two. Every model is kinematics-only
(JIGSAWS logs no events), the non-adversarial variant (na), causal, with the same number of
updates. Scores: frame accuracy, edit, F1@{10,25,50} per test trial, mean over trials, then mean
over splits (eval.metrics.score_trials).

    python experiments/sim2real_jigsaws.py --jigsaws /path/to/JIGSAWS/Suturing \
        --out runs/sim2real --steps 600

``--jigsaws`` defaults to ``$STISE_JIGSAWS_SAMPLE/Suturing``, else ``data/jigsaws-sample/Suturing``
(the same sample the tests read). The script writes OUT/results.json and OUT/results.md and copies
both to experiments/results/sim2real_jigsaws.*.
Every step is a `stise` verb and resumes when the script is run again.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
from pathlib import Path

import numpy as np

from eval.metrics import score_trials
from stisebench.cli import main as stise
from stisenet.data import open_dataset
from stisenet.run import load_run

SIM_SPEC = {"name": "sim2real", "seed": 11,
            "trials": {"per_combination": 2, "n_throws": 2, "duration_scale": 1.0},
            "image": {"modalities": []}, "nuisance": {"kinematics.noise": "random"},
            "splits": {"by": "random", "val": 0.1, "test": 0.0}}


#: The JIGSAWS Suturing folder read when --jigsaws is not given.
DEFAULT_JIGSAWS = Path(os.environ.get("STISE_JIGSAWS_SAMPLE",
                                      Path(__file__).resolve().parents[1] / "data" / "jigsaws-sample"), "Suturing")


def run(cmd: list[str]) -> None:
    print("$ stise " + " ".join(cmd), flush=True)
    if stise(cmd) != 0:
        raise SystemExit(f"failed: stise {' '.join(cmd)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jigsaws", default=str(DEFAULT_JIGSAWS),
                    help=f"JIGSAWS task folder, e.g. .../Suturing (default {DEFAULT_JIGSAWS})")
    ap.add_argument("--out", default="runs/sim2real")
    ap.add_argument("--steps", type=int, default=600, help="updates of every JIGSAWS run")
    ap.add_argument("--pretrain-steps", type=int, default=1500)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if not Path(args.jigsaws, "kinematics").is_dir():
        print(f"error: --jigsaws {args.jigsaws} is not a JIGSAWS task folder (no kinematics/); pass your "
              f"copy's Suturing folder, or set STISE_JIGSAWS_SAMPLE to the folder that holds it", file=sys.stderr)
        raise SystemExit(2)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    spec = out / "sim_spec.json"
    spec.write_text(json.dumps(SIM_SPEC))
    run(["generate", "--config", str(spec), "--out", str(out / "sim"), "--workers", str(args.workers)])
    run(["train", "--data", str(out / "sim"), "--variant", "na", "--modalities", "kin", "--causal",
         "--max-steps", str(args.pretrain_steps), "--out", str(out / "pretrained")])

    uri = f"jigsaws:{args.jigsaws}"
    trials = list(open_dataset(uri))
    users = sorted({t.meta["surgeon"] for t in trials})
    settings = {f"train on {n} user{'s' if n > 1 else ''}": n for n in (len(users) - 1, 1)}
    results = {"users": users, "steps": args.steps, "pretrain_steps": args.pretrain_steps,
               "averaging": "per test trial, then mean over trials, then mean over splits", "settings": {}}
    for setting, n_train in settings.items():
        rows = {"scratch": [], "sim-pretrained": []}
        for train_users in itertools.combinations(users, n_train):
            test = [t for t in trials if t.meta["surgeon"] not in train_users]
            tag = "".join(train_users)
            common = ["--data", uri, "--users", ",".join(train_users), "--max-steps", str(args.steps), "--no-progress"]
            scratch, tuned = out / f"scratch-{tag}", out / f"finetuned-{tag}"
            run(["train", *common, "--variant", "na", "--modalities", "kin", "--causal", "--out", str(scratch)])
            run(["finetune", *common, "--pretrained", str(out / "pretrained"), "--out", str(tuned)])
            for name, folder in (("scratch", scratch), ("sim-pretrained", tuned)):
                model = load_run(folder)
                score = score_trials([model.predict_trial(t) for t in test], [t.state for t in test])
                rows[name].append({"train_users": list(train_users), **score})
        summary = {name: {m: round(float(np.mean([r[m] for r in rs])), 2) for m in rs[0] if m != "train_users"}
                   for name, rs in rows.items()}
        results["settings"][setting] = {"splits": rows, "mean": summary}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    lines = [f"# Sim-pretraining vs scratch on JIGSAWS (users {', '.join(users)})", "",
             f"Kinematics-only NA models, causal, {args.steps} updates per run; the sim model was pretrained "
             f"for {args.pretrain_steps} updates. Averaging: {results['averaging']}.", ""]
    for setting, block in results["settings"].items():
        lines += [f"## {setting}", "", "| model | accuracy | edit | F1@10 | F1@25 | F1@50 |", "|---|---|---|---|---|---|"]
        for name, m in block["mean"].items():
            lines.append(f"| {name} | {m['accuracy']:.1f} | {m['edit']:.1f} | {m['f1@10']:.1f} | "
                         f"{m['f1@25']:.1f} | {m['f1@50']:.1f} |")
        lines.append("")
    (out / "results.md").write_text("\n".join(lines))
    results_dir = Path(__file__).parent / "results"
    results_dir.mkdir(exist_ok=True)
    (results_dir / "sim2real_jigsaws.json").write_text(json.dumps(results, indent=1))
    (results_dir / "sim2real_jigsaws.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
