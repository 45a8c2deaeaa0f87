"""``stise train``: train StiseNet (or an ablation) on a dataset of ours or on JIGSAWS.

::

    stise train --data DATASET --variant stisenet --out RUN [--max-steps N] [--budget-unit updates|p1]
                [--val-every N] [--patience N] [--device cpu|cuda]
                [--causal | --non-causal] [--modalities vis,kin,evt] [--config TRAIN.json]
                [--unet UNET.pt | --pretrain-unet-steps N] [--freeze-vis-trunk]
                [--clusters CLUSTERS.json] [--train-split train] [--val-split val]
                [--seed N] [--batch-size N] [--image-size S] [--num-workers N] [--kin-source psm|all]
                [--kin-frame recorded|camera] [--cotrain URI [--real-share F]] [--no-progress]

Every check and every resolved setting is :func:`stisenet.plan.plan_training`'s (the flags are
its arguments); this verb parses the flags, calls it, runs the plan and prints the outcome.

Data. A dataset of ours trains on its split ``train`` (``--train-split``) and validates on
``val`` when that split has episodes (``--val-split`` names another, ``--val-split none``
switches validation off). ``jigsaws:PATH`` trains on every trial of the task folder, without
validation (JIGSAWS has no stored splits; evaluation protocols live in ``eval``).

Co-training. ``--cotrain URI`` trains on a second dataset's trials (all its splits) beside the
training trials, relabelled into their state vocabulary through the native -> JIGSAWS map (states
with no gesture are left unlabelled), one side repeated so that about ``--real-share`` (default
0.5) of the trial seconds, hence of the sampled windows, are the training trials';
``train.config.json`` records the share reached and the repeat counts. At a share of 0.5, a run
samples as many real windows as one without co-training when its ``--max-steps`` is twice the
other's. ``stise finetune`` takes both flags too.

Modalities. Default: ``vis,kin,evt`` for a dataset of ours with images, ``kin,evt`` without,
``kin`` for JIGSAWS (it logs no events). A modality the data lacks is an error. Images are
resized to ``model.image_size``; unless ``--image-size`` or the config sets it, that is the
dataset's own frame side (the smaller one, rounded down to a multiple of ``2**(vis_depth-1)``),
at most 256 (the paper's size). The mask channel is the dataset's own mask in the paper's
classes (:mod:`stisenet.windows`).

Config. ``--config`` holds a :class:`stisenet.train.TrainConfig` as JSON (``to_dict`` layout,
any subset of fields; ``model`` is a nested, partial :class:`~stisenet.config.StiseNetConfig`),
optionally with a ``"segmentation"`` object (:class:`stisenet.segmentation.SegmentationConfig`
fields) for ``--pretrain-unet-steps``. A file with a top-level ``"train"`` object (a run's
``train.config.json`` or ``config.json``) is read from that object. Flags win over the file.

U-Net. ``--unet PATH`` initialises the visual trunk from a trained segmentation U-Net
(``unet.pt`` of :func:`stisenet.segmentation.train_unet`; its ``unet.json`` beside it, when
present, gives ``vis_width``/``vis_depth`` unless the config sets them).
``--pretrain-unet-steps N`` first trains one on the training split's frames and masks (validated
by per-class IoU on the validation split) into ``RUN/unet.pt`` + ``RUN/unet.json``, then
initialises from it (a rerun finds it there and does not train it again). The U-Net
itself is never changed by StiseNet's training. ``--freeze-vis-trunk`` keeps the trunk at that
initialisation and trains on its cached per-frame features (fast on a CPU).

Budget. ``--max-steps`` counts in ``--budget-unit``: ``updates`` (the default here: every update
counts, P1 and P2 alike) or ``p1`` (P1, predictor, updates only; for NA and the baselines the
same), as the config's ``budget_unit`` field; ``--val-every`` counts in the same unit. ``stise
evaluate`` and ``stise demo`` compare models and count in ``p1``.

Early stopping. A run that validates keeps its best model in ``RUN/checkpoints/best.pt``;
``--patience N`` stops it once N validations in a row (every ``--val-every``) have not improved
the best validation accuracy. It needs validation trials. A rerun of a run that stopped early
trains no further.

Technique label l. ``--clusters FILE`` reads trial id -> cluster id from a JSON object (a
``stise cluster`` result with a top-level ``"labels"`` object, or a plain object); trials it
does not list get no label. Default: the ground-truth ``technique`` of each trial.

Run folder. ``RUN`` gets the trainer's files (``config.json``, ``log.jsonl``, ``val.jsonl``,
``checkpoints/``; see :mod:`stisenet.train`), ``train.config.json`` (this verb's resolved
config) and, with ``--pretrain-unet-steps``, ``unet.pt`` + ``unet.json``. Rerunning
the same command resumes from ``RUN/checkpoints/last.pt``; a larger ``--max-steps`` continues
the run, and the result equals an uninterrupted run bit for bit on the CPU. ``--max-steps``,
``--device``, ``--num-workers`` and ``--no-progress`` may change between calls; anything else
that changes what is trained makes the call fail with a one-line error before anything is
written.

Several processes. Under ``torchrun`` the trainer runs DistributedDataParallel (see
:mod:`stisenet.train`) and only rank 0 writes; with ``--pretrain-unet-steps`` rank 0 trains the
U-Net while the other ranks wait for it.
"""

