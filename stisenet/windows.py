"""From :class:`~stisenet.trial.Trial` objects to StiseNet's inputs: resampling, features, windows.

Resampling
    StiseNet runs at ``fps`` (10 Hz). A trial recorded at ``f = meta["fps"]`` is resampled by
    nearest-frame selection (:func:`resample_indices`): model frame ``j`` (time ``j / fps``) takes
    source frame ``round(j * f / fps)`` (halves round up), for ``j = 0 .. floor((T - 1) * fps / f)``.
    Kinematics, events, states and images all take the same source frames, so labels stay aligned
    and nothing is interpolated (states and events are categorical; a blend of two frames' images
    is no frame of the video). 30 Hz -> 10 Hz keeps source frames 0, 3, 6, ...; a rate below
    ``fps`` repeats frames. The way back (:func:`model_frame_of`) gives source frame ``i`` the
    latest model frame at or before it, ``floor(i * fps / f)``; that model frame's own source
    frame is ``<= i``, so a causal model's prediction for frame ``i`` uses source frames ``<= i``.

Kinematics
    As in the paper, each manipulator block of the JIGSAWS layout (19 columns
    ``<arm>.pos_x`` ... ``<arm>.gripper_angle``, :data:`MANIPULATOR_FIELDS`) becomes 13 features
    (:data:`FEATURE_FIELDS`): position (3), the rotation matrix as Euler angles (3, see
    :func:`rotation_to_euler`), linear velocity (3), angular velocity (3), gripper angle (1).
    ``kin_source="psm"`` takes the two PSM blocks (26 features), ``"all"`` every complete block
    present (JIGSAWS: MTM left, MTM right, PSM left, PSM right, 52 features). With
    ``kin_center="causal"`` every feature first has its running mean over the trial so far
    subtracted (:func:`causal_center`: frame t minus the mean of frames 0..t), which removes each
    trial's workspace offset, orientation habit and gripper zero without looking ahead. Features are
    then z-scored per column by a :class:`Normalizer` fitted on the training trials. Before all
    that, ``kin_frame="camera"`` turns the PSM blocks of a simulated trial from the world frame the
    simulator records into the endoscope's frame, with JIGSAWS' axis conventions
    (:func:`camera_frame_kinematics`), so simulated and real motions share axes; JIGSAWS' own rows
    are already relative to the endoscope and pass unchanged.

Images
    ``vis`` is RGB / 255 plus, for ``in_channels=4``, the mask channel: the trial's simulator
    class ids mapped to the paper's classes (:func:`stisenet.unet.to_paper_classes`) and scaled by
    :func:`stisenet.unet.mask_to_channel`. Frames are resized to ``image_size`` with OpenCV
    (area interpolation for RGB, nearest for masks). A :class:`WindowDataset` keeps its trials'
    resampled, resized frames in memory as uint8 (``4 * image_size**2`` bytes a model frame) and
    converts a window to float on access.

Frozen visual features
    When the visual trunk is frozen, its per-frame output does not change during training:
    :func:`compute_visual_features` runs it once over every trial and returns
    ``{trial id: (n_model_frames, F) tensor}``; a :class:`WindowDataset` given that dict yields
    ``"vis_features"`` windows instead of images, so CPU training never touches a pixel. The dict
    holds tensors only: ``torch.save`` it and reload it with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from generators.fileio import strict_from_dict
from generators.frames import JIGSAWS_CAMERA_SIGNS, POSE_ONLY_IMAGE, psm_in_camera_frame  # re-exported here
from stisenet.config import KIN_CENTERS, KIN_FRAMES, KIN_SOURCES, MODALITIES, StiseNetConfig  # KIN_* re-exported
from stisenet.trial import Trial
from stisenet.unet import keeping_masks, mask_to_channel, to_paper_classes

__all__ = [
    "FEATURE_FIELDS",
    "JIGSAWS_CAMERA_SIGNS",
    "POSE_ONLY_IMAGE",
    "KIN_CENTERS",
    "KIN_FRAMES",
    "KIN_SOURCES",
    "MANIPULATOR_FIELDS",
    "PSM_BLOCKS",
    "InputSpec",
    "Normalizer",
    "WindowDataset",
    "camera_frame_kinematics",
    "compute_visual_features",
    "kinematic_features",
    "manipulator_blocks",
    "model_frame_of",
    "pad_windows",
    "psm_in_camera_frame",
    "resample_indices",
    "rotation_to_euler",
    "technique_ids",
    "technique_vocabulary",
    "vis_to_float",
    "window_starts",
]

#: The 19 columns of one manipulator block, in JIGSAWS order (as ``sim.recorder.MANIPULATOR_FIELDS``).
MANIPULATOR_FIELDS: tuple[str, ...] = (
    *(f"pos_{a}" for a in "xyz"),
    *(f"rot_{r}{c}" for r in (1, 2, 3) for c in (1, 2, 3)),
    *(f"vel_{a}" for a in "xyz"),
    *(f"angvel_{a}" for a in "xyz"),
    "gripper_angle",
)

#: The 13 features StiseNet reads per manipulator block, in order.
FEATURE_FIELDS: tuple[str, ...] = (
    *(f"pos_{a}" for a in "xyz"),
    "roll", "pitch", "yaw",
    *(f"vel_{a}" for a in "xyz"),
    *(f"angvel_{a}" for a in "xyz"),
    "gripper_angle",
)

#: The patient-side instruments, left then right.
PSM_BLOCKS: tuple[str, ...] = ("psm_left", "psm_right")

_EPS = 1e-9  # guards floor/round against binary fractions just below an integer


# ------------------------------------------------------------------ resampling -------------------

def resample_indices(n_frames: int, src_fps: float, fps: float) -> np.ndarray:
    """Source frame of every model frame, by nearest-frame selection.

    Parameters
    ----------
    n_frames : int
        Frames of the source recording (T).
    src_fps : float
        Its frame rate.
    fps : float
        The model's frame rate.

    Returns
    -------
    numpy.ndarray of int64, shape (n,)
        ``round(j * src_fps / fps)`` for ``j = 0 .. floor((T - 1) * fps / src_fps)``; empty when
        ``n_frames`` is 0.

    Examples
    --------
    >>> resample_indices(10, 30.0, 10.0).tolist()
    [0, 3, 6, 9]
    >>> resample_indices(3, 5.0, 10.0).tolist()
    [0, 1, 1, 2, 2]
    """
    if n_frames <= 0:
        return np.zeros(0, dtype=np.int64)
    n = math.floor((n_frames - 1) * fps / src_fps + _EPS) + 1
    index = np.floor(np.arange(n) * src_fps / fps + 0.5 + _EPS).astype(np.int64)
    return np.minimum(index, n_frames - 1)


def model_frame_of(n_frames: int, src_fps: float, fps: float) -> np.ndarray:
    """Model frame that stands for every source frame: the latest one at or before it.

    Parameters
    ----------
    n_frames : int
        Frames of the source recording (T).
    src_fps, fps : float
        Source and model frame rates.

    Returns
    -------
    numpy.ndarray of int64, shape (T,)
        ``floor(i * fps / src_fps)`` for every source frame ``i``; its source frame
        (:func:`resample_indices`) is never after ``i``.

    Examples
    --------
    >>> model_frame_of(7, 30.0, 10.0).tolist()
    [0, 0, 0, 1, 1, 1, 2]
    """
    n_model = len(resample_indices(n_frames, src_fps, fps))
    frame = np.floor(np.arange(n_frames) * fps / src_fps + _EPS).astype(np.int64)
    return np.minimum(frame, max(n_model - 1, 0))


def window_starts(n: int, t_obs: int, stride: int) -> list[int]:
    """First frames of the training windows of a sequence.

    Windows of ``t_obs`` frames start every ``stride`` frames; when the last of those does not
    end at the sequence's end, one more window is added that does, so every frame is covered.
    A sequence shorter than ``t_obs`` has no window.

    Examples
    --------
    >>> window_starts(10, 4, 3)
    [0, 3, 6]
    >>> window_starts(11, 4, 3)
    [0, 3, 6, 7]
    >>> window_starts(3, 4, 1)
    []
    """
    if n < t_obs:
        return []
    starts = list(range(0, n - t_obs + 1, stride))
    if starts[-1] != n - t_obs:
        starts.append(n - t_obs)
    return starts


# ------------------------------------------------------------------ kinematics -------------------

def rotation_to_euler(rot: np.ndarray) -> np.ndarray:
    """Euler angles (roll, pitch, yaw) of rotation matrices, Z-Y-X convention.

    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, so roll = atan2(R32, R33), pitch = asin(-R31)
    in [-pi/2, pi/2], yaw = atan2(R21, R11). Recorded matrices are not exactly orthonormal, so
    the argument of asin is clipped to [-1, 1]; at pitch = +-pi/2 (gimbal lock) roll and yaw are
    not unique and the formula returns one valid pair.

    Parameters
    ----------
    rot : numpy.ndarray, shape (..., 3, 3)
        Rotation matrices.

    Returns
    -------
    numpy.ndarray, shape (..., 3)
        roll, pitch, yaw in radians, same float dtype as ``rot``.
    """
    roll = np.arctan2(rot[..., 2, 1], rot[..., 2, 2])
    pitch = np.arcsin(np.clip(-rot[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(rot[..., 1, 0], rot[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def manipulator_blocks(columns: Sequence[str]) -> list[str]:
    """Prefixes of the complete 19-column manipulator blocks, in order of appearance.

    Examples
    --------
    >>> manipulator_blocks([f"psm_left.{f}" for f in MANIPULATOR_FIELDS] + ["psm_left.q.roll", "ecm.pos_x"])
    ['psm_left']
    """
    present = set(columns)
    prefixes = dict.fromkeys(c.rsplit(".", 1)[0] for c in columns if "." in c)
    return [p for p in prefixes if all(f"{p}.{f}" in present for f in MANIPULATOR_FIELDS)]


def kinematic_features(kin: np.ndarray, columns: Sequence[str], source: str = "psm") -> tuple[np.ndarray, list[str]]:
    """Turn JIGSAWS-layout kinematics into the paper's features (see the module notes).

    Parameters
    ----------
    kin : numpy.ndarray, shape (T, K)
        Kinematics; column ``k`` named ``columns[k]``.
    columns : sequence of str
        Column names, ``<arm>.<field>`` with the fields of :data:`MANIPULATOR_FIELDS`.
    source : {"psm", "all"}
        The blocks to read: the two PSMs (:data:`PSM_BLOCKS`), or every complete block.

    Returns
    -------
    features : numpy.ndarray of float32, shape (T, 13 * blocks)
        Per block: position, roll/pitch/yaw, linear velocity, angular velocity, gripper angle.
    names : list of str
        Feature names, ``<arm>.<field>`` with the fields of :data:`FEATURE_FIELDS`.

    Raises
    ------
    ValueError
        On an unknown ``source``, or when the blocks it needs are not all there.
    """
    if source not in KIN_SOURCES:
        raise ValueError(f"kin_source is {source!r}; use one of {KIN_SOURCES}")
    complete = manipulator_blocks(columns)
    if source == "psm":
        missing = [b for b in PSM_BLOCKS if b not in complete]
        if missing:
            raise ValueError(f"kinematics lack the complete 19-column block(s) {missing} "
                             f"({missing[0]}.pos_x ... {missing[0]}.gripper_angle); check the columns")
        blocks = list(PSM_BLOCKS)
    else:
        if not complete:
            raise ValueError("kinematics hold no complete 19-column manipulator block (<arm>.pos_x ... "
                             "<arm>.gripper_angle); check the columns")
        blocks = complete
    where = {name: k for k, name in enumerate(columns)}
    parts, names = [], []
    for b in blocks:
        block = kin[:, [where[f"{b}.{f}"] for f in MANIPULATOR_FIELDS]]  # (T, 19) in MANIPULATOR_FIELDS order
        parts += [block[:, 0:3], rotation_to_euler(block[:, 3:12].reshape(-1, 3, 3)), block[:, 12:19]]
        names += [f"{b}.{f}" for f in FEATURE_FIELDS]
    return np.concatenate(parts, axis=1).astype(np.float32), names


def camera_frame_kinematics(trial: Trial) -> np.ndarray:
    """A trial's kinematics (T, K) with its PSMs relative to the endoscope (``kin_frame="camera"``).

    Trials whose source records them so (``meta["kinematics_frame"] == "camera"``: JIGSAWS) are
    returned as they are; trials with the endoscope's pose (a rendered dataset of ours stores
    ``camera_T_world``) go through :func:`psm_in_camera_frame`. Raises ``ValueError`` otherwise.
    """
    if trial.meta.get("kinematics_frame") == "camera":
        return trial.kinematics
    camera = trial.camera_T_world
    if camera is None:
        raise ValueError(f"trial {trial.id!r}: kin_frame 'camera' needs the endoscope's pose (camera_T_world), which "
                         "a dataset of ours stores only when it renders (generate it with an image modality, e.g. "
                         f"\"image\": {json.dumps(POSE_ONLY_IMAGE)}), or kinematics recorded relative to the "
                         "endoscope (JIGSAWS); else use kin_frame 'recorded'")
    return psm_in_camera_frame(trial.kinematics, trial.kinematics_columns, camera)


def causal_center(x: np.ndarray) -> np.ndarray:
    """Every column minus its running mean so far: row t becomes ``x[t] - mean(x[0..t])``.

    Causal: row t depends on rows 0..t only, so a causal model stays causal. The first row becomes 0.

    Examples
    --------
    >>> causal_center(np.array([[1.0], [3.0], [8.0]])).ravel().tolist()
    [0.0, 1.0, 4.0]
    """
    x = np.asarray(x, dtype=np.float64)
    running = np.cumsum(x, axis=0) / np.arange(1, len(x) + 1)[:, None]  # (T, K) mean of rows 0..t
    return (x - running).astype(np.float32)


@dataclass
class Normalizer:
    """Per-column z-scoring, ``(x - mean) / std``, with statistics from the training trials.

    Parameters
    ----------
    mean, std : numpy.ndarray of float32, shape (K,)
        Column statistics; ``std`` is positive.
    """

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, arrays: Iterable[np.ndarray], min_std: float = 1e-6) -> "Normalizer":
        """Mean and standard deviation of every column over all rows of ``arrays``.

        Parameters
        ----------
        arrays : iterable of numpy.ndarray, each (T_i, K)
            The training sequences (at the model's frame rate).
        min_std : float
            Columns whose standard deviation is below this (constant columns) get std 1.
        """
        data = np.concatenate([np.asarray(a, dtype=np.float64) for a in arrays], axis=0)
        if not len(data):
            raise ValueError("Normalizer.fit got no rows; give it the training sequences")
        std = data.std(axis=0)
        std[std < min_std] = 1.0
        return cls(data.mean(axis=0).astype(np.float32), std.astype(np.float32))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Normalise (T, K) rows; float32 out."""
        if x.shape[-1] != len(self.mean):
            raise ValueError(f"Normalizer has {len(self.mean)} columns, got an array of shape {x.shape}")
        return ((x - self.mean) / self.std).astype(np.float32)

    def to_dict(self) -> dict:
        """JSON-serialisable statistics (float32 values survive the round trip exactly)."""
        return {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std]}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Normalizer":
        """Inverse of :meth:`to_dict`."""
        return cls(np.asarray(d["mean"], dtype=np.float32), np.asarray(d["std"], dtype=np.float32))


