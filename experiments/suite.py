"""The benchmark suite StiseBench-C: build it, make its reference, and score the reference rows.

1. ``stise suite build --name stisebench-c`` (``OUT/suite``), timed: the suite's data.
2. ``stise suite reference`` (unless the version's reference is shipped): the probes, the suite's reference seeds.
3. The README's reference rows: NA, NO, StiseNet (fused inputs, causal, the default recipe),
   the LSTM and TCN baselines, each trained on the suite's training split with the same budget
   (``--max-steps`` P1 updates), ``--seeds`` seeds, through ``stise shift`` in ``OUT/models``
   (which reads the suite's training split and U-Net in place; its own test sweep is one small level), then every run scored on the
   suite against its stored reference (``stise suite score``); mean ± std over seeds.

    python experiments/suite.py --out runs/suite-exp

Every step resumes. The table goes to experiments/results/suite.{md,json}; with
``--ship-reference`` the suite's reference.json is also copied to eval/suites/, from where every
later build of this version takes it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from eval.seeds import machine
from stisebench.cli import main as stise

RESULTS = Path(__file__).parent / "results"
MODELS = ("na", "no", "stisenet", "lstm", "tcn")


def _timed(argv: list[str], stamp: Path) -> float:
    """Run one stise call (resumed when done before); its wall time (s), kept in `stamp` once it finished."""
    if stamp.is_file():
        return json.loads(stamp.read_text())["wall_s"]
    print("$ stise " + " ".join(argv), flush=True)
    start = time.perf_counter()
    if stise(argv) != 0:
        raise SystemExit(f"failed: stise {' '.join(argv)}")
    wall = round(time.perf_counter() - start, 1)
    stamp.write_text(json.dumps({"wall_s": wall}))
    return wall


STEPS = ("build", "reference", "train", "score")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/suite-exp")
    ap.add_argument("--suite", help="the suite's folder (default OUT/suite)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steps", default=",".join(STEPS), help=f"the steps to run now, of {','.join(STEPS)} "
                                                             "(each resumes; the table needs them all done)")
    ap.add_argument("--ship-reference", action="store_true", help="copy the suite's reference.json to eval/suites/")
    args = ap.parse_args()
    out = Path(args.out)
    suite = Path(args.suite) if args.suite else out / "suite"
    models = out / "models"
    steps = [s for s in args.steps.split(",") if s]
    if set(steps) - set(STEPS):
        raise SystemExit(f"--steps {args.steps}: use some of {','.join(STEPS)}")
    out.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",")]
    if "build" in steps:
        _timed(["suite", "build", "--name", "stisebench-c", "--out", str(suite), "--workers", str(args.workers),
                "--no-progress"], out / "build.wall.json")
    if "reference" in steps and (not (suite / "reference.json").is_file() or (out / "reference.wall.json").is_file()):
        _timed(["suite", "reference", "--suite", str(suite), "--no-progress"], out / "reference.wall.json")
    if args.ship_reference:
        from eval.suite import SHIPPED

        manifest = json.loads((suite / "suite.json").read_text())
        SHIPPED.mkdir(exist_ok=True)
        shutil.copyfile(suite / "reference.json", SHIPPED / f"{manifest['name']}-{manifest['version']}.reference.json")
    if "train" in steps:
        for name in ("nominal/data", "nominal/unet"):  # the suite's training split and U-Net, read in place
            link = models / name
            if not link.exists():
                link.parent.mkdir(parents=True, exist_ok=True)
                link.symlink_to((suite / name).resolve())
        _timed(["shift", "--preset", "invariance", "--models", ",".join(MODELS), "--seeds", args.seeds,
                "--max-steps", str(args.max_steps), "--out", str(models), "--no-progress",
                "--factors", "light.intensity", "--severities", "1"], out / "train.wall.json")
    boards = []
    for seed in seeds if "score" in steps else []:
        runs = [str(models / "nominal" / f"seed-{seed}" / "runs" / "split-test" / f"{m}-causal") for m in MODELS]
        board_dir = out / f"scores-seed-{seed}"
        _timed(["suite", "score", "--suite", str(suite), "--runs", ",".join(runs), "--out", str(board_dir),
                "--no-progress"], out / f"score-{seed}.wall.json")
        boards.append(json.loads((board_dir / "leaderboard.json").read_text()))
    if len(boards) != len(seeds) or not all((out / f"{s}.wall.json").is_file() for s in ("build", "train")):
        print(f"steps {steps} done; the table needs every step")
        return
    walls = {p.name.split(".")[0]: json.loads(p.read_text())["wall_s"] for p in sorted(out.glob("*.wall.json"))}
    manifest = json.loads((suite / "suite.json").read_text())
    rows = []
    for m in MODELS:
        name = f"{m}-causal"
        cells = [next(r for r in b["rows"] if r["model"] == name) for b in boards]
        row = {"model": m}
        for key in ("clean", "perturbed", "mce", "relative_mce"):
            vals = [c[key] for c in cells]
            row[key], row[f"{key}_std"] = (None, None) if None in vals else (float(np.mean(vals)), float(np.std(vals)))
        row["per_factor_ce"] = {f: float(np.mean([b["per_factor"][name][f]["ce"] for b in boards]))
                                for f in manifest["factors"]}
        rows.append(row)
    command = "python experiments/suite.py " + " ".join(sys.argv[1:])
    table = {"suite": manifest["name"], "version": manifest["version"], "sizes": manifest["sizes"],
             "reference": boards[0]["reference"], "command": command, "wall_s": walls,
             "machine": machine(), "max_steps": args.max_steps, "seeds": seeds, "rows": rows}

    def pm(v, s, d):
        return "—" if v is None else f"{v:.{d}f}" + (f" ± {s:.{d}f}" if len(seeds) > 1 else "")

    minutes = ", ".join(f"{k} {v / 60:.1f} min" for k, v in walls.items())
    lines = [f"# {manifest['name']} {manifest['version']}: reference rows", "", f"`{command}`: {minutes} on "
             f"{table['machine']}.", "", f"Reference: {table['reference']}. Models trained on the suite's training "
             f"split, causal, {args.max_steps} P1 updates each, seeds {seeds}" + ("; mean ± std over seeds." if len(seeds) > 1 else "."), "",
             "| model | clean accuracy | perturbed accuracy | mCE | relative mCE |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {pm(r['clean'], r['clean_std'], 1)} | {pm(r['perturbed'], r['perturbed_std'], 1)}"
                     f" | {pm(r['mce'], r['mce_std'], 3)} | {pm(r['relative_mce'], r['relative_mce_std'], 3)} |")
    lines += ["", "CE per factor (mean over seeds):", "", "| factor | " + " | ".join(MODELS) + " |",
              "|---|" + "---|" * len(MODELS)]
    for f in manifest["factors"]:
        lines.append(f"| `{f}` | " + " | ".join(f"{r['per_factor_ce'][f]:.2f}" for r in rows) + " |")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "suite.json").write_text(json.dumps(table, indent=1))
    (RESULTS / "suite.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
