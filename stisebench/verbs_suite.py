"""``stise suite``: the fixed, versioned benchmark suite (:mod:`eval.suite`).

``build`` writes a suite's frozen data (test sweep at every factor × severity plus nominal, and
the nominal training split); ``reference`` trains the reference probes on the training split and
stores their errors with the suite (not needed for a version this project ships a reference
for); ``score`` scores trained runs and outside models (``--model MODULE:FACTORY``,
docs/predictors.md) on it and writes a leaderboard. Each resumes when rerun.
"""

from __future__ import annotations

from pathlib import Path

from stisebench.common import CliError, write_resolved


def add_suite(sub) -> None:
    from eval.suite import SUITES

    p = sub.add_parser("suite", help="the fixed benchmark suite: build it, make its reference, score models on it",
                       description=__doc__.split("\n\n")[1])
    what = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    b = what.add_parser("build", help="build (or finish) a suite's data")
    b.add_argument("--name", default="stisebench-c", choices=list(SUITES), help="the suite (default stisebench-c)")
    b.add_argument("--out", required=True, help="the suite's folder (new, empty, or this suite's)")
    b.add_argument("--workers", type=int, default=1, help="generation worker processes (default 1)")
    b.add_argument("--adopt", action="store_true",
                   help="--out is a `stise shift` run with the suite's settings (as experiments/sensitivity.py "
                        "makes): take its data as the suite's, checked, and generate only what it lacks")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(func=_build)
    r = what.add_parser("reference", help="train the reference probes on the training split and store their errors")
    r.add_argument("--suite", required=True, help="a built suite's folder")
    r.add_argument("--device", default="cpu")
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(func=_reference)
    s = what.add_parser("score", help="score runs and outside models on a suite: a leaderboard")
    s.add_argument("--suite", required=True, help="a built suite's folder (with its reference.json)")
    s.add_argument("--runs", help="comma-separated training run folders")
    s.add_argument("--model", action="append",
                   help="an outside model as MODULE:FACTORY (docs/predictors.md); repeatable or comma-separated")
    s.add_argument("--out", required=True, help="output folder (leaderboard.md, leaderboard.json, robustness.json)")
    s.add_argument("--device", default="cpu")
    s.add_argument("--batch-size", type=int, default=64, help="windows per forward pass (default 64)")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=_score)


def _build(args) -> int:
    from eval.suite import build_suite, read_suite

    if args.workers < 1:
        raise CliError(f"--workers is {args.workers}; use a positive integer")
    out = build_suite(args.name, args.out, workers=args.workers, progress=not args.no_progress, adopt=args.adopt)
    m = read_suite(out)
    sizes = m["sizes"]
    print(f"suite: {out} ({m['name']} {m['version']}): {sizes['test_datasets']} test datasets of "
          f"{sizes['test_episodes_per_dataset']} episode(s), {sizes['train_episodes']} training episodes, "
          f"{sizes['bytes'] / 2**20:.0f} MiB")
    if not (Path(out) / "reference.json").is_file():
        print(f"no stored reference for this version: make it with `stise suite reference --suite {out}`")
    return 0


def _reference(args) -> int:
    from eval.suite import make_reference

    ref = make_reference(args.suite, device=args.device, progress=not args.no_progress)
    print(f"reference: {Path(args.suite) / 'reference.json'} ({ref['model']})")
    return 0


def _score(args) -> int:
    from eval.suite import leaderboard_markdown, read_reference, score_suite, write_leaderboard
    from stisebench.verbs_eval import check_factories, load_predictors, model_inputs, torch_device

    read_reference(args.suite)  # a finished suite with its reference, before any model is loaded
    if args.batch_size < 1:
        raise CliError(f"--batch-size is {args.batch_size}; use a positive integer")
    runs, specs, names = model_inputs({"runs": args.runs, "model": args.model})
    factories = check_factories(specs)
    device = torch_device(args.device)
    models = load_predictors(runs, specs, factories, names, device)
    board = score_suite(args.suite, models, device=device, batch_size=args.batch_size, progress=not args.no_progress)
    target = write_leaderboard(board, args.out)
    write_resolved(Path(args.out), "suite-score", {"suite": str(Path(args.suite).resolve()),
                                                   "runs": [str(r.resolve()) for r in runs], "model": specs})
    print(leaderboard_markdown(board))
    print(f"leaderboard: {target}")
    return 0
