"""``stise cluster``, ``stise robustness`` and ``stise report``.

::

    stise cluster --data URI [--k-min 2] [--k-max 8] [--hz 2] [--radius 0.1] [--n-init 5] [--seed 0]
                  [--split train|val|test|all] [--columns C1,C2,...] [--normalize trial|global|none]
                  [--out DIR] [--config FILE] [--no-progress]
    stise robustness [--runs RUN1,RUN2,...] [--model MODULE:FACTORY ...] --sweep DIR[,DIR...] --out DIR
                  [--reference RUN_OR_NAME]
                  [--split S] [--probe-frames 200] [--folds 5] [--seed 0] [--umap-unit segment|frame]
                  [--no-umap] [--device cpu] [--batch-size 64] [--config FILE] [--no-progress]
    stise report RUN_DIR [--out report.html]

As every verb (see :mod:`stisebench.cli`): ``--config FILE`` is a JSON object of the same
settings as the flags (keys are the flags' names with ``_`` for ``-``, e.g. ``{"k_max": 6}``),
flags win; the resolved settings are written as ``<verb>.config.json`` next to the output; bad
input exits with status 2 and a one-line message.

``stise cluster`` writes into ``--out`` (default ``DATASET/clusters``, for ``jigsaws:PATH``
``PATH/clusters``):

- ``clusters.json``: :meth:`stisenet.cluster.ClusterResult.to_dict` (``chosen_k``, ``labels``
  trial id -> cluster id for the chosen k, ``ari``, ``sakoe_chiba_radius``, ``per_k`` with each
  k's ``inertia``, ``normalized_inertia``, ``silhouette``, ``ari`` and ``labels``, ``trial_ids``,
  ``config``) plus ``data`` (the URI), ``split``, ``n_trials`` and ``truth`` (trial id ->
  ``{"technique", "surgeon"}``). Its ``labels`` is what ``stise train --clusters`` reads.
- ``fig4.png``: normalised inertia and mean silhouette against k, chosen k marked (Fig. 4).

The ARI is against the ground-truth ``technique`` and only given when every trial has one
(not for JIGSAWS). ``--k-max`` above ``n_trials - 1`` is lowered to it (silhouettes need
``k < n_trials``), with a note; ``--hz 0`` keeps every frame, ``--radius 0`` drops the
Sakoe-Chiba band.

``stise robustness`` writes into ``--out``: ``robustness.json``
(:func:`eval.robustness.evaluate_robustness`, plus ``representation``: model -> the UMAP files
or a note), ``accuracy.png`` (accuracy against level, a panel per factor, a line per model),
``drift.png`` (drift of e1 and e2 against level) and, unless ``--no-umap``, for every run with
codes ``umap_<model>.json`` / ``umap_<model>.png`` (:mod:`eval.representation`, on the first
sweep's nominal level). ``--model MODULE:FACTORY`` (repeatable, or comma-separated) adds outside
models: MODULE is a ``.py`` file or an importable module, ``FACTORY()`` is called with no
arguments and returns a :class:`eval.predictor.Predictor` (docs/predictors.md). Runs are named by
their folder's name, outside models by the file's stem or the module's last part (each made
unique with ``-2``, ``-3`` ... when two share one); ``--reference`` takes a run folder of
``--runs`` or such a name.

``stise report RUN_DIR`` writes one self-contained HTML page (:mod:`eval.report`), by default
``RUN_DIR/report.html``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from generators.extras import require
from stisebench.common import CliError, load_config, parse_list, write_resolved

__all__ = ["add_cluster", "add_report", "add_robustness"]


def _settings(args, defaults: dict, verb: str) -> dict:
    """Resolved settings: flags (not None) over ``--config`` over ``defaults``; unknown config keys are errors."""
    config = load_config(getattr(args, "config", None))
    unknown = sorted(set(config) - set(defaults))
    if unknown:
        raise CliError(f"--config: unknown setting(s) {unknown} for stise {verb}; known: {', '.join(sorted(defaults))}")
    out = {}
    for key, default in defaults.items():
        flag = getattr(args, key, None)
        out[key] = flag if flag is not None else config.get(key, default)
    return out


def _progress_default(args) -> bool:
    return not args.no_progress


# ------------------------------------------------------------------ stise cluster ----------------

CLUSTER_DEFAULTS = {"data": None, "k_min": 2, "k_max": 8, "hz": 2.0, "radius": 0.1, "n_init": 5, "seed": 0,
                    "split": None, "columns": None, "normalize": "trial", "out": None}


def add_cluster(sub) -> None:
    """Register ``stise cluster`` on an argparse sub-parser collection."""
    p = sub.add_parser("cluster", help="DTW k-means technique clustering of a dataset's trials (Fig. 4)",
                       description="Cluster the trials' kinematics with DTW k-means for every k in "
                                   "[k-min, k-max], choose k by the highest mean silhouette, and write "
                                   "clusters.json (labels, per-k inertia and silhouette, chosen k, ARI against "
                                   "ground-truth technique when known) and fig4.png.")
    p.add_argument("--data", help="dataset folder or jigsaws:PATH")
    p.add_argument("--config", help="JSON object of these settings (flags win)")
    p.add_argument("--k-min", type=int, help="smallest k (default 2)")
    p.add_argument("--k-max", type=int, help="largest k (default 8; lowered to n_trials - 1)")
    p.add_argument("--hz", type=float, help="rate the kinematics are block-averaged to (default 2; 0 keeps all)")
    p.add_argument("--radius", type=float,
                   help="Sakoe-Chiba radius as a fraction of the longest series (default 0.1; 0: no band)")
    p.add_argument("--n-init", type=int, help="k-means restarts per k (default 5)")
    p.add_argument("--seed", type=int, help="seed of k-means++ and its restarts (default 0)")
    p.add_argument("--split", help="split of a dataset of ours (default train; 'all' for every episode); "
                                   "JIGSAWS has none")
    p.add_argument("--columns", help="comma-separated kinematics columns (default: both PSMs' tooltip "
                                     "position and gripper angle)")
    p.add_argument("--normalize", choices=["trial", "global", "none"], help="z-normalisation (default trial)")
    p.add_argument("--out", help="output folder (default DATA/clusters)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_cluster)


def run_cluster(args) -> int:
    """``stise cluster``: see the module notes."""
    import warnings

    from tqdm.auto import tqdm

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="h5py not installed")  # tslearn's, at import; hdf5 is not used
        from stisenet.cluster import cluster_trials, plot_elbow_silhouette
    from stisenet.data import open_dataset

    s = _settings(args, CLUSTER_DEFAULTS, "cluster")
    uri, split, out = _cluster_source(s)
    dataset = open_dataset(uri, split=None if split == "all" else split)
    trials = list(tqdm(dataset, desc="load trials", unit="trial", disable=not _progress_default(args)))
    if len(trials) < 3:
        raise CliError(f"{uri}{f' (split {split})' if split and split != 'all' else ''} has {len(trials)} trial(s); "
                       "clustering with silhouettes needs at least 3")
    config = _cluster_config(s, len(trials))
    print(f"clustering {len(trials)} trials for k = {config.k_range[0]}..{config.k_range[-1]} "
          f"(DTW at {config.target_hz or 'full'} Hz) ...", file=sys.stderr)
    try:
        result = cluster_trials(trials, config)
    except RuntimeError as err:
        raise CliError(str(err)) from None

    out.mkdir(parents=True, exist_ok=True)
    d = result.to_dict() | {
        "data": uri, "split": split, "n_trials": len(trials),
        "truth": {t.id: {"technique": t.meta.get("technique"), "surgeon": t.meta.get("surgeon")} for t in trials},
    }
    _write_json(out / "clusters.json", d)
    name = Path(uri[len("jigsaws:"):] if uri.startswith("jigsaws:") else uri).name
    plot_elbow_silhouette(result, out / "fig4.png", title=f"{name}: {len(trials)} trials")
    write_resolved(out, "cluster", s | {"data": uri, "split": split, "k_max": config.k_range[-1],
                                       "out": str(out), "cluster": config.to_dict()})
    print(f"chosen k: {result.chosen_k} (mean silhouette {result.silhouette[result.chosen_k]:.3f})")
    ari = "n/a (not every trial has a ground-truth technique)" if result.ari is None else f"{result.ari:.3f}"
    print(f"ARI vs technique: {ari}")
    print(f"clusters: {out / 'clusters.json'}\nfigure:   {out / 'fig4.png'}")
    return 0


def _cluster_source(s: dict) -> tuple[str, str | None, Path]:
    """The data URI, the split to cluster (``"all"``: every episode; None for JIGSAWS) and the output folder."""
    if not s["data"]:
        raise CliError("give the trials with --data DATASET or --data jigsaws:PATH")
    uri = str(s["data"])
    jigsaws = uri.startswith("jigsaws:")
    split = s["split"]
    if jigsaws and split not in (None, "all"):
        raise CliError("JIGSAWS has no stored splits: drop --split (every trial of the task folder is clustered)")
    if split is None:
        split = None if jigsaws else "train"
    out = Path(s["out"]) if s["out"] else Path(uri[len("jigsaws:"):] if jigsaws else uri) / "clusters"
    return uri, split, out


def _cluster_config(s: dict, n_trials: int):
    """The ClusterConfig of the settings; k_max is lowered (with a note) to n_trials - 1."""
    from stisenet.cluster import DEFAULT_COLUMNS, ClusterConfig

    k_min, k_max = int(s["k_min"]), int(s["k_max"])
    if k_min < 2:
        raise CliError(f"--k-min must be >= 2, got {k_min}")
    if k_min > n_trials - 1:
        raise CliError(f"--k-min {k_min} needs more trials: {n_trials} trials allow k <= {n_trials - 1}")
    if k_max > n_trials - 1:
        print(f"note: --k-max {k_max} lowered to {n_trials - 1} ({n_trials} trials; silhouettes need "
              "k < n_trials)", file=sys.stderr)
        k_max = n_trials - 1
    if k_max < k_min:
        raise CliError(f"--k-max {k_max} is below --k-min {k_min}")
    columns = parse_list(s["columns"], str) if isinstance(s["columns"], str) else s["columns"]
    try:
        return ClusterConfig(
            k_range=range(k_min, k_max + 1), target_hz=float(s["hz"]) or None,
            sakoe_chiba_radius=float(s["radius"]) or None, n_init=int(s["n_init"]), seed=int(s["seed"]),
            columns=tuple(columns) if columns else DEFAULT_COLUMNS, normalize=s["normalize"])
    except ValueError as err:
        raise CliError(f"bad clustering setting: {err}") from None


# ------------------------------------------------------------------ stise robustness -------------

ROBUSTNESS_DEFAULTS = {"runs": None, "model": None, "sweep": None, "out": None, "reference": None, "split": None,
                       "probe_frames": 200, "folds": 5, "seed": 0, "umap_unit": "segment", "no_umap": False,
                       "device": "cpu", "batch_size": 64}


def add_robustness(sub) -> None:
    """Register ``stise robustness`` on an argparse sub-parser collection."""
    from stisenet.variants import REFERENCE

    p = sub.add_parser("robustness", help="score trained runs and outside models on every level of nuisance "
                                          "sweeps",
                       description="Per model, factor and level: accuracy, edit, F1@{10,25,50} (per trial, then "
                                   "mean), corruption error against a reference run (mCE), drift of e1 and e2 "
                                   "from the clean rendering, and a linear probe of the level from e1 vs e2. "
                                   "Writes robustness.json, accuracy.png, drift.png and UMAP figures.")
    p.add_argument("--runs", help="comma-separated training run folders")
    p.add_argument("--model", action="append",
                   help="an outside model as MODULE:FACTORY (a .py file or importable module; FACTORY() "
                        "returns a Predictor, docs/predictors.md); repeatable or comma-separated")
    p.add_argument("--sweep", help="sweep folder (stise sweep), or several, comma-separated")
    p.add_argument("--out", help="output folder")
    p.add_argument("--reference", help=f"run folder or name of the CE reference (default: the first "
                                       f"'{REFERENCE}' run, else the first run)")
    p.add_argument("--split", help="evaluate only episodes of this split (default: every episode)")
    p.add_argument("--probe-frames", type=int, help="model frames per trial and level for the probe (default 200)")
    p.add_argument("--folds", type=int, help="probe cross-validation folds (default 5)")
    p.add_argument("--seed", type=int, help="seed of the probe and UMAP (default 0)")
    p.add_argument("--umap-unit", choices=["segment", "frame"],
                   help="UMAP points: one per state instance (default) or per frame")
    p.add_argument("--no-umap", action="store_true", default=None, help="skip the UMAP figures")
    p.add_argument("--device", help="torch device (default cpu)")
    p.add_argument("--batch-size", type=int, help="windows per forward pass (default 64)")
    p.add_argument("--config", help="JSON object of these settings (flags win)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_robustness)


def run_robustness(args) -> int:
    """``stise robustness``: see the module notes."""
    from eval.robustness import evaluate_robustness, plot_accuracy, plot_drift
    from stisenet.data import open_dataset

    s = _settings(args, ROBUSTNESS_DEFAULTS, "robustness")
    runs, specs, sweeps, names, reference = _robustness_inputs(s)
    factories = check_factories(specs)
    if not s["no_umap"]:  # before hours of scoring, not at the figures
        require("umap", "umap", "for the UMAP figures; --no-umap skips them")
    device = torch_device(s["device"])
    models = load_predictors(runs, specs, factories, names, device)
    result = evaluate_robustness(models, sweeps, reference=reference, split=s["split"],
                                 probe_frames=int(s["probe_frames"]), folds=int(s["folds"]), seed=int(s["seed"]),
                                 batch_size=int(s["batch_size"]), progress=_progress_default(args),
                                 keep_nominal_codes=not s["no_umap"])
    sources = dict(zip(names, [str(r.resolve()) for r in runs] + specs))
    for name in names[:len(runs)]:
        result["models"][name]["run"] = sources[name]
    for name, spec in zip(names[len(runs):], specs):
        result["models"][name]["factory"] = spec
    out = Path(s["out"])
    out.mkdir(parents=True, exist_ok=True)
    codes = result.pop("_nominal_codes", {})
    state_names = open_dataset(result["sweeps"][0]["nominal"]).header["state_names"] if codes else []
    result["representation"] = {name: _representation(name, result, codes, state_names, s, out) for name in names}
    _write_json(out / "robustness.json", result)
    plot_accuracy(result, out / "accuracy.png")
    drift = plot_drift(result, out / "drift.png")
    write_resolved(out, "robustness", s | {"runs": [str(r) for r in runs], "model": specs,
                                           "sweep": [str(x) for x in sweeps], "models": sources,
                                           "reference": result["reference"], "device": str(device)})
    print(f"reference: {result['reference']} ({result['reference_rule']})")
    for name in names:
        m = result["summary"][name]
        clean = (m["clean"] or {}).get("accuracy")
        print(f"{name}: clean acc {_num(clean)}  perturbed acc {_num(m['perturbed']['accuracy'])}  "
              f"mCE {_num(m['mce'], 3)}  drift e1/e2 {_num(m['drift_e1'], 3)}/{_num(m['drift_e2'], 3)}  "
              f"probe e1/e2 {_num(m['probe_e1'])}/{_num(m['probe_e2'])}")
    print(f"robustness: {out / 'robustness.json'}\nfigures:    {out / 'accuracy.png'}"
          + (f", {out / 'drift.png'}" if drift is not None else ""))
    return 0


def check_factories(specs: list[str]) -> list:
    """The ``--model MODULE:FACTORY`` factories, loaded and their signatures checked (before any model is built)."""
    from eval.predictor import check_signature, load_factory

    factories = [load_factory(spec) for spec in specs]
    for spec, factory in zip(specs, factories):
        check_signature(factory, f"--model {spec!r}")
    return factories


def load_predictors(runs: list[Path], specs: list[str], factories: list, names: list[str], device) -> dict:
    """Name -> model: the training runs (loaded), then the outside models (built by their factories)."""
    from eval.predictor import call_factory
    from stisenet.run import load_run

    models = {n: load_run(r, device=device) for n, r in zip(names, runs)}
    return models | {n: call_factory(factory, f"--model {spec!r}")
                     for n, spec, factory in zip(names[len(runs):], specs, factories)}


def model_inputs(s: dict) -> tuple[list[Path], list[str], list[str]]:
    """The ``--runs`` folders, the ``--model`` specs and the model names (runs, then outside models), checked."""
    from eval.predictor import spec_name, unique_names

    runs = [Path(r) for r in (parse_list(s["runs"], str) if isinstance(s["runs"], str) else s["runs"] or [])]
    given = [s["model"]] if isinstance(s["model"], str) else s["model"] or []
    specs = [spec for item in given for spec in parse_list(item, str)]
    if not runs and not specs:
        raise CliError("give the trained runs with --runs RUN1,RUN2,... and/or outside models with "
                       "--model MODULE:FACTORY")
    for run in runs:
        if not (run / "config.json").is_file():
            raise CliError(f"--runs: {run} is not a training run (no config.json)")
    names = unique_names([run.resolve().name or "run" for run in runs] + [spec_name(spec) for spec in specs])
    return runs, specs, names


def _robustness_inputs(s: dict) -> tuple[list[Path], list[str], list[Path], list[str], str | None]:
    """The run folders, the outside models' specs, the sweep folders, the model names (runs, then
    outside models) and the reference's name, all checked."""
    runs, specs, names = model_inputs(s)
    sweeps = [Path(x) for x in (parse_list(s["sweep"], str) if isinstance(s["sweep"], str) else s["sweep"] or [])]
    if not sweeps:
        raise CliError("give a sweep folder with --sweep DIR (make one with `stise sweep`)")
    if not s["out"]:
        raise CliError("give an output folder with --out DIR")
    for sweep in sweeps:
        if not (sweep / "sweep.json").is_file():
            raise CliError(f"--sweep: {sweep} is not a sweep (no sweep.json); make one with `stise sweep`")
    reference = s["reference"]
    if reference is not None:
        by_path = {str(r.resolve()): n for r, n in zip(runs, names)}
        reference = by_path.get(str(Path(reference).resolve()), reference)
        if reference not in names:
            raise CliError(f"--reference {s['reference']} is none of the runs or models ({', '.join(names)})")
    for key in ("probe_frames", "folds", "batch_size"):
        if int(s[key]) < (2 if key != "batch_size" else 1):
            raise CliError(f"--{key.replace('_', '-')} is {s[key]}; use a larger number")
    return runs, specs, sweeps, names, reference


