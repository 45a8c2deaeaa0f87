"""Technique clustering: DTW k-means over trial kinematics, k chosen by mean silhouette.

StiseNet's discriminator D works against a trial-level latent ``l``, the
surgical technique, which the paper (Qin et al., Sec. II-C) infers by k-means
clustering of the training trials' kinematics under a dynamic-time-warping
distance, choosing k by the maximum mean silhouette coefficient and showing the
elbow of the inertia curve next to it (Fig. 4). This module does that:

1. :func:`prepare_series` turns each trial into a short multichannel series:
   the chosen kinematics columns (by default both PSM tooltip positions and
   gripper angles), block-averaged down to ``target_hz`` and z-normalised.
2. :func:`cluster_trials` computes the DTW distance matrix of those series once
   (``tslearn.metrics.cdist_dtw`` with a Sakoe-Chiba band), fits one
   ``tslearn.clustering.TimeSeriesKMeans(metric="dtw")`` (DBA barycentres,
   k-means++ initialisation, ``n_init`` restarts) per k with the same band, and
   scores every k by the mean silhouette on the precomputed matrix.
3. :func:`plot_elbow_silhouette` draws the paper's Fig. 4.

Choices made here:

* **Downsampling** averages non-overlapping blocks of ``round(fps / target_hz)``
  frames (a box filter, so fast jitter does not alias); a last, shorter block
  is averaged too, so a trial's end is kept. The effective rate is
  ``fps / round(fps / target_hz)`` (exactly 2 Hz from JIGSAWS' 30 Hz). DTW
  k-means costs roughly the square of the series length, so this is what makes
  clustering fast; technique lives in the slow geometry of the path.
* **Normalisation** defaults to ``"trial"``: every channel of every trial is
  z-normalised by its own mean and standard deviation. A technique is a path
  *shape* (sweeping left to right, right to left, back and forth), while the
  absolute workspace position and extent of the path vary with port placement,
  patient and camera set-up. Per-trial normalisation removes those offsets.
  Measured on the synthetic three-technique set of ``tests/test_cluster.py``
  (18 trials, per-trial workspace offsets of 2 cm s.d. and path amplitudes of
  0.7-1.3; eight data seeds, default settings, k = 3): ``"trial"`` recovered
  technique with adjusted Rand index 1.00 on every seed, ``"global"`` (one
  mean and s.d. per channel over all trials, which keeps between-trial
  offsets) 0.24 on average and ``"none"`` 0.10 (the gripper angle, in radians,
  swamps positions in metres). Without the offsets ``"global"`` also reaches
  1.00, so nothing is lost by the default. On the JIGSAWS Suturing sample
  (users B, C, D) both choose k = 3, and the three clusters are exactly the
  three users. A channel whose standard deviation is below ``1e-8`` is only
  centred (it becomes zeros).
* **Sakoe-Chiba radius** is given as a fraction of the longest (downsampled)
  series or in downsampled frames (``radius_unit``); the resolved radius, in
  frames, is reported in :attr:`ClusterResult.sakoe_chiba_radius`. tslearn
  widens the band by the length difference of two series, so series of any
  lengths can always be aligned. ``None`` means unconstrained DTW.
* **Inertia** is tslearn's ``inertia_``: the *mean* (not the sum) over trials
  of the squared DTW distance to the trial's barycentre. The paper's sum
  differs by the constant factor n, which the normalised curve of Fig. 4
  (inertia / max inertia) does not see.
* **Choice of k**: the k of highest mean silhouette; ties go to the smallest k.
  Silhouettes are defined for ``2 <= k <= n_trials - 1`` only, which
  :func:`cluster_trials` enforces.
* **Randomness**: each k's model is seeded with ``config.seed`` (k-means++ and
  its restarts draw from it), so a k's result depends on the data, the
  configuration and k only, not on which other k are in ``k_range``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from sklearn.metrics import adjusted_rand_score
from tslearn.clustering import EmptyClusterError, TimeSeriesKMeans, silhouette_score
from tslearn.metrics import cdist_dtw
from tslearn.utils import to_time_series_dataset

from stisenet.trial import Trial

__all__ = [
    "DEFAULT_COLUMNS",
    "ClusterConfig",
    "ClusterResult",
    "cluster_trials",
    "plot_elbow_silhouette",
    "prepare_series",
]

#: Kinematics columns clustered by default: tooltip position and gripper angle of both PSMs.
DEFAULT_COLUMNS: tuple[str, ...] = tuple(
    f"{arm}.{quantity}"
    for arm in ("psm_left", "psm_right")
    for quantity in ("pos_x", "pos_y", "pos_z", "gripper_angle")
)

#: Channels with a standard deviation below this are centred but not scaled.
_MIN_STD = 1e-8

Normalization = Literal["trial", "global", "none"]
RadiusUnit = Literal["fraction", "frames"]


@dataclass(frozen=True)
class ClusterConfig:
    """Settings of a technique-clustering run.

    Parameters
    ----------
    k_range : sequence of int
        Numbers of clusters to try, each at least 2 (stored as a sorted tuple
        without repeats). Default 2..8.
    target_hz : float or None
        Rate the kinematics are block-averaged down to before clustering;
        None keeps every frame. Default 2 Hz.
    sakoe_chiba_radius : float or None
        Width of the Sakoe-Chiba band, in the unit ``radius_unit``; None for
        unconstrained DTW. Default 0.1 (a tenth of the longest series).
    radius_unit : {"fraction", "frames"}
        ``"fraction"``: ``sakoe_chiba_radius`` in (0, 1] is a fraction of the
        longest downsampled series (rounded up to whole frames).
        ``"frames"``: it is a whole number of downsampled frames, at least 0.
    n_init : int
        k-means restarts per k (each from its own k-means++ draw); the one of
        lowest inertia is kept.
    max_iter : int
        Maximum k-means iterations per restart.
    seed : int
        Seed of every random draw (k-means++ initialisation and restarts).
    columns : sequence of str
        Kinematics columns to cluster, by name; every trial must have them all.
    normalize : {"trial", "global", "none"}
        z-normalise each trial's channels by its own statistics (``"trial"``),
        by statistics pooled over all trials (``"global"``), or not at all.
        See the module notes for why ``"trial"`` is the default.
    n_jobs : int or None
        Parallel jobs for DTW distance computations (joblib convention; None
        is one).

    Raises
    ------
    ValueError
        If a value is out of its range (one-line message naming the field).

    Examples
    --------
    >>> config = ClusterConfig(k_range=range(2, 5), target_hz=5)
    >>> config.k_range, config.columns[:2]
    ((2, 3, 4), ('psm_left.pos_x', 'psm_left.pos_y'))
    """

    k_range: Sequence[int] = (2, 3, 4, 5, 6, 7, 8)
    target_hz: float | None = 2.0
    sakoe_chiba_radius: float | None = 0.1
    radius_unit: RadiusUnit = "fraction"
    n_init: int = 5
    max_iter: int = 50
    seed: int = 0
    columns: Sequence[str] = DEFAULT_COLUMNS
    normalize: Normalization = "trial"
    n_jobs: int | None = None

    def __post_init__(self) -> None:
        ks = tuple(sorted({_as_int(k, "k_range") for k in self.k_range}))
        if not ks or ks[0] < 2:
            raise ValueError(f"k_range must hold numbers of clusters >= 2, got {list(self.k_range)}")
        object.__setattr__(self, "k_range", ks)
        columns = tuple(self.columns)
        if not columns or not all(isinstance(c, str) for c in columns):
            raise ValueError(f"columns must be a non-empty sequence of column names, got {self.columns!r}")
        if len(set(columns)) != len(columns):
            raise ValueError(f"columns must not repeat, got {list(columns)}")
        object.__setattr__(self, "columns", columns)
        if self.target_hz is not None and not (_is_real(self.target_hz) and self.target_hz > 0):
            raise ValueError(f"target_hz must be a positive number or None, got {self.target_hz!r}")
        if self.radius_unit not in ("fraction", "frames"):
            raise ValueError(f"radius_unit must be 'fraction' or 'frames', got {self.radius_unit!r}")
        radius = self.sakoe_chiba_radius
        if radius is not None:
            if self.radius_unit == "fraction" and not (_is_real(radius) and 0 < radius <= 1):
                raise ValueError(f"a fractional sakoe_chiba_radius must lie in (0, 1], got {radius!r}")
            if self.radius_unit == "frames" and _as_int(radius, "sakoe_chiba_radius") < 0:
                raise ValueError(f"sakoe_chiba_radius in frames must be >= 0, got {radius!r}")
        if _as_int(self.n_init, "n_init") < 1:
            raise ValueError(f"n_init must be >= 1, got {self.n_init}")
        if _as_int(self.max_iter, "max_iter") < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        _as_int(self.seed, "seed")
        if self.normalize not in ("trial", "global", "none"):
            raise ValueError(f"normalize must be 'trial', 'global' or 'none', got {self.normalize!r}")
        if self.n_jobs is not None:
            _as_int(self.n_jobs, "n_jobs")

    def to_dict(self) -> dict[str, Any]:
        """The configuration as a JSON-serialisable dict (tuples become lists).

        Examples
        --------
        >>> ClusterConfig(k_range=(2, 3)).to_dict()["k_range"]
        [2, 3]
        """
        return {
            key: list(value) if isinstance(value, tuple) else value
            for key, value in dataclasses.asdict(self).items()
        }


@dataclass(eq=False)
class ClusterResult:
    """Outcome of :func:`cluster_trials`.

    Attributes
    ----------
    trial_ids : tuple of str
        The clustered trials, in input order; every per-trial array below is
        aligned with it.
    k_values : tuple of int
        The numbers of clusters tried, ascending.
    inertia : dict of int to float
        Per k, mean squared DTW distance of a trial to its cluster's barycentre.
    silhouette : dict of int to float
        Per k, mean silhouette coefficient on the DTW distance matrix.
    chosen_k : int
        The k of highest mean silhouette (smallest k on ties).
    labels_by_k : dict of int to numpy.ndarray
        Per k, the cluster id (0..k-1) of every trial, (n_trials,) int64.
    models : dict of int to tslearn.clustering.TimeSeriesKMeans
        Per k, the fitted model (its ``cluster_centers_`` are the barycentres,
        in the normalised, downsampled space of :func:`prepare_series`).
    distances : numpy.ndarray
        (n_trials, n_trials) DTW distance matrix the silhouettes use.
    ari_by_k : dict of int to float, or None
        Per k, adjusted Rand index of the labels against ``meta["technique"]``;
        None unless every trial has a known technique.
    sakoe_chiba_radius : int or None
        Band radius actually used, in downsampled frames (None: no band).
    config : ClusterConfig
        The configuration of the run.
    """

    trial_ids: tuple[str, ...]
    k_values: tuple[int, ...]
    inertia: dict[int, float]
    silhouette: dict[int, float]
    chosen_k: int
    labels_by_k: dict[int, np.ndarray]
    models: dict[int, TimeSeriesKMeans]
    distances: np.ndarray
    ari_by_k: dict[int, float] | None
    sakoe_chiba_radius: int | None
    config: ClusterConfig

    @property
    def labels(self) -> dict[str, int]:
        """Cluster id of every trial for the chosen k, by trial id."""
        return self._labels_for(self.chosen_k)

    @property
    def ari(self) -> float | None:
        """Adjusted Rand index of the chosen k's labels against technique, or None."""
        return None if self.ari_by_k is None else self.ari_by_k[self.chosen_k]

    @property
    def normalized_inertia(self) -> dict[int, float]:
        """Per k, inertia divided by the largest inertia over all k (Fig. 4's curve)."""
        largest = max(self.inertia.values())
        return {k: (value / largest if largest > 0 else 0.0) for k, value in self.inertia.items()}

    def _labels_for(self, k: int) -> dict[str, int]:
        return {trial_id: int(label) for trial_id, label in zip(self.trial_ids, self.labels_by_k[k])}

    def to_dict(self) -> dict[str, Any]:
        """The result as a JSON-serialisable dict (models and distances left out).

        Returns
        -------
        dict
            ``chosen_k``, ``labels`` (trial id -> cluster id for the chosen k),
            ``ari`` (float or None), ``sakoe_chiba_radius`` (frames or None),
            ``per_k`` (one dict per k with ``k``, ``inertia``,
            ``normalized_inertia``, ``silhouette``, ``ari`` and ``labels``),
            ``trial_ids`` and ``config``.
        """
        normalized = self.normalized_inertia
        return {
            "chosen_k": self.chosen_k,
            "labels": self.labels,
            "ari": self.ari,
            "sakoe_chiba_radius": self.sakoe_chiba_radius,
            "per_k": [
                {
                    "k": k,
                    "inertia": self.inertia[k],
                    "normalized_inertia": normalized[k],
                    "silhouette": self.silhouette[k],
                    "ari": None if self.ari_by_k is None else self.ari_by_k[k],
                    "labels": self._labels_for(k),
                }
                for k in self.k_values
            ],
            "trial_ids": list(self.trial_ids),
            "config": self.config.to_dict(),
        }