# ------------------------------------------------------------------ techniques -------------------

def technique_vocabulary(trials: Iterable[Trial]) -> list[str]:
    """The ground-truth techniques (``meta["technique"]``, None skipped) of ``trials``, sorted.

    Technique ``i`` of the returned list is label ``l = i``.
    """
    return sorted({str(t.meta["technique"]) for t in trials if t.meta["technique"] is not None})


def technique_ids(trials: Sequence[Trial], *, vocabulary: Sequence[str] | None = None,
                  clusters: Mapping[str, int] | None = None) -> list[int]:
    """The technique label l of every trial, -1 where unknown.

    Parameters
    ----------
    trials : sequence of Trial
    vocabulary : sequence of str, optional
        Ground-truth techniques (:func:`technique_vocabulary` of the training trials): l is the
        index of ``meta["technique"]``, -1 when it is None or not in the vocabulary.
    clusters : mapping of str to int, optional
        Trial id -> technique cluster (the clustering output); overrides ``vocabulary``.
        Trials it does not list get -1.
    """
    if clusters is not None:
        return [int(clusters.get(t.id, -1)) for t in trials]
    index = {name: i for i, name in enumerate(vocabulary or ())}
    return [index.get(str(t.meta["technique"]), -1) if t.meta["technique"] is not None else -1 for t in trials]