def _representation(name: str, result: dict, codes: dict, state_names: list[str], s: dict, out: Path) -> dict:
    """One model's entry of ``representation``: its UMAP of the nominal codes (files in ``out``), or why none."""
    from eval.representation import codes_from_frames, embed_codes, plot_representation
    from eval.robustness import safe_name

    if s["no_umap"]:
        return {"note": "skipped (--no-umap)"}
    if name not in codes:
        info = result["models"][name]
        return {"note": (f"model {name!r} (variant {info['variant']!r}) has no e1/e2" if not info["has_codes"]
                         else "the first sweep has no nominal level")}
    stem = f"umap_{safe_name(name)}"
    try:
        rep = embed_codes(codes_from_frames(codes[name], state_names, unit=s["umap_unit"], seed=int(s["seed"])),
                          random_state=int(s["seed"]))
    except ValueError as err:
        return {"note": str(err)}
    title = f"{name} on {Path(result['sweeps'][0]['nominal']).parent.name}/nominal"
    plot_representation(rep, out / f"{stem}.png", title)
    _write_json(out / f"{stem}.json", rep.to_dict() | {"figure": f"{stem}.png", "title": title})
    return {"json": f"{stem}.json", "figure": f"{stem}.png", "unit": rep.unit, "n_points": rep.n_points,
            "silhouette": rep.silhouette}


