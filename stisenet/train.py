"""Training StiseNet on Trials: the run folder, exact resume, DistributedDataParallel.

Run folder (``out_dir``)::

    config.json              the resolved run: TrainConfig (model sizes resolved from the data), the
                             input spec (fps, kinematic feature names, normaliser statistics, image
                             size), state and event names, technique vocabulary, trial ids, world size
    log.jsonl                one line per update: "step" (0-based update index), "epoch", "phase"
                             ("p1"/"p2"/"warmup"/"joint"), every loss term of ``stisenet_losses`` and every entry of
                             ``monitor_terms`` (the columns below)
    val.jsonl                one line per validation: "step" (updates done), "loss_m" (mean over the
                             labelled frames of the validation windows), "accuracy" (% of those frames)
    checkpoints/last.pt      written every ``ckpt_every`` updates, at each new best validation and at
                             the end (the budget spent, or an early stop), atomically
    checkpoints/best.pt      a copy of last.pt at the best validation accuracy so far (runs that validate)
    checkpoints/step-XXXXXXXX.pt   the same as last.pt, kept, with ``keep_checkpoints``

log.jsonl columns, by variant (every loss term of the batch, whichever side it updated):

    ``loss_m``, ``loss_p1``                              every variant (``loss_p1`` = alpha ``loss_m``
                                                         for "na" and the baselines)
    ``loss_r``, ``loss_f1``, ``loss_f2``, ``adv_f1``,    "stisenet" and "no": reconstruction, the
    ``adv_f2``, ``loss_p2``, ``loss_task``,             disentanglers' errors on the true and on random
    ``ref_f1``, ``ref_f2``                               targets, P2's objective, P1's without its
                                                         adversarial terms; ``ref_f1``/``ref_f2``:
                                                         the error of a disentangler predicting the
                                                         batch mean of its target (the codes' variance)
    ``loss_d``, ``adv_d``, ``acc_d``                     "stisenet": D's cross-entropy on the true and
                                                         the uniform target, D's accuracy (%; chance
                                                         100 / n_techniques; null without labels)

Budget. ``max_steps`` counts in ``config.budget_unit`` (:mod:`stisenet.variants`): ``"updates"``,
or ``"p1"``, where the run makes ``updates_for_budget(max_steps, "p1", model)`` updates, stopping
right after its ``max_steps``-th P1 update, and ``val_every`` counts P1 updates too.

Validation, best checkpoint, early stopping. With validation trials the run validates every
``val_every`` (and at the end); each validation whose accuracy beats every earlier one writes
last.pt and then best.pt (a copy of it, so best.pt holds the step). With ``patience`` > 0 the run
stops after ``patience`` validations in a row without a new best; last.pt then records the stop,
and calling :func:`train` again on the folder trains no further (whatever ``max_steps``). The
early-stopping state (best step and accuracy, validations since, stopped) and the seconds spent
in the training loop so far (``wall_s``; a killed call's work after its last checkpoint is
redone, and counted, once) are part of every checkpoint; :func:`run_summary` reads them.

DistributedDataParallel. Under ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) a gloo
(CPU) or NCCL (CUDA, one GPU per process, ``cuda:LOCAL_RANK``) process group is set up, every
rank reads its own shard (``DistributedSampler`` with the same seed), gradients are averaged
across ranks, and only rank 0 writes files; logged losses are the means over the ranks. Rank 0
validates and sends the accuracy to every rank, so all take the same early-stopping decisions.
The scheduled optimizer updates one side per batch, P1 with ``backward(inputs=P1)`` and P2 with a
second forward through P2 alone, which a DDP wrapper around the whole model cannot follow: it
waits for a gradient of every parameter in the forward graph, and ``backward(inputs=P1)`` never
produces P2's (``find_unused_parameters`` does not help, as P2's parameters are in the graph).
Our choice: one DDP wrapper per side. Each wraps a module that holds only that side's modules
(so DDP hooks only that side's parameters) and computes the model's own method: ``forward`` for
the P1 pass, ``adversaries`` for the P2 pass. In a P1 update every P1 parameter gets a gradient
and P2's are not DDP's business; in a P2 update P1 runs under ``no_grad``, where its wrapper does
no gradient bookkeeping. Neither wrapper needs ``find_unused_parameters``, and the model, its
``state_dict`` and the optimizer stay those of the single-process run.
Both wrappers broadcast rank 0's weights when built, so every rank starts (and stays) identical.

Long chunks. With ``chunk_length`` (causal models) the training and validation windows are that
many model frames long instead of ``t_obs``; a shorter trial is one window of its whole length,
and :func:`stisenet.windows.pad_windows` pads each batch to its longest window with a ``valid``
mask that every loss term honours. Each window starts from the zero state (truncated BPTT), as
a streamed trial does at its first frame. Without it nothing changes: ``t_obs`` windows, shorter
trials dropped, the default collation.

Kinematic augmentation. ``kin_noise``, ``kin_scale`` and ``kin_offset`` (TrainConfig) perturb the
normalised kinematics of every training batch (:func:`augment_kinematics`), from a generator
seeded by the run seed, the rank and the update index: no draw from the global RNG, and a resumed
run draws what the uninterrupted one would.

Blanked kinematics. With ``kin_dropout`` p > 0 (TrainConfig) each training window's kinematics and
events are set to 0 (the normalised mean; no events) with probability p (:func:`blank_windows`, a
generator seeded as the augmentation's), so a model that also reads images must learn the state
from them, where it would otherwise lean on its kinematics alone.

Class balance. With ``class_balance`` p > 0 (TrainConfig) the state loss L_M weights each frame
by its class's ``(N / (C n_c)) ** p`` (:func:`stisenet.losses.class_weights`), from the labelled
frames of the training trials (each frame once, not per overlapping window); every side of the
schedule uses the same weights. Validation losses and all scores stay unweighted.

Frozen visual trunk. With ``freeze_vis_trunk`` the visual trunk keeps its initial weights (from
``unet_init`` when given, as in the paper); its per-frame features are computed once
(:func:`stisenet.windows.compute_visual_features`) and the visual LSTM trains on them, which makes
vision affordable on a CPU. The saved model is a plain StiseNet: at inference it reads images.
"""

