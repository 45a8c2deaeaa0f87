"""``stise shift``: train clean, test shifted (:mod:`eval.shift`).

Trains every model on nominal data (``--train nominal``, the default) and/or on randomised data
(``--train random``: domain randomisation), each with the same budget in P1 updates, and scores
them on held-out surgeons' episodes with one factor at a time shifted to severities 1..5:
accuracy, CE, mCE and relative mCE against the NA reference, per factor, severity and model,
mean ± std over ``--seeds``. Rerunning the same command resumes.

The visual models start from a U-Net pre-trained on the training data (``--unet-steps``), keep
its trunk frozen (``--train-vis-trunk`` trains it) and, by default, read the mask channel that
U-Net predicts from the RGB (``--mask-channel unet``), so a shift of the images reaches them
through the mask as it would on real video.
"""

from __future__ import annotations

from pathlib import Path

from stisebench.common import CliError, load_config, parse_list, write_resolved


def add_shift(sub) -> None:
    from eval.shift import DEFAULT_MODELS
    from generators.presets import PRESETS
    from stisenet.config import MASK_CHANNELS
    from stisenet.variants import BUDGET_UNITS

    p = sub.add_parser("shift", help="train clean, test shifted: every factor x severity x model, CE and mCE",
                       description=__doc__.split("\n\n")[1])
    p.add_argument("--preset", choices=list(PRESETS), help="start from a shipped spec (invariance: made for this)")
    p.add_argument("--config", help="dataset spec (JSON); merged over --preset")
    p.add_argument("--out", required=True)
    p.add_argument("--train", default="nominal", help="training regimes: nominal and/or random (default nominal)")
    p.add_argument("--models", default=",".join(DEFAULT_MODELS),
                   help=f"models, as for stise evaluate (default {','.join(DEFAULT_MODELS)})")
    p.add_argument("--reference", help="the CE reference model (default na, else the first NA model)")
    p.add_argument("--factors", help="factors to shift (default every factor)")
    p.add_argument("--severities", default="1,2,3,4,5", help="severities to test at (default 1,2,3,4,5)")
    p.add_argument("--seeds", default="0", help="training seeds (default 0; e.g. 0,1,2)")
    p.add_argument("--settings", default="causal", help="causal and/or non-causal (default causal)")
    p.add_argument("--test-episodes", type=int, default=1,
                   help="held-out episodes per technique and test surgeon (default 1)")
    p.add_argument("--train-config", help="TrainConfig JSON shared by every run")
    p.add_argument("--max-steps", type=int, default=300, help="every run's budget, in --budget-unit (default 300)")
    p.add_argument("--budget-unit", choices=BUDGET_UNITS[::-1], default="p1",
                   help="p1: predictor updates, equal across models (default); updates: every update")
    p.add_argument("--unet-steps", type=int, default=150, help="U-Net pre-training updates (default 150)")
    p.add_argument("--mask-channel", choices=MASK_CHANNELS,
                   help="the visual models' mask channel: predicted by the U-Net (default) or the data's masks")
    p.add_argument("--train-vis-trunk", action="store_true", help="train the visual trunk instead of freezing it")
    p.add_argument("--workers", type=int, default=1, help="generation worker processes (default 1)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_shift)


def _shift(args) -> int:
    from eval.shift import base_config, check_shift, held_out_spec, run_shift
    from generators.spec import load_spec

    if args.config is None and args.preset is None:
        raise CliError("give a spec with --config FILE or --preset (invariance is made for this protocol)")
    for flag in ("max_steps", "unet_steps", "test_episodes", "workers"):
        value = getattr(args, flag)
        if value < (1 if flag in ("test_episodes", "workers") else 0):
            raise CliError(f"--{flag.replace('_', '-')} is {value}; use a "
                           f"{'positive' if flag in ('test_episodes', 'workers') else 'non-negative'} integer")
    spec = load_spec(args.config, args.preset)
    models = [m for m in args.models.split(",") if m]
    regimes = [r for r in args.train.split(",") if r]
    settings = [s for s in args.settings.split(",") if s]
    factors = [f for f in args.factors.split(",") if f] if args.factors is not None else None
    severities, seeds = parse_list(args.severities, int), parse_list(args.seeds, int)
    try:
        check_shift(models, regimes, severities, seeds, factors, args.reference, settings)
    except ValueError as e:
        raise CliError(str(e)) from None
    held_out_spec(spec)  # the spec must hold out surgeons
    base = base_config(spec, load_config(args.train_config), mask_channel=args.mask_channel,
                       train_vis_trunk=args.train_vis_trunk, budget_unit=args.budget_unit)
    out = Path(args.out)
    write_resolved(out, "shift", {k: v for k, v in vars(args).items() if k != "func"} | {"train": base.to_dict()})
    run_shift(spec, out, base, models=models, regimes=regimes, factors=factors, severities=severities, seeds=seeds,
              settings=settings, max_steps=args.max_steps, budget_unit=args.budget_unit, unet_steps=args.unet_steps,
              test_per_combination=args.test_episodes, reference=args.reference, workers=args.workers,
              device=args.device, progress=not args.no_progress)
    print((out / "shift.md").read_text())
    return 0
