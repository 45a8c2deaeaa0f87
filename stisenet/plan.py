"""A training plan: every check and every resolved setting of a training call, before anything is written.

:func:`plan_training` opens the data, merges the three sources of settings (the config mapping,
the call's own arguments, what the data implies), checks the result and returns a
:class:`TrainingPlan`; :meth:`TrainingPlan.run` then writes the run folder and trains. ``stise
train`` and ``stise finetune`` are this pair behind an argument parser, and Python code can call
it the same way::

    plan = plan_training("data/tiny", "runs/kin", modalities="kin,evt", max_steps=200)
    plan.run()

The arguments mirror the flags of ``stise train`` (``max_steps`` is ``--max-steps`` ...), and a
:class:`PlanError` names the offending argument by its flag, so the CLI reports it unchanged.

Resolution rules (the ``stise train`` documentation says the same in the user's terms):

* modalities: the argument, else ``model.modalities`` of the config, else
  :func:`default_modalities` of the data; a modality the data lacks is an error;
* image size (with ``vis``): the argument, else ``model.image_size``, else the data's frame side
  (the smaller one) rounded down to a multiple of ``2**(vis_depth-1)``, at most
  :data:`MAX_IMAGE_SIZE`;
* U-Net: ``unet`` initialises the visual trunk from a trained U-Net (its ``unet.json`` gives
  ``vis_width``/``vis_depth`` unless the config sets them); ``pretrain_unet_steps`` plans a U-Net
  pre-training into ``OUT/unet.pt`` first;
* co-training: ``cotrain`` names a second dataset whose trials train beside the data's own,
  relabelled into its state vocabulary (:func:`stisenet.transfer.to_vocabulary`), the data's
  training trials or the co-trained ones repeated so that about ``real_share`` (default 0.5) of the
  trial seconds, hence of the windows, are the data's (:func:`stisenet.transfer.cotraining_mix`);
  the plan records the second dataset, the share reached and each side's repeat count, and names
  the co-trained trials ``cotrain:ID``;
* arguments win over the config; the config's ``"segmentation"`` object holds
  :class:`~stisenet.segmentation.SegmentationConfig` fields for the pre-training; a config
  holding a top-level ``"train"`` object (a run's ``train.config.json``) is read from that.

The run folder gets :data:`PLAN_FILE` (the plan's resolved settings) beside the trainer's files.
Calling again with the same arguments resumes the run; only :data:`OPERATIONAL_KEYS` (and the
trainer's :data:`~stisenet.runconfig.OPERATIONAL_FIELDS`) may change between calls.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from generators.fileio import atomic_write_text
from stisenet.config import MODALITIES, StiseNetConfig
from stisenet.variants import VARIANTS

if TYPE_CHECKING:  # importing this module stays light (no torch): the CLI reads its defaults
    import torch

    from stisenet.runconfig import TrainConfig
    from stisenet.segmentation import SegmentationConfig
    from stisenet.trial import Trial

__all__ = ["DEFAULT_MAX_STEPS", "MAX_IMAGE_SIZE", "OPERATIONAL_KEYS", "PLAN_FILE", "PlanError", "TrainingPlan",
           "TrainingResult", "check_modalities", "cotraining_share", "cotraining_trials", "dataset_image_side", "default_image_size", "default_modalities",
           "plan_training"]

DEFAULT_MAX_STEPS = 1000
#: Largest default image side (the paper's size).
MAX_IMAGE_SIZE = 256
#: The plan's resolved settings in the run folder.
PLAN_FILE = "train.config.json"
#: Keys of :data:`PLAN_FILE` that a resumed call may change.
OPERATIONAL_KEYS = ("data", "clusters_file", "max_steps", "device", "progress")
_SAME_RUN_FIX = "use another --out or the run's own settings"


class PlanError(ValueError):
    """Bad input to :func:`plan_training`: one line naming the argument (by its ``stise train`` flag) and the fix."""


@dataclass(frozen=True)
class TrainingResult:
    """What :meth:`TrainingPlan.run` did: on rank 0, the U-Net report and the last validation line."""

    is_main: bool
    unet: dict | None  # train_unet's report, when a U-Net was pre-trained in this call
    last_val: dict | None  # the run's last val.jsonl line, when it validates


@dataclass(frozen=True)
class TrainingPlan:
    """A checked training call: the run folder, the trainer's inputs and the settings it records.

    Attributes
    ----------
    out : pathlib.Path
        The run folder.
    config : TrainConfig
        What the trainer gets (its data-dependent sizes are resolved by the trainer).
    train_trials, val_trials : list of Trial
    max_steps : int
    device : torch.device
    pretrain : SegmentationConfig or None
        The U-Net pre-training to do first (into ``unet_path``), if any.
    unet_path : str or None
        The U-Net the visual trunk starts from (given, or pre-trained here).
    resolved : dict
        The content of :data:`PLAN_FILE`.
    progress : bool
        Show progress bars.
    """

    out: Path
    config: TrainConfig
    train_trials: list[Trial]
    val_trials: list[Trial]
    max_steps: int
    device: torch.device
    pretrain: SegmentationConfig | None
    unet_path: str | None
    resolved: dict
    progress: bool = True

    def run(self, on_unet: Callable[[Path, dict], None] | None = None) -> TrainingResult:
        """Write :data:`PLAN_FILE`, pre-train the U-Net when planned, then train (resuming a run there).

        Under torchrun only rank 0 writes; with a U-Net to pre-train, rank 0 trains it while the
        other ranks wait for it in a process group set up here (the trainer joins it).
        ``on_unet(path, report)`` is called on rank 0 once a U-Net is pre-trained.
        """
        from stisenet.distributed import ProcessGroup, rank, world_size
        from stisenet.train import VAL_LOG_FILE, train

        main = rank() == 0
        group = None
        if world_size() > 1 and self.pretrain is not None:  # U-Net pre-training may take long
            group = ProcessGroup.from_env(self.device, timeout=datetime.timedelta(hours=12))
        unet = None
        try:
            if main:
                self.out.mkdir(parents=True, exist_ok=True)
                atomic_write_text(self.out / PLAN_FILE, json.dumps(self.resolved, indent=1, sort_keys=True))
                if self.pretrain is not None:
                    unet = self._pretrain_unet(on_unet)
            if group is not None:
                group.barrier()  # the other ranks wait for rank 0's U-Net
            train(self.config, self.train_trials, self.val_trials, self.out, max_steps=self.max_steps,
                  device=self.device, resume=True, progress=self.progress)
        finally:
            if group is not None:
                group.close(wait=False)
        val_log = self.out / VAL_LOG_FILE
        lines = val_log.read_text().splitlines() if main and val_log.is_file() else []
        return TrainingResult(main, unet, json.loads(lines[-1]) if lines else None)

    def _pretrain_unet(self, on_unet) -> dict | None:
        """Train the U-Net into ``unet_path`` unless an identical one (same config, same trials) is there."""
        from stisenet.segmentation import UNET_FILE, train_unet, trained_unet

        folder = Path(self.unet_path).parent
        if trained_unet(self.pretrain, self.train_trials, folder) is not None:
            return None
        _, report = train_unet(self.pretrain, self.train_trials, self.val_trials, folder, device=self.device,
                               progress=self.progress)
        if on_unet is not None:
            on_unet(folder / UNET_FILE, report)
        return report


def default_modalities(trials: Sequence[Trial]) -> tuple[str, ...]:
    """The inputs the trials offer: ``kin``, with ``evt`` when they all log events, ``vis`` when all have rgb and mask."""
    trials = list(trials)
    evt = bool(trials) and all(t.events is not None for t in trials)
    vis = bool(trials) and all(t.has_rgb and t.has_mask for t in trials)
    return tuple(m for m in MODALITIES if m == "kin" or (m == "evt" and evt) or (m == "vis" and vis))


def plan_training(data: str | Path, out: str | Path, *, variant: str | None = None, causal: bool | None = None,
                  max_steps: int | None = None, device: str = "cpu", modalities: str | Sequence[str] | None = None,
                  config: Mapping | None = None, config_source: str | None = None, unet: str | Path | None = None,
                  pretrain_unet_steps: int | None = None, freeze_vis_trunk: bool | None = None,
                  clusters: str | Path | None = None, train_split: str = "train", val_split: str | None = None,
                  seed: int | None = None, batch_size: int | None = None, image_size: int | None = None,
                  num_workers: int | None = None, users: str | None = None, kin_source: str | None = None,
                  kin_frame: str | None = None, budget_unit: str | None = None, patience: int | None = None,
                  val_every: int | None = None, cotrain: str | Path | None = None, real_share: float | None = None,
                  progress: bool = True) -> TrainingPlan:
    """Check a training call and resolve its settings, writing nothing (see the module notes).

    Parameters
    ----------
    data : str or pathlib.Path
        A dataset folder of ours, or ``jigsaws:PATH``.
    out : str or pathlib.Path
        The run folder: new, empty, or holding this run (which is then resumed).
    config : Mapping, optional
        TrainConfig fields (``model``: partial StiseNetConfig fields, ``segmentation``:
        SegmentationConfig fields), as read from ``config_source`` (named in messages).
    variant, causal, max_steps, device, modalities, unet, pretrain_unet_steps, freeze_vis_trunk, clusters, \