# ------------------------------------------------------------------ inputs -----------------------

def vis_to_float(vis: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Packed uint8 frames (..., C, S, S) -> the model's float32 images.

    Channels 0-2 hold RGB (0..255) and become RGB / 255; channel 3, where present, holds paper
    class ids and becomes :func:`stisenet.unet.mask_to_channel` of them.
    """
    vis = torch.as_tensor(vis)
    rgb = vis[..., :3, :, :].float() / 255.0
    if vis.shape[-3] == 3:
        return rgb
    return torch.cat([rgb, mask_to_channel(vis[..., 3:, :, :])], dim=-3)


@dataclass
class InputSpec:
    """How a Trial becomes StiseNet's inputs at the model's frame rate.

    Parameters
    ----------
    modalities : tuple of str
        Inputs to produce, a subset of ``("vis", "kin", "evt")``.
    fps : float
        Model frame rate.
    kin_source : {"psm", "all"}
        Kinematic blocks (see :func:`kinematic_features`).
    normalizer : Normalizer, optional
        Kinematics normalisation; None leaves the features raw (used only while fitting).
    image_size : int
        Side of the square model images.
    in_channels : {3, 4}
        RGB only, or RGB + mask channel.
    kin_features : list of str
        Names of the kinematic features the normaliser was fitted on; trials must give these.
        Empty: not checked.
    kin_center : {"none", "causal"}
        Per-trial centring of the features before the normaliser (see :func:`causal_center`).
    kin_frame : {"recorded", "camera"}
        The kinematics as recorded, or the PSMs relative to the endoscope
        (:func:`camera_frame_kinematics`), before the features.
    """

    modalities: tuple[str, ...] = MODALITIES
    fps: float = 10.0
    kin_source: str = "psm"
    normalizer: Normalizer | None = None
    image_size: int = 256
    in_channels: int = 4
    kin_features: list[str] = field(default_factory=list)
    kin_center: str = "none"
    kin_frame: str = "recorded"

    def __post_init__(self):
        if self.kin_center not in KIN_CENTERS:
            raise ValueError(f"InputSpec.kin_center is {self.kin_center!r}; use one of {KIN_CENTERS}")
        if self.kin_frame not in KIN_FRAMES:
            raise ValueError(f"InputSpec.kin_frame is {self.kin_frame!r}; use one of {KIN_FRAMES}")

    @classmethod
    def fit(cls, config: StiseNetConfig, trials: Sequence[Trial], kin_source: str = "psm",
            kin_center: str = "none", kin_frame: str = "recorded") -> "InputSpec":
        """The spec of a model config, with the kinematics normaliser fitted on ``trials``.

        Parameters
        ----------
        config : StiseNetConfig
            Gives modalities, fps, image_size and in_channels.
        trials : sequence of Trial
            The training trials (only their kinematics are read).
        kin_source : {"psm", "all"}
            Kinematic blocks.
        kin_center : {"none", "causal"}
            Per-trial centring before the normaliser.
        kin_frame : {"recorded", "camera"}
            The frame of the PSM kinematics (:func:`camera_frame_kinematics`).
        """
        spec = cls(config.modalities, config.fps, kin_source, None, config.image_size, config.in_channels,
                   kin_center=kin_center, kin_frame=kin_frame)
        if "kin" in spec.modalities:
            if not trials:
                raise ValueError("no training trials to fit the kinematics normaliser on")
            features = [spec.kinematics(t) for t in trials]
            names = features[0][1]
            other = [t.id for t, (_, n) in zip(trials, features) if n != names]
            if other:
                raise ValueError(f"trials {other} give other kinematic features than {trials[0].id!r}; "
                                 "train on trials of one layout")
            spec.kin_features = names
            spec.normalizer = Normalizer.fit(f for f, _ in features)
        return spec

    def kinematics(self, trial: Trial) -> tuple[np.ndarray, list[str]]:
        """(n, K) kinematic features at the model frame rate (normalised when the spec has a
        normaliser) and their names."""
        index = resample_indices(trial.n_frames, trial.meta["fps"], self.fps)
        kin = camera_frame_kinematics(trial) if self.kin_frame == "camera" else trial.kinematics
        features, names = kinematic_features(kin[index], trial.kinematics_columns, self.kin_source)
        if self.kin_features and names != self.kin_features:
            raise ValueError(f"trial {trial.id!r} gives kinematic features {names[:3]}... "
                             f"({len(names)}), expected {self.kin_features[:3]}... ({len(self.kin_features)})")
        if self.kin_center == "causal":
            features = causal_center(features)
        return (self.normalizer(features) if self.normalizer is not None else features), names

    def encode(self, trial: Trial, *, images: bool = True) -> dict[str, np.ndarray]:
        """The whole trial as model inputs at the model frame rate.

        Parameters
        ----------
        trial : Trial
        images : bool
            Read and pack the video (when ``"vis"`` is a modality); False skips it.

        Returns
        -------
        dict of str to numpy.ndarray
            ``"state"`` (n,) int64 and, per modality, ``"kin"`` (n, K) float32, ``"evt"`` (n, E)
            float32, ``"vis"`` (n, C, S, S) uint8 packed frames (see :func:`vis_to_float`).
        """
        index = resample_indices(trial.n_frames, trial.meta["fps"], self.fps)
        out = {"state": trial.state[index]}
        if "kin" in self.modalities:
            out["kin"] = self.kinematics(trial)[0]
        if "evt" in self.modalities:
            if trial.events is None:
                raise ValueError(f"trial {trial.id!r} has no events; drop 'evt' from the modalities")
            out["evt"] = trial.events[index].astype(np.float32)
        if "vis" in self.modalities and images:
            out["vis"] = self.frames(trial)
        return out

    def frames(self, trial: Trial) -> np.ndarray:
        """The trial's images at the model frame rate, packed: (n, C, S, S) uint8.

        Channels 0-2 are RGB, channel 3 (``in_channels=4``) the paper class ids of the mask;
        :func:`vis_to_float` turns them into model input.
        """
        index = resample_indices(trial.n_frames, trial.meta["fps"], self.fps)
        if not trial.has_rgb or (self.in_channels == 4 and not trial.has_mask):
            need = "rgb" if self.in_channels == 3 else "rgb and mask"
            raise ValueError(f"trial {trial.id!r} lacks {need} for 'vis' with in_channels={self.in_channels}; "
                             "drop 'vis' from the modalities or use a source with images")
        S = self.image_size
        planes = [_resize(trial.rgb[index], S, cv2.INTER_AREA).transpose(0, 3, 1, 2)]  # (n, 3, S, S)
        if self.in_channels == 4:
            mask = to_paper_classes(trial.mask[index])  # (n, H, W) paper class ids
            planes.append(_resize(mask, S, cv2.INTER_NEAREST)[:, None])  # (n, 1, S, S)
        return np.ascontiguousarray(np.concatenate(planes, axis=1))

    def to_dict(self) -> dict:
        """JSON-serialisable spec, normaliser statistics included."""
        return {"modalities": list(self.modalities), "fps": self.fps, "kin_source": self.kin_source,
                "kin_features": list(self.kin_features), "image_size": self.image_size,
                "in_channels": self.in_channels, "kin_center": self.kin_center, "kin_frame": self.kin_frame,
                "normalizer": self.normalizer.to_dict() if self.normalizer is not None else None}

    @classmethod
    def from_dict(cls, d: Mapping) -> "InputSpec":
        """Inverse of :meth:`to_dict`; unknown keys are an error, missing keys take defaults."""
        d = dict(d)
        if d.get("normalizer") is not None:
            d["normalizer"] = Normalizer.from_dict(d["normalizer"])
        for name, kind in (("modalities", tuple), ("kin_features", list)):
            if name in d:
                d[name] = kind(d[name])
        return strict_from_dict(cls, d, "InputSpec")


def _resize(frames: np.ndarray, size: int, interpolation: int) -> np.ndarray:
    """Resize (n, H, W[, 3]) uint8 frames to (n, size, size[, 3])."""
    if frames.shape[1:3] == (size, size):
        return frames
    return np.stack([cv2.resize(f, (size, size), interpolation=interpolation) for f in frames])


def compute_visual_features(trials: Sequence[Trial], spec: InputSpec,
                            encoder: Callable[[torch.Tensor], torch.Tensor], *, batch_size: int = 64,
                            device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Run a frozen per-frame visual encoder once over every model frame of every trial.

    Parameters
    ----------
    trials : sequence of Trial
        Trials with images (see ``InputSpec.encode``).
    spec : InputSpec
        Frame rate, image size and channels.
    encoder : callable
        (N, C, S, S) float images on ``device`` -> (N, F) features; called under
        ``torch.no_grad``. It must be per-frame (no statistics across the batch), so the features
        do not depend on the batching.
    batch_size : int
        Frames per encoder call.
    device : str or torch.device
        Where the encoder runs.

    Returns
    -------
    dict of str to torch.Tensor
        Trial id -> (n_model_frames, F) float32 CPU tensor, for :class:`WindowDataset`.
    """
    features = {}
    with torch.no_grad(), keeping_masks():
        for trial in trials:
            frames = spec.frames(trial)
            chunks = [encoder(vis_to_float(torch.from_numpy(frames[i:i + batch_size])).to(device)).float().cpu()
                      for i in range(0, len(frames), batch_size)]
            features[trial.id] = torch.cat(chunks)
    return features


class WindowDataset(Dataset):
    """Training windows of ``t_obs`` model frames over a sequence of trials.

    Windows start every ``stride`` model frames (see :func:`window_starts`); trials shorter than
    ``t_obs`` model frames contribute none, or, with ``keep_short``, one window of their whole
    length (batch those with :func:`pad_windows`). Item ``i`` is a dict of tensors (``t`` = ``t_obs``,
    or a short trial's length):

    - ``"kin"`` (t_obs, K) float32, normalised features (when ``"kin"`` is a modality),
    - ``"evt"`` (t_obs, E) float32 0/1 (when ``"evt"`` is),
    - ``"vis"`` (t_obs, C, S, S) float32 images, or ``"vis_features"`` (t_obs, F) when the dataset
      was given precomputed ``visual_features`` (when ``"vis"`` is),
    - ``"state"`` (t_obs,) int64, -1 unlabeled,
    - ``"technique"`` () int64 technique label l, -1 unknown,
    - ``"trial"`` () int64, the index of the trial in ``trials``.

    Parameters
    ----------
    trials : sequence of Trial
    spec : InputSpec
        How trials become inputs (with a fitted normaliser when ``"kin"`` is a modality).
    t_obs : int
        Window length in model frames.
    stride : int
        Model frames between window starts.
    techniques : sequence of int, optional
        Technique label per trial (:func:`technique_ids`); all -1 when omitted.
    visual_features : mapping of str to torch.Tensor, optional
        :func:`compute_visual_features` output covering every trial; images are then not read.
    keep_short : bool
        A trial shorter than ``t_obs`` model frames (but not empty) is one window of its whole length.
    """

    def __init__(self, trials: Sequence[Trial], spec: InputSpec, *, t_obs: int, stride: int,
                 techniques: Sequence[int] | None = None,
                 visual_features: Mapping[str, torch.Tensor] | None = None, keep_short: bool = False):
        if t_obs < 1 or stride < 1:
            raise ValueError(f"t_obs and stride must be positive, got {t_obs} and {stride}")
        if techniques is not None and len(techniques) != len(trials):
            raise ValueError(f"{len(techniques)} technique labels for {len(trials)} trials")
        self.trials, self.spec, self.t_obs, self.stride = list(trials), spec, t_obs, stride
        self.techniques = list(techniques) if techniques is not None else [-1] * len(self.trials)
        use_features = visual_features is not None and "vis" in spec.modalities
        self.sequences = []
        for trial in self.trials:
            seq = {k: torch.from_numpy(v) for k, v in spec.encode(trial, images=not use_features).items()}
            if use_features:
                if trial.id not in visual_features:
                    raise ValueError(f"visual_features lack trial {trial.id!r}; compute them for every trial")
                seq["vis_features"] = visual_features[trial.id]
                if len(seq["vis_features"]) != len(seq["state"]):
                    raise ValueError(f"visual_features of trial {trial.id!r} have {len(seq['vis_features'])} "
                                     f"frames, the trial has {len(seq['state'])} at {spec.fps} Hz")
            self.sequences.append(seq)
        short = lambda n: [0] if keep_short and 0 < n < t_obs else []  # noqa: E731 (one whole-trial window)
        self.index = [(i, s) for i, seq in enumerate(self.sequences)
                      for s in window_starts(len(seq["state"]), t_obs, stride) or short(len(seq["state"]))]
        if not self.index:
            what = "frames" if keep_short else f"{t_obs} frames"
            raise ValueError(f"no trial has {what} at {spec.fps} Hz; use longer trials or a smaller t_obs")

    def state_counts(self, n_classes: int) -> torch.Tensor:
        """(n_classes,) int64: labelled model frames per state over the trials that give windows (each frame once)."""
        used = sorted({i for i, _ in self.index})  # a trial too short for a window trains nothing
        labels = torch.cat([self.sequences[i]["state"][self.sequences[i]["state"] >= 0] for i in used])
        return torch.bincount(labels, minlength=n_classes)[:n_classes]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        trial, start = self.index[i]
        window = {k: v[start:start + self.t_obs] for k, v in self.sequences[trial].items()}
        if "vis" in window:
            window["vis"] = vis_to_float(window["vis"])
        window["technique"] = torch.tensor(self.techniques[trial], dtype=torch.int64)
        window["trial"] = torch.tensor(trial, dtype=torch.int64)
        return window


def pad_windows(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Collate windows of different lengths (a DataLoader's ``collate_fn``): pad them at the end.

    Per-frame tensors are padded to the longest window, ``"state"`` with -1 (unlabelled: no
    ``L_M``), the inputs with zeros; per-window ones (``"technique"``, ``"trial"``) are stacked.
    ``"valid"`` (B, T) bool marks the real frames, for the losses (:func:`stisenet.losses.stisenet_losses`).
    A causal model's outputs at the real frames do not depend on the padding after them.
    """
    length = max(len(item["state"]) for item in items)
    batch = {}
    for key in items[0]:
        values = [item[key] for item in items]
        if values[0].ndim == 0:
            batch[key] = torch.stack(values)
            continue
        fill = -1 if key == "state" else 0
        batch[key] = torch.stack([torch.cat([v, v.new_full((length - len(v), *v.shape[1:]), fill)]) for v in values])
    batch["valid"] = torch.stack([torch.arange(length) < len(item["state"]) for item in items])  # (B, T)
    return batch
