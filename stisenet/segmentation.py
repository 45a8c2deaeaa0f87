"""Pre-training the segmentation U-Net on a dataset's frames and masks (paper Sec. II-A).

The paper segments every frame into tissue / instrument with a U-Net "trained on the generated
masks and frozen afterwards", and initialises StiseNet's visual trunk from its encoder
(:attr:`stisenet.train.TrainConfig.unet_init`). :func:`train_unet` trains that
:class:`~stisenet.unet.UNet` (RGB in, the paper's classes out: background, tissue, instrument,
:func:`stisenet.unet.to_paper_classes` of the simulator's ids) on every ``stride``-th frame of the
training trials, scores per-class IoU on the validation trials, and writes into its folder:

``unet.pt``
    the trained ``state_dict`` (``torch.save``; loads with ``torch.load(weights_only=True)`` into
    ``UNet(3, 3, width, depth)``), what ``TrainConfig.unet_init`` reads;
``unet.json``
    the :class:`SegmentationConfig`, the trial ids and frame counts, the final training loss and
    the IoU of every class (``null`` for a class absent from both prediction and ground truth)
    with their mean.

Both files are written atomically (temporary file, then rename). Training is deterministic for
a seed on the CPU: the initialisation is seeded, batches are drawn from permutations of a seeded
generator, and the model has no dropout and no batch statistics (GroupNorm).

Frames are resized to ``image_size`` (area interpolation for RGB, nearest for masks), which
should be StiseNet's ``image_size`` so the encoder sees the scale the trunk will. Class
frequencies are very uneven (instruments cover a few percent of a frame); ``class_weighting``
``"balanced"`` (the default) weights each class's pixels by the inverse square root of its
frequency in the training frames, normalised to a pixel-weighted mean of 1.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from generators.fileio import atomic_write, atomic_write_text, strict_from_dict
from stisenet.trial import Trial
from stisenet.unet import PAPER_CLASSES, UNet, to_paper_classes

__all__ = ["UNET_CONFIG_FILE", "UNET_FILE", "SegmentationConfig", "load_unet", "segmentation_frames",
           "segmentation_iou", "train_unet", "trained_unet"]

UNET_FILE = "unet.pt"
UNET_CONFIG_FILE = "unet.json"
CLASS_WEIGHTINGS = ("balanced", "none")


@dataclass
class SegmentationConfig:
    """Settings of a U-Net pre-training run.

    Parameters
    ----------
    steps : int
        Adam updates.
    batch_size : int
        Frames per update.
    lr : float
        Adam learning rate.
    stride : int
        Take every ``stride``-th frame of each trial (consecutive frames are near duplicates).
    width, depth : int
        U-Net size; must equal ``StiseNetConfig.vis_width`` / ``vis_depth`` of the model whose
        visual trunk it initialises.
    image_size : int, optional
        Frames are resized to ``image_size`` x ``image_size``; None keeps their own size (then it
        must be divisible by ``2**(depth-1)``).
    class_weighting : {"balanced", "none"}
        Per-class loss weights (see the module notes).
    seed : int
        Seeds the initialisation and the batch order.
    """

    steps: int = 500
    batch_size: int = 16
    lr: float = 1e-3
    stride: int = 5
    width: int = 16
    depth: int = 4
    image_size: int | None = None
    class_weighting: str = "balanced"
    seed: int = 0

    def __post_init__(self):
        for name in ("steps", "batch_size", "stride", "width", "depth"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                _fail(name, f"is {value!r}", "use a positive integer")
        if not _is_int(self.seed) or self.seed < 0:
            _fail("seed", f"is {self.seed!r}", "use an integer >= 0")
        if not (isinstance(self.lr, (int, float)) and not isinstance(self.lr, bool) and self.lr > 0):
            _fail("lr", f"is {self.lr!r}", "use a positive number")
        if self.image_size is not None:
            side = 2 ** (self.depth - 1)
            if not _is_int(self.image_size) or self.image_size < 1 or self.image_size % side:
                _fail("image_size", f"is {self.image_size!r}",
                      f"use a positive multiple of 2**(depth-1) = {side}, or null for the frames' own size")
        if self.class_weighting not in CLASS_WEIGHTINGS:
            _fail("class_weighting", f"is {self.class_weighting!r}", f"use one of {CLASS_WEIGHTINGS}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> "SegmentationConfig":
        """Build from ``to_dict`` output; unknown keys are an error, missing keys take defaults."""
        return strict_from_dict(cls, d, "SegmentationConfig")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _fail(name: str, problem: str, fix: str):
    raise ValueError(f"SegmentationConfig.{name} {problem}; {fix}")


# ------------------------------------------------------------------ data ------------------------

def segmentation_frames(trials: Sequence[Trial], stride: int, image_size: int | None = None,
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Every ``stride``-th frame of every trial, as U-Net inputs and targets.

    Returns
    -------
    rgb : torch.Tensor of uint8, shape (N, 3, S, S)
        RGB frames (resized to ``image_size`` when given).
    target : torch.Tensor of uint8, shape (N, S, S)
        Paper class ids (:data:`stisenet.unet.PAPER_CLASSES`) of their masks.

    Raises
    ------
    ValueError
        When a trial lacks rgb or mask, or the trials' frames differ in size (give ``image_size``).
    """
    rgbs, masks = [], []
    for trial in trials:
        if not (trial.has_rgb and trial.has_mask):
            raise ValueError(f"trial {trial.id!r} lacks rgb or mask; the U-Net trains on a dataset with both")
        rgb, mask = trial.rgb[::stride], to_paper_classes(trial.mask[::stride])  # (n, H, W, 3), (n, H, W)
        if image_size is not None and rgb.shape[1:3] != (image_size, image_size):
            rgb = np.stack([cv2.resize(f, (image_size, image_size), interpolation=cv2.INTER_AREA) for f in rgb])
            mask = np.stack([cv2.resize(m, (image_size, image_size), interpolation=cv2.INTER_NEAREST) for m in mask])
        rgbs.append(rgb)
        masks.append(mask)
    if not rgbs:
        raise ValueError("no trials to take segmentation frames from")
    sizes = sorted({r.shape[1:3] for r in rgbs})
    if len(sizes) > 1:
        raise ValueError(f"trials have frames of sizes {sizes}; give an image_size to resize them to")
    rgb = torch.from_numpy(np.ascontiguousarray(np.concatenate(rgbs).transpose(0, 3, 1, 2)))
    return rgb, torch.from_numpy(np.ascontiguousarray(np.concatenate(masks)))