def prepare_series(trials: Sequence[Trial], config: ClusterConfig) -> list[np.ndarray]:
    """The series that :func:`cluster_trials` clusters: selected, downsampled, normalised.

    Parameters
    ----------
    trials : sequence of Trial
        Trials with every column of ``config.columns`` and ``meta["fps"]``.
    config : ClusterConfig
        Columns, target rate and normalisation to apply.

    Returns
    -------
    list of numpy.ndarray of float64
        One (T_i, len(config.columns)) array per trial, in input order; T_i is
        the number of downsampling blocks of trial i.

    Raises
    ------
    ValueError
        If there are no trials, a trial lacks a column, or a trial is shorter
        than two frames after downsampling.

    Examples
    --------
    Thirty frames at 30 Hz become two 15-frame block means at 2 Hz:

    >>> import numpy as np
    >>> trial = Trial("t", np.arange(60, dtype=np.float32).reshape(30, 2), np.zeros(30, np.int64),
    ...               None, {"surgeon": "B", "technique": None, "fps": 30.0}, ["a", "b"], ["S1"])
    >>> prepare_series([trial], ClusterConfig(columns=["b"], normalize="none"))[0].ravel().tolist()
    [15.0, 45.0]
    """
    if not trials:
        raise ValueError("no trials to cluster")
    series = []
    for trial in trials:
        missing = [c for c in config.columns if c not in trial.kinematics_columns]
        if missing:
            raise ValueError(f"trial {trial.id!r} lacks kinematics column(s) {', '.join(missing)}")
        index = [trial.kinematics_columns.index(c) for c in config.columns]
        values = trial.kinematics[:, index].astype(np.float64)
        values = _block_mean(values, trial.meta["fps"], config.target_hz)
        if values.shape[0] < 2:
            raise ValueError(
                f"trial {trial.id!r} has {values.shape[0]} frame(s) after downsampling to "
                f"{config.target_hz} Hz; DTW clustering needs at least 2"
            )
        series.append(values)
    if config.normalize == "trial":
        series = [_zscore(s, s.mean(axis=0), s.std(axis=0)) for s in series]
    elif config.normalize == "global":
        pooled = np.concatenate(series)
        mean, std = pooled.mean(axis=0), pooled.std(axis=0)
        series = [_zscore(s, mean, std) for s in series]
    return series


