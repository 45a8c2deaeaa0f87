"""Train clean, test shifted, and the converse (domain randomisation): ``stise shift`` on the invariance preset.

Two calls of the protocol (:mod:`eval.shift`), sharing one test sweep (3 held-out surgeon_e
episodes, one per technique, at the nominal level and at severities 1, 3, 5 of every factor):

- ``nominal``: every model trained on nominal data, 3 seeds;
- ``random``: every model trained on randomised data (every factor drawn from its random
  distribution), ``--random-seeds`` seeds (default 1: the CPU budget).

Models: vision-only NA, kinematics-only NA, fused NA (the CE reference), NO and StiseNet (fused),
causal, ``--max-steps`` predictor updates each (StiseNet and NO: the default recipe of
experiments/recipes.py, 1:5 with gamma = delta = 0.1, so 6x the updates under its 1:5 schedule;
``--recipe paper`` trains them with the paper's, ``{"model": {"recipe": "paper"}}``, as the table
of generator 0.5.0 was). Visual models: a U-Net pre-trained per regime (150 updates) initialises the frozen trunk
and predicts the mask channel.

    python experiments/shift.py --out runs/shift-exp

Every step resumes when the script is run again. The tables are merged into
experiments/results/shift.{md,json} and the accuracy-against-severity curves drawn into
experiments/results/shift.png.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from eval.seeds import machine
from stisebench.cli import main as stise

RESULTS = Path(__file__).parent / "results"


def _call(argv: list[str], out: Path, tables_only: bool = False) -> float:
    """Run one ``stise shift`` (resumed when done before); its wall time (s), summed over the calls that worked.

    ``tables_only``: read the finished call's wall time and run nothing (its shift.json must be there).
    """
    timing = out / "wall.json"
    finished_before = (out / "shift.json").exists() and timing.exists()
    if tables_only:
        if not finished_before:
            raise SystemExit(f"--tables-only: {out} has no finished shift.json and wall.json; run without it")
        return json.loads(timing.read_text())["wall_s"]
    print("$ stise " + " ".join(argv), flush=True)
    start = time.perf_counter()
    if stise(argv) != 0:
        raise SystemExit(f"failed: stise {' '.join(argv)}")
    wall = json.loads(timing.read_text())["wall_s"] if timing.exists() else 0.0
    if not finished_before:
        wall += time.perf_counter() - start
        timing.write_text(json.dumps({"wall_s": round(wall, 1)}))
    return wall


def _figure(merged: dict, target: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from eval.report import draw_curve
    from eval.shift import curves

    drawn = curves(merged)
    cols = 4
    rows = -(-len(drawn) // cols)
    figure = Figure(figsize=(4.2 * cols, 3.0 * rows), dpi=90, layout="constrained")
    FigureCanvasAgg(figure)
    for i, curve in enumerate(drawn):
        ax = figure.add_subplot(rows, cols, i + 1)
        draw_curve(ax, curve)
        ax.set_ylim(0, 100)
        if i:
            ax.get_legend().remove()
    figure.savefig(target, metadata={"Software": None})


def write_results(result: dict, text: str, stem: str) -> None:
    """experiments/results/<stem>.json (the result), .md (`text`) and .png (the curves); `text` printed."""
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{stem}.json").write_text(json.dumps(result, indent=1))
    (RESULTS / f"{stem}.md").write_text(text)
    _figure(result, RESULTS / f"{stem}.png")
    print(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/shift-exp")
    ap.add_argument("--seeds", default="0,1,2", help="seeds of the nominal regime")
    ap.add_argument("--random-seeds", default="0", help="seeds of the randomised regime ('' skips it)")
    ap.add_argument("--severities", default="1,3,5")
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--recipe", choices=("default", "paper"), default="default",
                    help="StiseNet's and NO's training recipe (experiments/results/recipes.md)")
    ap.add_argument("--tables-only", action="store_true",
                    help="rebuild the merged tables and figure from the finished calls' shift.json, running nothing")
    args = ap.parse_args()
    out = Path(args.out)
    recipe = out / "train.json"
    recipe.parent.mkdir(parents=True, exist_ok=True)
    if not args.tables_only:  # the finished calls' own recipe stays
        recipe.write_text(json.dumps({"model": {"recipe": "paper"}} if args.recipe == "paper" else {}))
    common = ["--preset", "invariance", "--train-config", str(recipe), "--severities", args.severities, "--max-steps", str(args.max_steps),
              "--workers", str(args.workers), "--no-progress"]
    calls = [("nominal", args.seeds)] + ([("random", args.random_seeds)] if args.random_seeds else [])
    wall, merged = 0.0, None
    for regime, seeds in calls:
        folder = out / regime
        folder.mkdir(parents=True, exist_ok=True)
        if regime != "nominal" and not (folder / "test").exists():
            (folder / "test").symlink_to((out / "nominal" / "test").resolve())  # one test sweep for both
        wall += _call(["shift", "--train", regime, "--seeds", seeds, "--out", str(folder), *common], folder,
                      args.tables_only)
        result = json.loads((folder / "shift.json").read_text())
        if merged is None:
            merged = dict(result, seeds={regime: result["seeds"]})
        else:
            merged["regimes"] += result["regimes"]
            merged["seeds"][regime] = result["seeds"]
            for key in ("summary", "per_factor", "rows"):
                merged[key] += result[key]
    from eval.shift import sensitivity

    merged["sensitivity"] = sensitivity(merged)
    argv = [a for a in sys.argv[1:] if a != "--tables-only"]
    version = json.loads((out / "nominal" / "test" / "nominal" / "dataset.json").read_text())["generator_version"]
    merged.update(command="python experiments/shift.py " + " ".join(argv), wall_s=round(wall, 1),
                  machine=machine(), generator_version=version, recipe=json.loads(recipe.read_text()))
    from eval.shift import to_markdown

    text = to_markdown(dict(merged, seeds=[f"{r}: {s}" for r, s in merged["seeds"].items()]))
    text = text.replace("\n", f"\n\n`{merged['command']}`: {wall / 60:.1f} min on {merged['machine']}, generator "
                              f"{version}, {args.max_steps} predictor updates per model; StiseNet's and NO's "
                              f"recipe: {merged['recipe'].get('model', {}).get('recipe', 'default')} "
                              f"(`{recipe.read_text()}` as --train-config).\n", 1)
    write_results(merged, text, "shift")


if __name__ == "__main__":
    main()