def _to_float(rgb: torch.Tensor) -> torch.Tensor:
    return rgb.float() / 255.0


@torch.no_grad()
def segmentation_iou(unet: UNet, rgb: torch.Tensor, target: torch.Tensor, *, batch_size: int = 64,
                     device: str | torch.device = "cpu") -> dict[str, float | None]:
    """Per-class intersection over union of the U-Net's predictions, pooled over all frames.

    Parameters
    ----------
    unet : UNet
    rgb : torch.Tensor of uint8, shape (N, 3, S, S)
    target : torch.Tensor of uint8, shape (N, S, S)
        Paper class ids.

    Returns
    -------
    dict
        ``{class name: IoU in [0, 1] or None}`` (None: the class is in neither prediction nor
        target), in :data:`stisenet.unet.PAPER_CLASSES` order.
    """
    was_training = unet.training
    unet.eval()
    n = unet.n_classes
    intersection, union = torch.zeros(n, dtype=torch.int64), torch.zeros(n, dtype=torch.int64)
    for i in range(0, len(rgb), batch_size):
        pred = unet.predict(_to_float(rgb[i:i + batch_size]).to(device)).cpu()  # (b, S, S)
        gt = target[i:i + batch_size].long()
        for c in range(n):
            p, g = pred == c, gt == c
            intersection[c] += int((p & g).sum())
            union[c] += int((p | g).sum())
    unet.train(was_training)
    names = PAPER_CLASSES if n == len(PAPER_CLASSES) else tuple(str(c) for c in range(n))
    return {names[c]: (float(intersection[c]) / float(union[c]) if union[c] else None) for c in range(n)}


def _class_weights(target: torch.Tensor, n_classes: int, mode: str) -> torch.Tensor | None:
    if mode == "none":
        return None
    freq = torch.bincount(target.flatten().long(), minlength=n_classes).double()
    freq = freq / freq.sum()
    weight = torch.where(freq > 0, freq.clamp_min(1e-12).rsqrt(), torch.zeros_like(freq))
    return (weight / (weight * freq).sum()).float()  # pixel-weighted mean weight 1


# ------------------------------------------------------------------ training --------------------