def cluster_trials(trials: Sequence[Trial], config: ClusterConfig | None = None) -> ClusterResult:
    """Cluster trials by technique with DTW k-means; choose k by mean silhouette.

    Parameters
    ----------
    trials : sequence of Trial
        Trials with unique ids (see :func:`prepare_series` for what else they need).
    config : ClusterConfig, optional
        Settings; the defaults when None.

    Returns
    -------
    ClusterResult
        Per-k inertia, silhouette, labels and models, the chosen k and, when
        every trial's ``meta["technique"]`` is known, the adjusted Rand index
        against it.

    Raises
    ------
    ValueError
        If trial ids repeat, a k of ``config.k_range`` is not below the number
        of trials (silhouettes need ``k <= n_trials - 1``), or
        :func:`prepare_series` rejects the trials.
    RuntimeError
        If k-means for some k leaves a cluster empty in every restart.

    Examples
    --------
    Two ramps up and two ramps down, of different lengths, fall into two clusters:

    >>> import numpy as np
    >>> def trial(name, values):
    ...     kin = np.asarray(values, np.float32)[:, None]
    ...     return Trial(name, kin, np.zeros(len(kin), np.int64), None,
    ...                  {"surgeon": "B", "technique": name[:-1], "fps": 2.0}, ["x"], ["S1"])
    >>> trials = [trial("up1", range(6)), trial("up2", range(9)),
    ...           trial("down1", range(6, 0, -1)), trial("down2", range(9, 0, -1))]
    >>> result = cluster_trials(trials, ClusterConfig(k_range=[2, 3], columns=["x"], n_init=2))
    >>> result.chosen_k, result.ari
    (2, 1.0)
    >>> result.labels["up1"] == result.labels["up2"] != result.labels["down1"]
    True
    """
    config = ClusterConfig() if config is None else config
    ids = [trial.id for trial in trials]
    repeated = sorted({i for i in ids if ids.count(i) > 1})
    if repeated:
        raise ValueError(f"trial ids must be unique, repeated: {repeated}")
    too_large = [k for k in config.k_range if k >= len(trials)]
    if too_large:
        raise ValueError(
            f"k_range {list(config.k_range)} needs more trials than k; {len(trials)} trials allow k <= "
            f"{len(trials) - 1} (silhouettes are undefined for k >= n_trials)"
        )
    series = prepare_series(trials, config)
    dataset = to_time_series_dataset(series)
    radius = _resolve_radius(config, max(s.shape[0] for s in series))
    metric_params = (
        {} if radius is None else {"global_constraint": "sakoe_chiba", "sakoe_chiba_radius": radius}
    )
    distances = cdist_dtw(dataset, n_jobs=config.n_jobs, **metric_params)

    techniques = [trial.meta["technique"] for trial in trials]
    known_technique = all(t is not None for t in techniques)
    inertia, silhouette, labels_by_k, models, ari_by_k = {}, {}, {}, {}, {}
    for k in config.k_range:
        models[k], labels_by_k[k] = _fit_kmeans(dataset, k, config, metric_params)
        inertia[k] = float(models[k].inertia_)
        silhouette[k] = float(silhouette_score(distances, labels_by_k[k], metric="precomputed"))
        if known_technique:
            ari_by_k[k] = float(adjusted_rand_score(techniques, labels_by_k[k]))
    chosen_k = max(config.k_range, key=lambda k: (silhouette[k], -k))
    return ClusterResult(
        trial_ids=tuple(ids),
        k_values=config.k_range,
        inertia=inertia,
        silhouette=silhouette,
        chosen_k=chosen_k,
        labels_by_k=labels_by_k,
        models=models,
        distances=distances,
        ari_by_k=ari_by_k if known_technique else None,
        sakoe_chiba_radius=radius,
        config=config,
    )


