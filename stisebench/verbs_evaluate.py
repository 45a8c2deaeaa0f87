"""``stise evaluate``: train and score models under a protocol (Tables III/IV).

``--models`` picks this project's variants (``--models ''``: none); ``--model MODULE:FACTORY``
(repeatable, or comma-separated) adds outside models: MODULE is a ``.py`` file or an importable
module, and ``FACTORY(train_trials)`` is called once per split with that split's training trials
(a list of :class:`stisenet.trial.Trial`) and returns a :class:`eval.predictor.Predictor`, scored
on the split's test trials like the trained runs (docs/predictors.md). A bad factory, or a
predictor's unusable output, stops the verb before the first run trains.

``--protocol louo`` / ``loso`` on ``jigsaws:PATH`` read the release's split files
(``Experimental_setup/<Task>/.../GestureRecognition/{UserOut,SuperTrialOut}``, looked for beside
and above the task folder; :mod:`stisenet.jigsaws`) where they exist and compute the splits from
the trials present otherwise; ``--split-files require`` / ``ignore`` insist on the files or skip
them. The verb prints where its splits came from before training. ``--kin-source psm|all`` picks
the kinematic inputs of every run (TrainConfig.kin_source), ``--kin-frame recorded|camera`` their
frame (TrainConfig.kin_frame).

Budget. ``--max-steps N`` is every run's budget in ``--budget-unit``: ``p1`` (default), N
predictor (P1) updates for every model, so StiseNet and NO, which spend most updates on their
adversaries, make as many predictor updates as NA and the baselines; ``updates``, N updates of
any kind. ``--val-every`` counts in the same unit.

Validation and early stopping. ``--val-fraction F`` holds out that share of each split's training
trials (never its test trials; a draw seeded by ``--seed`` and the split's name, at least one) to
validate on every ``--val-every`` (with ``--seeds``, drawn by each seed); each run is then scored
with its best checkpoint.
``--patience N`` also stops a run after N validations without a better accuracy.

Co-training. ``--cotrain URI [--real-share F]`` trains every run of this project's models on its
split's training trials mixed with URI's trials (every split), relabelled into the data's states,
so that about F (default 0.5) of the trial seconds are the split's (as ``stise train --cotrain``;
:func:`eval.evaluate.evaluate`). Validation and test trials stay the split's own.

Seeds. One run's held-out score is a draw (experiments/results/seeds.md: 10 to 20 points between
seeds on the held-out technique). ``--seeds 0,1,2,3,4`` trains every run once per seed into
``OUT/seed-<s>/`` (the splits stay those of ``--seed``) and writes the tables over seeds
(:mod:`eval.seeds`): mean ± std and the 95 % interval per model, and each model's paired accuracy
difference from ``--reference`` (default ``na``, else the first model) with its interval. Rerunning
with more seeds reuses the finished ones.
"""

from __future__ import annotations

from pathlib import Path

from stisebench.common import CliError, guard_output, load_config, parse_list, run_has_checkpoint, write_resolved


