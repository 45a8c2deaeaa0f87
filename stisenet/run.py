"""A trained run as a model: :func:`load_run` and whole-trial prediction.

``load_run(RUN)`` rebuilds the model of a :func:`stisenet.train.train` run folder from its
config.json and a checkpoint, in eval mode. Called on a batch dict it returns per-frame state
logits (B, T, C) — a tensor, not StiseNet's output dict (docs/format.md). The batch holds the model's
own inputs, exactly what :class:`stisenet.windows.WindowDataset` yields with the run's
:class:`~stisenet.windows.InputSpec` (``run.spec``): ``"kin"`` (B, T, K) the normalised kinematic
features, ``"evt"`` (B, T, E) 0/1 events, ``"vis"`` (B, T, C, S, S) float images (or
``"vis_features"``, see :class:`stisenet.train.VisualFeatureStiseNet`), at the model's frame rate.

Whole trials (:meth:`RunModel.trial_logits`, :meth:`RunModel.predict_trial`,
:meth:`RunModel.trial_outputs`) are read in one of two modes, the run's
``StiseNetConfig.inference`` unless the call's ``mode`` says otherwise:

``"stream"`` (causal models only)
    The model runs once over the whole trial, carrying its recurrent state (and its attention's
    last ``t_obs`` frames) from frame to frame, exactly as :meth:`RunModel.step` fed one frame at a
    time would: the output at t sees every frame <= t of the trial, from its zero state at frame 0.

``"window"`` (the paper's)
    The model was trained on windows of ``t_obs`` model frames and predicts with windows of that
    length: model frame t is read at position ``t - s(t)`` of the window starting at
    ``s(t) = clip(t - offset, 0, n - t_obs)``, where

- causal model: ``offset = t_obs - 1``, the window ending at t. The first ``t_obs - 1`` frames
  are read from the first window, where a causal model's logits at t still see frames <= t only;
- non-causal model: ``offset = t_obs // 2``, the window centred on t (shifted inside the trial at
  its ends), so each frame has about ``t_obs / 2`` frames of context on either side, as in training.

A trial shorter than ``t_obs`` model frames is read as one window. Logits are mapped back from
the model's frame rate to the trial's own by :func:`stisenet.windows.model_frame_of` (the latest
model frame at or before each frame), so a causal prediction at frame i depends on the trial's
frames <= i only. The visual trunk runs once per model frame (its output is per-frame) and the
windows (or the stream) read its features. Those features are kept, while the Trial object lives,
per visual encoder (a digest of the trunk's and the U-Net's weights and the image settings): a
run's labels and codes, or several runs that share a frozen trunk (as ``stise evaluate`` and
``stise shift`` train them from one U-Net), read a trial's video once. Runs whose trunks differ
(another seed's mask-channel filters) but share a U-Net still predict each video's masks once in a
process: a frozen U-Net keeps them (:mod:`stisenet.unet`).

Real time: :meth:`RunModel.step` takes one model frame of B streams (the run's inputs as above,
without the T axis, e.g. ``{"kin": (B, K)}``) and the state after the frames before (None at
the start) and returns that frame's logits (B, C) and the new state.
"""

from __future__ import annotations

import weakref
from pathlib import Path

import numpy as np
import torch
from torch import nn

from generators.format import read_json
from generators.fileio import DataError
from stisenet.train import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    LAST_CHECKPOINT,
    TrainConfig,
    build_model,
    load_checkpoint,
)
from stisenet.config import INFERENCE_MODES, require_causal
from stisenet.trial import Trial
from stisenet.unet import weights_digest
from stisenet.windows import InputSpec, compute_visual_features, model_frame_of

__all__ = ["RunModel", "load_run"]


