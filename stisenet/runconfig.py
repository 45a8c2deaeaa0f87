"""What defines a training run: its :class:`TrainConfig`, the config resolved from the data, the same-run check.

A run folder's ``config.json`` is :meth:`ResolvedRun.to_dict`. A run may be resumed only with
the same resolved config, the :data:`OPERATIONAL_FIELDS` aside; :func:`check_same_run` is that
check, used by the trainer (on ``config.json``) and by the training plan
(:mod:`stisenet.plan`, on ``train.config.json`` too).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from generators.fileio import strict_from_dict
from stisenet.config import StiseNetConfig
from stisenet.trial import Trial
from stisenet.variants import BUDGET_UNITS
from stisenet.windows import KIN_CENTERS, KIN_FRAMES, KIN_SOURCES, InputSpec, technique_ids, technique_vocabulary

__all__ = ["FORMAT_VERSION", "OPERATIONAL_FIELDS", "ResolvedRun", "TrainConfig", "check_same_run",
           "config_differences", "operational_fields"]

#: Version of the run folder's config.json and checkpoint layout.
FORMAT_VERSION = 1
#: TrainConfig fields that do not change what a run computes: a resumed run may change them
#: (``val_every`` only while ``patience`` is 0: with early stopping it decides when the run stops).
OPERATIONAL_FIELDS = ("log_every", "val_every", "ckpt_every", "keep_checkpoints", "num_workers")


@dataclass
class TrainConfig:
    """Everything that defines a training run besides its data, length and device.

    The learning rate, loss weights, gradient clipping and the P1:P2 schedule are fields of
    ``model`` (``model.lr`` ...), where :class:`~stisenet.schedule.ScheduledAdversarialOptimizer`
    reads them; they are not repeated here. ``model.kin_dim``, ``evt_dim``, ``n_classes`` and
    ``n_techniques`` are resolved from the training trials (the resolved config is in the run's
    config.json); ``n_techniques`` keeps its value only when the trials carry no technique label.

    Parameters
    ----------
    model : StiseNetConfig
        The model.
    batch_size : int
        Windows per batch (per rank under DDP).
    stride : int
        Model frames between the starts of consecutive training windows.
    chunk_length : int, optional
        Long-chunk training (truncated back-propagation through time): training windows of this
        many model frames instead of ``model.t_obs`` (which stays the input attention's span), a
        trial shorter than that being one window of its whole length (padded in its batch, the
        padding masked out of every loss). Every window starts from a zero state, so gradients
        span at most ``chunk_length`` frames. Causal models only (a bidirectional one would read
        the padding); >= ``model.t_obs``. None: windows of ``t_obs`` frames, shorter trials dropped.
    seed : int
        Seeds the model initialisation, the data order and the training randomness.
    log_every : int
        Updates between refreshes of the progress bar's losses and flushes of log.jsonl.
    val_every : int
        Budget (in ``budget_unit``) between validations; 0: validate only at the end (when there
        are val trials). In unit ``"p1"`` a validation follows every ``val_every``-th P1 update.
    budget_unit : {"updates", "p1"}
        How the run's budget (``train``'s ``max_steps``) and ``val_every`` are counted: every
        update, or P1 (predictor) updates only (:mod:`stisenet.variants`; the same for a model
        without P2).
    patience : int
        Early stopping: stop once this many validations in a row have not improved on the best
        validation accuracy so far; 0: never stop early. Needs validation trials and
        ``val_every`` > 0. Whenever a run validates, ``checkpoints/best.pt`` keeps its best model.
    ckpt_every : int
        Updates between checkpoints (one is also written at the end).
    keep_checkpoints : bool
        Also keep every checkpoint as ``checkpoints/step-XXXXXXXX.pt``.
    num_workers : int
        DataLoader worker processes (0: load in the training process).
    kin_source : {"psm", "all"}
        Kinematic blocks (:func:`stisenet.windows.kinematic_features`).
    kin_center : {"none", "causal"}
        ``"causal"``: every kinematic feature minus its running mean over the trial so far, before
        the z-score (:func:`stisenet.windows.causal_center`); removes per-trial offsets, stays causal.
    kin_frame : {"recorded", "camera"}
        ``"camera"``: the PSM kinematics relative to the endoscope, with JIGSAWS' axis conventions
        (:func:`stisenet.windows.camera_frame_kinematics`): simulated trials (recorded in the world
        frame) need their camera poses, which a dataset stores when it renders; JIGSAWS trials
        pass as they are. For sim-pretraining before real fine-tuning.
    kin_noise, kin_scale, kin_offset : float
        Training-time augmentation of the normalised kinematic features (z units; 0 disables each;
        :func:`stisenet.train.augment_kinematics`): per frame and feature, added Gaussian noise of
        std ``kin_noise``; per training window and feature, a gain ``1 + kin_scale * N(0, 1)`` and
        an offset of std ``kin_offset``. Drawn from a generator seeded by the run seed, the rank
        and the update index, so a resumed run draws what the uninterrupted one would. Validation
        and inference read the data unchanged.
    kin_dropout : float
        Probability that a training window's kinematics and events are blanked (set to 0 after
        normalisation, the training mean; events to none), so that a model reading images beside
        them must learn the state from its images too, and an image factor can then move it (ours;
        0 disables it). Drawn per window as the augmentation is; validation and inference read
        every input. Only for models that read ``vis`` and ``kin``.
    class_balance : float
        Class-balanced state loss: L_M weights each labelled training frame of state c by
        ``(N / (C n_c)) ** class_balance`` (``n_c`` frames of c among the ``N`` labelled training
        frames, ``C`` states seen; :func:`stisenet.losses.class_weights`), and averages over the
        frames' weights. 0 (the default) is the plain mean, 1 inverse frequency, 0.5 between.
        Validation and scores are unweighted.
    technique_clusters : dict of str to int, optional
        Technique label source: trial id -> cluster id (the clustering output). None: labels
        from the ground truth ``meta["technique"]``, by a vocabulary of the training trials.
    freeze_vis_trunk : bool
        Keep the visual trunk fixed and train on its precomputed features (see :mod:`stisenet.train`).
    init_from : str, optional
        Fine-tuning: a training run folder whose final weights initialise the model (every
        parameter of matching name and shape; the normaliser is refitted on this run's data).
    head_map : dict of str to list of int, optional
        With ``init_from``, how the state read-out (M's last layer, or a baseline's) is
        initialised when the class sets differ: target class (as a string) -> source classes
        whose weight rows are averaged; target classes not listed keep a fresh initialisation.
        An empty dict re-initialises the whole read-out; None keeps it (same classes only).
    freeze : list of str
        With ``init_from``, P1 modules kept at their initialisation, by name (``extractors.kin``, ``E``, ``M``,
        ``net`` ...; see ``p1_modules``).
    reinit : list of str
        With ``init_from``, P1 modules (names as for ``freeze``) left as a run without
        ``init_from`` starts them (a random initialisation, or the U-Net's encoder for the visual
        trunk under ``unet_init``) instead of the pretrained weights: which part of a pretrained
        model carries what transfers. A module in both lists stays at that start, fixed; a
        reinitialised ``M`` keeps its fresh read-out (``head_map`` does not apply).
    unet_init : str, optional
        Path of a trained segmentation UNet's state_dict (``torch.save(unet.state_dict())``, a
        ``UNet(3, 3, model.vis_width, model.vis_depth)``) to initialise the visual trunk from.
    """

    model: StiseNetConfig = field(default_factory=StiseNetConfig)
    batch_size: int = 16
    stride: int = 5
    chunk_length: int | None = None
    seed: int = 0
    log_every: int = 10
    val_every: int = 0
    budget_unit: str = "updates"
    patience: int = 0
    ckpt_every: int = 500
    keep_checkpoints: bool = False
    num_workers: int = 0
    kin_source: str = "psm"
    kin_center: str = "none"
    kin_frame: str = "recorded"
    kin_noise: float = 0.0
    kin_scale: float = 0.0
    kin_offset: float = 0.0
    kin_dropout: float = 0.0
    class_balance: float = 0.0
    technique_clusters: dict[str, int] | None = None
    freeze_vis_trunk: bool = False
    unet_init: str | None = None
    init_from: str | None = None
    head_map: dict[str, list[int]] | None = None
    freeze: tuple[str, ...] = ()
    reinit: tuple[str, ...] = ()

    def __post_init__(self):
        if isinstance(self.model, Mapping):
            self.model = StiseNetConfig.from_dict(dict(self.model))
        for name in ("batch_size", "stride", "log_every", "ckpt_every"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 1:
                _fail(name, f"is {getattr(self, name)!r}", "use a positive integer")
        for name in ("seed", "val_every", "num_workers", "patience"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 0:
                _fail(name, f"is {getattr(self, name)!r}", "use an integer >= 0")
        for name in ("keep_checkpoints", "freeze_vis_trunk"):
            if not isinstance(getattr(self, name), bool):
                _fail(name, f"is {getattr(self, name)!r}", "use true or false")
        if self.budget_unit not in BUDGET_UNITS:
            _fail("budget_unit", f"is {self.budget_unit!r}", f"use one of {BUDGET_UNITS}")
        if self.patience > 0 and self.val_every == 0:
            _fail("patience", f"is {self.patience} with val_every 0 (one validation, at the end)",
                  "set val_every > 0 or patience 0")
        if self.chunk_length is not None:
            if not _is_int(self.chunk_length) or self.chunk_length < self.model.t_obs:
                _fail("chunk_length", f"is {self.chunk_length!r}",
                      f"use an integer >= model.t_obs ({self.model.t_obs}), or null for t_obs windows")
            if not self.model.causal:
                _fail("chunk_length", "is set for a bidirectional model (causal=False), which would read the "
                      "padding of short trials", "drop chunk_length or use model.causal=true")
        if self.kin_source not in KIN_SOURCES:
            _fail("kin_source", f"is {self.kin_source!r}", f"use one of {KIN_SOURCES}")
        if self.kin_center not in KIN_CENTERS:
            _fail("kin_center", f"is {self.kin_center!r}", f"use one of {KIN_CENTERS}")
        if self.kin_frame not in KIN_FRAMES:
            _fail("kin_frame", f"is {self.kin_frame!r}", f"use one of {KIN_FRAMES}")
        for name in ("kin_noise", "kin_scale", "kin_offset"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0 <= value < 10):
                _fail(name, f"is {value!r}", "use a standard deviation in z units, >= 0 and < 10 (0 disables it)")
            setattr(self, name, float(value))
        if not (isinstance(self.kin_dropout, (int, float)) and not isinstance(self.kin_dropout, bool)
                and 0 <= self.kin_dropout < 1):
            _fail("kin_dropout", f"is {self.kin_dropout!r}", "use a probability in [0, 1) (0 disables it)")
        self.kin_dropout = float(self.kin_dropout)
        if self.kin_dropout and not {"vis", "kin"} <= set(self.model.modalities):
            _fail("kin_dropout", f"is {self.kin_dropout} for a model reading {'+'.join(self.model.modalities)}",
                  "use it with a model that reads vis and kin (it blanks the kinematics so the images must carry "
                  "the state), or set it to 0")
        if not (isinstance(self.class_balance, (int, float)) and not isinstance(self.class_balance, bool)
                and 0 <= self.class_balance <= 1):
            _fail("class_balance", f"is {self.class_balance!r}", "use an exponent in [0, 1] (0: unweighted, "
                  "1: inverse class frequency)")
        self.class_balance = float(self.class_balance)
        if self.technique_clusters is not None:
            clusters = self.technique_clusters
            if not isinstance(clusters, Mapping) or not all(
                    isinstance(k, str) and _is_int(v) and v >= 0 for k, v in clusters.items()):
                _fail("technique_clusters", "is not a mapping of trial id to cluster id",
                      "use {trial_id: integer >= 0, ...}")
            self.technique_clusters = dict(clusters)
        for name in ("freeze", "reinit"):
            value = getattr(self, name)
            if isinstance(value, str):
                _fail(name, f"is the string {value!r}", f'use a list of module names, e.g. ["{value}"]')
            setattr(self, name, tuple(value))
            if value and self.init_from is None:
                _fail(name, "is set without init_from", f"give the pretrained run in init_from, or drop {name}")
        if self.head_map is not None:
            if self.init_from is None:
                _fail("head_map", "is set without init_from", "give the pretrained run in init_from")
            if not isinstance(self.head_map, Mapping) or not all(
                    isinstance(v, (list, tuple)) and all(_is_int(i) and i >= 0 for i in v) for v in self.head_map.values()):
                _fail("head_map", "is not a mapping of target class to source classes", 'use {"0": [0, 3], ...}')
            self.head_map = {str(k): [int(i) for i in v] for k, v in self.head_map.items()}
        if (self.freeze_vis_trunk or self.unet_init is not None) and "vis" not in self.model.modalities:
            _fail("freeze_vis_trunk" if self.freeze_vis_trunk else "unet_init", "needs 'vis' in model.modalities",
                  "add 'vis' or drop the option")

    def to_dict(self) -> dict:
        """JSON-serialisable dict of every field (``model`` as a nested dict)."""
        return {**dataclasses.asdict(self), "model": self.model.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping) -> "TrainConfig":
        """Build from ``to_dict`` output; unknown keys are an error, missing keys take defaults."""
        return strict_from_dict(cls, d, "TrainConfig")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _fail(name: str, problem: str, fix: str):
    raise ValueError(f"TrainConfig.{name} {problem}; {fix}")



@dataclass
class ResolvedRun:
    """A run's settings once the training data has filled in the data-dependent ones (its config.json)."""

    config: TrainConfig
    spec: InputSpec
    state_names: list[str]
    event_names: list[str]
    vocabulary: list[str] | None
    train_ids: list[str]
    val_ids: list[str]
    world_size: int

    @classmethod
    def from_data(cls, config: TrainConfig, train_trials: Sequence[Trial], val_trials: Sequence[Trial],
                  world_size: int) -> "ResolvedRun":
        """Resolve ``config`` on the trials: vocabularies, normaliser, the model's data-dependent sizes.

        Raises ``ValueError`` (one line) when there are no training trials or the trials disagree
        on their state or event vocabularies.
        """
        if not train_trials:
            raise ValueError("no training trials")
        trials = [*train_trials, *val_trials]
        model = config.model
        state_names = list(train_trials[0].state_names)
        other = [t.id for t in trials if list(t.state_names) != state_names]
        if other:
            raise ValueError(f"trials {other} have another state vocabulary than {train_trials[0].id!r}; "
                             "map them to one vocabulary first")
        event_names = []
        if "evt" in model.modalities:
            event_names = list(train_trials[0].event_names)
            other = [t.id for t in trials if t.events is None or list(t.event_names) != event_names]
            if other or not event_names:
                raise ValueError(f"trials {other or [train_trials[0].id]} lack the events {event_names}; "
                                 "drop 'evt' from the modalities or use trials with events")
        spec = InputSpec.fit(model, train_trials, config.kin_source, config.kin_center, config.kin_frame)
        vocabulary = None
        if config.technique_clusters is not None:
            n_techniques = max(config.technique_clusters.values(), default=-1) + 1
        else:
            vocabulary = technique_vocabulary(train_trials)
            n_techniques = len(vocabulary)
        sizes = {"n_classes": len(state_names), "n_techniques": n_techniques or model.n_techniques}
        if "kin" in model.modalities:
            sizes["kin_dim"] = len(spec.kin_features)
        if "evt" in model.modalities:
            sizes["evt_dim"] = len(event_names)
        resolved = dataclasses.replace(config, model=dataclasses.replace(model, **sizes))
        return cls(resolved, spec, state_names, event_names, vocabulary, [t.id for t in train_trials],
                   [t.id for t in val_trials], world_size)

    def techniques(self, trials: Sequence[Trial]) -> list[int]:
        """Technique label of each trial (-1: none), by the run's vocabulary or clusters."""
        return technique_ids(trials, vocabulary=self.vocabulary, clusters=self.config.technique_clusters)

    def to_dict(self) -> dict:
        """The run's config.json."""
        return {"format_version": FORMAT_VERSION, "train": self.config.to_dict(), "inputs": self.spec.to_dict(),
                "state_names": self.state_names, "event_names": self.event_names,
                "technique_vocabulary": self.vocabulary,
                "trials": {"train": self.train_ids, "val": self.val_ids}, "world_size": self.world_size}