from __future__ import annotations

import contextlib
import filecmp
import hashlib
import itertools
import json
import math
import random
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler
from tqdm.auto import tqdm

from generators.fileio import DataError, atomic_write, atomic_write_text
from stisenet.checkpoint import CHECKPOINT_FIX, read_torch_file
from stisenet.config import StiseNetConfig
from stisenet.distributed import DistributedStiseNet, ProcessGroup
from stisenet.losses import class_weights, masked_cross_entropy
from stisenet.model import StiseNet
from stisenet.runconfig import FORMAT_VERSION, OPERATIONAL_FIELDS, ResolvedRun, TrainConfig, check_same_run
from stisenet.schedule import ScheduledAdversarialOptimizer
from stisenet.trial import Trial
from stisenet.unet import PAPER_CLASSES, UNet
from stisenet.variants import budget_done, p1_updates, updates_for_budget
from stisenet.windows import WindowDataset, compute_visual_features, pad_windows

__all__ = ["BEST_CHECKPOINT", "CHECKPOINT_DIR", "CONFIG_FILE", "LAST_CHECKPOINT", "LOG_FILE", "OPERATIONAL_FIELDS",
           "VAL_LOG_FILE", "TrainConfig", "VisualFeatureStiseNet", "build_model", "load_checkpoint", "run_summary",
           "augment_kinematics", "blank_windows", "check_module_names", "train"]

CONFIG_FILE = "config.json"
LOG_FILE = "log.jsonl"
VAL_LOG_FILE = "val.jsonl"
CHECKPOINT_DIR = "checkpoints"
LAST_CHECKPOINT = "last.pt"
BEST_CHECKPOINT = "best.pt"


class VisualFeatureStiseNet(StiseNet):
    """StiseNet that can take its visual trunk's output precomputed, and freeze that trunk.

    ``batch["vis_features"]`` (B, T, F), the per-frame features of :meth:`frame_features`
    (F = the deepest map's channels times vis_grid squared), stands in for ``batch["vis"]``: the visual LSTM reads it
    directly, which is what the model computes from the images anyway. Parameters and
    ``state_dict`` keys are StiseNet's, and batches with images behave exactly as in StiseNet.
    """

    def __init__(self, config: StiseNetConfig, unet: UNet | None = None):
        super().__init__(config, unet)
        self.vis_trunk_frozen = False

    def freeze_visual_trunk(self) -> None:
        """Stop training the visual trunk: it leaves P1 and no longer requires gradients."""
        self.extractors["vis"].trunk.requires_grad_(False)
        self.vis_trunk_frozen = True

    def p1_parameters(self) -> list[nn.Parameter]:
        """P1's parameters, without the visual trunk's once it is frozen."""
        params = super().p1_parameters()
        if not self.vis_trunk_frozen:
            return params
        frozen = {id(p) for p in self.extractors["vis"].trunk.parameters()}
        return [p for p in params if id(p) not in frozen]

    def frame_features(self, images: torch.Tensor) -> torch.Tensor:
        """The visual trunk's per-frame output: (N, C, S, S) images -> (N, F), its deepest map pooled to a
        grid; with a U-Net (``mask_channel="unet"``) channel 3 is its predicted mask first."""
        if self.unet is not None:
            images = self._with_predicted_mask(images.unsqueeze(1)).squeeze(1)  # (N, 4, S, S)
        return self.extractors["vis"].frame_features(images)

    def _features(self, batch: dict[str, torch.Tensor], state: dict) -> tuple[torch.Tensor, dict]:
        """H and the extractors' new states, as in StiseNet, from ``batch["vis_features"]`` instead of
        images when it is present."""
        if "vis_features" not in batch or "vis" not in self.extractors:
            return super()._features(batch, state)
        missing = [m for m in self.config.modalities if m != "vis" and m not in batch]
        if missing:
            raise ValueError(f"batch lacks {missing}: this model reads {list(self.config.modalities)}")
        vis = batch["vis_features"].float()
        width = self.extractors["vis"].n_features
        if vis.ndim != 3 or vis.shape[2] != width:
            raise ValueError(f"batch['vis_features'] has shape {tuple(vis.shape)}, expected (B, T, {width})")
        parts, new = [], {}  # (B, T, n_<name> * directions) each
        for name, extractor in self.extractors.items():
            x = vis if name == "vis" else batch[name].float()
            h, new[name] = (extractor.read if name == "vis" else extractor)(x, state.get(name))
            parts.append(h)
        return torch.cat(parts, dim=-1), new  # (B, T, h_dim)