def trained_unet(config: SegmentationConfig, train_trials: Sequence[Trial], folder: str | Path) -> Path | None:
    """``folder``'s U-Net file when ``train_unet`` made it with this config on these training trials, else None.

    What lets a rerun skip a U-Net it trained before: ``unet.json`` records both. An unreadable
    ``unet.json`` counts as no U-Net (it is trained again).
    """
    folder = Path(folder)
    info = folder / UNET_CONFIG_FILE
    if not ((folder / UNET_FILE).is_file() and info.is_file()):
        return None
    try:
        done = json.loads(info.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    same = (isinstance(done, dict) and done.get("config") == config.to_dict()
            and done.get("trials", {}).get("train") == [t.id for t in train_trials])
    return folder / UNET_FILE if same else None


def train_unet(config: SegmentationConfig, train_trials: Sequence[Trial], val_trials: Sequence[Trial] | None = None,
               out_dir: str | Path | None = None, *, device: str | torch.device = "cpu",
               progress: bool = True) -> tuple[UNet, dict]:
    """Train the segmentation U-Net; score it; save it (see the module notes).

    Parameters
    ----------
    config : SegmentationConfig
    train_trials : sequence of Trial
        Trials with ``rgb`` and ``mask``.
    val_trials : sequence of Trial, optional
        Scored by per-class IoU; without them the IoU is that of the training frames
        (``"iou_split": "train"`` in the report).
    out_dir : str or pathlib.Path, optional
        Folder for ``unet.pt`` and ``unet.json`` (created); None saves nothing.
    device : str or torch.device
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    unet : UNet
        The trained model, frozen (:meth:`UNet.freeze`), on ``device``.
    report : dict
        What ``unet.json`` holds.
    """
    device = torch.device(device)
    cfg = config
    rgb, target = segmentation_frames(train_trials, cfg.stride, cfg.image_size)
    side = 2 ** (cfg.depth - 1)
    if rgb.shape[-1] % side or rgb.shape[-2] % side:
        raise ValueError(f"frames of {tuple(rgb.shape[-2:])} pixels are not divisible by 2**(depth-1) = {side}; "
                         "set SegmentationConfig.image_size")
    weight = _class_weights(target, len(PAPER_CLASSES), cfg.class_weighting)

    unet, losses = _fit(cfg, rgb, target, weight, device, progress)

    val_trials = list(val_trials or ())
    if val_trials:
        val_rgb, val_target = segmentation_frames(val_trials, cfg.stride, cfg.image_size or rgb.shape[-1])
        iou = segmentation_iou(unet, val_rgb, val_target, device=device)
    else:
        val_rgb, iou = rgb[:0], segmentation_iou(unet, rgb, target, device=device)
    scored = [v for v in iou.values() if v is not None]
    report = {
        "config": cfg.to_dict(),
        "image_size": int(rgb.shape[-1]),
        "classes": list(PAPER_CLASSES),
        "class_weights": weight.tolist() if weight is not None else None,
        "trials": {"train": [t.id for t in train_trials], "val": [t.id for t in val_trials]},
        "frames": {"train": int(len(rgb)), "val": int(len(val_rgb))},
        "final_loss": float(np.mean(losses[-10:])) if losses else None,
        "iou_split": "val" if val_trials else "train",
        "iou": iou,
        "mean_iou": float(np.mean(scored)) if scored else None,
    }
    if out_dir is not None:
        _save(unet, report, Path(out_dir))
    return unet, report


def _fit(cfg: SegmentationConfig, rgb: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None,
         device: torch.device, progress: bool) -> tuple[UNet, list[float]]:
    """The training loop: ``cfg.steps`` Adam updates on batches of a seeded permutation per epoch.

    Returns the frozen U-Net and the loss of every update.
    """
    torch.manual_seed(cfg.seed)
    unet = UNet(3, len(PAPER_CLASSES), cfg.width, cfg.depth).to(device)
    optimizer = torch.optim.Adam(unet.parameters(), lr=cfg.lr)
    order = torch.Generator().manual_seed(cfg.seed)
    perm, pos = torch.randperm(len(rgb), generator=order), 0
    losses = []
    unet.train()
    with tqdm(total=cfg.steps, desc="unet", unit="step", dynamic_ncols=True, disable=not progress) as bar:
        for step in range(cfg.steps):
            if pos + cfg.batch_size > len(perm) and pos > 0:  # a new epoch: a fresh permutation
                perm, pos = torch.randperm(len(rgb), generator=order), 0
            idx = perm[pos:pos + cfg.batch_size]
            pos += cfg.batch_size
            x = _to_float(rgb[idx]).to(device)  # (b, 3, S, S)
            y = target[idx].long().to(device)  # (b, S, S)
            loss = F.cross_entropy(unet(x), y, weight=weight.to(device) if weight is not None else None)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
            bar.update(1)
            if (step + 1) % 10 == 0 or step + 1 == cfg.steps:
                bar.set_postfix(loss=f"{np.mean(losses[-10:]):.4f}", refresh=False)
    unet.freeze()
    return unet, losses


def _save(unet: UNet, report: dict, out: Path) -> None:
    """``unet.pt`` (the state_dict, on the CPU) and ``unet.json`` (the report) in ``out``, each written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in unet.state_dict().items()}
    atomic_write(out / UNET_FILE, lambda tmp: torch.save(state, tmp))
    atomic_write_text(out / UNET_CONFIG_FILE, json.dumps(report, indent=1) + "\n")


def load_unet(path: str | Path, *, device: str | torch.device = "cpu") -> UNet:
    """A U-Net saved by :func:`train_unet`, frozen.

    Parameters
    ----------
    path : str or pathlib.Path
        ``unet.pt``, or the folder holding it; its size is read from ``unet.json`` beside it.
    """
    path = Path(path)
    if path.is_dir():
        path = path / UNET_FILE
    info = path.with_name(UNET_CONFIG_FILE)
    if not path.is_file() or not info.is_file():
        raise FileNotFoundError(f"{path} (with {info.name} beside it) not found; train one with train_unet")
    cfg = SegmentationConfig.from_dict(json.loads(info.read_text())["config"])
    unet = UNet(3, len(PAPER_CLASSES), cfg.width, cfg.depth)
    unet.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return unet.to(device).freeze()