def _num(value, digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def torch_device(name: str):
    import torch

    try:
        device = torch.device(name)
    except RuntimeError:
        raise CliError(f"--device {name!r} is not a torch device (cpu, cuda, cuda:1 ...)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CliError("--device cuda: no CUDA device here; use --device cpu")
    return device


# ------------------------------------------------------------------ stise report -----------------

def add_report(sub) -> None:
    """Register ``stise report`` on an argparse sub-parser collection."""
    p = sub.add_parser("report", help="one self-contained HTML page of a folder's runs and results",
                       description="Gather training curves (log.jsonl), evaluation tables (results.json), "
                                   "robustness.json, clusters.json + fig4.png and UMAP figures found under "
                                   "RUN_DIR into one HTML page with every image embedded; missing parts become "
                                   "notes saying what to run.")
    p.add_argument("run_dir", help="folder to gather from")
    p.add_argument("--out", help="HTML file (default RUN_DIR/report.html)")
    p.set_defaults(func=run_report)


def run_report(args) -> int:
    """``stise report``: see the module notes."""
    from eval.report import write_report

    root = Path(args.run_dir)
    if not root.is_dir():
        raise CliError(f"{root} is not a folder")
    if args.out is not None and not args.out.endswith((".html", ".htm")):
        raise CliError(f"--out {args.out}: the report is written as FILE.html")
    path = write_report(root, args.out)
    write_resolved(path.parent, "report", {"run_dir": str(root.resolve()), "out": str(path.resolve())})
    print(f"report: {path}")
    return 0


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)