from __future__ import annotations

import argparse

from stisebench.common import CliError, check_run_checkpoint, guard_output, load_config, run_has_checkpoint
from stisenet.plan import DEFAULT_MAX_STEPS, MAX_IMAGE_SIZE
from stisenet.variants import BUDGET_UNITS, describe

VERB = "train"


def add_train(sub) -> None:
    """Register ``stise train`` on an argparse subparsers object."""
    p = sub.add_parser(VERB, help="train StiseNet (or its NO / NA ablation) on a dataset or JIGSAWS",
                       description="Train StiseNet (or another variant) on split train of a dataset of ours "
                       "(validated on val) or on every trial of jigsaws:PATH. Rerunning the same command resumes "
                       "the run; a larger --max-steps continues it.")
    add_train_arguments(p)
    p.set_defaults(func=run_train)


def add_train_arguments(p) -> None:
    """The flags of ``stise train`` (shared by ``stise finetune``); they are :func:`stisenet.plan.plan_training`'s arguments."""
    p.add_argument("--data", required=True, metavar="URI",
                   help="dataset folder of ours, or jigsaws:PATH (a JIGSAWS task folder)")
    p.add_argument("--variant", metavar="VARIANT", help=f"one of {describe()}; default stisenet")
    causal = p.add_mutually_exclusive_group()
    causal.add_argument("--causal", dest="causal", action="store_const", const=True,
                        help="forward-only model (default)")
    causal.add_argument("--non-causal", dest="causal", action="store_const", const=False,
                        help="bidirectional model (sees the future)")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (created; an existing run is resumed)")
    p.add_argument("--max-steps", type=int, metavar="N",
                   help=f"the run's budget in --budget-unit (default {DEFAULT_MAX_STEPS})")
    p.add_argument("--budget-unit", choices=BUDGET_UNITS,
                   help="what --max-steps and --val-every count: updates (default) or p1 (predictor updates only)")
    p.add_argument("--val-every", type=int, metavar="N",
                   help="validate every N (in --budget-unit; default the config's, 0: at the end only)")
    p.add_argument("--patience", type=int, metavar="N",
                   help="stop early after N validations without a better accuracy (default 0: never)")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or cuda:N")
    p.add_argument("--modalities", metavar="LIST",
                   help="comma-separated subset of vis,kin,evt (default: what the data has)")
    p.add_argument("--config", metavar="FILE", help="JSON of TrainConfig fields (\"model\": StiseNetConfig fields, "
                   "\"segmentation\": SegmentationConfig fields); flags win")
    unet = p.add_mutually_exclusive_group()
    unet.add_argument("--unet", metavar="PATH",
                      help="trained segmentation U-Net (unet.pt) to initialise the visual trunk from")
    unet.add_argument("--pretrain-unet-steps", type=int, metavar="N",
                      help="first train a U-Net for N steps on the training frames (into RUN/unet.pt)")
    p.add_argument("--freeze-vis-trunk", action=argparse.BooleanOptionalAction, default=None,
                   help="keep the visual trunk at its initialisation and train on its cached features")
    p.add_argument("--clusters", metavar="FILE",
                   help="JSON trial id -> technique cluster (default: ground-truth technique)")
    p.add_argument("--train-split", default="train", metavar="SPLIT",
                   help="split to train on (datasets of ours; default train)")
    p.add_argument("--val-split", metavar="SPLIT",
                   help="split to validate on (default: val when it has episodes; none: no validation)")
    p.add_argument("--seed", type=int, metavar="N", help="run seed (model init, data order, U-Net pre-training)")
    p.add_argument("--batch-size", type=int, metavar="N", help="windows per update")
    p.add_argument("--image-size", type=int, metavar="S",
                   help=f"side of the model images (default: the data's, at most {MAX_IMAGE_SIZE})")
    p.add_argument("--num-workers", type=int, metavar="N", help="data loader worker processes")
    p.add_argument("--users", metavar="LIST", help="JIGSAWS users to train on, e.g. B,C (default: all)")
    add_cotrain_arguments(p)
    add_kin_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_cotrain_arguments(p) -> None:
    """``--cotrain URI`` and ``--real-share F`` (co-training), shared by ``stise train`` and ``evaluate``."""
    p.add_argument("--cotrain", metavar="URI",
                   help="co-train: a second dataset (every split) trained on beside --data's training trials, "
                        "relabelled into their states (simulated sutures beside JIGSAWS)")
    p.add_argument("--real-share", type=float, metavar="F",
                   help="with --cotrain: the share of trial seconds (hence windows) that are --data's (default 0.5)")