def build_model(config: StiseNetConfig) -> nn.Module:
    """The network of a config: :class:`VisualFeatureStiseNet` for StiseNet and its ablations, a
    :class:`~stisenet.baselines.Baseline` for the kinematics-only ``lstm`` and ``tcn``."""
    from stisenet.baselines import Baseline
    from stisenet.variants import BASELINES

    if config.variant in BASELINES:
        return Baseline(config)
    unet = UNet(3, len(PAPER_CLASSES), config.vis_width, config.vis_depth) if config.mask_channel == "unet" else None
    return VisualFeatureStiseNet(config, unet)


def _readout(model: nn.Module) -> nn.Linear:
    """The per-frame state read-out layer of a StiseNet or a baseline."""
    return model.net.head if hasattr(model, "net") else model.M.head


def check_module_names(cfg: TrainConfig, model: nn.Module | None = None) -> dict[str, nn.Module]:
    """``model``'s P1 modules by name; ValueError where ``cfg.freeze`` or ``cfg.reinit`` names another.

    Without ``model``, the names are checked on ``build_model(cfg.model)`` (they depend on the variant
    and the inputs only), and only where ``freeze`` or ``reinit`` is set: before any run is made.
    """
    if model is None:
        if not (cfg.freeze or cfg.reinit):
            return {}
        model = build_model(cfg.model)
    modules = model.p1_modules()
    for field in ("freeze", "reinit"):
        unknown = [m for m in getattr(cfg, field) if m not in modules]
        if unknown:
            raise ValueError(f"{field}: no P1 module {unknown}; modules are {sorted(modules)}")
    return modules


def _init_from_run(model: nn.Module, cfg: TrainConfig) -> None:
    """Fine-tuning: load a pretrained run's weights (but those of the ``reinit`` modules), map or reset
    the read-out, freeze modules."""
    path = Path(cfg.init_from) / CHECKPOINT_DIR / LAST_CHECKPOINT
    if not path.is_file():
        raise ValueError(f"init_from {cfg.init_from}: no checkpoint at {path}; train the pretrained run first")
    modules = check_module_names(cfg, model)
    source = load_checkpoint(path)["model"]
    fresh = {f"{m}.{n}" for m in cfg.reinit for n in modules[m].state_dict()}  # keys left as initialised
    source = {k: v for k, v in source.items() if k not in fresh}
    own = model.state_dict()
    head = _readout(model)
    head_names = {n for n, p in model.named_parameters() if any(p is q for q in head.parameters())}
    if cfg.head_map is None:
        mismatched = [k for k in own if k in source and source[k].shape != own[k].shape]
        if mismatched:
            raise ValueError(f"init_from {cfg.init_from}: shapes differ for {mismatched[:3]} (other classes?); "
                             "give head_map (an empty one re-initialises the read-out)")
    missing = [k for k in own if k not in source and k not in head_names and k not in fresh]
    if missing:
        raise ValueError(f"init_from {cfg.init_from}: the pretrained model lacks {missing[:3]}; "
                         "pretrain with the same variant and modalities")
    keep = {k: v for k, v in source.items() if k in own and v.shape == own[k].shape
            and (cfg.head_map is None or k not in head_names)}
    model.load_state_dict(keep, strict=False)
    if cfg.head_map and not head_names & fresh:  # a reinitialised M keeps its fresh read-out
        (w_name,) = [n for n in head_names if n.endswith("weight")]
        (b_name,) = [n for n in head_names if n.endswith("bias")]
        w_src, b_src = source[w_name], source[b_name]
        with torch.no_grad():
            for target, sources in cfg.head_map.items():
                if sources:
                    head.weight[int(target)] = w_src[sources].mean(0)
                    head.bias[int(target)] = b_src[sources].mean()
    for name in cfg.freeze:
        modules[name].requires_grad_(False)


