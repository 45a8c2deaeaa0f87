"""What StiseNet's codes hold: UMAP of e1 and e2 per state instance, and state silhouettes (paper, Fig. 7).

The paper embeds "arrays of e1 and e2 in each state instance (a consecutive block of time frames
of the same surgical state)" in 2-D with UMAP and shows three views: e1 and e2 together (they
should fall apart into two clouds, the disentanglers' doing), e1 coloured by state (clean
clusters: e1 carries the state) and e2 coloured by state (intertwined), each with its mean
silhouette coefficient. This module does the same for a trained run:

1. :func:`collect_codes` reads e1 and e2 of every model frame of some trials
   (:meth:`stisenet.run.RunModel.trial_outputs`, the windows the model predicts with) and turns
   them into points, one of two ways (``unit``):

   - ``"segment"`` (default, the paper's): one point per state instance, the mean code over a
     maximal run of model frames with the same ground-truth state within one trial;
   - ``"frame"``: one point per labelled model frame, subsampled uniformly at random (seeded)
     to at most ``max_points``, for data with few state instances.

   Unlabelled frames (state -1) are left out in both.
2. :func:`embed_codes` fits UMAP (umap-learn, ``random_state`` fixed, so a run is
   reproducible; ``n_neighbors`` is lowered to ``n_points - 1`` for small sets) to e1, to e2 and,
   when they have the same width, to the stacked [e1; e2] (the "e1 vs e2" view), and scores each
   view by the mean silhouette (sklearn, Euclidean) of its labels: states for e1 and e2, code
   identity for the joint view. Silhouettes are given both in the code space itself
   (``silhouette``, the number to compare: it does not depend on UMAP's randomness) and in the
   2-D embedding (``silhouette_umap``, what the figure shows). A silhouette needs at least two
   labels and fewer labels than points; it is None otherwise. sklearn scores a point that is
   alone in its label 0.
3. :func:`plot_representation` draws the three panels; :func:`analyze_representation` does all of
   it and writes ``<stem>.json`` (:meth:`RepresentationResult.to_dict`) and ``<stem>.png``.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from sklearn.metrics import silhouette_score

from eval.metrics import segments
from generators.extras import require
from stisenet.trial import Trial
from stisenet.windows import resample_indices

__all__ = [
    "Codes",
    "RepresentationResult",
    "analyze_representation",
    "codes_from_frames",
    "collect_codes",
    "embed_codes",
    "plot_representation",
    "silhouette",
]

Unit = Literal["segment", "frame"]
#: ``kind`` field of the JSON written by :func:`analyze_representation` (the report looks for it).
JSON_KIND = "stisebench.representation"


@dataclass
class Codes:
    """e1/e2 points of some trials, one per state instance or per frame.

    Attributes
    ----------
    e1, e2 : numpy.ndarray of float32
        (n, e1_dim) and (n, e2_dim) codes.
    state : numpy.ndarray of int64
        (n,) ground-truth state id of every point.
    trial_ids : list of str
        The trial each point comes from.
    unit : {"segment", "frame"}
        What a point is (see the module notes).
    state_names : list of str
        State vocabulary of the run.
    """

    e1: np.ndarray
    e2: np.ndarray
    state: np.ndarray
    trial_ids: list[str]
    unit: Unit
    state_names: list[str]


@dataclass
class RepresentationResult:
    """UMAP embeddings of e1 and e2 and the silhouettes of their labels.

    Attributes
    ----------
    unit : {"segment", "frame"}
        What a point is.
    n_points : int
        Points per code (the joint view has twice as many).
    n_trials : int
        Trials the points come from.
    states : list of str
        Names of the states present, in id order.
    silhouette : dict of str to float or None
        ``"e1"``, ``"e2"`` (state labels) and ``"e1_vs_e2"`` (code identity; None when the widths
        differ): mean silhouette in the code space.
    silhouette_umap : dict of str to float or None
        The same in the 2-D UMAP embedding.
    embedding : dict of str to numpy.ndarray
        ``"e1"``, ``"e2"`` (n_points, 2) and, when present, ``"e1_vs_e2"`` (2 n_points, 2)
        (e1's points first).
    state : numpy.ndarray of int64
        (n_points,) state id of every point.
    state_names : list of str
        The run's state vocabulary (``state`` indexes it).
    umap_params : dict
        The UMAP settings used.
    """

    unit: Unit
    n_points: int
    n_trials: int
    states: list[str]
    silhouette: dict[str, float | None]
    silhouette_umap: dict[str, float | None]
    embedding: dict[str, np.ndarray]
    state: np.ndarray
    state_names: list[str]
    umap_params: dict[str, Any] = field(default_factory=dict)

    def to_dict(self, *, with_points: bool = True) -> dict[str, Any]:
        """JSON-serialisable summary.

        Parameters
        ----------
        with_points : bool
            Also store the 2-D points (``points``: view -> list of [x, y]) and ``state`` (so the
            figure can be redrawn without the model).

        Returns
        -------
        dict
            ``kind`` (:data:`JSON_KIND`), ``unit``, ``n_points``, ``n_trials``, ``states``,
            ``silhouette``, ``silhouette_umap``, ``umap_params``, ``state_names`` and, with points,
            ``points`` and ``state``.
        """
        d: dict[str, Any] = {
            "kind": JSON_KIND, "unit": self.unit, "n_points": self.n_points, "n_trials": self.n_trials,
            "states": list(self.states), "silhouette": dict(self.silhouette),
            "silhouette_umap": dict(self.silhouette_umap), "umap_params": dict(self.umap_params),
            "state_names": list(self.state_names),
        }
        if with_points:
            d["points"] = {k: np.round(v.astype(np.float64), 5).tolist() for k, v in self.embedding.items()}
            d["state"] = self.state.tolist()
        return d


def collect_codes(run, trials: Sequence[Trial], *, unit: Unit = "segment", max_points: int = 2000,
                  seed: int = 0, batch_size: int = 64) -> Codes:
    """e1 and e2 of a run on some trials, as points per state instance or per frame.

    Parameters
    ----------
    run : stisenet.run.RunModel
        A trained run (:func:`stisenet.run.load_run`) of a variant with e1/e2 (not "na").
    trials : sequence of Trial
        Trials the run can read (its modalities, kinematic layout, state vocabulary).
    unit : {"segment", "frame"}
        One point per state instance (mean code over it) or per labelled model frame.
    max_points : int
        With ``unit="frame"``, at most this many frames are kept, drawn uniformly at random.
    seed : int
        Seed of that draw.
    batch_size : int
        Windows per forward pass.

    Returns
    -------
    Codes
        The points, in trial order (segments in time order; sampled frames in time order).

    Raises
    ------
    ValueError
        On an unknown unit, a run without e1/e2, or when no trial has a labelled frame.
    """
    if unit not in ("segment", "frame"):
        raise ValueError(f"unit must be 'segment' or 'frame', got {unit!r}")
    if max_points < 2:
        raise ValueError(f"max_points must be >= 2, got {max_points}")
    frames = []
    for trial in trials:
        out = run.trial_outputs(trial, ("e1", "e2"), batch_size=batch_size, model_rate=True)
        state = trial.state[resample_indices(trial.n_frames, trial.meta["fps"], run.spec.fps)]
        frames.append((trial.id, out["e1"].float().cpu().numpy(), out["e2"].float().cpu().numpy(), state))
    return codes_from_frames(frames, list(run.state_names), unit=unit, max_points=max_points, seed=seed)


def codes_from_frames(frames: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]], state_names: Sequence[str],
                      *, unit: Unit = "segment", max_points: int = 2000, seed: int = 0) -> Codes:
    """Points from per-frame codes already computed: the second half of :func:`collect_codes`.

    Parameters
    ----------
    frames : sequence of (str, numpy.ndarray, numpy.ndarray, numpy.ndarray)
        Per trial: its id, e1 (n, e1_dim), e2 (n, e2_dim) and the state (n,) of its n model frames.
    state_names : sequence of str
        The state vocabulary.
    unit, max_points, seed
        As in :func:`collect_codes`.

    Returns
    -------
    Codes
    """
    if unit not in ("segment", "frame"):
        raise ValueError(f"unit must be 'segment' or 'frame', got {unit!r}")
    if max_points < 2:
        raise ValueError(f"max_points must be >= 2, got {max_points}")
    e1s, e2s, states, ids = [], [], [], []
    for trial_id, e1, e2, state in frames:
        state = np.asarray(state, np.int64)
        if unit == "segment":
            for label, start, end in segments(state):
                if label == -1:
                    continue
                e1s.append(e1[start:end].mean(axis=0, keepdims=True))
                e2s.append(e2[start:end].mean(axis=0, keepdims=True))
                states.append([label])
                ids.append(trial_id)
        else:
            keep = np.flatnonzero(state != -1)
            e1s.append(e1[keep])
            e2s.append(e2[keep])
            states.append(state[keep])
            ids += [trial_id] * keep.size
    if not ids:
        raise ValueError("no labelled frames in the given trials: nothing to embed")
    e1, e2 = np.concatenate(e1s).astype(np.float32), np.concatenate(e2s).astype(np.float32)
    state = np.concatenate([np.asarray(s, np.int64) for s in states])
    if unit == "frame" and state.size > max_points:
        pick = np.sort(np.random.default_rng(seed).choice(state.size, max_points, replace=False))
        e1, e2, state, ids = e1[pick], e2[pick], state[pick], [ids[i] for i in pick]
    return Codes(e1, e2, state, ids, unit, list(state_names))


def silhouette(points: np.ndarray, labels: np.ndarray) -> float | None:
    """Mean silhouette coefficient (Euclidean) of ``labels`` on ``points``; None where undefined.

    Parameters
    ----------
    points : numpy.ndarray
        (n, d) points.
    labels : numpy.ndarray
        (n,) labels.

    Returns
    -------
    float or None
        sklearn's ``silhouette_score``, in [-1, 1]; None unless ``2 <= n_labels <= n - 1``.

    Examples
    --------
    >>> import numpy as np
    >>> round(silhouette(np.array([[0.0], [0.1], [5.0], [5.1]]), np.array([0, 0, 1, 1])), 2)
    0.98
    >>> silhouette(np.zeros((3, 2)), np.array([0, 0, 0])) is None
    True
    """
    n_labels = len(np.unique(labels))
    if not 2 <= n_labels <= len(labels) - 1:
        return None
    return float(silhouette_score(points, labels, metric="euclidean"))


def embed_codes(codes: Codes, *, random_state: int = 0, n_neighbors: int = 15,
                min_dist: float = 0.1) -> RepresentationResult:
    """UMAP of e1, e2 and [e1; e2], with the silhouettes of their labels (see the module notes).

    Parameters
    ----------
    codes : Codes
        Points from :func:`collect_codes` (at least 3).
    random_state : int
        UMAP's seed (it then runs single-threaded and is reproducible).
    n_neighbors : int
        UMAP's neighbourhood size, capped at ``n_points - 1``.
    min_dist : float
        UMAP's minimum distance between embedded points.

    Returns
    -------
    RepresentationResult

    Raises
    ------
    ValueError
        With fewer than 3 points.
    """
    n = len(codes.state)
    if n < 3:
        raise ValueError(f"UMAP needs at least 3 points, got {n}; use unit='frame' or more trials")
    params = {"n_neighbors": int(min(n_neighbors, n - 1)), "min_dist": float(min_dist),
              "random_state": int(random_state), "metric": "euclidean"}
    views: dict[str, tuple[np.ndarray, np.ndarray]] = {"e1": (codes.e1, codes.state), "e2": (codes.e2, codes.state)}
    if codes.e1.shape[1] == codes.e2.shape[1]:
        views["e1_vs_e2"] = (np.concatenate([codes.e1, codes.e2]), np.repeat([0, 1], n))
    embedding, sil, sil_umap = {}, {"e1_vs_e2": None}, {"e1_vs_e2": None}
    for name, (points, labels) in views.items():
        embedding[name] = _umap(points, params)
        sil[name] = silhouette(points, labels)
        sil_umap[name] = silhouette(embedding[name], labels)
    present = sorted(set(codes.state.tolist()))
    return RepresentationResult(codes.unit, n, len(set(codes.trial_ids)), [codes.state_names[s] for s in present],
                                sil, sil_umap, embedding, codes.state.copy(), list(codes.state_names), params)


def _umap(points: np.ndarray, params: dict) -> np.ndarray:
    """2-D UMAP embedding of (n, d) points; spectral initialisation needs more points than a handful."""
    umap = require("umap", "umap", "for the UMAP figures; --no-umap skips them")

    init = "spectral" if len(points) > 10 else "random"
    with warnings.catch_warnings():
        # fixed random_state: umap-learn warns that it runs single-threaded, and small sets warn
        # that the spectral graph is disconnected; both are expected here.
        warnings.simplefilter("ignore")
        model = umap.UMAP(n_components=2, init=init, n_jobs=1, **params)
        return np.asarray(model.fit_transform(np.asarray(points, np.float32)), np.float32)


def plot_representation(result: RepresentationResult | dict, target, title: str | None = None):
    """Draw the UMAP views (e1 vs e2, e1 by state, e2 by state), each with its silhouettes.

    Parameters
    ----------
    result : RepresentationResult or dict
        A result, or its :meth:`~RepresentationResult.to_dict` with points (as read from JSON).
    target : str, pathlib.Path or binary file
        Where the PNG goes.
    title : str, optional
        Figure title.

    Returns
    -------
    The ``target``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    d = result.to_dict() if isinstance(result, RepresentationResult) else result
    points = {k: np.asarray(v, np.float64) for k, v in d["points"].items()}
    state = np.asarray(d["state"], np.int64)
    names = d["state_names"]
    views = [v for v in ("e1_vs_e2", "e1", "e2") if v in points]
    figure = Figure(figsize=(4.0 * len(views), 3.8), dpi=110, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, len(views), squeeze=False)[0]
    cmap = _state_colours(len(names))
    for ax, view in zip(axes, views):
        xy = points[view]
        if view == "e1_vs_e2":
            n = len(xy) // 2
            ax.scatter(xy[:n, 0], xy[:n, 1], s=10, c="tab:blue", label="e1", alpha=0.8)
            ax.scatter(xy[n:, 0], xy[n:, 1], s=10, c="tab:red", label="e2", alpha=0.8)
            ax.legend(fontsize="small", loc="best")
            heading = "e1 and e2"
        else:
            for s in sorted(set(state.tolist())):
                sel = state == s
                ax.scatter(xy[sel, 0], xy[sel, 1], s=10, color=cmap[s % len(cmap)], label=names[s].split(" ")[0],
                           alpha=0.85)
            heading = f"{view} by state"
        ax.set_title(f"{heading}\n{_sil_text(d['silhouette'].get(view), d['silhouette_umap'].get(view))}",
                     fontsize="small")
        ax.set_xticks([])
        ax.set_yticks([])
    handles, labels = axes[-1].get_legend_handles_labels()
    if views[-1] != "e1_vs_e2" and handles:
        figure.legend(handles, labels, loc="outside right center", fontsize="x-small", title="state")
    if title:
        figure.suptitle(title)
    figure.savefig(target, format="png", metadata={"Software": None})
    return target


def _sil_text(space: float | None, flat: float | None) -> str:
    fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    return f"silhouette {fmt(space)} (codes), {fmt(flat)} (2-D)"


def _state_colours(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab20" if n > 10 else "tab10"]
    return [cmap(i % cmap.N) for i in range(max(n, 1))]


def analyze_representation(run, trials: Sequence[Trial], out_dir: str | Path | None = None, *,
                           stem: str = "umap", unit: Unit = "segment", max_points: int = 2000, seed: int = 0,
                           title: str | None = None, batch_size: int = 64) -> RepresentationResult:
    """:func:`collect_codes`, :func:`embed_codes` and, with ``out_dir``, ``<stem>.json`` and ``<stem>.png``.

    Parameters
    ----------
    run : stisenet.run.RunModel
        A trained run with e1/e2.
    trials : sequence of Trial
        Trials to read.
    out_dir : str or pathlib.Path, optional
        Folder for the JSON (:meth:`RepresentationResult.to_dict` with points, plus ``figure``,
        the PNG's file name, and ``title``) and the PNG; nothing is written without it.
    stem : str
        File name stem.
    unit, max_points, seed, batch_size
        As in :func:`collect_codes`; ``seed`` is also UMAP's ``random_state``.
    title : str, optional
        Figure title.

    Returns
    -------
    RepresentationResult
    """
    result = embed_codes(collect_codes(run, trials, unit=unit, max_points=max_points, seed=seed,
                                       batch_size=batch_size), random_state=seed)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        plot_representation(result, out / f"{stem}.png", title)
        d = result.to_dict() | {"figure": f"{stem}.png", "title": title}
        (out / f"{stem}.json").write_text(json.dumps(d))
    return result