def config_differences(stored: Mapping, current: Mapping, *, ignore: Sequence[str] = (),
                       depth: int | None = None) -> list[str]:
    """Dotted keys (at most six) where two run configs differ, operational keys aside.

    A ``train`` field, or an ``inputs`` (InputSpec) field, missing from a config (one written
    before the field existed) counts as its default value.

    Parameters
    ----------
    stored, current : Mapping
        Run configs holding a ``"train"`` object (a TrainConfig's ``to_dict``), as read from JSON.
    ignore : sequence of str
        Top-level keys that may change between calls, besides ``train``'s :data:`OPERATIONAL_FIELDS`.
    depth : int, optional
        Name differences only down to this many levels (1: top-level keys); None: to the leaves.
    """
    defaults = json.loads(json.dumps(TrainConfig().to_dict()))
    input_defaults = json.loads(json.dumps(InputSpec().to_dict()))

    def identity(d: Mapping) -> dict:
        d = {k: v for k, v in d.items() if k not in ignore}
        if isinstance(d.get("inputs"), Mapping):
            d["inputs"] = {**input_defaults, **d["inputs"]}
        train = d.get("train")
        if isinstance(train, Mapping):
            train = {**defaults, **train}
            if isinstance(train["model"], Mapping):
                train["model"] = {**defaults["model"], **train["model"]}
            d["train"] = {k: v for k, v in train.items() if k not in operational_fields(train)}
        return d

    return _differ(identity(stored), identity(json.loads(json.dumps(current))), depth)[:6]