def add_evaluate(sub) -> None:
    from eval.protocols import PROTOCOLS, SPLIT_FILES
    from stisebench.verbs_train import add_cotrain_arguments, add_kin_arguments
    from stisenet.variants import BUDGET_UNITS, VARIANTS, describe

    p = sub.add_parser("evaluate", help="train and score models under a protocol (the paper's Tables III/IV)",
                       description="For every split of the protocol, model and setting: train with the same "
                                   "budget, predict the test trials, score them; write results.json and "
                                   "results.md. Rerunning resumes finished and interrupted runs.")
    p.add_argument("--data", required=True, help="dataset folder or jigsaws:PATH")
    p.add_argument("--protocol", required=True, choices=list(PROTOCOLS),
                   help="; ".join(f"{name}: {what}" for name, what in PROTOCOLS.items()))
    p.add_argument("--models", default=",".join(VARIANTS),
                   help=f"comma-separated variants: {describe()} (default all of them); a variant may name its own "
                        "inputs after a colon: na:vis, na:kin+evt")
    p.add_argument("--model", action="append", default=[],
                   help="an outside model as MODULE:FACTORY (a .py file or importable module); "
                        "FACTORY(train_trials) returns a Predictor (docs/predictors.md); repeatable")
    p.add_argument("--settings", default="non-causal,causal", help="causal and/or non-causal")
    p.add_argument("--split-files", choices=SPLIT_FILES, default="auto",
                   help="louo/loso on jigsaws:PATH: use the release's Experimental_setup split files where "
                        "found, else compute the splits from the trials present (auto, default); insist on "
                        "the files (require); always compute (ignore)")
    p.add_argument("--k", type=int, default=5, help="folds for --protocol kfold")
    p.add_argument("--factor", help="nuisance key for held_out_nuisance, e.g. light.intensity")
    p.add_argument("--test-range", help="low,high of --factor held out for testing")
    p.add_argument("--modalities", help="inputs of the StiseNet rows, e.g. vis,kin,evt (default: what the data has)")
    p.add_argument("--config", help="TrainConfig JSON shared by every run")
    add_kin_arguments(p)
    add_cotrain_arguments(p)
    p.add_argument("--max-steps", type=int, default=500, help="every run's budget, in --budget-unit (default 500)")
    p.add_argument("--budget-unit", choices=BUDGET_UNITS[::-1], default="p1",
                   help="p1: predictor updates, equal across variants (default); updates: every update")
    p.add_argument("--val-fraction", type=float, default=0.0,
                   help="share of each split's training trials to validate on (default 0: no validation)")
    p.add_argument("--val-every", type=int, help="validate every N, in --budget-unit (default: the config's; 0: "
                   "at the end only)")
    p.add_argument("--patience", type=int,
                   help="stop a run after N validations without a better accuracy (needs --val-fraction)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0, help="seed of the splits and, without --seeds, of every run")
    p.add_argument("--seeds", help="train every run once per seed (comma-separated, e.g. 0,1,2,3,4) and report "
                   "mean ± std, 95 %% intervals and paired differences over seeds")
    p.add_argument("--reference", help="with --seeds: the model the others are paired against (default na, else "
                   "the first model)")
    p.add_argument("--out", required=True)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_evaluate)


def _any_run_checkpoint(out: Path) -> bool:
    """Whether one of the protocol's runs has a checkpoint (then the folder is resumable work, and kept)."""
    return any(run_has_checkpoint(run) for runs in [out / "runs", *out.glob("seed-*/runs")] if runs.is_dir()
               for split in runs.iterdir() for run in split.glob("*"))


