"""Does each factor bite? The test bed's own sensitivity, with probes trained long enough to read the scene.

``stise shift`` on the invariance preset with only the two probe models of
:data:`eval.shift.PROBES`: the vision-only NA (``na:vis``) for the image, light, camera, tissue and
instrument factors, the kinematics-only NA (``na:kin``) for the kinematic and style factors. Both
are causal, trained on nominal data (every factor off) for ``--max-steps`` updates (default 2400:
the vision-only NA reaches 68 % there, against 31 % at the 300 of experiments/shift.py,
experiments/results/vision.md), 3 seeds, and scored on the held-out surgeon_e's episodes (one per
technique) at the nominal level and at severities 1 to 5 of every factor. A factor bites when
severity 5 costs its probe at least ``eval.shift.BITE`` (10) points.

The data, the U-Net and the seed-0 probes are those of the ``stisebench-c`` suite's reference
(:mod:`eval.suite`: the same preset, test sweep, training split, probes and budget), so this run's
``--out`` can itself become the suite folder: ``stise suite build --out OUT --adopt`` checks that
its data is the suite's (this script's default severities, every factor) and finds every dataset
made, and ``stise suite reference --suite OUT`` reads seed 0's scores back (rewriting OUT's
shift.json, shift.md and curves.json with them: write this run's tables first). Links to its
folders do not do it: the runs' configs name the U-Net by its path, so runs reached through
another folder differ.

    python experiments/sensitivity.py --out runs/sensitivity

Every step resumes when the script is run again. The table goes to
experiments/results/sensitivity.{md,json} and the curves to experiments/results/sensitivity.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from eval.seeds import machine
from shift import _call, write_results  # experiments/shift.py: one stise-shift call, the tables and curves


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/sensitivity")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--severities", default="1,2,3,4,5")
    ap.add_argument("--max-steps", type=int, default=2400)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tables-only", action="store_true",
                    help="rebuild the tables and figure from the finished call's shift.json, running nothing")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    argv = ["shift", "--preset", "invariance", "--train", "nominal", "--models", "na:vis,na:kin", "--reference",
            "na:kin", "--seeds", args.seeds, "--severities", args.severities, "--max-steps", str(args.max_steps),
            "--workers", str(args.workers), "--out", str(out), "--no-progress"]
    wall = _call(argv, out, args.tables_only)
    from eval.shift import to_markdown

    result = json.loads((out / "shift.json").read_text())
    version = json.loads((out / "test" / "nominal" / "dataset.json").read_text())["generator_version"]
    command = "python experiments/sensitivity.py " + " ".join(a for a in sys.argv[1:] if a != "--tables-only")
    result.update(command=command, wall_s=round(wall, 1), machine=machine(),
                  generator_version=version)
    n = sum(r["bites"] for r in result["sensitivity"])
    text = to_markdown(result).replace(
        "# Train clean, test shifted", "# Does each factor bite? Probes trained on nominal data", 1).replace(
        "\n", f"\n\n`{command}`: {wall / 60:.1f} min on {result['machine']}, generator {version}, "
              f"{result['max_steps']} updates per probe. {n} of {len(result['sensitivity'])} factors bite.\n", 1)
    write_results(result, text, "sensitivity")


if __name__ == "__main__":
    main()
