"""Vision that carries the surgical state: a vision-only NA on nominal data, one change at a time.

Data: the ``invariance`` preset (45 short sutures, 3 techniques x 5 surgeons x 3, 64x64) with every
nuisance factor at its nominal value (``"nuisance": {"*": "default"}``). Protocol: the dataset's
own split (``stise evaluate --protocol dataset``): train on surgeons a-d, test on the held-out
surgeon_e (9 trials). Every run: causal NA reading the images only (``na:vis``), visual trunk
initialised from a segmentation U-Net pre-trained on the training surgeons (300 updates) and kept
frozen (its features cached: the CPU budget), ``--max-steps`` predictor updates, 3 seeds.

The steps are cumulative, in a fixed order; every step is reported (none is dropped on its test
score):

1. ``paper``: the deepest U-Net map averaged over space (``vis_grid`` 1), raw features, the
   data's true masks as the mask channel;
2. ``grid``: the map average-pooled to a 4 x 4 grid instead, which keeps where things are;
3. ``norm``: the pooled features layer-normalised before the visual LSTM;
4. ``unet-mask``: the mask channel predicted by the U-Net from the RGB (``mask_channel: unet``),
   as on real video and as a nuisance sweep needs (a true mask ignores every image factor);
5. ``longer``: 4x the predictor updates;
6. ``longer-8x``: 8x the predictor updates (at 4x the vision-only model still gained 15 points over
   1x, so the budget, not the read-out, was what bound it last).

Then, with the last step's model settings and the base budget (``--max-steps``: the kinematic
attention encoder makes an update far dearer than the cached visual features do), the
kinematics-only and the fused NA are trained too, and the fused NA is scored again with its video
blanked (every frame black), which shows how much of its accuracy the images carry.

    python experiments/vision.py --out runs/vision

Rerunning resumes every evaluation; OUT/results.{json,md} are rewritten and copied to
experiments/results/vision.*.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from eval.seeds import machine
from stisebench.cli import main as stise

#: (name, what changes, StiseNetConfig fields added to the model so far, budget multiplier).
STEPS: list[tuple[str, str, dict, int]] = [
    ("paper", "spatial mean of the deepest U-Net map, raw features, the data's true masks",
     {"vis_grid": 1, "vis_norm": False, "mask_channel": "input"}, 1),
    ("grid", "the deepest map average-pooled to a 4 x 4 grid", {"vis_grid": 4}, 1),
    ("norm", "pooled features layer-normalised before the visual LSTM", {"vis_norm": True}, 1),
    ("unet-mask", "the mask channel predicted by the U-Net from the RGB", {"mask_channel": "unet"}, 1),
    ("longer", "4x the predictor updates", {}, 4),
    ("longer-8x", "8x the predictor updates", {}, 8),
]
INPUT_MODELS = ("na:kin", "na")  # trained beside the last step, at the base budget
METRICS = ("accuracy", "edit", "f1@10", "f1@25", "f1@50")
NOMINAL = {"nuisance": {"*": "default"}}


def _run(argv: list[str]) -> None:
    print("$ stise " + " ".join(argv), flush=True)
    if stise(argv) != 0:
        raise SystemExit(f"failed: stise {' '.join(argv)}")


def _evaluate(data: Path, out: Path, config: dict, models, steps: int, seed: int) -> tuple[dict, float]:
    """One ``stise evaluate`` (resumed when done before) and its wall time (s), kept from the call that finished it."""
    out.parent.mkdir(parents=True, exist_ok=True)
    timing, cfg = out.parent / f"{out.name}.wall.json", out.parent / f"{out.name}.config.json"
    cfg.write_text(json.dumps(config, indent=1))
    finished_before = (out / "results.json").exists() and timing.exists()
    start = time.perf_counter()
    _run(["evaluate", "--data", str(data), "--protocol", "dataset", "--models", ",".join(models),
          "--settings", "causal", "--max-steps", str(steps), "--seed", str(seed), "--config", str(cfg),
          "--out", str(out), "--no-progress"])
    wall = json.loads(timing.read_text())["wall_s"] if timing.exists() else 0.0
    if not finished_before:
        wall += time.perf_counter() - start
        timing.write_text(json.dumps({"wall_s": round(wall, 1)}))
    return json.loads((out / "results.json").read_text()), wall


def _rows(result: dict, table: str = "causal") -> dict[str, dict]:
    return {r["model"]: r for t in result["tables"] if t["setting"] == table for r in t["rows"]}


def _stat(values) -> list[float]:
    return [round(float(np.mean(values)), 2), round(float(np.std(values)), 2)]


def _blanked(trial):
    """The trial with every video frame black (RGB 0) and every mask pixel background (0)."""
    shape = trial.rgb.shape
    return dataclasses.replace(trial, rgb_loader=lambda: np.zeros(shape, np.uint8),
                               mask_loader=lambda: np.zeros(shape[:3], np.uint8))


def _blank_scores(run_dir: Path, trials, *, video: bool = True, blank: tuple[str, ...] = ()) -> dict:
    """The run's scores on ``trials`` with their video blanked (:func:`_blanked`; unless ``video`` is
    False) and the model inputs ``blank`` set to 0 (:class:`eval.predictor.RunPredictor`'s ``blank``)."""
    from eval.evaluate import score_predictor
    from eval.predictor import RunPredictor
    from stisenet.run import load_run

    trials = [_blanked(t) for t in trials] if video else list(trials)
    return score_predictor(RunPredictor(load_run(run_dir), blank=blank), trials, run_dir.name)


def _measure(result: dict, data: Path, folder: Path, config: dict, models, steps: int, seeds) -> tuple[dict, dict]:
    """Evaluate ``models`` for every seed under ``folder``; per model and metric [mean, std] over seeds,
    windowed and streamed. Adds the wall time to ``result``."""
    runs = []
    for seed in seeds:
        res, wall = _evaluate(data, folder / f"seed-{seed}", config, models, steps, seed)
        runs.append(res)
        result["wall_s"] += wall
    return tuple({m: {k: _stat([_rows(r, table)[m][k] for r in runs]) for k in METRICS} for m in models}
                 for table in ("causal", "causal (stream)"))


def _markdown(result: dict) -> str:
    lines = ["# Vision that carries the state: vision-only NA on nominal data", "", f"`{result['command']}`", "",
             f"Data: {result['data']}. Held-out surgeon_e (9 trials), causal NA, {result['max_steps']} predictor "
             f"updates per run (x the step's multiplier), seeds {result['seeds']}; mean ± std over seeds of the "
             f"per-trial mean. Windowed reading (the paper's); the streamed reading is in results.json. "
             f"Wall time {result['wall_s'] / 60:.1f} min on {result['machine']}.", "",
             "| step | change | P1 updates | vision-only NA accuracy | edit | F1@10 | F1@50 |", "|---|---|---|---|---|---|---|"]
    for step in result["steps"]:
        c = step["summary"]["na:vis"]
        lines.append(f"| {step['name']} | {step['change']} | {step['max_steps']} | " + " | ".join(
            f"{c[m][0]:.1f} ± {c[m][1]:.1f}" for m in ("accuracy", "edit", "f1@10", "f1@50")) + " |")
    final = result.get("final")
    if final:
        lines += ["", f"## Kinematics and fused inputs, the last step's settings ({final['max_steps']} P1 updates "
                  "each)", "", "| model | accuracy | edit | F1@10 | F1@50 |", "|---|---|---|---|---|"]
        for model, c in final["summary"].items():
            lines.append(f"| {model} | " + " | ".join(f"{c[m][0]:.1f} ± {c[m][1]:.1f}"
                                                        for m in ("accuracy", "edit", "f1@10", "f1@50")) + " |")
        lines += ["", "How much the fused NA reads its images: the same runs scored with the video blanked "
                  "(every frame black) reach "
                  f"{final['blank']['accuracy'][0]:.1f} ± {final['blank']['accuracy'][1]:.1f} % against "
                  f"{final['summary']['na']['accuracy'][0]:.1f} ± {final['summary']['na']['accuracy'][1]:.1f} % "
                  "with it."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/vision")
    ap.add_argument("--max-steps", type=int, default=600, help="predictor updates of every run (before a step's multiplier)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--unet-steps", type=int, default=300)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    out, seeds = Path(args.out), [int(s) for s in args.seeds.split(",")]
    out.mkdir(parents=True, exist_ok=True)
    result = {"data": "invariance preset, nominal", "max_steps": args.max_steps, "seeds": seeds, "steps": [],
              "wall_s": 0.0, "machine": machine(),
              "command": "python experiments/vision.py " + " ".join(sys.argv[1:])}
    spec, data, unet = out / "nominal.json", out / "data", out / "unet"
    spec.write_text(json.dumps(NOMINAL))
    start = time.perf_counter()
    _run(["generate", "--preset", "invariance", "--config", str(spec), "--out", str(data),
          "--workers", str(args.workers), "--no-progress"])
    _run(["train", "--data", str(data), "--variant", "na", "--modalities", "vis", "--max-steps", "0",
          "--pretrain-unet-steps", str(args.unet_steps), "--out", str(unet), "--no-progress"])
    result["wall_s"] += time.perf_counter() - start
    base = {"unet_init": str((unet / "unet.pt").resolve()), "freeze_vis_trunk": True}
    model: dict = {}
    for name, change, delta, factor in STEPS:
        model = {**model, **delta}
        steps = args.max_steps * factor
        summary, stream = _measure(result, data, out / name, {**base, "model": model}, ("na:vis",), steps, seeds)
        result["steps"].append({"name": name, "change": change, "model": dict(model), "max_steps": steps,
                                "summary": summary, "stream": stream})
    summary, stream = _measure(result, data, out / "inputs", {**base, "model": model}, INPUT_MODELS,
                               args.max_steps, seeds)
    from stisenet.data import open_dataset

    test = list(open_dataset(data, split="test"))
    blank = [_blank_scores(out / "inputs" / f"seed-{seed}" / "runs" / "split-test" / "na-causal", test)
             for seed in seeds]
    result["final"] = {"max_steps": args.max_steps, "summary": summary, "stream": stream,
                       "blank": {k: _stat([b[k] for b in blank]) for k in METRICS}}
    text = _markdown(result)
    (out / "results.json").write_text(json.dumps(result, indent=1))
    (out / "results.md").write_text(text)
    results_dir = Path(__file__).parent / "results"
    (results_dir / "vision.json").write_text(json.dumps(result, indent=1))
    (results_dir / "vision.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