def train(config: TrainConfig, train_trials: Sequence[Trial], val_trials: Sequence[Trial] | None,
          out_dir: str | Path, *, max_steps: int, device: str | torch.device = "cpu", resume: bool = True,
          progress: bool = True) -> VisualFeatureStiseNet:
    """Train StiseNet on windows of ``train_trials`` until its budget is spent or it stops early.

    Parameters
    ----------
    config : TrainConfig
        The run's settings.
    train_trials : sequence of Trial
        Training trials: they give the windows, the normaliser, the vocabularies.
    val_trials : sequence of Trial, optional
        Validated on every ``config.val_every`` (in ``config.budget_unit``) and at the end; needed
        by ``config.patience``.
    out_dir : str or pathlib.Path
        The run folder (see the module notes).
    max_steps : int
        The run's budget in ``config.budget_unit``: total updates (P1 and P2 each count one), or
        P1 updates. It is the run's, not this call's: a resumed run stops at the same step as an
        uninterrupted one.
    device : str or torch.device
        ``"cpu"``, ``"cuda"`` ...; under torchrun with CUDA each process takes ``cuda:LOCAL_RANK``.
    resume : bool
        Continue from ``out_dir/checkpoints/last.pt`` when it exists; False starts over (the
        folder's previous config, logs and checkpoints are replaced).
    progress : bool
        Show a tqdm progress bar (rank 0 only).

    Returns
    -------
    VisualFeatureStiseNet
        The trained model (unwrapped, on the device).

    Raises
    ------
    ValueError
        On bad settings or data, or when resuming a run whose resolved config differs.
    """
    if not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 0:
        raise ValueError(f"max_steps is {max_steps!r}; use an integer >= 0")
    if config.patience > 0 and not val_trials:
        raise ValueError(f"patience {config.patience} (early stopping) needs validation trials; "
                         "give val_trials or set patience 0")
    group = ProcessGroup.from_env(device)
    try:
        model = _Trainer(config, train_trials, list(val_trials or ()), Path(out_dir), group, progress).run(
            max_steps, resume)
    except BaseException:
        group.close(wait=False)  # the other ranks may never reach a barrier
        raise
    group.close(wait=True)
    return model


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint with ``torch.load(weights_only=True)``, on the CPU.

    Returns
    -------
    dict
        ``format_version``, ``step`` (updates done), ``world_size``, ``model`` (state_dict),
        ``optimizer`` (``ScheduledAdversarialOptimizer.state_dict``), ``rng`` (one entry per rank),
        ``early_stopping`` (``best_step``, ``best_accuracy``, ``bad``: validations since the best,
        ``stopped``) and ``wall_s`` (seconds in the training loop so far); a checkpoint written
        before these existed reads as never validated, not stopped, ``wall_s`` None.
    """
    checkpoint = read_torch_file(path)  # a truncated or corrupt file is a DataError naming it
    if not isinstance(checkpoint, dict) or checkpoint.get("format_version") != FORMAT_VERSION:
        raise DataError(f"{path} is not a format-{FORMAT_VERSION} StiseNet checkpoint; {CHECKPOINT_FIX}")
    checkpoint.setdefault("early_stopping", asdict(EarlyStopping()))
    checkpoint.setdefault("wall_s", None)
    return checkpoint


def run_summary(run_dir: str | Path) -> dict:
    """What a run folder's training did, from its config.json and last checkpoint.

    Returns
    -------
    dict
        ``updates`` (total updates done), ``p1_updates`` (of which P1), ``budget_unit``,
        ``best_step`` (updates done at the best validation; None without validation),
        ``best_accuracy`` (%, or None), ``stopped_early`` (bool) and ``wall_s`` (seconds in the
        training loop, summed over the calls that trained it; None for an old checkpoint).
    """
    run_dir = Path(run_dir)
    train_config = TrainConfig.from_dict(json.loads((run_dir / CONFIG_FILE).read_text())["train"])
    checkpoint = load_checkpoint(run_dir / CHECKPOINT_DIR / LAST_CHECKPOINT)
    stopping = checkpoint["early_stopping"]
    return {"updates": checkpoint["step"], "p1_updates": p1_updates(checkpoint["step"], train_config.model),
            "budget_unit": train_config.budget_unit, "best_step": stopping["best_step"],
            "best_accuracy": stopping["best_accuracy"], "stopped_early": stopping["stopped"],
            "wall_s": checkpoint["wall_s"]}


@dataclass
class EarlyStopping:
    """The best validation so far and whether the run has stopped early (a checkpoint's ``early_stopping``).

    Attributes
    ----------
    patience : int
        Validations in a row without a new best after which the run stops; 0: never.
    best_step : int or None
        Updates done at the best validation.
    best_accuracy : float or None
        Its accuracy (%).
    bad : int
        Validations since the best.
    stopped : bool
        The run stopped early.
    """

    patience: int = 0
    best_step: int | None = None
    best_accuracy: float | None = None
    bad: int = 0
    stopped: bool = False

    def update(self, step: int, accuracy: float) -> bool:
        """Take a validation's accuracy; return whether it is a new best (strictly above every earlier one)."""
        if self.best_accuracy is None or accuracy > self.best_accuracy:
            self.best_step, self.best_accuracy, self.bad = step, accuracy, 0
            return True
        self.bad += 1
        self.stopped = 0 < self.patience <= self.bad
        return False



class _ResumableSampler(DistributedSampler):
    """``DistributedSampler`` (shuffled by ``seed + epoch``) that can start an epoch at sample ``start``."""

    def __init__(self, dataset, num_replicas: int, rank: int, seed: int):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed)
        self.start = 0

    def __iter__(self) -> Iterator[int]:
        return itertools.islice(super().__iter__(), self.start, None)

    def __len__(self) -> int:
        return self.num_samples - self.start