def _fit_kmeans(dataset: np.ndarray, k: int, config: ClusterConfig,
                metric_params: dict) -> tuple[TimeSeriesKMeans, np.ndarray]:
    """DTW k-means with ``k`` clusters (``config``'s restarts and seed): the model and the labels.

    Raises ``RuntimeError`` when every restart leaves a cluster empty.
    """
    model = TimeSeriesKMeans(
        n_clusters=k,
        metric="dtw",
        metric_params=metric_params or None,
        n_init=config.n_init,
        max_iter=config.max_iter,
        n_jobs=config.n_jobs,
        random_state=config.seed,
    )
    try:
        labels = np.asarray(model.fit(dataset).labels_, dtype=np.int64)
    except EmptyClusterError:
        labels = None
    if labels is None or len(np.unique(labels)) != k:
        raise RuntimeError(
            f"DTW k-means with k={k} left a cluster empty in every restart; "
            f"drop k={k} from k_range or add trials"
        )
    return model, labels


def plot_elbow_silhouette(result: ClusterResult, path: str | Path, title: str | None = None) -> Path:
    """Draw normalised inertia and mean silhouette against k, the chosen k marked (paper, Fig. 4).

    Parameters
    ----------
    result : ClusterResult
        A clustering run.
    path : str or pathlib.Path
        PNG file to write; its folder must exist.
    title : str, optional
        Figure title (e.g. the dataset's name).

    Returns
    -------
    pathlib.Path
        ``path``.

    Notes
    -----
    Drawn on an Agg canvas of its own, so pyplot's global state and backend
    are left untouched. Inertia (left axis) is divided by its maximum over k;
    the silhouette has its own axis on the right; a dotted vertical line marks
    the chosen k.

    Examples
    --------
    >>> import tempfile, numpy as np
    >>> result = ClusterResult(("a", "b", "c"), (2,), {2: 1.0}, {2: 0.5}, 2, {2: np.array([0, 0, 1])},
    ...                        {}, np.zeros((3, 3)), None, None, ClusterConfig(k_range=[2]))
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     png = plot_elbow_silhouette(result, Path(tmp) / "fig4.png")
    ...     png.stat().st_size > 0
    True
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    ks = list(result.k_values)
    normalized = result.normalized_inertia
    figure = Figure(figsize=(4.5, 3.2), dpi=150, layout="constrained")
    FigureCanvasAgg(figure)
    inertia_axis = figure.add_subplot()
    silhouette_axis = inertia_axis.twinx()
    (inertia_line,) = inertia_axis.plot(ks, [normalized[k] for k in ks], "o-", color="tab:blue")
    (silhouette_line,) = silhouette_axis.plot(ks, [result.silhouette[k] for k in ks], "s-", color="tab:orange")
    chosen = inertia_axis.axvline(result.chosen_k, linestyle=":", color="black")
    inertia_axis.set_xlabel("number of clusters k")
    inertia_axis.set_xticks(ks)
    inertia_axis.set_ylabel("normalised inertia", color="tab:blue")
    silhouette_axis.set_ylabel("mean silhouette", color="tab:orange")
    inertia_axis.legend(
        [inertia_line, silhouette_line, chosen],
        ["inertia / max", "mean silhouette", f"chosen k = {result.chosen_k}"],
        loc="best",
        fontsize="small",
    )
    if title:
        inertia_axis.set_title(title)
    figure.savefig(path, format="png")
    return path


def _block_mean(values: np.ndarray, fps: float, target_hz: float | None) -> np.ndarray:
    """Average non-overlapping blocks of ``round(fps / target_hz)`` frames (a shorter last block too)."""
    if target_hz is None:
        return values
    step = max(1, round(fps / target_hz))
    if step == 1:
        return values
    n_full = values.shape[0] // step
    blocks = values[: n_full * step].reshape(n_full, step, values.shape[1]).mean(axis=1)
    if values.shape[0] > n_full * step:
        blocks = np.concatenate([blocks, values[n_full * step :].mean(axis=0, keepdims=True)])
    return blocks


def _zscore(values: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``(values - mean) / std``, leaving near-constant channels centred but unscaled."""
    return (values - mean) / np.where(std > _MIN_STD, std, 1.0)


def _resolve_radius(config: ClusterConfig, longest: int) -> int | None:
    """The Sakoe-Chiba radius in downsampled frames, or None for no band."""
    if config.sakoe_chiba_radius is None:
        return None
    if config.radius_unit == "frames":
        return int(config.sakoe_chiba_radius)
    return max(1, math.ceil(config.sakoe_chiba_radius * longest - 1e-9))  # 0.07 * 100 is 7.000000000000001


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _as_int(value: object, name: str) -> int:
    """``value`` as an int, or a ``ValueError`` naming the field."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must hold whole numbers, got {value!r}")
    return int(value)