class RunModel(nn.Module):
    """A trained StiseNet with what it needs to read trials: input spec, vocabularies, run config.

    Parameters
    ----------
    model : VisualFeatureStiseNet or stisenet.baselines.Baseline
        The trained network.
    spec : InputSpec
        How trials become its inputs (fps, kinematic features and their normaliser, images).
    run_config : dict
        The run's config.json.

    Attributes
    ----------
    state_names : list of str
        Class c of the logits is state ``state_names[c]``.
    event_names : list of str
        The event columns the model reads (empty without ``"evt"``).
    """

    def __init__(self, model: nn.Module, spec: InputSpec, run_config: dict):
        super().__init__()
        self.model, self.spec, self.run_config = model, spec, run_config
        self.state_names = list(run_config["state_names"])
        self.event_names = list(run_config["event_names"])

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Per-frame state logits (B, T, C) of a batch of model inputs (see the module notes)."""
        return self.model(batch)["logits"]

    @torch.no_grad()
    def step(self, frame: dict[str, torch.Tensor], state=None) -> tuple[torch.Tensor, object]:
        """State logits (B, C) of one more model frame of B streams, and the state after it (causal runs only).

        Parameters
        ----------
        frame : dict of str to torch.Tensor
            The frame's model inputs without the T axis (``"kin"`` (B, K), ``"evt"`` (B, E),
            ``"vis"`` (B, C, S, S) or ``"vis_features"`` (B, F)).
        state : optional
            The state this returned for the frame before; None at a stream's first frame.
        """
        out, state = self.model.step(frame, state)
        return out["logits"], state

    def resolve_mode(self, mode: str | None = None) -> str:
        """``mode``, checked, or the run's ``inference`` when None; "stream" needs a causal run."""
        mode = mode or self.model.config.inference
        if mode not in INFERENCE_MODES:
            raise ValueError(f"inference mode {mode!r}: use one of {INFERENCE_MODES}")
        if mode == "stream":
            require_causal(self.model.config)
        return mode

    def check_blank(self, blank: tuple[str, ...]) -> None:
        """Raise ValueError unless ``blank`` is a sequence of modalities the run reads (:meth:`trial_outputs`)."""
        if isinstance(blank, str):
            raise ValueError(f"blank={blank!r} is a string: pass a tuple of modalities, e.g. ({blank!r},)")
        unread = [m for m in blank if m not in self.spec.modalities]
        if unread:
            raise ValueError(f"cannot blank {unread}: the run reads {list(self.spec.modalities)}")

    @torch.no_grad()
    def trial_logits(self, trial: Trial, *, batch_size: int = 64, mode: str | None = None) -> torch.Tensor:
        """State logits of every frame of a trial, at the trial's own frame rate.

        Parameters
        ----------
        trial : Trial
            A trial with the run's kinematic layout, events and images as the model needs.
        batch_size : int
            Windows (and, for images, frames) per forward pass.
        mode : {"window", "stream"}, optional
            Inference mode (see the module notes); default the run's ``inference``.

        Returns
        -------
        torch.Tensor
            (trial.n_frames, C) float32 logits on the model's device.
        """
        return self.trial_outputs(trial, ("logits",), batch_size=batch_size, mode=mode)["logits"]

    def predict_trial(self, trial: Trial, *, batch_size: int = 64, mode: str | None = None) -> np.ndarray:
        """Predicted state id of every frame of a trial, at its own frame rate: (trial.n_frames,) int64.

        ``mode``: as in :meth:`trial_logits`.
        """
        return self.trial_logits(trial, batch_size=batch_size, mode=mode).argmax(-1).cpu().numpy().astype(np.int64)

    @torch.no_grad()
    def trial_outputs(self, trial: Trial, keys: tuple[str, ...] = ("logits", "e1", "e2"), *,
                      batch_size: int = 64, model_rate: bool = False,
                      mode: str | None = None, blank: tuple[str, ...] = ()) -> dict[str, torch.Tensor]:
        """Per-frame tensors of StiseNet's output dict (``logits``, ``e1``, ``e2``, ``H`` ...) for a whole trial.

        In window mode each model frame is read from one window (see the module notes): for a
        causal model the window ending at it, for a non-causal one the window centred on it; every
        output is taken at that frame's position in its window. In stream mode the model runs once
        over the trial, carrying its state.

        Parameters
        ----------
        trial : Trial
            A trial with the run's kinematic layout, events and images as the model needs.
        keys : tuple of str
            Entries of the model's output dict to return; variant "na" has no ``e1``/``e2``.
        batch_size : int
            Windows (and, for images, frames) per forward pass.
        model_rate : bool
            Return one row per model frame (the trial resampled to ``spec.fps``) instead of one
            per frame of the trial.
        mode : {"window", "stream"}, optional
            Inference mode; default the run's ``inference``.
        blank : tuple of str, optional
            Modalities of the run (``"kin"``, ``"evt"``, ``"vis"``) whose input is set to 0 on every
            frame: the normalised kinematics or events (as ``TrainConfig.kin_dropout`` blanks a
            training window), or the visual trunk's features. A test-time ablation: how far the
            model leans on the other inputs.

        Returns
        -------
        dict of str to torch.Tensor
            ``key -> (n, D_key)`` float32 on the model's device; n is ``trial.n_frames``, or the
            number of model frames with ``model_rate``.

        Raises
        ------
        ValueError
            If the trial has no frames, the model does not produce one of ``keys``, or ``mode`` is
            unknown or "stream" for a non-causal run, or ``blank`` names a modality the run does not read.
        """
        if trial.n_frames == 0:
            raise ValueError(f"trial {trial.id!r} has no frames")
        self._check_outputs(keys)
        self.check_blank(blank)
        mode = self.resolve_mode(mode)
        device = next(self.parameters()).device
        inputs, n = self._sequence(trial, batch_size, device)
        for m in blank:
            key = "vis_features" if m == "vis" else m
            inputs[key] = torch.zeros_like(inputs[key])
        if mode == "stream":
            streamed = self.model.stream({k: v[None] for k, v in inputs.items()})[0]  # (1, n, D) each
            out = {k: streamed[k][0] for k in keys}
        else:
            out = self._windowed(inputs, n, keys, batch_size)
        if model_rate:
            return out
        frame = model_frame_of(trial.n_frames, trial.meta["fps"], self.spec.fps)
        return {k: v[frame] for k, v in out.items()}

    def _windowed(self, inputs: dict[str, torch.Tensor], n: int, keys: tuple[str, ...],
                  batch_size: int) -> dict[str, torch.Tensor]:
        """Window mode: ``key -> (n, D)`` at the model rate, each frame read from its own window."""
        length = min(self.model.config.t_obs, n)
        offset = length - 1 if self.model.config.causal else length // 2
        starts = np.clip(np.arange(n) - offset, 0, n - length)  # window start of every model frame
        windows = np.unique(starts)
        chunks = [self.model({k: torch.stack([v[s:s + length] for s in chunk]) for k, v in inputs.items()})
                  for chunk in (windows[i:i + batch_size] for i in range(0, len(windows), batch_size))]
        rows = np.searchsorted(windows, starts), np.arange(n) - starts
        return {k: torch.cat([c[k] for c in chunks])[rows] for k in keys}  # (n, D)

    def _check_outputs(self, keys: tuple[str, ...]) -> None:
        """Raise unless the model produces every one of ``keys``."""
        produced = {"logits", "H"}  # every model gives these; StiseNet variants with E also the codes
        if getattr(self.model, "E", None) is not None:
            produced |= {"e1", "e2", "recon", "f1", "f2"}
        if getattr(self.model, "D", None) is not None:
            produced.add("d_logits")
        unknown = [k for k in keys if k not in produced]
        if unknown:
            raise ValueError(f"a {self.model.config.variant!r} model has no output {unknown}; "
                             f"it gives {sorted(produced)}")

    def _sequence(self, trial: Trial, batch_size: int,
                  device: torch.device) -> tuple[dict[str, torch.Tensor], int]:
        """The whole trial at the model rate as model inputs (``kin``/``evt``, the visual trunk's
        ``vis_features``), and its number of model frames."""
        seq = self.spec.encode(trial, images=False)
        inputs = {k: torch.from_numpy(seq[k]).to(device) for k in ("kin", "evt") if k in seq}
        if "vis" in self.spec.modalities:
            inputs["vis_features"] = self._visual_features(trial, batch_size, device)
        return inputs, len(seq["state"])

    def _visual_features(self, trial: Trial, batch_size: int, device: torch.device) -> torch.Tensor:
        """The trial's per-frame visual features (n, F), from :data:`_FEATURES` when this encoder made them."""
        key = (self._encoder_digest(), self.spec.fps, self.spec.image_size, self.spec.in_channels)
        kept = _FEATURES.setdefault(trial, {})
        if key not in kept:
            kept[key] = compute_visual_features([trial], self.spec, self.model.frame_features,
                                                batch_size=batch_size, device=device)[trial.id].cpu()
        return kept[key].to(device)

    def _encoder_digest(self) -> str:
        """A digest of everything the per-frame visual features depend on: the trunk's and U-Net's
        weights and the pooling grid (hashed on every call, so a changed weight gives a new key)."""
        return weights_digest(self.model.extractors["vis"].trunk, self.model.unet,
                              salt=repr(self.model.config.vis_grid))


