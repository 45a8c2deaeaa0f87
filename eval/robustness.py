"""Robustness of trained runs to nuisance sweeps: scores per level, corruption error, code drift, probes.

A sweep (:func:`generators.sweep.run_sweep`) renders the same episodes at every level of a
nuisance factor, every other value (trajectories, labels) bit-identical, plus a nominal baseline.
:func:`evaluate_robustness` reads every level of one or more sweeps with every given run and
measures, per model, per factor, per level:

**Scores.** Frame accuracy, edit score and F1@{10,25,50} (:mod:`eval.metrics`), each computed per
trial and then averaged over the trials of the level, unweighted (exactly
:func:`eval.metrics.score_trials`). Every model is read through the predictor protocol
(:mod:`eval.predictor`): predictions are whole-trial, at the trial's own frame rate (for a
trained run :meth:`stisenet.run.RunModel.trial_outputs`, the windows of ``trial_logits``); codes
are one row per frame at the predictor's ``code_fps`` (a run's model rate). The error is
``100 - accuracy``.

**Corruption error** (Hendrycks & Dietterich's ImageNet-C): per factor f and model m,
``CE_f = sum_s E(m, f, s) / sum_s E(ref, f, s)`` over the perturbed levels s of f (the nominal
level is not a severity), and ``mCE = mean_f CE_f``; the *relative* CE,
``sum_s (E(m, f, s) - E(m, clean)) / sum_s (E(ref, f, s) - E(ref, clean))``, measures the
degradation only (None without a nominal level or when the reference does not degrade). The
reference model is ``reference`` when given, else the first run of variant ``"na"`` (the paper's
non-adversarial ablation, ImageNet-C's AlexNet), else the first run; its CE is 1 by
construction (None where its summed error is 0).

**Drift** of e1 and e2 (models with codes): for a trial rendered at the nominal level (codes
C, one row per model frame) and at level s (codes P of the same frames), the mean over frames of
``||P_t - C_t||_2``, averaged over trials, divided by the clean codes' spread: the root mean
squared distance of all clean codes (every frame of every trial) to their mean. 0 means the code
ignores the factor; 1 is a move as large as the typical spread of the code over a procedure. The
nominal level's drift is 0 by definition (its codes are the clean ones). A factor that changes the
motion itself (``surgeon.variation`` retimes the suture) leaves no frame-to-frame pairs: its drift is
None.

**Nuisance probe**: how linearly decodable the level is from each code. Samples are model frames
(at most ``probe_frames`` per trial and level, evenly spaced, the same frames at every level; at the
same fractions of the trial where a factor retimes it),
the target is the level (nominal included as a class), the probe a standardised
``LogisticRegression``; its accuracy is cross-validated *over trials* (``GroupKFold``, a
trial's renderings at all levels in the same fold, so the probe never sees the test trial at any
level). With a single trial, folds are contiguous blocks of its frames instead (each block at
every level in one fold), which the JSON records. An invariant e1 should decode the level near
chance (``100 / n_levels``: every class has the same frames); e2 may keep it.

The result is a JSON-serialisable dict (layout in :func:`evaluate_robustness`), which
:func:`plot_accuracy`, :func:`plot_drift` and :mod:`eval.report` draw from.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eval.metrics import METRICS, score_trials
from eval.predictor import EXTERNAL, as_predictor, check_codes, has_codes, predict_labels
from generators.sweep import load_sweep
from stisenet.data import open_dataset
from stisenet.variants import REFERENCE
from stisenet.windows import resample_indices

__all__ = [
    "FORMAT_VERSION",
    "Level",
    "evaluate_robustness",
    "plot_accuracy",
    "plot_drift",
    "sweep_levels",
]

FORMAT_VERSION = 1
AVERAGING = ("every metric is computed per trial (eval.metrics), then averaged over the trials of a level "
             "(unweighted mean), as eval.metrics.score_trials does")
NOMINAL = "nominal"


@dataclass(frozen=True)
class Level:
    """One dataset of a sweep.

    Attributes
    ----------
    factor : str or None
        The swept factor; None for the nominal baseline.
    label : str
        Short name: ``"nominal"``, or the level part of the folder name (``"0.5"``, ``"s3"``).
    value : object
        The factor's value as in sweep.json (a number, a list, ``{"severity": s}`` or
        ``"nominal"``).
    dataset : str
        Absolute path of the level's dataset.
    """

    factor: str | None
    label: str
    value: Any
    dataset: str

    @property
    def is_nominal(self) -> bool:
        """Whether this is the nominal baseline."""
        return self.factor is None


def sweep_levels(sweep_dir: str | Path) -> tuple[Level | None, dict[str, list[Level]]]:
    """The nominal level and the perturbed levels by factor of a sweep folder.

    Parameters
    ----------
    sweep_dir : str or pathlib.Path
        A folder with ``sweep.json``.

    Returns
    -------
    (Level or None, dict of str to list of Level)
        The nominal level (None when the sweep has none) and, per factor in sweep order, its
        levels in sweep order.

    Raises
    ------
    FileNotFoundError
        Without ``sweep.json``.
    ValueError
        When the sweep holds no perturbed level.
    """
    path = Path(sweep_dir)
    if not (path / "sweep.json").is_file():
        raise FileNotFoundError(f"{path} is not a sweep: it has no sweep.json (make one with `stise sweep`)")
    manifest = load_sweep(path)
    nominal, factors = None, {}
    for entry in manifest["levels"]:
        factor = entry["name"]
        folder = Path(entry["dataset"]).name
        if factor is None:
            nominal = Level(None, NOMINAL, entry["value"], entry["dataset"])
            continue
        label = folder.split("=", 1)[1] if folder.startswith(f"{factor}=") else folder
        factors.setdefault(factor, []).append(Level(factor, label, entry["value"], entry["dataset"]))
    if not factors:
        raise ValueError(f"{path}/sweep.json lists no perturbed level")
    return nominal, factors


# ------------------------------------------------------------------ evaluation -------------------

@dataclass
class _Rendering:
    """What one model gives on one trial at one level."""

    pred: np.ndarray  # (T,) at the trial's rate
    codes: dict[str, np.ndarray] | None  # e1/e2 (n, D) at the predictor's code rate, None without codes


def evaluate_robustness(runs: Mapping[str, Any], sweeps: Sequence[str | Path], *, reference: str | None = None,
                        split: str | Sequence[str] | None = None, probe_frames: int = 200, folds: int = 5,
                        seed: int = 0, batch_size: int = 64, device: str = "cpu", progress: bool = True,
                        keep_nominal_codes: bool = False) -> dict[str, Any]:
    """Score runs on every level of some sweeps; see the module notes for every quantity.

    Parameters
    ----------
    runs : mapping of str to Predictor, RunModel or path
        Model name -> any :class:`eval.predictor.Predictor` (an outside model), a loaded run
        (:func:`stisenet.run.load_run`) or a run folder; every one is scored through the
        predictor protocol (docs/predictors.md).
    sweeps : sequence of str or pathlib.Path
        Sweep folders; a factor may appear in one of them only.
    reference : str, optional
        Name of the reference model of the corruption error (default: the first ``"na"`` run,
        else the first run).
    split : str or list of str, optional
        Evaluate only episodes of these splits (default: every episode of each level).
    probe_frames : int
        Model frames per trial and level for the nuisance probe (evenly spaced).
    folds : int
        Cross-validation folds of the probe (at most the number of trials).
    seed : int
        Seed of the probe's solver.
    batch_size : int
        Windows per forward pass.
    device : str
        Where run folders are loaded.
    progress : bool
        Show a progress bar.
    keep_nominal_codes : bool
        Return the first sweep's nominal level's per-frame codes and states under the private key
        ``"_nominal_codes"`` (model -> list of (trial id, e1, e2, state)), for
        :func:`eval.representation.codes_from_frames`; not JSON-serialisable, pop it before
        writing.

    Returns
    -------
    dict
        ``format_version``; ``averaging`` (how metrics are averaged, in words); ``metrics``;
        ``error`` (its definition); ``reference`` (model name) and ``reference_rule``;
        ``models``: name -> {``run``, ``variant``, ``modalities``, ``causal``, ``has_codes``} (an
        outside predictor's ``run`` is None, its ``variant`` ``"external"`` unless it says);
        ``sweeps``: list of {``path``, ``nominal`` (dataset or None), ``factors``};
        ``factors``: factor -> {``sweep``, ``levels``, ``ce``, ``relative_ce``, ``probe``} where
        ``levels`` lists the nominal level first (when the sweep has one), each
        {``label``, ``value``, ``is_nominal``, ``dataset``, ``n_trials``,
        ``scores``: model -> {metric: %, ``error``: %},
        ``drift``: model -> {``e1``, ``e2``} or None}, ``ce`` and ``relative_ce``: model -> float or
        None, ``probe``: model -> {``e1``: %, ``e2``: %, ``chance``: %, ``n_samples``, ``n_levels``,
        ``cv``} or None;
        ``summary``: model -> {``clean``: metrics at the nominal level (mean over sweeps) or None,
        ``perturbed``: metrics averaged over every perturbed level of every factor, ``mce``,
        ``relative_mce``, ``drift_e1``, ``drift_e2`` (mean over perturbed levels and factors),
        ``probe_e1``, ``probe_e2`` (mean over factors)}.

    Raises
    ------
    ValueError
        On no runs, an unknown reference, a factor in two sweeps, levels with different
        episodes, a level without trials, or a run that cannot read the trials;
        :class:`eval.predictor.PredictorError` (a ValueError) on a predictor's unusable output.
    """
    if not runs:
        raise ValueError("no runs to evaluate")
    if not sweeps:
        raise ValueError("no sweep to evaluate on")
    if probe_frames < 2 or folds < 2:
        raise ValueError(f"probe_frames and folds must be >= 2, got {probe_frames} and {folds}")
    models, paths = _load_runs(runs, device, batch_size)
    names = list(models)
    variants = {n: getattr(m, "variant", EXTERNAL) for n, m in models.items()}
    reference, rule = _reference(reference, variants)
    codes_of = {n: has_codes(m) for n, m in models.items()}  # no e1/e2: "na", baselines, most outside models
    plan = _sweep_plan(sweeps)
    datasets = _open_levels(plan, split, models)
    renderings, gts = _render_all(datasets, models, codes_of, progress)

    result: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "averaging": AVERAGING,
        "metrics": list(METRICS),
        "error": "100 - accuracy (frame accuracy, percent)",
        "reference": reference,
        "reference_rule": rule,
        "models": {n: {"run": paths[n], "variant": variants[n], "modalities": _optional_list(models[n], "modalities"),
                       "causal": getattr(models[n], "causal", None), "has_codes": codes_of[n]} for n in names},
        "sweeps": [{"path": p, "nominal": nom.dataset if nom else None, "factors": list(f)} for p, nom, f in plan],
    }
    result["factors"], cleans = _score_factors(plan, renderings, gts, codes_of, reference,
                                               probe=(probe_frames, folds, seed))
    result["summary"] = _summary(result, names, cleans)
    first_nominal = plan[0][1]
    if keep_nominal_codes and first_nominal is not None:
        trials = datasets[first_nominal.dataset]
        result["_nominal_codes"] = {
            n: [(t.id, r.codes["e1"], r.codes["e2"], _code_states(t, models[n]))
                for t, r in zip(trials, renderings[first_nominal.dataset][n])]
            for n in names if codes_of[n]}
    return result


def _optional_list(predictor, attr: str) -> list | None:
    value = getattr(predictor, attr, None)
    return None if value is None else list(value)


def _code_states(trial, predictor) -> np.ndarray:
    """The trial's states at the rows of the predictor's codes (its ``code_fps``, else every frame)."""
    fps = getattr(predictor, "code_fps", None)
    return trial.state if fps is None else trial.state[resample_indices(trial.n_frames, trial.meta["fps"], fps)]


def _score_factors(plan, renderings, gts, codes_of: dict[str, bool], reference: str,
                   probe: tuple[int, int, int]) -> tuple[dict[str, dict], list[dict]]:
    """The ``factors`` entry of the result, and the nominal level's entry of every sweep that has one.

    ``probe`` is (probe_frames, folds, seed) of the nuisance probe.
    """
    names = list(codes_of)
    factors_out: dict[str, dict] = {}
    cleans = []
    for sweep_path, nominal, factors in plan:
        clean = (renderings[nominal.dataset], _spreads(renderings[nominal.dataset], codes_of)) if nominal else None
        nominal_entry = _level_entry(nominal, renderings, gts, names, clean) if nominal else None
        if nominal:
            cleans.append(nominal_entry)
        for factor, levels in factors.items():
            entries = [nominal_entry] if nominal else []
            entries += [_level_entry(level, renderings, gts, names, clean) for level in levels]
            factor_levels = ([nominal] if nominal else []) + levels
            factors_out[factor] = {
                "sweep": sweep_path,
                "levels": entries,
                "ce": _ce(entries, names, reference, relative=False),
                "relative_ce": _ce(entries, names, reference, relative=True),
                "probe": {n: (_probe([renderings[lv.dataset][n] for lv in factor_levels], *probe)
                              if codes_of[n] else None) for n in names},
            }
    return factors_out, cleans


def _load_runs(runs: Mapping[str, Any], device: str,
               batch_size: int) -> tuple[dict[str, Any], dict[str, str | None]]:
    """Name -> Predictor (run folders loaded, RunModels wrapped), and name -> run folder (None if given loaded)."""
    from stisenet.run import load_run

    models: dict[str, Any] = {}
    paths: dict[str, str | None] = {}
    for name, run in runs.items():
        if isinstance(run, (str, Path)):
            paths[name] = str(Path(run).resolve())
            run = load_run(run, device=device)
        else:
            paths[name] = None
        models[name] = as_predictor(run, batch_size=batch_size, name=name)
    return models, paths


def _reference(reference: str | None, variants: dict[str, str]) -> tuple[str, str]:
    """The reference model of the corruption error and the rule that chose it."""
    names = list(variants)
    if reference is None:
        reference = next((n for n in names if variants[n] == REFERENCE), names[0])
        if variants[reference] == REFERENCE:
            return reference, f"first run of variant '{REFERENCE}'"
        return reference, f"first run (no '{REFERENCE}' run given)"
    if reference not in variants:
        raise ValueError(f"reference {reference!r} is not one of the runs {names}")
    return reference, "given"


def _sweep_plan(sweeps: Sequence[str | Path]) -> list[tuple[str, Level | None, dict[str, list[Level]]]]:
    """(sweep path, nominal Level or None, {factor: [Level]}) per sweep; a factor may be swept once."""
    plan = []
    seen: dict[str, str] = {}
    for sweep in sweeps:
        nominal, factors = sweep_levels(sweep)
        for factor in factors:
            if factor in seen:
                raise ValueError(f"factor {factor!r} is swept in both {seen[factor]} and {sweep}; give one of them")
            seen[factor] = str(sweep)
        plan.append((str(Path(sweep).resolve()), nominal, factors))
    return plan


def _open_levels(plan, split, models: dict[str, Any]) -> dict[str, Any]:
    """Dataset path -> its trials (lazy images), for every level; checks that a sweep's levels hold
    the same episodes and that every run predicts the sweep's states."""
    datasets = {}
    for _, nominal, factors in plan:
        for level in ([nominal] if nominal else []) + [lv for lvs in factors.values() for lv in lvs]:
            trials = open_dataset(level.dataset, split=split)
            if len(trials) == 0:
                raise ValueError(f"{level.dataset} has no episodes{f' in split {split}' if split else ''}")
            datasets[level.dataset] = trials
    for sweep_path, nominal, factors in plan:
        levels = ([nominal] if nominal else []) + [lv for lvs in factors.values() for lv in lvs]
        ids = [datasets[lv.dataset].ids for lv in levels]
        for lv, other in zip(levels[1:], ids[1:]):
            if other != ids[0]:
                raise ValueError(f"sweep {sweep_path}: {lv.dataset} holds other episodes than {levels[0].dataset}")
    first = datasets[next(iter(datasets))][0]
    for name, model in models.items():
        vocabulary = getattr(model, "state_names", None)
        if vocabulary is not None and list(first.state_names) != list(vocabulary):
            raise ValueError(f"model {name!r} predicts other states than the sweep labels "
                             f"({len(vocabulary)} vs {len(first.state_names)}); "
                             "use models trained on this vocabulary")
    return datasets


def _render_all(datasets: dict[str, Any], models: dict[str, Any], codes_of: dict[str, bool],
                progress: bool) -> tuple[dict[str, dict[str, list[_Rendering]]], dict[str, list[np.ndarray]]]:
    """Every model on every trial of every level: dataset -> model -> renderings, and dataset -> states."""
    from tqdm.auto import tqdm

    renderings: dict[str, dict[str, list[_Rendering]]] = {}
    gts: dict[str, list[np.ndarray]] = {}
    total = sum(len(t) for t in datasets.values())
    with tqdm(total=total, desc="robustness", unit="trial", disable=not progress, dynamic_ncols=True) as bar:
        for path, trials in datasets.items():
            renderings[path] = {n: [] for n in models}
            gts[path] = []
            for trial in trials:
                gts[path].append(trial.state)
                for name, model in models.items():
                    pred = predict_labels(model, trial, len(trial.state_names), name)
                    codes = check_codes(model, trial, name) if codes_of[name] else None
                    renderings[path][name].append(_Rendering(pred, codes))
                bar.update(1)
    return renderings, gts


def _spreads(clean: dict[str, list[_Rendering]], codes_of: dict[str, bool]) -> dict[str, dict[str, float]]:
    """Per model and code: RMS distance of all clean codes to their mean."""
    out = {}
    for name, rendered in clean.items():
        if not codes_of[name]:
            continue
        out[name] = {}
        for code in ("e1", "e2"):
            pooled = np.concatenate([r.codes[code] for r in rendered]).astype(np.float64)
            out[name][code] = float(np.sqrt(np.mean(np.sum((pooled - pooled.mean(0)) ** 2, axis=1))))
    return out


def _level_entry(level: Level, renderings, gts, names, clean) -> dict[str, Any]:
    """The JSON entry of one level: scores of every model and (with a clean baseline) drift."""
    path = level.dataset
    scores = {}
    for n in names:
        s = score_trials([r.pred for r in renderings[path][n]], gts[path])
        scores[n] = s | {"error": 100.0 - s["accuracy"]}
    drift: dict[str, Any] = {}
    for n in names:
        rendered = renderings[path][n]
        if rendered[0].codes is None or clean is None or any(
                len(r.codes["e1"]) != len(b.codes["e1"]) for r, b in zip(rendered, clean[0][n])):
            drift[n] = None  # no codes, no clean baseline, or a factor that retimes the suture (no frame pairs)
        elif level.is_nominal:
            drift[n] = {"e1": 0.0, "e2": 0.0}
        else:
            base, spread = clean[0][n], clean[1][n]
            drift[n] = {}
            for code in ("e1", "e2"):
                moves = [float(np.mean(np.linalg.norm(r.codes[code] - b.codes[code], axis=1)))
                         for r, b in zip(rendered, base)]
                drift[n][code] = float(np.mean(moves) / spread[code]) if spread[code] > 0 else None
    return {"label": level.label, "value": level.value, "is_nominal": level.is_nominal, "dataset": path,
            "n_trials": len(gts[path]), "scores": scores, "drift": drift}


def _ce(entries: list[dict], names: list[str], reference: str, *, relative: bool) -> dict[str, float | None]:
    """Corruption error (or relative CE) of every model against the reference on one factor."""
    perturbed = [e for e in entries if not e["is_nominal"]]
    clean = next((e for e in entries if e["is_nominal"]), None)
    if relative and clean is None:
        return {n: None for n in names}

    def total(n: str) -> float:
        errors = sum(e["scores"][n]["error"] for e in perturbed)
        return errors - len(perturbed) * clean["scores"][n]["error"] if relative else errors

    ref = total(reference)
    if ref <= 0:
        return {n: None for n in names}
    return {n: (1.0 if n == reference else total(n) / ref) for n in names}


def _probe(levels: list[list[_Rendering]], probe_frames: int, folds: int, seed: int) -> dict[str, Any] | None:
    """Cross-validated linear decoding of the level from e1 and from e2 (see the module notes)."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import GroupKFold, cross_val_predict
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    n_levels, n_trials = len(levels), len(levels[0])
    if n_levels < 2:
        return None
    # the same number of frames per trial at every level, at the same fractions of each rendering's length
    # (the same frames where a factor keeps the timing; a style factor may retime the suture)
    sizes = [min(probe_frames, *(len(lv[t].codes["e1"]) for lv in levels)) for t in range(n_trials)]

    def pick(rendering, t: int) -> np.ndarray:
        return np.linspace(0, len(rendering.codes["e1"]) - 1, sizes[t]).round().astype(np.int64)

    if n_trials >= 2:
        n_splits = min(folds, n_trials)
        group_of = [np.full(size, t) for t, size in enumerate(sizes)]
        cv = f"GroupKFold over trials, {n_splits} folds"
    else:
        n_splits = min(folds, sizes[0])
        if n_splits < 2:
            return None
        group_of = [np.arange(sizes[0]) * n_splits // sizes[0]]  # contiguous blocks of the one trial
        cv = f"one trial: {n_splits} contiguous blocks of its frames as folds"
    target = np.concatenate([np.full(size, lv) for lv in range(n_levels) for size in sizes])
    groups = np.concatenate([g for _ in range(n_levels) for g in group_of])
    out: dict[str, Any] = {"chance": 100.0 / n_levels, "n_samples": int(target.size), "n_levels": n_levels, "cv": cv}
    for code in ("e1", "e2"):
        x = np.concatenate([r.codes[code][pick(r, t)] for lv in levels for t, r in enumerate(lv)]).astype(np.float64)
        probe = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, random_state=seed))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            guess = cross_val_predict(probe, x, target, groups=groups, cv=GroupKFold(n_splits=n_splits))
        out[code] = float(np.mean(guess == target) * 100.0)
    return out


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _summary(result: dict, names: list[str], cleans: list[dict]) -> dict[str, dict[str, Any]]:
    factors = result["factors"].values()
    out = {}
    for n in names:
        perturbed = [e for f in factors for e in f["levels"] if not e["is_nominal"]]
        drifts = [e["drift"][n] for e in perturbed if e["drift"][n] is not None]
        probes = [f["probe"][n] for f in factors if f["probe"][n] is not None]
        out[n] = {
            "clean": {m: _mean(c["scores"][n][m] for c in cleans) for m in METRICS} if cleans else None,
            "perturbed": {m: _mean(e["scores"][n][m] for e in perturbed) for m in METRICS},
            "mce": None if any(f["ce"][n] is None for f in factors) else _mean(f["ce"][n] for f in factors),
            "relative_mce": (None if any(f["relative_ce"][n] is None for f in factors)
                             else _mean(f["relative_ce"][n] for f in factors)),
            "drift_e1": _mean(d["e1"] for d in drifts),
            "drift_e2": _mean(d["e2"] for d in drifts),
            "probe_e1": _mean(p["e1"] for p in probes),
            "probe_e2": _mean(p["e2"] for p in probes),
        }
    return out


# ------------------------------------------------------------------ plots ------------------------

def plot_accuracy(result: dict, target, metric: str = "accuracy"):
    """One panel per factor: ``metric`` against level (nominal first), one line per model.

    Parameters
    ----------
    result : dict
        :func:`evaluate_robustness` output (or robustness.json read back).
    target : str, pathlib.Path or binary file
        Where the PNG goes.
    metric : str
        One of :data:`eval.metrics.METRICS`.

    Returns
    -------
    The ``target``.
    """
    def values(entries, model):
        return [e["scores"][model][metric] for e in entries]

    return _plot_per_factor(result, target, values, ylabel=f"{metric} (%)", styles=[("-", None)])


def plot_drift(result: dict, target):
    """One panel per factor: drift of e1 (solid) and e2 (dashed) against level, per model with codes.

    Parameters
    ----------
    result : dict
        :func:`evaluate_robustness` output (or robustness.json read back).
    target : str, pathlib.Path or binary file
        Where the PNG goes.

    Returns
    -------
    The ``target``, or None when no model has codes or no sweep has a nominal level.
    """
    with_codes = [n for n, m in result["models"].items() if m["has_codes"]]
    if not with_codes or not any(e["is_nominal"] for f in result["factors"].values() for e in f["levels"]):
        return None

    def values(entries, model, code):
        return [math.nan if e["drift"][model] is None or e["drift"][model][code] is None else e["drift"][model][code]
                for e in entries]

    return _plot_per_factor(result, target, values, ylabel="drift (clean spread = 1)",
                            styles=[("-", "e1"), ("--", "e2")], models=with_codes)


def _plot_per_factor(result: dict, target, values, *, ylabel: str, styles, models=None):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    factors = result["factors"]
    models = list(result["models"]) if models is None else models
    n = len(factors)
    columns = min(n, 3)
    rows = math.ceil(n / columns)
    figure = Figure(figsize=(4.2 * columns, 3.2 * rows), dpi=110, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, columns, squeeze=False).ravel()
    colours = [f"C{i % 10}" for i in range(len(models))]
    for ax, (factor, f) in zip(axes, factors.items()):
        entries = f["levels"]
        x = np.arange(len(entries))
        for model, colour in zip(models, colours):
            for style, code in styles:
                y = values(entries, model) if code is None else values(entries, model, code)
                label = model if code is None else f"{model} {code}"
                ax.plot(x, y, style, marker="o", color=colour, label=label)
        ax.set_xticks(x, [e["label"] for e in entries], rotation=30 if len(entries) > 5 else 0)
        ax.set_title(factor, fontsize="medium")
        ax.set_xlabel("level")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    axes[0].legend(fontsize="x-small", loc="best")
    figure.savefig(target, format="png", metadata={"Software": None})
    return target


def safe_name(name: str) -> str:
    """A model name as a file-name part: anything but letters, digits, ``.``, ``_``, ``-`` becomes ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "model"