class _Trainer:
    """One call of :func:`train`: set-up, the update loop, logs and checkpoints."""

    def __init__(self, config: TrainConfig, train_trials: Sequence[Trial], val_trials: list[Trial], out: Path,
                 group: ProcessGroup, progress: bool):
        self.group, self.out, self.progress = group, out, progress
        self.resolved = ResolvedRun.from_data(config, train_trials, val_trials, group.world_size)
        self.config = cfg = self.resolved.config
        self.device = group.device

        if cfg.model.mask_channel == "unet" and cfg.unet_init is None and cfg.init_from is None:
            raise ValueError("TrainConfig.model.mask_channel is 'unet' without a U-Net; give unet_init (stise train "
                             "--unet PATH or --pretrain-unet-steps N)")
        _seed_everything(cfg.seed)  # model initialisation: the same on every rank
        self.model = build_model(cfg.model).to(self.device)
        if cfg.unet_init is not None:
            unet = UNet(3, len(PAPER_CLASSES), cfg.model.vis_width, cfg.model.vis_depth)
            unet.load_state_dict(torch.load(cfg.unet_init, map_location="cpu", weights_only=True))
            self.model.extractors["vis"].init_from_unet(unet.to(self.device))
            if self.model.unet is not None:  # mask_channel "unet": the same U-Net predicts the mask channel
                self.model.unet.load_state_dict(unet.state_dict())
        if cfg.init_from is not None:
            _init_from_run(self.model, cfg)
        visual_features = None
        if cfg.freeze_vis_trunk:
            self.model.freeze_visual_trunk()
            visual_features = compute_visual_features([*train_trials, *val_trials], self.resolved.spec,
                                                      self.model.frame_features, device=self.device)

        chunked = cfg.chunk_length is not None  # long chunks: short trials are whole windows, batches padded
        windows = dict(t_obs=cfg.chunk_length or cfg.model.t_obs, stride=cfg.stride, keep_short=chunked,
                       visual_features=visual_features)
        dataset = WindowDataset(train_trials, self.resolved.spec, techniques=self.resolved.techniques(train_trials),
                                **windows)
        self.sampler = _ResumableSampler(dataset, group.world_size, group.rank, cfg.seed)
        self.loader_generator = torch.Generator()
        loading = dict(num_workers=cfg.num_workers, pin_memory=self.device.type == "cuda",
                       collate_fn=pad_windows if chunked else None)
        self.loader = DataLoader(dataset, cfg.batch_size, sampler=self.sampler, generator=self.loader_generator,
                                 **loading)
        self.batches_per_epoch = math.ceil(self.sampler.num_samples / cfg.batch_size)
        self.val_loader = None
        if val_trials and group.is_main:
            val_set = WindowDataset(val_trials, self.resolved.spec, techniques=self.resolved.techniques(val_trials),
                                    **windows)
            # its own generator: a DataLoader without one draws its iterator's base seed from the global
            # torch RNG, so each validation would shift the training randomness (dropout, random targets)
            self.val_loader = DataLoader(val_set, cfg.batch_size, generator=torch.Generator().manual_seed(0),
                                         **loading)
        stepper = self.model if group.world_size == 1 else DistributedStiseNet(self.model, self.device)
        class_weight = None
        if cfg.class_balance > 0:  # the state loss weighted by the training frames' class frequencies
            class_weight = class_weights(dataset.state_counts(cfg.model.n_classes), cfg.class_balance).to(self.device)
        self.optimizer = ScheduledAdversarialOptimizer(stepper, class_weight)
        self.validates = bool(val_trials)  # on every rank (rank 0 alone holds the validation loader)
        self.stopping = EarlyStopping(cfg.patience)
        self.wall_s, self.clock = 0.0, time.monotonic()  # loop seconds of earlier calls; this call's start

    # -- the loop ---------------------------------------------------------------------------------

    def run(self, max_steps: int, resume: bool) -> VisualFeatureStiseNet:
        cfg = self.config
        total = updates_for_budget(max_steps, cfg.budget_unit, cfg.model)  # updates of the whole run
        resumed = self._restore(resume)
        self.clock = time.monotonic()
        if not resumed and total == 0:
            self._save_checkpoint(0)  # a run of 0 steps still leaves a loadable model
        if self.stopping.stopped:
            total = self.optimizer.n_steps  # stopped early: a finished run
        main = self.group.is_main
        with (open(self.out / LOG_FILE, "a") if main else contextlib.nullcontext()) as log, \
                tqdm(total=total, initial=self.optimizer.n_steps, desc="train", unit="step", dynamic_ncols=True,
                     disable=not (self.progress and main)) as bar:
            for epoch, batch in self._batches(total):
                batch = self._augment(batch, self.optimizer.n_steps)
                report = _nan_to_none(self.group.mean(self.optimizer.step(_to_device(batch, self.device))))
                step = self.optimizer.n_steps  # updates done
                bar.update(1)
                if log is not None:
                    log.write(json.dumps({"step": report.pop("step"), "epoch": epoch, **report}) + "\n")
                    if _every(step, cfg.log_every):
                        log.flush()
                        bar.set_postfix(phase=report["phase"], loss_m=f"{report['loss_m']:.4f}", refresh=False)
                saved = False
                if self.validates and (step == total or self._validation_due(step)):
                    saved = self._validate(step, bar, log)
                if not saved and (step == total or self.stopping.stopped or _every(step, cfg.ckpt_every)):
                    self._save_checkpoint(step, log)
                if self.stopping.stopped:
                    break
        return self.model

    def _augment(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        """The batch of update ``step`` with its kinematics augmented (TrainConfig ``kin_noise`` ...) and,
        with ``kin_dropout``, some windows' kinematics and events blanked."""
        cfg = self.config
        if "kin" in batch and (cfg.kin_noise or cfg.kin_scale or cfg.kin_offset):
            generator = torch.Generator().manual_seed(_derived_seed("stisenet.augment", cfg.seed, self.group.rank, step))
            batch = {**batch, "kin": augment_kinematics(batch["kin"], noise=cfg.kin_noise, scale=cfg.kin_scale,
                                                        offset=cfg.kin_offset, generator=generator)}
        if cfg.kin_dropout:
            generator = torch.Generator().manual_seed(_derived_seed("stisenet.kin_dropout", cfg.seed, self.group.rank,
                                                                    step))
            batch = blank_windows(batch, cfg.kin_dropout, ("kin", "evt"), generator)
        return batch

    def _validation_due(self, step: int) -> bool:
        """Whether ``step`` updates done end a validation period (``val_every``, in the budget unit)."""
        unit, model, period = self.config.budget_unit, self.config.model, self.config.val_every
        done = budget_done(step, unit, model)
        return _every(done, period) and done != budget_done(step - 1, unit, model)

    def _restore(self, resume: bool) -> bool:
        """Load the folder's last checkpoint (when resuming and there is one) or seed a fresh run; prepare the folder.

        Returns whether a checkpoint was loaded.
        """
        path = self.out / CHECKPOINT_DIR / LAST_CHECKPOINT
        checkpoint = None
        if resume and path.is_file():
            self._check_same_run()
            checkpoint = load_checkpoint(path)
        self.group.barrier()  # every rank has read the folder before rank 0 changes it
        if checkpoint is not None:
            self.model.load_state_dict(checkpoint["model"])
            self.optimizer.load_state_dict(checkpoint["optimizer"])
            _set_rng_state(checkpoint["rng"][self.group.rank])
            self.stopping = EarlyStopping(**(checkpoint["early_stopping"] | {"patience": self.config.patience}))
            self.wall_s = checkpoint["wall_s"] or 0.0
        else:
            _seed_everything(_stream_seed(self.config.seed, self.group.rank))  # dropout, random targets
        if self.group.is_main:
            self._prepare_folder(checkpoint["step"] if checkpoint is not None else None)
        return checkpoint is not None

    def _batches(self, max_steps: int) -> Iterator[tuple[int, dict[str, torch.Tensor]]]:
        """(epoch, batch) for the updates from the optimizer's step count to ``max_steps``.

        The update count fixes the data position: epoch ``step // batches_per_epoch``, and within
        it the batch ``step % batches_per_epoch``, where the sampler starts.
        """
        step = self.optimizer.n_steps
        while step < max_steps:
            epoch, offset = divmod(step, self.batches_per_epoch)
            self.sampler.set_epoch(epoch)
            self.sampler.start = offset * self.config.batch_size
            self.loader_generator.manual_seed(self.config.seed + epoch)  # worker seeds: a function of the epoch
            for batch in itertools.islice(self.loader, max_steps - step):
                yield epoch, batch
                step += 1

    def _validate(self, step: int, bar: tqdm, log) -> bool:
        """Validate (rank 0), take the accuracy on every rank; at a new best write last.pt, then best.pt.

        Returns whether it wrote a checkpoint.
        """
        line = self._validation_scores(step) if self.group.is_main else None
        if self.group.world_size > 1:
            line = self.group.broadcast(line)
        if self.group.is_main:
            with open(self.out / VAL_LOG_FILE, "a") as f:
                f.write(json.dumps(line) + "\n")
            bar.set_postfix(val_accuracy=f"{line['accuracy']:.1f}", refresh=False)
        if not self.stopping.update(step, line["accuracy"]):
            return False
        self._save_checkpoint(step, log)
        if self.group.is_main:
            self._copy_best()
        return True

    @torch.no_grad()
    def _validation_scores(self, step: int) -> dict:
        """Frame-wise loss_m and accuracy over the validation windows (rank 0; no RNG is used)."""
        self.model.eval()
        loss, correct, labelled = 0.0, 0, 0
        for batch in self.val_loader:
            batch = _to_device(batch, self.device)
            logits, state = self.model(batch)["logits"], batch["state"]
            n = int((state != -1).sum())
            loss += float(masked_cross_entropy(logits, state)) * n
            correct += int(((logits.argmax(-1) == state) & (state != -1)).sum())
            labelled += n
        self.model.train()
        return {"step": step, "loss_m": loss / max(labelled, 1), "accuracy": 100.0 * correct / max(labelled, 1)}

    # -- files ------------------------------------------------------------------------------------

    def _check_same_run(self) -> None:
        """Raise unless the folder's run has this run's config (operational fields aside)."""
        check_same_run(self.out / CONFIG_FILE, self.resolved.to_dict(), where=str(self.out), depth=1,
                       fix="use another out_dir or resume=False")

    def _prepare_folder(self, resumed_step: int | None) -> None:
        """Rank 0: write config.json, then empty the logs (fresh run) or cut them back to the checkpoint."""
        checkpoints = self.out / CHECKPOINT_DIR
        checkpoints.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out / CONFIG_FILE, json.dumps(self.resolved.to_dict(), indent=1) + "\n")
        if resumed_step is None:
            for old in [*checkpoints.glob("step-*.pt"), checkpoints / LAST_CHECKPOINT, checkpoints / BEST_CHECKPOINT]:
                old.unlink(missing_ok=True)
            for name in (LOG_FILE, VAL_LOG_FILE):
                (self.out / name).write_text("")
            return
        _truncate_log(self.out / LOG_FILE, lambda line: line["step"] < resumed_step)
        _truncate_log(self.out / VAL_LOG_FILE, lambda line: line["step"] <= resumed_step)
        best = checkpoints / BEST_CHECKPOINT
        if self.stopping.best_step == resumed_step and not (
                best.is_file() and filecmp.cmp(best, checkpoints / LAST_CHECKPOINT, shallow=False)):
            self._copy_best()  # killed between last.pt and best.pt of a new best

    def _save_checkpoint(self, step: int, log=None) -> None:
        """Write last.pt (and, kept, step-XXXXXXXX.pt) after flushing ``log``; a collective."""
        rng = self.group.gather(_rng_state())  # a collective: every rank takes part
        if not self.group.is_main:
            return
        if log is not None:
            log.flush()  # the log holds every update the checkpoint has done
        state = {"format_version": FORMAT_VERSION, "step": step, "world_size": self.group.world_size,
                 "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "rng": rng,
                 "early_stopping": asdict(self.stopping),
                 "wall_s": self.wall_s + time.monotonic() - self.clock}
        folder = self.out / CHECKPOINT_DIR
        atomic_write(folder / LAST_CHECKPOINT, lambda tmp: torch.save(state, tmp))
        if self.config.keep_checkpoints:
            atomic_write(folder / f"step-{step:08d}.pt", lambda tmp: torch.save(state, tmp))

    def _copy_best(self) -> None:
        """Rank 0: best.pt := last.pt, atomically."""
        folder = self.out / CHECKPOINT_DIR
        atomic_write(folder / BEST_CHECKPOINT, lambda tmp: shutil.copyfile(folder / LAST_CHECKPOINT, tmp))