#: Trial -> {(encoder digest, fps, image size, channels): (n, F) CPU features}; an entry goes with its trial.
_FEATURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def load_run(run_dir: str | Path, *, device: str | torch.device = "cpu",
             checkpoint: str | Path | None = None) -> RunModel:
    """The trained model of a run folder, in eval mode, with no parameter requiring grad.

    Parameters
    ----------
    run_dir : str or pathlib.Path
        A :func:`stisenet.train.train` output folder.
    device : str or torch.device
        Where the model goes.
    checkpoint : str or pathlib.Path, optional
        A checkpoint of that run; default ``run_dir/checkpoints/last.pt``.

    Returns
    -------
    RunModel
        Callable on a batch dict, returning (B, T, C) logits; see the module notes.
    """
    run_dir = Path(run_dir)
    config_file = run_dir / CONFIG_FILE
    if not config_file.is_file():
        raise FileNotFoundError(f"{run_dir} is not a training run: it has no {CONFIG_FILE}")
    run_config = read_json(config_file, DataError, "run config")
    saved = run_config["train"].setdefault("model", {})
    saved.setdefault("vis_grid", 1)  # a run saved before these fields: the spatial mean, no norm
    saved.setdefault("vis_norm", False)
    saved.setdefault("warmup_steps", 0)  # ... and before the recipe's warm-up and gradient reversal
    saved.setdefault("adversary", "alternate")
    model = build_model(TrainConfig.from_dict(run_config["train"]).model)
    model.load_state_dict(load_checkpoint(checkpoint or run_dir / CHECKPOINT_DIR / LAST_CHECKPOINT)["model"])
    run = RunModel(model, InputSpec.from_dict(run_config["inputs"]), run_config).to(device)
    run.requires_grad_(False)
    return run.eval()