@guard_output(keep=_any_run_checkpoint)  # bad data: no half-made output folder
def _evaluate(args) -> int:
    from eval.evaluate import evaluate, parse_model
    from eval.predictor import check_signature, load_factory, spec_name, unique_names
    from eval.protocols import make_splits
    from stisenet.data import open_dataset
    from stisenet.plan import (cotraining_share, cotraining_trials, dataset_image_side, default_image_size,
                               default_modalities)
    from stisenet.train import TrainConfig
    from stisenet.variants import VARIANTS

    models = [m for m in args.models.split(",") if m]
    specs = [spec for item in args.model for spec in parse_list(item, str)]
    try:
        for m in models:
            parse_model(m)
    except ValueError as e:
        raise CliError(f"--models: {e}") from None
    if not (models or specs):
        raise CliError(f"--models {args.models!r}: use a comma-separated subset of {','.join(VARIANTS)} "
                       "(or give --model MODULE:FACTORY)")
    seeds = _seeds(args.seeds)
    names = unique_names([spec_name(spec) for spec in specs])
    taken = sorted(set(names) & set(models))
    if taken:
        raise CliError(f"--model: {', '.join(taken)} is also a variant's name; rename the file or module")
    if args.reference is not None and seeds is None:
        raise CliError("--reference pairs models over seeds; give --seeds too (e.g. --seeds 0,1,2,3,4)")
    if args.reference is not None and args.reference not in [*models, *names]:
        raise CliError(f"--reference {args.reference}: not one of the models evaluated "
                       f"({', '.join([*models, *names])})")
    factories = {n: load_factory(spec) for n, spec in zip(names, specs)}
    for spec, factory in zip(specs, factories.values()):
        check_signature(factory, f"--model {spec!r}", [])  # before the data is read
    trials = list(open_dataset(args.data))
    if not trials:
        raise CliError(f"{args.data} holds no trials")
    share = cotraining_share(args.cotrain, args.real_share)
    if args.cotrain is not None and not models:
        raise CliError(f"--cotrain {args.cotrain}: it mixes the training trials of this project's models, and "
                       "--models names none (outside --model predictors train on the split's trials alone); "
                       "give --models too or drop --cotrain")
    settings = [s for s in args.settings.split(",") if s]
    test_range = parse_list(args.test_range)
    if test_range is not None and len(test_range) != 2:
        raise CliError("--test-range takes low,high")
    splits = make_splits(trials, args.protocol, k=args.k, seed=args.seed, factor=args.factor,
                         test_range=tuple(test_range) if test_range else None, split_files=args.split_files)
    d = load_config(args.config)
    d.setdefault("seed", args.seed)
    for key in ("kin_source", "kin_frame"):
        if getattr(args, key) is not None:
            d[key] = getattr(args, key)
    for key in ("val_every", "patience"):
        value = getattr(args, key)
        if value is not None and value < 0:
            raise CliError(f"--{key.replace('_', '-')} is {value}; use an integer >= 0")
        if value is not None:
            d[key] = value
    if not 0 <= args.val_fraction < 1:
        raise CliError(f"--val-fraction is {args.val_fraction}; use a number in [0, 1) (0: no validation)")
    if args.max_steps < 0:
        raise CliError(f"--max-steps is {args.max_steps}; use an integer >= 0")
    cotrain = None
    if args.cotrain is not None:  # after the checks that need no data: a typo costs no dataset read
        cotrain = {"data": args.cotrain, "real_share": share,
                   "trials": cotraining_trials(args.cotrain, list(trials[0].state_names), share)}
    mixed = trials + (cotrain["trials"] if cotrain else [])  # the inputs every run's training trials offer
    if args.modalities or "modalities" not in d.get("model", {}):
        d.setdefault("model", {})["modalities"] = args.modalities or ",".join(default_modalities(mixed))
    reads_images = "vis" in str(d["model"]["modalities"]) or any(
        "vis" in m.partition(":")[2] for m in models)
    if reads_images and "image_size" not in d["model"] and not args.data.startswith("jigsaws:"):
        d["model"]["image_size"] = default_image_size(d["model"], dataset_image_side(args.data))  # as stise train
    base = TrainConfig.from_dict(d | {"budget_unit": args.budget_unit})
    if base.patience > 0 and args.val_fraction == 0:
        raise CliError(f"--patience {base.patience} (early stopping) needs validation trials; give --val-fraction")
    out = Path(args.out)
    sources = list(dict.fromkeys(s.source for s in splits))
    print(f"{args.protocol}: {len(splits)} splits ({', '.join(s.name for s in splits)}), {'; '.join(sources)}",
          flush=True)
    common = dict(models=models, settings=settings, max_steps=args.max_steps, budget_unit=args.budget_unit,
                  val_fraction=args.val_fraction, device=args.device, progress=not args.no_progress,
                  protocol=args.protocol, predictors=factories, cotrain=cotrain)
    if seeds is None:
        result = evaluate(trials, splits, base, out, **common)
    else:
        from eval.seeds import evaluate_seeds

        result = evaluate_seeds(trials, splits, base, out, seeds, reference=args.reference, **common)
    write_resolved(out, "evaluate", {k: v for k, v in vars(args).items() if k != "func"} | {"train": base.to_dict()})
    print((out / "results.md").read_text())
    return 0 if result else 1


def _seeds(text: str | None) -> list[int] | None:
    """``--seeds``: distinct integers >= 0, comma-separated; None when not given."""
    if text is None:
        return None
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise CliError(f"--seeds {text!r}: give comma-separated integers, e.g. 0,1,2,3,4") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise CliError(f"--seeds {text!r}: give distinct integers >= 0, e.g. 0,1,2,3,4")
    return seeds