def add_kin_arguments(p) -> None:
    """``--kin-source psm|all`` and ``--kin-frame recorded|camera`` (TrainConfig.kin_source, kin_frame),
    shared by ``stise train``, ``finetune`` and ``evaluate``."""
    from stisenet.config import KIN_FRAMES, KIN_SOURCES

    p.add_argument("--kin-source", choices=KIN_SOURCES, metavar="|".join(KIN_SOURCES),
                   help="kinematic inputs: the two PSMs (psm, 26 features) or every complete manipulator "
                        "block (all: JIGSAWS' MTMs and PSMs, 52); default: the config's, else psm")
    p.add_argument("--kin-frame", choices=KIN_FRAMES, metavar="|".join(KIN_FRAMES),
                   help="PSM kinematics as recorded (the simulator: world frame; JIGSAWS: relative to the "
                        "endoscope), or relative to the endoscope with JIGSAWS' axes (camera: for "
                        "sim-pretraining before real fine-tuning; needs a dataset that rendered images); "
                        "default: the config's, else recorded")


@guard_output(keep=run_has_checkpoint, check=check_run_checkpoint)  # bad data: no half-made run folder
def run_train(args, config: dict | None = None) -> int:
    """Run ``stise train`` for parsed ``args``; bad input raises :class:`CliError` before anything is written.

    ``config`` stands in for the ``--config`` file when given (``stise finetune`` builds one).
    """
    from stisenet.plan import PlanError, plan_training

    try:
        plan = plan_training(
            args.data, args.out, variant=args.variant, causal=args.causal, max_steps=args.max_steps,
            device=args.device, modalities=args.modalities,
            config=load_config(args.config) if config is None else config, config_source=args.config,
            unet=args.unet, pretrain_unet_steps=args.pretrain_unet_steps, freeze_vis_trunk=args.freeze_vis_trunk,
            clusters=args.clusters, train_split=args.train_split, val_split=args.val_split, seed=args.seed,
            batch_size=args.batch_size, image_size=args.image_size, num_workers=args.num_workers,
            users=getattr(args, "users", None), kin_source=args.kin_source, kin_frame=args.kin_frame,
            budget_unit=args.budget_unit, patience=args.patience, val_every=args.val_every,
            cotrain=args.cotrain, real_share=args.real_share, progress=not args.no_progress)
    except PlanError as e:
        raise CliError(str(e)) from None
    result = plan.run(on_unet=_print_unet)
    if not result.is_main:
        return 0
    from stisenet.train import run_summary

    done = run_summary(plan.out)
    co = plan.resolved.get("cotrain")
    trials = (f"{len(plan.train_trials)} training trials" if co is None else
              f"{len({t.id for t in plan.train_trials}) - co['trials']} training trials ×{co['repeats']['real']} "
              f"with {co['trials']} co-trained ones ×{co['repeats']['cotrain']}, real share {co['reached']:.2f}")
    summary = f"run: {plan.out} ({done['updates']} updates, {done['p1_updates']} of them P1, {trials}"
    if result.last_val is not None:
        summary += f", val accuracy {result.last_val['accuracy']:.1f} % at step {result.last_val['step']}"
    if done["best_step"] is not None:
        summary += f", best {done['best_accuracy']:.1f} % at step {done['best_step']}"
    print(summary + (", stopped early)" if done["stopped_early"] else ")"))
    return 0


def _print_unet(path, report: dict) -> None:
    iou = ", ".join(f"{k} {v:.2f}" if v is not None else f"{k} -" for k, v in report["iou"].items())
    print(f"unet: {path} (IoU on {report['iou_split']}: {iou})")