def operational_fields(train: Mapping) -> tuple[str, ...]:
    """The :data:`OPERATIONAL_FIELDS` of a TrainConfig dict: all of them, but ``val_every`` when it early-stops."""
    return tuple(f for f in OPERATIONAL_FIELDS if f != "val_every" or not train.get("patience"))


def check_same_run(path: str | Path, current: Mapping, *, where: str, fix: str, ignore: Sequence[str] = (),
                   depth: int | None = None) -> None:
    """Raise ``ValueError`` unless the run config stored at ``path`` equals ``current`` (see :func:`config_differences`).

    The message reads ``"{where} holds a run with another config (differs in [...]); {fix}"``;
    an unreadable ``path`` is refused too. A missing ``path`` passes.
    """
    path = Path(path)
    if not path.is_file():
        return
    try:
        stored = json.loads(path.read_text())
        differ = config_differences(stored, current, ignore=ignore, depth=depth)
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, AttributeError):
        raise ValueError(f"{where}: {path.name} is unreadable; use a new folder") from None
    if differ:
        raise ValueError(f"{where} holds a run with another config (differs in {differ}); {fix}")


def _differ(a: Mapping, b: Mapping, depth: int | None, prefix: str = "") -> list[str]:
    keys = []
    for k in sorted(a.keys() | b.keys()):
        if a.get(k) != b.get(k):
            if isinstance(a.get(k), Mapping) and isinstance(b.get(k), Mapping) and depth != 1:
                keys += _differ(a[k], b[k], None if depth is None else depth - 1, f"{prefix}{k}.")
            else:
                keys.append(f"{prefix}{k}")
    return keys