def blank_windows(batch: dict[str, torch.Tensor], p: float, keys, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """``batch`` with the inputs ``keys`` of each window set to 0, with probability ``p`` per window
    (one draw per window, shared by the keys; TrainConfig ``kin_dropout``).

    Examples
    --------
    >>> batch = {"kin": torch.ones(4, 3, 2), "evt": torch.ones(4, 3, 1), "vis": torch.ones(4, 3, 5)}
    >>> out = blank_windows(batch, 0.5, ("kin", "evt"), torch.Generator().manual_seed(0))
    >>> blank = out["kin"].sum(dim=(1, 2)) == 0
    >>> bool(torch.equal(blank, out["evt"].sum(dim=(1, 2)) == 0)), torch.equal(out["vis"], batch["vis"])
    (True, True)
    """
    present = [k for k in keys if k in batch]
    if not present:
        return batch
    B = batch[present[0]].shape[0]
    keep = (torch.rand(B, generator=generator) >= p).float()  # (B,) 1 keeps the window's inputs
    return {**batch, **{k: batch[k] * keep.view(B, *([1] * (batch[k].dim() - 1))).to(batch[k]) for k in present}}


def augment_kinematics(kin: torch.Tensor, *, noise: float, scale: float, offset: float,
                       generator: torch.Generator) -> torch.Tensor:
    """Perturb a batch of normalised kinematic windows: per-window gain and offset, per-frame noise.

    ``out = kin * (1 + scale * g) + offset * o + noise * n`` with ``g``, ``o`` of shape (B, 1, K)
    (one draw per window and feature) and ``n`` of shape (B, T, K), all standard normal from
    ``generator``. The gain and offset imitate a trial whose feature sits at another level or
    spread (another surgeon, another calibration); the noise, sensor jitter.

    Parameters
    ----------
    kin : Tensor
        (B, T, K) kinematic features, z-scored.
    noise, scale, offset : float
        Standard deviations, in z units; 0 leaves that part out.
    generator : torch.Generator
        The only source of randomness.

    Returns
    -------
    Tensor
        (B, T, K), a new tensor; ``kin`` itself is unchanged.

    Examples
    --------
    >>> kin = torch.zeros(2, 5, 3)
    >>> out = augment_kinematics(kin, noise=0.0, scale=0.5, offset=1.0, generator=torch.Generator().manual_seed(0))
    >>> out.shape, bool((out[:, :1] == out).all())  # no per-frame noise: one offset per window and feature
    (torch.Size([2, 5, 3]), True)
    >>> torch.equal(augment_kinematics(kin, noise=0, scale=0, offset=0, generator=torch.Generator()), kin)
    True
    """
    B, T, K = kin.shape
    g = torch.randn(B, 1, K, generator=generator, dtype=kin.dtype)  # (B, 1, K) gain draws
    o = torch.randn(B, 1, K, generator=generator, dtype=kin.dtype)  # (B, 1, K) offset draws
    n = torch.randn(B, T, K, generator=generator, dtype=kin.dtype)  # (B, T, K) per-frame noise
    return kin * (1 + scale * g) + offset * o + noise * n


def _every(step: int, period: int) -> bool:
    """Whether ``step`` is a multiple of ``period`` (never for period 0)."""
    return period > 0 and step % period == 0


def _nan_to_none(report: dict) -> dict:
    """``report`` with NaN floats (``acc_d`` of a batch without technique labels) as None: JSON null."""
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in report.items()}


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _truncate_log(path: Path, keep) -> None:
    """Keep the JSON lines of ``path`` for which ``keep(line)`` holds (a torn last line is dropped)."""
    if not path.is_file():
        path.write_text("")
        return
    kept = []
    for text in path.read_text().splitlines():
        try:
            line = json.loads(text)
        except json.JSONDecodeError:
            continue
        if keep(line):
            kept.append(text + "\n")
    atomic_write_text(path, "".join(kept))


# ------------------------------------------------------------------ randomness -------------------

def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _derived_seed(name: str, *parts: int) -> int:
    """A seed in [0, 2**63) that is a stable function of a stream name and integers (sha256 of them)."""
    digest = hashlib.sha256(":".join([name, *map(str, parts)]).encode()).digest()
    return int.from_bytes(digest[:8], "little") % 2**63


def _stream_seed(seed: int, rank: int) -> int:
    """Seed of a rank's training randomness, derived from the run seed (distinct from the init seed)."""
    return _derived_seed("stisenet.train", seed, rank)


def _rng_state() -> dict:
    """This process's RNG states as tensors and primitives (``weights_only``-loadable)."""
    _, keys, pos, has_gauss, cached_gaussian = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos), "has_gauss": int(has_gauss),
                  "cached_gaussian": float(cached_gaussian)},
        "python": {"version": version, "state": torch.tensor(internal, dtype=torch.int64), "gauss_next": gauss_next},
    }


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"].cpu())
    if state["cuda"]:
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"].tolist()), p["gauss_next"]))
