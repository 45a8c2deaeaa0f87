"""``stise train``: train StiseNet (or an ablation) on a dataset of ours or on JIGSAWS.

::

    stise train --data DATASET --variant stisenet --out RUN [--max-steps N] [--device cpu|cuda]
                [--causal | --non-causal] [--modalities vis,kin,evt] [--config TRAIN.json]
                [--unet UNET.pt | --pretrain-unet-steps N] [--freeze-vis-trunk]
                [--clusters CLUSTERS.json] [--train-split train] [--val-split val]
                [--seed N] [--batch-size N] [--image-size S] [--num-workers N] [--no-progress]

Data. A dataset of ours trains on its split ``train`` (``--train-split``) and validates on
``val`` when that split has episodes (``--val-split`` names another, ``--val-split none``
switches validation off). ``jigsaws:PATH`` trains on every trial of the task folder, without
validation (JIGSAWS has no stored splits; evaluation protocols live in ``eval``).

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
import hashlib
import json
import os
from pathlib import Path

from stisebench.common import (CliError, check_run_checkpoint, guard_output, load_config, run_has_checkpoint,
                               write_resolved)

VERB = "train"
DEFAULT_MAX_STEPS = 1000
MAX_IMAGE_SIZE = 256
#: Keys of train.config.json that a resumed call may change.
OPERATIONAL_KEYS = ("data", "clusters_file", "max_steps", "device", "progress")


def add_train(sub) -> None:
    """Register ``stise train`` on an argparse subparsers object."""
    p = sub.add_parser(VERB, help="train StiseNet (or its NO / NA ablation) on a dataset or JIGSAWS",
                       description="Train StiseNet (variant stisenet, no or na) on split train of a dataset of ours "
                       "(validated on val) or on every trial of jigsaws:PATH. Rerunning the same command resumes "
                       "the run; a larger --max-steps continues it.")
    _add_train_arguments(p)
    p.set_defaults(func=run_train)


def _add_train_arguments(p) -> None:
    p.add_argument("--data", required=True, metavar="URI",
                   help="dataset folder of ours, or jigsaws:PATH (a JIGSAWS task folder)")
    p.add_argument("--variant", metavar="VARIANT",
                   help="stisenet (default), no (no discriminator) or na (non-adversarial)")
    causal = p.add_mutually_exclusive_group()
    causal.add_argument("--causal", dest="causal", action="store_const", const=True,
                        help="forward-only model (default)")
    causal.add_argument("--non-causal", dest="causal", action="store_const", const=False,
                        help="bidirectional model (sees the future)")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (created; an existing run is resumed)")
    p.add_argument("--max-steps", type=int, metavar="N",
                   help=f"total updates of the run (default {DEFAULT_MAX_STEPS})")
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
                   help="side of the model images (default: the data's, at most 256)")
    p.add_argument("--num-workers", type=int, metavar="N", help="data loader worker processes")
    p.add_argument("--users", metavar="LIST", help="JIGSAWS users to train on, e.g. B,C (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# ------------------------------------------------------------------ the verb --------------------

@guard_output(keep=run_has_checkpoint, check=check_run_checkpoint)  # bad data: no half-made run folder
def run_train(args) -> int:
    """Run ``stise train`` for parsed ``args``; bad input raises :class:`CliError` before anything is written."""
    plan = _plan(args)
    out = plan["out"]
    from stisenet.train import VAL_LOG_FILE, train

    group = _ProcessGroupForPretraining(plan["device"]) if _world_size() > 1 and plan["pretrain"] else None
    try:
        if _rank() == 0:  # under torchrun only rank 0 writes (the trainer does the same)
            out.mkdir(parents=True, exist_ok=True)
            write_resolved(out, VERB, plan["resolved"])
            if plan["pretrain"] is not None:
                _pretrain_unet(plan, progress=not args.no_progress)
        if group is not None:
            group.barrier()  # the other ranks wait for rank 0's U-Net
        model = train(plan["config"], plan["train_trials"], plan["val_trials"], out, max_steps=plan["max_steps"],
                      device=plan["device"], resume=True, progress=not args.no_progress)
        del model
    finally:
        if group is not None:
            group.close()
    if _rank() != 0:
        return 0
    summary = f"run: {out} ({plan['max_steps']} steps, {len(plan['train_trials'])} training trials"
    val_log = out / VAL_LOG_FILE
    lines = [json.loads(line) for line in val_log.read_text().splitlines()] if val_log.is_file() else []
    if lines:
        summary += f", val accuracy {lines[-1]['accuracy']:.1f} % at step {lines[-1]['step']}"
    print(summary + ")")
    return 0


def _plan(args) -> dict:
    """Validate everything and resolve the run, writing nothing."""
    import torch

    from stisenet.config import MODALITIES, VARIANTS, StiseNetConfig
    from stisenet.segmentation import UNET_FILE, SegmentationConfig
    from stisenet.train import TrainConfig

    # -- flags that need no data
    max_steps = DEFAULT_MAX_STEPS if args.max_steps is None else args.max_steps
    if max_steps < 0:
        raise CliError(f"--max-steps is {max_steps}; use an integer >= 0")
    device = _device(args.device, torch)
    if args.variant is not None and args.variant not in VARIANTS:
        raise CliError(f"unknown variant {args.variant!r}; use one of {', '.join(VARIANTS)}")
    for flag in ("batch_size", "image_size", "pretrain_unet_steps"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            raise CliError(f"--{flag.replace('_', '-')} is {getattr(args, flag)}; use a positive integer")
    for flag in ("seed", "num_workers"):
        if getattr(args, flag) is not None and getattr(args, flag) < 0:
            raise CliError(f"--{flag.replace('_', '-')} is {getattr(args, flag)}; use an integer >= 0")
    modalities = None if args.modalities is None else _modalities(args.modalities, "--modalities", MODALITIES)

    # -- config file
    file_cfg = load_config(args.config)
    if isinstance(file_cfg.get("train"), dict):
        seg_file = file_cfg.get("segmentation")
        file_cfg = dict(file_cfg["train"])
    else:
        file_cfg = dict(file_cfg)
        seg_file = file_cfg.pop("segmentation", None)
    if seg_file is not None and not isinstance(seg_file, dict):
        raise CliError(f"{args.config}: \"segmentation\" must be an object of SegmentationConfig fields")
    model_cfg = file_cfg.pop("model", {})
    if not isinstance(model_cfg, dict):
        raise CliError(f"{args.config}: \"model\" must be an object of StiseNetConfig fields")
    model_cfg = dict(model_cfg)

    # -- data
    out = Path(args.out)
    _check_out(out)
    source = _open(args)
    train_trials, val_trials = source["train"], source["val"]
    trials = [*train_trials, *val_trials]
    if modalities is None and "modalities" in model_cfg:
        modalities = _modalities(model_cfg["modalities"], f"{args.config}: model.modalities", MODALITIES)
    modalities = tuple(m for m in MODALITIES if m in (modalities or source["default_modalities"]))
    in_channels = model_cfg.get("in_channels", 4)
    if "evt" in modalities:
        lacking = [t.id for t in trials if t.events is None]
        if lacking:
            raise CliError(f"modality evt: {source['kind']} trials have no events ({lacking[0]} ...); "
                           "drop evt from --modalities")
    if "vis" in modalities:
        need_mask = in_channels == 4
        lacking = [t.id for t in trials if not t.has_rgb or (need_mask and not t.has_mask)]
        if lacking:
            what = "rgb and mask" if need_mask else "rgb"
            raise CliError(f"modality vis: trial {lacking[0]} has no {what}; drop vis from --modalities"
                           + (" or set model.in_channels 3 in --config" if need_mask and not source["masks"] else ""))
    model_cfg["modalities"] = list(modalities)
    if args.variant is not None:
        model_cfg["variant"] = args.variant
    if args.causal is not None:
        model_cfg["causal"] = args.causal

    # -- U-Net
    unet_info = None
    if args.unet is not None or args.pretrain_unet_steps is not None:
        if "vis" not in modalities:
            flag = "--unet" if args.unet is not None else "--pretrain-unet-steps"
            raise CliError(f"{flag} initialises the visual trunk: it needs vis in --modalities")
    if args.unet is not None:
        unet_info = _read_unet(Path(args.unet), model_cfg, torch)
    if "vis" in modalities:
        depth = model_cfg.get("vis_depth", StiseNetConfig.vis_depth)
        if args.image_size is not None:
            model_cfg["image_size"] = args.image_size
        elif "image_size" not in model_cfg:
            side = 2 ** (max(int(depth), 1) - 1)
            native = source["image_side"] or MAX_IMAGE_SIZE
            model_cfg["image_size"] = max(side, min(native, MAX_IMAGE_SIZE) // side * side)
    elif args.image_size is not None:
        raise CliError("--image-size sets the size of the images: it needs vis in --modalities")
    try:
        model = StiseNetConfig.from_dict(model_cfg)
    except (ValueError, TypeError) as e:
        raise CliError(f"model config: {_first_line(e)}") from None

    pretrain = None
    unet_path = None
    if args.unet is not None:
        unet_path = str(Path(args.unet).resolve())
        _check_unet_shapes(unet_info, model)
    if args.pretrain_unet_steps is not None:
        if not source["masks"]:
            raise CliError(f"--pretrain-unet-steps trains on the data's masks: {source['kind']} data has none; "
                           "use --unet PATH")
        seed = args.seed if args.seed is not None else file_cfg.get("seed", 0)
        seg = {**(seg_file or {}), "steps": args.pretrain_unet_steps, "width": model.vis_width,
               "depth": model.vis_depth, "image_size": model.image_size, "seed": seed}
        try:
            pretrain = SegmentationConfig.from_dict(seg)
        except (ValueError, TypeError) as e:
            raise CliError(f"segmentation config: {_first_line(e)}") from None
        unet_path = str((out / UNET_FILE).resolve())

    # -- technique clusters
    clusters = None
    if args.clusters is not None:
        clusters = _read_clusters(Path(args.clusters), train_trials)

    # -- TrainConfig
    overrides = {"seed": args.seed, "batch_size": args.batch_size, "num_workers": args.num_workers,
                 "freeze_vis_trunk": args.freeze_vis_trunk}
    train_dict = {**file_cfg, **{k: v for k, v in overrides.items() if v is not None}, "model": model.to_dict()}
    if clusters is not None:
        train_dict["technique_clusters"] = clusters
    if unet_path is not None:
        train_dict["unet_init"] = unet_path
    try:
        config = TrainConfig.from_dict(train_dict)
    except (ValueError, TypeError) as e:
        raise CliError(f"train config: {_first_line(e)}") from None
    if config.unet_init is not None and unet_path is None:  # from the config file
        path = Path(config.unet_init)
        if not path.is_file():
            raise CliError(f"unet_init {path} (from {args.config}) not found")
        unet_info = _read_unet(path, {}, torch)
        _check_unet_shapes(unet_info, model)
    _check_lengths(train_trials, "training", model)
    _check_lengths(val_trials, "validation", model)

    # -- what the trainer will resolve, and the run already in RUN
    resolved_run = _dry_resolve(config, train_trials, val_trials)
    resolved = {
        "data": args.data,
        "source": source["kind"],
        "train_split": source["train_split"],
        "val_split": source["val_split"],
        "trials": {"train": [t.id for t in train_trials], "val": [t.id for t in val_trials]},
        "train": config.to_dict(),
        "segmentation": pretrain.to_dict() if pretrain is not None else None,
        "unet": unet_info["record"] if unet_info is not None else None,
        "clusters": clusters,
        "clusters_file": str(Path(args.clusters).resolve()) if clusters is not None else None,
        "max_steps": max_steps,
        "device": str(device),
        "progress": not args.no_progress,
    }
    _check_same_run(out, resolved, resolved_run)
    return {"out": out, "resolved": resolved, "config": config, "train_trials": train_trials,
            "val_trials": val_trials, "max_steps": max_steps, "device": device, "pretrain": pretrain,
            "unet_path": unet_path}


def _modalities(value, where: str, known) -> tuple[str, ...]:
    items = value.split(",") if isinstance(value, str) else value
    if not isinstance(items, (list, tuple)) or not all(isinstance(m, str) for m in items):
        raise CliError(f"{where} is {value!r}: use a comma-separated subset of {','.join(known)}")
    modalities = tuple(m.strip() for m in items if m.strip())
    if not modalities or any(m not in known for m in modalities) or len(set(modalities)) != len(modalities):
        raise CliError(f"{where} is {value!r}: use a comma-separated subset of {','.join(known)}")
    return modalities


def _device(name: str, torch):
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise CliError(f"--device {name!r}: use cpu, cuda or cuda:N") from None
    if device.type not in ("cpu", "cuda"):
        raise CliError(f"--device {name!r}: use cpu, cuda or cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise CliError(f"--device {name}: CUDA is not available here; use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise CliError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def _check_out(out: Path) -> None:
    from stisenet.train import CONFIG_FILE

    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} is a file; give a folder for the run")
    if out.is_dir() and any(out.iterdir()) and not ((out / f"{VERB}.config.json").is_file()
                                                    or (out / CONFIG_FILE).is_file()):
        raise CliError(f"--out {out} exists and holds no training run; use a new or empty folder")
    parent = out if out.exists() else next((p for p in out.absolute().parents if p.exists()), None)
    if parent is None or not os.access(parent, os.W_OK):
        raise CliError(f"--out {out}: {parent} is not writable")


def _open(args) -> dict:
    """The training and validation trials, and what the source offers."""
    from stisenet.data import open_dataset

    uri = str(args.data)
    jigsaws = uri.startswith("jigsaws:")
    try:
        if jigsaws:
            path = Path(uri[len("jigsaws:"):])
            if not path.is_dir():
                raise CliError(f"--data {uri}: {path} is not a folder (give a JIGSAWS task folder, e.g. .../Suturing)")
            if args.val_split is not None and args.val_split != "none":
                raise CliError("--val-split: JIGSAWS has no stored splits; train on all of it and evaluate "
                               "with `stise evaluate`")
            users = getattr(args, "users", None)
            where = {"surgeon": [u.strip() for u in users.split(",") if u.strip()]} if users else None
            train = list(open_dataset(uri, where=where))
            if not train:
                raise CliError(f"--data {uri}: no JIGSAWS trials found there" + (f" for users {users}" if users else ""))
            return {"kind": "jigsaws", "train": train, "val": [], "train_split": None, "val_split": None,
                    "default_modalities": ("kin",), "masks": False, "image_side": None}
        if getattr(args, "users", None):
            raise CliError("--users selects JIGSAWS users; for a dataset of ours use its splits")
        ds = open_dataset(uri)
        splits = sorted({r.get("split") for r in ds.index})
        train_ds = open_dataset(uri, split=args.train_split)
        if not len(train_ds):
            raise CliError(f"--data {uri}: no episodes in split {args.train_split!r} (splits: {splits})")
        val_split = args.val_split
        if val_split == "none":
            val_split = None
        elif val_split is None:
            val_split = "val" if "val" in splits and args.train_split != "val" else None
        elif val_split not in splits:
            raise CliError(f"--val-split {val_split!r}: the dataset has no such split (splits: {splits})")
        elif val_split == args.train_split:
            raise CliError(f"--val-split {val_split!r} is the training split; validate on another one")
        train = list(train_ds)
        val = list(open_dataset(uri, split=val_split)) if val_split is not None else []
    except CliError:
        raise
    except (ValueError, OSError, KeyError) as e:
        raise CliError(f"--data {uri}: {_first_line(e)}") from None
    images = all(t.has_rgb for t in [*train, *val])
    masks = all(t.has_mask for t in [*train, *val])
    image = ds.header.get("image") or {}
    side = min(image.get("width", 0), image.get("height", 0)) or None
    return {"kind": "dataset", "train": train, "val": val, "train_split": args.train_split, "val_split": val_split,
            "default_modalities": ("vis", "kin", "evt") if images and masks else ("kin", "evt"),
            "masks": masks, "image_side": side}


def _read_unet(path: Path, model_cfg: dict, torch) -> dict:
    """Load a U-Net state_dict (checking it), adopt its size from unet.json when the config leaves it open."""
    from stisenet.segmentation import UNET_CONFIG_FILE

    if not path.is_file():
        raise CliError(f"--unet {path} not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a file that is no checkpoint
        raise CliError(f"--unet {path}: not a saved U-Net state_dict ({_first_line(e)})") from None
    if not isinstance(state, dict) or "encoder.blocks.0.0.weight" not in state:
        raise CliError(f"--unet {path}: not a U-Net state_dict (save one with torch.save(unet.state_dict()))")
    info = path.with_name(UNET_CONFIG_FILE)
    if info.is_file():
        try:
            seg = json.loads(info.read_text())["config"]
            model_cfg.setdefault("vis_width", int(seg["width"]))
            model_cfg.setdefault("vis_depth", int(seg["depth"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise CliError(f"--unet {path}: {info} is unreadable; fix or remove it") from None
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"state": state, "record": {"path": str(path.resolve()), "sha256": digest}}


def _check_unet_shapes(info: dict, model) -> None:
    from stisenet.unet import PAPER_CLASSES, UNet

    reference = UNet(3, len(PAPER_CLASSES), model.vis_width, model.vis_depth).state_dict()
    state = info["state"]
    shapes_ok = set(state) == set(reference) and all(tuple(state[k].shape) == tuple(v.shape)
                                                     for k, v in reference.items())
    if not shapes_ok:
        raise CliError(f"--unet {info['record']['path']}: not a U-Net of vis_width {model.vis_width}, "
                       f"vis_depth {model.vis_depth}; set model.vis_width/vis_depth in --config to the U-Net's")


def _read_clusters(path: Path, train_trials) -> dict[str, int]:
    from generators.dataset import read_json

    d = read_json(path, CliError, "--clusters")
    if isinstance(d, dict) and isinstance(d.get("labels"), dict):
        d = d["labels"]
    ok = isinstance(d, dict) and d and all(isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool)
                                           and v >= 0 for k, v in d.items())
    if not ok:
        raise CliError(f"--clusters {path}: expected {{trial_id: cluster >= 0, ...}} or {{\"labels\": {{...}}}}")
    if not any(t.id in d for t in train_trials):
        raise CliError(f"--clusters {path} labels none of the training trials ({train_trials[0].id} ...)")
    return {k: int(v) for k, v in d.items()}


def _check_lengths(trials, which: str, model) -> None:
    from stisenet.windows import resample_indices

    if trials and all(len(resample_indices(t.n_frames, t.meta["fps"], model.fps)) < model.t_obs for t in trials):
        raise CliError(f"no {which} trial has t_obs = {model.t_obs} frames at {model.fps} Hz; "
                       "lower model.t_obs in --config or use longer trials")


def _dry_resolve(config, train_trials, val_trials) -> dict:
    """What the trainer will write as config.json (it fits the normaliser, checks vocabularies and events)."""
    from stisenet.train import _Resolved

    try:
        return _Resolved.from_data(config, train_trials, val_trials, _world_size()).to_dict()
    except (ValueError, TypeError) as e:
        raise CliError(_first_line(e)) from None


def _check_same_run(out: Path, resolved: dict, resolved_run: dict) -> None:
    """Refuse a RUN that holds another run (this verb's config or the trainer's)."""
    from stisenet.train import CONFIG_FILE, OPERATIONAL_FIELDS

    def verb_identity(d: dict) -> dict:
        d = {k: v for k, v in d.items() if k not in OPERATIONAL_KEYS}
        d["train"] = {k: v for k, v in d["train"].items() if k not in OPERATIONAL_FIELDS}
        return d

    def run_identity(d: dict) -> dict:
        return d | {"train": {k: v for k, v in d["train"].items() if k not in OPERATIONAL_FIELDS}}

    mine = out / f"{VERB}.config.json"
    if mine.is_file():
        try:
            stored = verb_identity(json.loads(mine.read_text()))
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError):
            raise CliError(f"--out {out}: {mine.name} is unreadable; use a new folder") from None
        current = verb_identity(json.loads(json.dumps(resolved)))
        if stored != current:
            raise CliError(f"--out {out} holds a run with another config (differs in {_differ(stored, current)}); "
                           "use another --out or the run's own settings")
    theirs = out / CONFIG_FILE
    if theirs.is_file():
        try:
            stored = run_identity(json.loads(theirs.read_text()))
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError):
            raise CliError(f"--out {out}: {CONFIG_FILE} is unreadable; use a new folder") from None
        current = run_identity(json.loads(json.dumps(resolved_run)))
        if stored != current:
            raise CliError(f"--out {out} holds a run with another config (differs in {_differ(stored, current)}); "
                           "use another --out or the run's own settings")


def _differ(a: dict, b: dict, prefix: str = "") -> list[str]:
    keys = []
    for k in sorted(a.keys() | b.keys()):
        if a.get(k) != b.get(k):
            if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
                keys += _differ(a[k], b[k], f"{prefix}{k}.")
            else:
                keys.append(f"{prefix}{k}")
    return keys[:6]


def _pretrain_unet(plan: dict, progress: bool) -> None:
    """Train the U-Net into RUN/unet.pt unless an identical one (same config, same trials) is there."""
    from stisenet.segmentation import UNET_CONFIG_FILE, UNET_FILE, train_unet

    folder = Path(plan["unet_path"]).parent
    info = folder / UNET_CONFIG_FILE
    if Path(plan["unet_path"]).is_file() and info.is_file():
        try:
            done = json.loads(info.read_text())
            if (done.get("config") == plan["pretrain"].to_dict()
                    and done.get("trials", {}).get("train") == [t.id for t in plan["train_trials"]]):
                return
        except json.JSONDecodeError:
            pass
    _, report = train_unet(plan["pretrain"], plan["train_trials"], plan["val_trials"], folder,
                           device=plan["device"], progress=progress)
    iou = ", ".join(f"{k} {v:.2f}" if v is not None else f"{k} -" for k, v in report["iou"].items())
    print(f"unet: {folder / UNET_FILE} (IoU on {report['iou_split']}: {iou})")


class _ProcessGroupForPretraining:
    """Under torchrun: the process group, set up before the trainer's, so the ranks can wait for rank 0's U-Net.

    The trainer finds it initialised and uses it (and leaves it to us to tear down).
    """

    def __init__(self, device):
        import datetime

        import torch
        import torch.distributed as dist

        self.dist, self.owned = dist, not dist.is_initialized()
        if self.owned:
            if device.type == "cuda":
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo",
                                    timeout=datetime.timedelta(hours=12))  # U-Net pre-training may take long

    def barrier(self) -> None:
        self.dist.barrier()

    def close(self) -> None:
        if self.owned and self.dist.is_initialized():
            self.dist.destroy_process_group()


def _world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def _rank() -> int:
    return int(os.environ.get("RANK", "0")) if _world_size() > 1 else 0


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__
