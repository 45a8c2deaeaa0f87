"""``stise demo``: the main job end to end on small defaults.

generate (demo preset) -> cluster -> pre-train the U-Net and train StiseNet, NA and a vision-only
NA (the same number of predictor updates each; the U-Net predicts their mask channel) -> sweeps of
three nuisance factors over the held-out surgeon's episodes, at severities beyond the training
data's random range -> robustness -> report. Every step is a
``stise`` verb (printed as it runs, so it can be rerun by hand); every step resumes, so an
interrupted demo continues where it stopped when run again.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from stisebench.common import CliError, write_resolved

#: (factor, severities): levels 3 and 5 lie beyond each factor's random range, which the models train on.
SWEEPS = (("light.intensity", "3,5"), ("camera.pose", "3,5"), ("image.noise", "3,5"))
#: The visual runs' mask channel: predicted by the U-Net from the RGB, so image factors reach it.
VISUAL_CONFIG = {"model": {"mask_channel": "unet"}}


def add_demo(sub) -> None:
    from stisenet.variants import BUDGET_UNITS

    p = sub.add_parser("demo", help="generate -> cluster -> train StiseNet and NA -> sweeps -> report",
                       description=__doc__.split("\n\n")[1])
    p.add_argument("--out", default="runs/demo", help="folder for everything (default runs/demo)")
    p.add_argument("--workers", type=int, default=2, help="generation worker processes (default 2)")
    p.add_argument("--max-steps", type=int, default=300,
                   help="budget of each training run, in --budget-unit (default 300)")
    p.add_argument("--budget-unit", choices=BUDGET_UNITS[::-1], default="p1",
                   help="p1: predictor updates, the same for StiseNet and NA (default); updates: every update")
    p.add_argument("--unet-steps", type=int, default=150, help="U-Net pre-training updates (default 150)")
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=run_demo)


def run_demo(args) -> int:
    from stisebench.cli import main

    out = Path(args.out)
    data, clusters = out / "data", out / "clusters"
    runs = {v: out / "runs" / v for v in ("stisenet", "na", "na-vis")}
    sweep_spec, visual = out / "sweep_spec.json", out / "visual.json"
    write_resolved(out, "demo", {k: v for k, v in vars(args).items() if k != "func"})
    visual.write_text(json.dumps(VISUAL_CONFIG))
    sweep_spec.write_text(json.dumps({"trials": {"surgeons": ["surgeon_e"]},
                                      "splits": {"by": "random", "val": 0.0, "test": 0.0}}))
    steps = [
        ["generate", "--preset", "demo", "--out", str(data), "--workers", str(args.workers)],
        ["cluster", "--data", str(data), "--out", str(clusters)],
        ["train", "--data", str(data), "--variant", "stisenet", "--out", str(runs["stisenet"]),
         "--max-steps", str(args.max_steps), "--budget-unit", args.budget_unit,
         "--pretrain-unet-steps", str(args.unet_steps), "--freeze-vis-trunk", "--config", str(visual),
         "--clusters", str(clusters / "clusters.json"), "--device", args.device],
        ["train", "--data", str(data), "--variant", "na", "--out", str(runs["na"]),
         "--max-steps", str(args.max_steps), "--budget-unit", args.budget_unit,
         "--unet", str(runs["stisenet"] / "unet.pt"), "--freeze-vis-trunk", "--config", str(visual),
         "--device", args.device],
        ["train", "--data", str(data), "--variant", "na", "--modalities", "vis", "--out", str(runs["na-vis"]),
         "--max-steps", str(args.max_steps), "--budget-unit", args.budget_unit,
         "--unet", str(runs["stisenet"] / "unet.pt"), "--freeze-vis-trunk", "--config", str(visual),
         "--device", args.device],
    ]
    for factor, severities in SWEEPS:
        steps.append(["sweep", "--preset", "demo", "--config", str(sweep_spec), "--factor", factor,
                      "--severities", severities, "--out", str(out / "sweeps" / factor), "--workers", str(args.workers)])
    steps += [
        ["robustness", "--runs", ",".join(str(r) for r in runs.values()),
         "--sweep", ",".join(str(out / "sweeps" / f) for f, _ in SWEEPS), "--out", str(out / "robustness")],
        ["report", str(out), "--out", str(out / "report.html")],
    ]
    t0 = time.time()
    for argv in steps:
        print(f"\n[demo {time.time() - t0:6.0f}s] stise {' '.join(argv)}", flush=True)
        rc = main(argv)
        if rc != 0:
            raise CliError(f"step 'stise {argv[0]}' failed (exit {rc}); fix it and rerun stise demo to continue")
    print(f"\n[demo {time.time() - t0:6.0f}s] done. Report: {(out / 'report.html').resolve()}")
    return 0