train_split, val_split, seed, batch_size, image_size, num_workers, users, kin_source, kin_frame, budget_unit, \
patience, val_every, cotrain, real_share, progress
        As the ``stise train`` flags of the same names (``val_split="none"``: no validation;
        ``kin_source``: TrainConfig.kin_source, ``"psm"`` or ``"all"``; ``kin_frame``:
        TrainConfig.kin_frame, ``"recorded"`` or ``"camera"``; ``max_steps`` counts in
        ``budget_unit``, default the config's, else ``"updates"``).

    Raises
    ------
    PlanError
        Bad input, with a one-line message.
    """
    max_steps = DEFAULT_MAX_STEPS if max_steps is None else max_steps
    device = _check_arguments(max_steps, device, variant, batch_size=batch_size, image_size=image_size,
                              pretrain_unet_steps=pretrain_unet_steps, seed=seed, num_workers=num_workers,
                              patience=patience, val_every=val_every)
    modalities = None if modalities is None else _modalities(modalities, "--modalities")
    file_cfg, seg_file, model_cfg = _split_config(config or {}, config_source)
    out = Path(out)
    _check_out(out)
    source = _open(str(data), train_split, val_split, users)
    cotrained = None
    share = cotraining_share(cotrain, real_share)
    if cotrain is not None:
        source, cotrained = _cotrain(source, str(cotrain), share)
    model_cfg = _model_settings(model_cfg, source, modalities, variant, causal, config_source)
    unet_info = None
    if unet is not None or pretrain_unet_steps is not None:
        if "vis" not in model_cfg["modalities"]:
            flag = "--unet" if unet is not None else "--pretrain-unet-steps"
            raise PlanError(f"{flag} initialises the visual trunk: it needs vis in --modalities")
    if unet is not None:
        unet_info = _read_unet(Path(unet), model_cfg)
    model = _model_config(model_cfg, source, image_size)
    if unet_info is not None:
        _check_unet_shapes(unet_info, model)
    pretrain = _pretrain_config(pretrain_unet_steps, seg_file, model, source,
                                seed if seed is not None else file_cfg.get("seed", 0))
    unet_path = str(Path(unet).resolve()) if unet is not None else None
    if pretrain is not None:
        from stisenet.segmentation import UNET_FILE

        unet_path = str((out / UNET_FILE).resolve())
    labels = None if clusters is None else _read_clusters(Path(clusters), source.train)
    overrides = {"seed": seed, "batch_size": batch_size, "num_workers": num_workers, "kin_source": kin_source,
                 "kin_frame": kin_frame, "freeze_vis_trunk": freeze_vis_trunk, "technique_clusters": labels,
                 "unet_init": unet_path,
                 "budget_unit": budget_unit, "patience": patience, "val_every": val_every}
    train_config, config_unet = _train_config(file_cfg, overrides, model, config_source)
    unet_info = config_unet or unet_info
    if model.mask_channel == "unet" and train_config.unet_init is None and train_config.init_from is None:
        raise PlanError("model.mask_channel 'unet' predicts the mask with a U-Net: give --unet PATH or "
                        "--pretrain-unet-steps N")
    resolved = {
        "data": str(data), "source": source.kind, "train_split": source.train_split, "val_split": source.val_split,
        "trials": {"train": [t.id for t in source.train], "val": [t.id for t in source.val]},
        "train": train_config.to_dict(),
        "segmentation": pretrain.to_dict() if pretrain is not None else None,
        "unet": unet_info["record"] if unet_info is not None else None,
        "clusters": labels,
        "clusters_file": str(Path(clusters).resolve()) if labels is not None else None,
        "max_steps": max_steps, "device": str(device), "progress": progress,
    }
    if cotrained is not None:  # only then: the plans of runs without co-training stay as they were
        resolved["cotrain"] = cotrained
    _check_run(out, resolved, train_config, source)
    return TrainingPlan(out, train_config, source.train, source.val, max_steps, device, pretrain, unet_path,
                        resolved, progress)


# ------------------------------------------------------------------ the steps of a plan --------

@dataclass(frozen=True)
class _Source:
    """The training and validation trials, and what the source offers."""

    kind: str  # "dataset" or "jigsaws"
    train: list[Trial]
    val: list[Trial]
    train_split: str | None
    val_split: str | None
    masks: bool  # every trial has a mask
    image_side: int | None  # the smaller side of the frames


def _check_arguments(max_steps, device: str, variant, **counts) -> torch.device:
    """Check the arguments that need no data; return the device."""
    if max_steps < 0:
        raise PlanError(f"--max-steps is {max_steps}; use an integer >= 0")
    device = _device(device)
    if variant is not None and variant not in VARIANTS:
        raise PlanError(f"unknown variant {variant!r}; use one of {', '.join(VARIANTS)}")
    for name, value in counts.items():
        flag = "--" + name.replace("_", "-")
        if value is None:
            continue
        at_least_zero = name in ("seed", "num_workers", "patience", "val_every")
        if at_least_zero and value < 0:
            raise PlanError(f"{flag} is {value}; use an integer >= 0")
        if not at_least_zero and value < 1:
            raise PlanError(f"{flag} is {value}; use a positive integer")
    return device


def _device(name: str) -> torch.device:
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise PlanError(f"--device {name!r}: use cpu, cuda or cuda:N") from None
    if device.type not in ("cpu", "cuda"):
        raise PlanError(f"--device {name!r}: use cpu, cuda or cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise PlanError(f"--device {name}: CUDA is not available here; use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise PlanError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def _modalities(value, where: str) -> tuple[str, ...]:
    items = value.split(",") if isinstance(value, str) else value
    if not isinstance(items, (list, tuple)) or not all(isinstance(m, str) for m in items):
        raise PlanError(f"{where} is {value!r}: use a comma-separated subset of {','.join(MODALITIES)}")
    modalities = tuple(m.strip() for m in items if m.strip())
    if not modalities or any(m not in MODALITIES for m in modalities) or len(set(modalities)) != len(modalities):
        raise PlanError(f"{where} is {value!r}: use a comma-separated subset of {','.join(MODALITIES)}")
    return modalities


def _split_config(config: Mapping, where: str | None) -> tuple[dict, dict | None, dict]:
    """The config's TrainConfig fields, its ``segmentation`` object and its ``model`` object."""
    if isinstance(config.get("train"), dict):
        seg_file = config.get("segmentation")
        file_cfg = dict(config["train"])
    else:
        file_cfg = dict(config)
        seg_file = file_cfg.pop("segmentation", None)
    if seg_file is not None and not isinstance(seg_file, dict):
        raise PlanError(f"{where}: \"segmentation\" must be an object of SegmentationConfig fields")
    model_cfg = file_cfg.pop("model", {})
    if not isinstance(model_cfg, dict):
        raise PlanError(f"{where}: \"model\" must be an object of StiseNetConfig fields")
    return file_cfg, seg_file, dict(model_cfg)


def _check_out(out: Path) -> None:
    from stisenet.train import CONFIG_FILE

    if out.exists() and not out.is_dir():
        raise PlanError(f"--out {out} is a file; give a folder for the run")
    if out.is_dir() and any(out.iterdir()) and not ((out / PLAN_FILE).is_file() or (out / CONFIG_FILE).is_file()):
        raise PlanError(f"--out {out} exists and holds no training run; use a new or empty folder")
    parent = out if out.exists() else next((p for p in out.absolute().parents if p.exists()), None)
    if parent is None or not os.access(parent, os.W_OK):
        raise PlanError(f"--out {out}: {parent} is not writable")


def _open(uri: str, train_split: str, val_split: str | None, users: str | None) -> _Source:
    """Open ``jigsaws:PATH`` (every trial trains) or a dataset of ours (its splits)."""
    from stisenet.data import open_dataset

    try:
        if uri.startswith("jigsaws:"):
            return _open_jigsaws(uri, val_split, users)
        if users:
            raise PlanError("--users selects JIGSAWS users; for a dataset of ours use its splits")
        ds = open_dataset(uri)
        splits = sorted({r.get("split") for r in ds.index})
        train_ds = open_dataset(uri, split=train_split)
        if not len(train_ds):
            raise PlanError(f"--data {uri}: no episodes in split {train_split!r} (splits: {splits})")
        if val_split == "none":
            val_split = None
        elif val_split is None:
            val_split = "val" if "val" in splits and train_split != "val" else None
        elif val_split not in splits:
            raise PlanError(f"--val-split {val_split!r}: the dataset has no such split (splits: {splits})")
        elif val_split == train_split:
            raise PlanError(f"--val-split {val_split!r} is the training split; validate on another one")
        train = list(train_ds)
        val = list(open_dataset(uri, split=val_split)) if val_split is not None else []
    except PlanError:
        raise
    except (ValueError, OSError, KeyError) as e:
        raise PlanError(f"--data {uri}: {_first_line(e)}") from None
    return _Source("dataset", train, val, train_split, val_split, all(t.has_mask for t in [*train, *val]),
                   dataset_image_side(uri))


def _open_jigsaws(uri: str, val_split: str | None, users: str | None) -> _Source:
    from stisenet.data import open_dataset

    path = Path(uri[len("jigsaws:"):])
    if not path.is_dir():
        raise PlanError(f"--data {uri}: {path} is not a folder (give a JIGSAWS task folder, e.g. .../Suturing)")
    if val_split is not None and val_split != "none":
        raise PlanError("--val-split: JIGSAWS has no stored splits; train on all of it and evaluate "
                        "with `stise evaluate`")
    where = {"surgeon": [u.strip() for u in users.split(",") if u.strip()]} if users else None
    train = list(open_dataset(uri, where=where))
    if not train:
        raise PlanError(f"--data {uri}: no JIGSAWS trials found there" + (f" for users {users}" if users else ""))
    return _Source("jigsaws", train, [], None, None, False, None)


def cotraining_share(cotrain: str | Path | None, real_share: float | None) -> float | None:
    """The real share co-training asks for: ``real_share``, 0.5 by default; None without ``cotrain``,
    where a ``real_share`` given is a :class:`PlanError` (``stise train`` and ``evaluate`` alike)."""
    if cotrain is None:
        if real_share is not None:
            raise PlanError("--real-share is co-training's real share: give --cotrain DATA too, or drop it")
        return None
    return 0.5 if real_share is None else real_share


def cotraining_trials(uri: str, state_names: list[str], real_share: float) -> list[Trial]:
    """The trials of ``uri`` (every split) to co-train on beside data of ``state_names``: relabelled
    into those states (:func:`stisenet.transfer.to_vocabulary`) and renamed ``cotrain:ID``.

    Raises :class:`PlanError` (one line, naming ``--cotrain`` or ``--real-share``) for a share outside
    (0, 1), a dataset that cannot be opened or holds no trials, or one none of whose states maps.
    ``stise train --cotrain`` and ``stise evaluate --cotrain`` both open their second dataset here.
    """
    from dataclasses import replace

    from stisenet.data import open_dataset
    from stisenet.transfer import to_vocabulary

    if not 0 < real_share < 1:
        raise PlanError(f"--real-share {real_share}: give the real share of the trial seconds in (0, 1), e.g. 0.5")
    try:
        extra = list(open_dataset(uri))
    except (ValueError, OSError, KeyError) as e:
        raise PlanError(f"--cotrain {uri}: {_first_line(e)}") from None
    if not extra:
        raise PlanError(f"--cotrain {uri}: no trials; co-train on a dataset that holds some")
    names = list(state_names)
    # renamed cotrain:ID, apart from the data's own ids (two datasets of ours share episode ids;
    # cached visual features and cluster labels are keyed by trial id)
    extra = [replace(to_vocabulary(t, names), id=f"cotrain:{t.id}") for t in extra]
    if all((t.state < 0).all() for t in extra):
        raise PlanError(f"--cotrain {uri}: none of its states maps into the data's ({names[0]} ...); "
                        "co-train on data whose states the native -> JIGSAWS map relates")
    return extra


def _cotrain(source: _Source, uri: str, real_share: float) -> tuple[_Source, dict]:
    """``source`` with ``uri``'s trials (every split) mixed into its training trials (see the module notes)."""
    from dataclasses import replace

    from stisenet.transfer import cotraining_mix

    extra = cotraining_trials(uri, list(source.train[0].state_names), real_share)
    mix, reached = cotraining_mix(source.train, extra, real_share)
    repeats = {side: sum(t is first for t in mix) for side, first in (("real", source.train[0]), ("cotrain", extra[0]))}
    record = {"data": uri, "real_share": real_share, "reached": round(reached, 4), "trials": len(extra),
              "repeats": repeats}
    return replace(source, train=mix, masks=source.masks and all(t.has_mask for t in extra)), record


def _model_settings(model_cfg: dict, source: _Source, modalities, variant, causal, where) -> dict:
    """``model_cfg`` with the modalities (checked against the data), the variant and the causality."""
    trials = [*source.train, *source.val]
    if modalities is None and "modalities" in model_cfg:
        modalities = _modalities(model_cfg["modalities"], f"{where}: model.modalities")
    modalities = tuple(m for m in MODALITIES if m in (modalities or default_modalities(trials)))
    check_modalities(trials, modalities, source.kind, model_cfg.get("in_channels", 4) == 4)
    model_cfg = {**model_cfg, "modalities": list(modalities)}
    if variant is not None:
        model_cfg["variant"] = variant
    if causal is not None:
        model_cfg["causal"] = causal
    return model_cfg


def check_modalities(trials: Sequence[Trial], modalities: Sequence[str], kind: str, need_mask: bool = True) -> None:
    """Raise :class:`PlanError` (one line, naming the modality and the fix) where a trial lacks an input
    of ``modalities``: events for ``evt``, rgb (and the mask, with ``need_mask``) for ``vis``. ``kind``
    names the trials in the message ("dataset", "jigsaws", "co-trained")."""
    if "evt" in modalities:
        lacking = [t.id for t in trials if t.events is None]
        if lacking:
            raise PlanError(f"modality evt: {kind} trials have no events ({lacking[0]} ...); "
                            "drop evt from --modalities")
    if "vis" in modalities:
        lacking = [t for t in trials if not t.has_rgb or (need_mask and not t.has_mask)]
        if lacking:
            what = "rgb and mask" if need_mask else "rgb"
            no_masks = need_mask and any(t.has_rgb and not t.has_mask for t in lacking)
            raise PlanError(f"modality vis: {kind} trial {lacking[0].id} has no {what}; drop vis from --modalities"
                            + (" or set model.in_channels 3 in --config" if no_masks else ""))


def default_image_size(model_cfg: Mapping, image_side: int | None) -> int:
    """The model image side a config without ``image_size`` gets: the data's frame side (the smaller
    one; None: unknown) rounded down to a multiple of ``2**(vis_depth-1)``, at most :data:`MAX_IMAGE_SIZE`."""
    side = 2 ** (max(int(model_cfg.get("vis_depth", StiseNetConfig.vis_depth)), 1) - 1)
    native = image_side or MAX_IMAGE_SIZE
    return max(side, min(native, MAX_IMAGE_SIZE) // side * side)


def dataset_image_side(uri: str | Path) -> int | None:
    """The smaller frame side of a dataset of ours (its header), None when it has no images."""
    from stisenet.data import open_dataset

    image = open_dataset(uri).header.get("image") or {}
    return min(image.get("width", 0), image.get("height", 0)) or None


def _model_config(model_cfg: dict, source: _Source, image_size: int | None) -> StiseNetConfig:
    """The StiseNetConfig, with the image size resolved (see the module notes)."""
    model_cfg = dict(model_cfg)
    if "vis" in model_cfg["modalities"]:
        if image_size is not None:
            model_cfg["image_size"] = image_size
        elif "image_size" not in model_cfg:
            model_cfg["image_size"] = default_image_size(model_cfg, source.image_side)
    elif image_size is not None:
        raise PlanError("--image-size sets the size of the images: it needs vis in --modalities")
    try:
        return StiseNetConfig.from_dict(model_cfg)
    except (ValueError, TypeError) as e:
        raise PlanError(f"model config: {_first_line(e)}") from None


def _pretrain_config(steps: int | None, seg_file: dict | None, model: StiseNetConfig, source: _Source,
                     seed: int) -> SegmentationConfig | None:
    """The U-Net pre-training of ``steps`` updates, sized as the model's visual trunk."""
    from stisenet.segmentation import SegmentationConfig

    if steps is None:
        return None
    if not source.masks:
        raise PlanError(f"--pretrain-unet-steps trains on the data's masks: {source.kind} data has none; "
                        "use --unet PATH")
    seg = {**(seg_file or {}), "steps": steps, "width": model.vis_width, "depth": model.vis_depth,
           "image_size": model.image_size, "seed": seed}
    try:
        return SegmentationConfig.from_dict(seg)
    except (ValueError, TypeError) as e:
        raise PlanError(f"segmentation config: {_first_line(e)}") from None


def _train_config(file_cfg: dict, overrides: dict, model: StiseNetConfig,
                  where: str | None) -> tuple[TrainConfig, dict | None]:
    """The TrainConfig (the config's fields, the arguments given over them), and the U-Net of its unet_init.

    A ``unet_init`` that comes from the config (not from the arguments) is read and checked here;
    the second value is that U-Net's :func:`_read_unet` record, else None.
    """
    from stisenet.runconfig import TrainConfig

    train_dict = {**file_cfg, **{k: v for k, v in overrides.items() if v is not None}, "model": model.to_dict()}
    try:
        config = TrainConfig.from_dict(train_dict)
    except (ValueError, TypeError) as e:
        raise PlanError(f"train config: {_first_line(e)}") from None
    _check_module_names(config)
    if config.unet_init is not None and overrides["unet_init"] is None:  # from the config
        path = Path(config.unet_init)
        if not path.is_file():
            raise PlanError(f"unet_init {path} (from {where}) not found")
        info = _read_unet(path, {})
        _check_unet_shapes(info, model)
        return config, info
    return config, None


def _check_module_names(config) -> None:
    """Raise :class:`PlanError` where ``freeze`` or ``reinit`` names a module the model's P1 side lacks
    (before anything is written; :func:`stisenet.train.check_module_names` on the config's model)."""
    from stisenet.train import check_module_names

    try:
        check_module_names(config)
    except ValueError as e:
        raise PlanError(str(e)) from None


def _read_unet(path: Path, model_cfg: dict) -> dict:
    """Load a U-Net state_dict (checking it); adopt its size from unet.json when ``model_cfg`` leaves it open."""
    import torch

    from stisenet.segmentation import UNET_CONFIG_FILE

    if not path.is_file():
        raise PlanError(f"--unet {path} not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a file that is no checkpoint
        raise PlanError(f"--unet {path}: not a saved U-Net state_dict ({_first_line(e)})") from None
    if not isinstance(state, dict) or "encoder.blocks.0.0.weight" not in state:
        raise PlanError(f"--unet {path}: not a U-Net state_dict (save one with torch.save(unet.state_dict()))")
    info = path.with_name(UNET_CONFIG_FILE)
    if info.is_file():
        try:
            seg = json.loads(info.read_text())["config"]
            model_cfg.setdefault("vis_width", int(seg["width"]))
            model_cfg.setdefault("vis_depth", int(seg["depth"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise PlanError(f"--unet {path}: {info} is unreadable; fix or remove it") from None
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"state": state, "record": {"path": str(path.resolve()), "sha256": digest}}


def _check_unet_shapes(info: dict, model: StiseNetConfig) -> None:
    from stisenet.unet import PAPER_CLASSES, UNet

    reference = UNet(3, len(PAPER_CLASSES), model.vis_width, model.vis_depth).state_dict()
    state = info["state"]
    shapes_ok = set(state) == set(reference) and all(tuple(state[k].shape) == tuple(v.shape)
                                                     for k, v in reference.items())
    if not shapes_ok:
        raise PlanError(f"--unet {info['record']['path']}: not a U-Net of vis_width {model.vis_width}, "
                        f"vis_depth {model.vis_depth}; set model.vis_width/vis_depth in --config to the U-Net's")


def _read_clusters(path: Path, train_trials: list[Trial]) -> dict[str, int]:
    from generators.format import read_json

    d = read_json(path, PlanError, "--clusters")
    if isinstance(d, dict) and isinstance(d.get("labels"), dict):
        d = d["labels"]
    ok = isinstance(d, dict) and d and all(isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool)
                                           and v >= 0 for k, v in d.items())
    if not ok:
        raise PlanError(f"--clusters {path}: expected {{trial_id: cluster >= 0, ...}} or {{\"labels\": {{...}}}}")
    if not any(t.id in d for t in train_trials):
        raise PlanError(f"--clusters {path} labels none of the training trials ({train_trials[0].id} ...)")
    return {k: int(v) for k, v in d.items()}


def _check_run(out: Path, resolved: dict, config: TrainConfig, source: _Source) -> None:
    """Refuse trials too short for the model, data the trainer would refuse, and an ``out`` that holds
    another run (by :data:`PLAN_FILE` or by the trainer's config.json)."""
    from stisenet.distributed import world_size
    from stisenet.runconfig import ResolvedRun, check_same_run
    from stisenet.train import CONFIG_FILE
    from stisenet.windows import resample_indices

    model = config.model
    if config.patience > 0 and not source.val:
        raise PlanError(f"--patience {config.patience} (early stopping) needs validation trials; "
                        "give --val-split with episodes (or a dataset with a val split), or --patience 0")
    needed, what = (model.t_obs, f"t_obs = {model.t_obs} frames") if config.chunk_length is None else (1, "a frame")
    for trials, which in ((source.train, "training"), (source.val, "validation")):  # long chunks: any trial is one
        if trials and all(len(resample_indices(t.n_frames, t.meta["fps"], model.fps)) < needed for t in trials):
            raise PlanError(f"no {which} trial has {what} at {model.fps} Hz; "
                            "lower model.t_obs in --config or use longer trials")
    try:  # what the trainer will write as config.json (it fits the normaliser, checks vocabularies and events)
        resolved_run = ResolvedRun.from_data(config, source.train, source.val, world_size()).to_dict()
    except (ValueError, TypeError) as e:
        raise PlanError(_first_line(e)) from None
    try:
        check_same_run(out / PLAN_FILE, resolved, where=f"--out {out}", fix=_SAME_RUN_FIX, ignore=OPERATIONAL_KEYS)
        check_same_run(out / CONFIG_FILE, resolved_run, where=f"--out {out}", fix=_SAME_RUN_FIX)
    except ValueError as e:
        raise PlanError(str(e)) from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__
