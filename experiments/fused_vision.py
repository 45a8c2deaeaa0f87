"""Does the fused model read its images? Blanked kinematics (``kin_dropout``), and image sweeps that bite it.

A fused NA (vision, kinematics, events) trained on nominal data learns the state from its
kinematics alone: scored with every video frame black it loses nothing (experiments/results/vision.md),
so no image, light, camera or tissue factor can move it, and a robustness test bed cannot tell a
fused model that resists them from one that does not. ``kin_dropout`` (TrainConfig) blanks each
training window's kinematics and events with probability p, so that the images must carry the state
too. This experiment measures what it changes, with ``stise shift`` (:mod:`eval.shift`) on the
invariance preset:

- ``fused``: the vision-only NA (``na:vis``, the probe of experiments/sensitivity.py) and the fused NA,
  trained on nominal data;
- ``fused-kin-dropout``: the fused NA trained on the same data with ``{"kin_dropout": 0.5}``
  (it shares the first call's training data, U-Net and test sweep, linked into its folder).

Every model causal, ``--max-steps`` predictor updates (default 2400), 3 seeds, U-Net pre-trained for
300 updates (experiments/vision.py's) and predicting the mask channel, the trunk frozen. Scored on the
held-out surgeon_e's episodes (one per technique) at the nominal level and at severities 3 and 5 of the
:data:`FACTORS` (those that cost the vision-only probe at least 10 points, experiments/results/sensitivity.md)
and of the :data:`KIN_FACTORS`; then, per :data:`BLANKS`, with the video blanked (every frame black), with
the kinematics and events blanked (set to 0 after normalisation, as ``kin_dropout`` blanks a training
window), and at severity 5 of kinematics.noise with the video blanked. The three models' robustness is
scored per seed in one table, against the plain fused NA (the CE reference), so the CE rows compare the
two fused models directly; its mCE and mean perturbed accuracy cover all 12 factors.

    python experiments/fused_vision.py --out runs/fused-vision

Every step resumes when the script is run again. Writes experiments/results/fused_vision.{md,json,png}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from eval.seeds import machine
from shift import _call, write_results  # experiments/shift.py: one stise-shift call, the tables and curves
from vision import _blank_scores, _stat  # experiments/vision.py: scores with the video black; [mean, std]

#: The image, light, camera and tissue factors that bit the vision-only probe at generator 0.6.0, when
#: results/fused_vision.md was measured (sensitivity.md's history; 0.7.0's stronger levels add to them).
FACTORS = ("image.haze", "light.intensity", "tissue.color", "light.direction", "camera.pose", "camera.fov",
           "image.noise", "image.vignette", "image.jpeg", "light.color_temperature")
#: (call, TrainConfig fields, models trained); the second call reuses the first one's data.
CALLS = (("fused", {}, "na:vis,na"), ("fused-kin-dropout", {"kin_dropout": 0.5}, "na"))
DROPOUT_ROW = "na+kin_dropout"  # the second call's fused NA in the merged tables
#: The kinematic factors: what a fused model that reads its images could resist better.
KIN_FACTORS = ("kinematics.noise", "kinematics.bias")
#: Scores with inputs blanked: column -> (test dataset of the sweep, video black, model inputs set to 0).
#: The last asks where a fused model's resistance to kinematic noise comes from: its images, or not.
BLANKS = {"video blanked": ("nominal", True, ()), "kinematics blanked": ("nominal", False, ("kin", "evt")),
          "kinematics.noise s5, video blanked": ("kinematics.noise=s5", True, ())}
SHARED = ("test", "nominal/data", "nominal/unet")  # made by the first call, linked into the second's folder


def _runs(folder: Path, seed: int, models: str) -> dict[str, Path]:
    from eval.evaluate import run_name

    return {m: folder / "nominal" / f"seed-{seed}" / "runs" / "split-test" / run_name(m, "causal")
            for m in models.split(",")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/fused-vision")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--severities", default="3,5")
    ap.add_argument("--max-steps", type=int, default=2400)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--preset", default="invariance", help="the dataset preset (its split must hold out surgeons)")
    args = ap.parse_args()
    out = Path(args.out)
    seeds = [int(s) for s in args.seeds.split(",")]
    wall = 0.0
    for i, (name, fields, models) in enumerate(CALLS):
        folder = out / name
        (folder / "nominal").mkdir(parents=True, exist_ok=True)
        if i:
            for part in SHARED:
                if not (folder / part).exists():
                    (folder / part).symlink_to((out / CALLS[0][0] / part).resolve())
        config = folder / "train.json"
        config.write_text(json.dumps(fields))
        wall += _call(["shift", "--preset", args.preset, "--train", "nominal", "--models", models,
                       "--train-config", str(config), "--factors", ",".join(FACTORS + KIN_FACTORS), "--severities", args.severities,
                       "--seeds", args.seeds, "--max-steps", str(args.max_steps), "--unet-steps", "300",
                       "--workers", str(args.workers), "--out", str(folder), "--no-progress"], folder)

    from eval.robustness import evaluate_robustness
    from eval.shift import ROBUSTNESS_FILE, _robustness, aggregate, to_markdown
    from stisenet.data import open_dataset

    start = time.perf_counter()
    first, second = (out / c[0] for c in CALLS)
    sweep = first / "test"
    datasets = {d: list(open_dataset(sweep / d)) for d in {d for d, _, _ in BLANKS.values()} if (sweep / d).is_dir()}
    nominal = datasets["nominal"]
    blank_data = {name: datasets[d] for name, (d, _, _) in BLANKS.items() if d in datasets}  # each read once
    per_seed, blank = [], {row: {name: [] for name in blank_data} for row in ("na", DROPOUT_ROW)}
    for seed in seeds:
        runs = _runs(first, seed, CALLS[0][2]) | {DROPOUT_ROW: _runs(second, seed, "na")["na"]}
        per_seed.append(_robustness(out / f"seed-{seed}-{ROBUSTNESS_FILE}", runs, sweep, "na", "cpu", False,
                                    evaluate_robustness))
        for row, scores in blank.items():
            for name, trials in blank_data.items():
                _, video, inputs = BLANKS[name]
                scores[name].append(_blank_scores(runs[row], trials, video=video, blank=inputs)["accuracy"])
    wall += time.perf_counter() - start
    result = aggregate({"nominal": per_seed}, reference="na", severities=[int(s) for s in args.severities.split(",")],
                       seeds=seeds)
    result.update(max_steps=args.max_steps, budget_unit="p1", settings=["causal"], test_per_combination=1,
                  calls={name: fields for name, fields, _ in CALLS},
                  blank={row: {name: {"accuracy": _stat(v), "per_seed": [round(a, 2) for a in v]}
                               for name, v in scores.items()} for row, scores in blank.items()},
                  command="python experiments/fused_vision.py " + " ".join(sys.argv[1:]), wall_s=round(wall, 1),
                  machine=machine(), generator_version=json.loads((sweep / "nominal" / "dataset.json").read_text())
                  .get("generator_version"))
    clean = {r["model"]: r for r in result["summary"]}
    lines = ["", "## Does the fused NA read its images?", "",
             f"Accuracy on the {len(nominal)} nominal test episodes as they are, with every video frame black, and "
             f"with the kinematics and events set to 0 after normalisation; and on the episodes at severity 5 of "
             f"kinematics.noise with every video frame black (where swept; mean ± std over seeds {seeds}).", "",
             "| model | TrainConfig | accuracy | " + " | ".join(blank_data) + " |",
             "|---|---|---|" + "---|" * len(blank_data)]
    for row, fields in (("na", CALLS[0][1]), (DROPOUT_ROW, CALLS[1][1])):
        c = clean[row]
        lines.append(f"| {row} | `{json.dumps(fields)}` | {c['clean']:.1f} ± {c['clean_std']:.1f} | " + " | ".join(
            "{:.1f} ± {:.1f}".format(*result["blank"][row][name]["accuracy"]) for name in blank_data) + " |")
    text = to_markdown(dict(result, seeds=seeds)).replace(
        "# Train clean, test shifted", "# Does the fused model read its images? Blanked kinematics and image sweeps",
        1).replace("\n", f"\n\n`{result['command']}`: {wall / 60:.1f} min on {result['machine']}, generator "
                         f"{result['generator_version']}, {args.max_steps} predictor updates per model; "
                         f"`{DROPOUT_ROW}`: the fused NA trained with `kin_dropout` 0.5.\n", 1)
    text = text.rstrip("\n") + "\n" + "\n".join(lines) + "\n"
    write_results(result, text, "fused_vision")


if __name__ == "__main__":
    main()
