"""Train clean, test shifted: the nuisance-controlled robustness protocol (``stise shift``).

A model trained on nominal data (every nuisance factor at its nominal value) meets, at test time,
held-out episodes with one factor shifted at severities 1..5. That is the use a controllable
simulator exists for: every factor's cost is measured alone, on the same episodes. The converse
regime trains on randomised data (domain randomisation, every factor drawn from its random
distribution) and meets the same test episodes.

Steps (each resumes; rerunning the same call finishes an interrupted one):

1. **Test sweep** (``OUT/test``): the spec's test surgeons (``splits.test`` of a by-surgeon
   split) at ``test_per_combination`` episodes per technique, seeded ``spec.seed + 1`` so no
   episode repeats a training one, every factor nominal; then one dataset per factor and
   severity (:func:`generators.sweep.run_sweep`), each differing from the nominal rendering only
   in that factor's outputs.
2. Per training **regime** (``nominal``: ``{"*": "default"}``; ``random``: ``{"*": "random"}``):
   the spec's dataset with the regime's nuisances (``OUT/<regime>/data``); when a model reads
   images, a segmentation U-Net pre-trained on its train split (``OUT/<regime>/unet``), which
   initialises the visual trunk and, with ``model.mask_channel = "unet"``, predicts the mask
   channel.
3. Per regime and **seed**: :func:`eval.evaluate.evaluate` under the ``dataset`` protocol (train
   on the train and val episodes, score on the dataset's own test episodes), every model with the
   same budget in P1 updates (``OUT/<regime>/seed-<k>/``: ``runs/``, ``results.json``), then
   :func:`eval.robustness.evaluate_robustness` of those runs on the test sweep
   (``shift-robustness.json`` beside them).
4. **Tables** (``OUT/shift.json``, ``OUT/shift.md``), means ± std over seeds:

   - ``rows``: per regime, model, factor and severity (0 is the nominal test level): frame
     accuracy and error (100 - accuracy);
   - ``per_factor``: per regime, model and factor, the corruption error
     ``CE_f = sum_s E(m, f, s) / sum_s E(ref, f, s)`` and the relative CE
     ``sum_s (E(m, f, s) - E(m, nominal)) / sum_s (E(ref, f, s) - E(ref, nominal))`` against the
     reference model (ImageNet-C's definitions, :mod:`eval.robustness`), each computed per seed;
   - ``summary``: per regime and model, the clean (nominal) accuracy, the mean perturbed accuracy,
     ``mce`` (mean CE over factors) and ``relative_mce`` (mean relative CE over the factors where
     the reference degrades at all: a factor that costs the reference nothing has no relative CE;
     ``relative_mce_factors`` counts the factors used).

   ``OUT/curves.json`` holds accuracy against severity per factor (a series per model and regime),
   which ``stise report`` draws with the tables.

   - ``sensitivity`` (per factor, regime ``nominal``): the test bed's own check that a factor bites.
     The probe is the single-input NA that reads what the factor changes (:data:`PROBES`: the
     vision-only ``na:vis`` for image, light, camera, tissue and instrument factors, the
     kinematics-only ``na:kin`` for kinematic and style factors); the row gives its accuracy at
     every severity, the ``drop`` from nominal to the highest severity, whether accuracy never
     rises with severity (``monotone``, on the means over seeds) and whether the drop is at least
     :data:`BITE` points (``bites``).

A relative mCE below 1 means a model loses less accuracy under the shifts than the reference does.
The reference defaults to the fused NA (``"na"``), the paper's non-adversarial ablation.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from generators.fileio import atomic_write_text
from generators.spec import DatasetSpec, SpecError

FORMAT_VERSION = 1
#: Factor kind (:data:`generators.nuisance.KINDS`) -> the model whose accuracy shows whether the
#: factor bites: the NA that reads only what the factor changes.
PROBES = {"structural": "na:vis", "parametric": "na:vis", "dynamic": "na:vis", "image": "na:vis",
          "kinematic": "na:kin", "style": "na:kin"}
#: Points of accuracy a factor's highest severity must cost its probe model to count as biting.
BITE = 10.0
#: Training regimes: the nuisance spec of the training dataset.
REGIMES: dict[str, dict] = {"nominal": {"*": "default"}, "random": {"*": "random"}}
#: The models of the protocol: vision-only, kinematics-only and fused NA, then NO and StiseNet (fused).
DEFAULT_MODELS = ("na:vis", "na:kin", "na", "no", "stisenet")
SHIFT_FILE = "shift.json"
ROBUSTNESS_FILE = "shift-robustness.json"


def held_out_spec(spec: DatasetSpec, per_combination: int = 1) -> DatasetSpec:
    """The held-out test episodes' spec: the spec's test surgeons, seeded ``spec.seed + 1``, nominal.

    Raises :class:`~generators.spec.SpecError` unless the spec splits by surgeon with test surgeons.
    """
    s = spec.splits
    if s.by != "surgeon" or not s.test:
        raise SpecError("the shift protocol tests on held-out surgeons: give the spec splits "
                        '{"by": "surgeon", "test": ["surgeon_e"]} (the demo and invariance presets do)')
    d = spec.to_dict()
    d["seed"] = spec.seed + 1
    d["trials"] = dict(d["trials"], surgeons=list(s.test), per_combination=per_combination)
    d["nuisance"] = dict(REGIMES["nominal"])
    d["splits"] = {"by": "random", "val": 0.0, "test": 0.0}
    return DatasetSpec.from_dict(d)


def training_spec(spec: DatasetSpec, regime: str) -> DatasetSpec:
    """The training dataset's spec: the spec with the regime's nuisances (:data:`REGIMES`)."""
    d = spec.to_dict()
    d["nuisance"] = dict(REGIMES[regime])
    return DatasetSpec.from_dict(d)


def base_config(spec: DatasetSpec, train: dict | None = None, *, mask_channel: str | None = None,
                train_vis_trunk: bool = False, budget_unit: str = "p1"):
    """The :class:`~stisenet.runconfig.TrainConfig` every run of the protocol shares, from a TrainConfig dict.

    As ``stise train`` does for the data: every input the spec records (``vis`` when it has RGB
    and masks), the data's frame side as ``image_size``; the visual models read the mask channel
    the U-Net predicts (``mask_channel``, default ``"unet"``) and keep its trunk frozen unless
    ``train_vis_trunk``. No ``unet_init``: :func:`run_shift` pre-trains one per regime.
    """
    from stisenet.plan import default_image_size
    from stisenet.runconfig import TrainConfig

    d = json.loads(json.dumps(train or {}))  # a deep copy
    model = d.setdefault("model", {})
    images = {"rgb", "mask"} <= set(spec.image.modalities)
    model.setdefault("modalities", ["vis", "kin", "evt"] if images else ["kin", "evt"])
    if images and "image_size" not in model:
        model["image_size"] = default_image_size(model, min(spec.image.width, spec.image.height))
    if mask_channel is not None or "vis" in model["modalities"]:
        model["mask_channel"] = mask_channel or model.get("mask_channel", "unet")
    if "vis" in model["modalities"] and not train_vis_trunk:
        d.setdefault("freeze_vis_trunk", True)
    return TrainConfig.from_dict(d | {"budget_unit": budget_unit})


def default_reference(models: Sequence[str]) -> str:
    """``"na"`` when it is a model, else the first NA model (``"na:kin"`` ...), else the first model."""
    if "na" in models:
        return "na"
    return next((m for m in models if m.split(":")[0] == "na"), models[0])


def check_shift(models: Sequence[str], regimes: Sequence[str], severities: Sequence[int], seeds: Sequence[int],
                factors: Sequence[str] | None, reference: str | None, settings: Sequence[str]) -> str:
    """Every check of :func:`run_shift`'s arguments, before anything runs; returns the reference model.

    Raises a one-line ``ValueError`` naming the bad argument and the fix.
    """
    from eval.evaluate import SETTINGS, parse_model
    from generators import nuisance as nz

    if not models:
        raise ValueError("no model to train; name at least one (e.g. na:vis,na:kin,na,no,stisenet)")
    for m in models:
        parse_model(m)
    if len(set(models)) != len(models):
        raise ValueError(f"models {list(models)} repeat a name; name each once")
    bad = [r for r in regimes if r not in REGIMES]
    if bad or not regimes:
        raise ValueError(f"training regime(s) {bad or regimes!r}; use nominal and/or random")
    if not severities or any(not (isinstance(s, int) and 1 <= s <= 5) for s in severities):
        raise ValueError(f"severities {list(severities)}; use integers 1..5")
    if not seeds or any(not (isinstance(s, int) and s >= 0) for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {list(seeds)}; use distinct integers >= 0")
    unknown = [f for f in (factors or ()) if f not in nz.FACTORS]
    if unknown or (factors is not None and not factors):
        raise ValueError(f"unknown factor(s) {unknown}; factors: {', '.join(nz.FACTORS)}" if unknown
                         else "no factor to shift; name at least one or leave the factors out for all")
    if not settings or any(s not in SETTINGS for s in settings):
        raise ValueError(f"settings {list(settings)}; use causal and/or non-causal")
    reference = reference or default_reference(models)
    if reference not in models:
        raise ValueError(f"reference {reference!r} is not one of the models {list(models)}; name one of them")
    return reference


def run_shift(spec: DatasetSpec, out: str | Path, base_config, *, models: Sequence[str] = DEFAULT_MODELS,
              regimes: Sequence[str] = ("nominal",), factors: Sequence[str] | None = None,
              severities: Sequence[int] = (1, 2, 3, 4, 5), seeds: Sequence[int] = (0,),
              settings: Sequence[str] = ("causal",), max_steps: int = 300, budget_unit: str = "p1",
              unet_steps: int = 150, test_per_combination: int = 1, reference: str | None = None,
              workers: int = 1, device: str = "cpu", progress: bool = True) -> dict[str, Any]:
    """Run the train-clean/test-shifted protocol; see the module notes. Rerunning resumes.

    Parameters
    ----------
    spec : DatasetSpec
        The data (the ``invariance`` preset is made for it); its nuisances are replaced by each
        regime's, and its split must hold out surgeons.
    out : str or pathlib.Path
        Output folder.
    base_config : stisenet.runconfig.TrainConfig
        Shared by every run (its ``model.modalities`` are those of the models named without
        inputs; ``seed`` is replaced by each seed). When a model reads images and the config has
        no ``unet_init``, the regime's pre-trained U-Net is used.
    models : sequence of str
        Table rows, as :func:`eval.evaluate.parse_model` reads them (``"na:vis"`` ...).
    regimes : sequence of {"nominal", "random"}
    factors : sequence of str, optional
        Factors to shift (default: every factor of :data:`generators.nuisance.FACTORS`).
    severities : sequence of int
        Severities 1..5 to test at.
    seeds : sequence of int
        One training of every model per seed.
    settings : sequence of {"causal", "non-causal"}
        With both, a model's non-causal run is named ``"<model> (non-causal)"``.
    max_steps, budget_unit
        Every run's budget (P1 updates by default: equal predictor budgets).
    unet_steps : int
        U-Net pre-training updates (when a model reads images and ``unet_init`` is unset).
    test_per_combination : int
        Test episodes per technique and test surgeon.
    reference : str, optional
        The CE reference model (default :func:`default_reference`).
    workers : int
        Generation worker processes.

    Returns
    -------
    dict
        What ``shift.json`` holds (module notes).
    """
    from eval.evaluate import evaluate, parse_model, run_name
    from eval.protocols import dataset_split
    from eval.robustness import evaluate_robustness
    from stisenet.data import open_dataset

    reference = check_shift(models, regimes, severities, seeds, factors, reference, settings)
    out = Path(out)
    reads_images = any("vis" in (parse_model(m)[1] or base_config.model.modalities) for m in models)
    ref_row = _row_name(reference, "causal" if "causal" in settings else settings[0], settings)
    sweep, data_of = prepare_data(spec, out, regimes=regimes, factors=factors, severities=severities,
                                  test_per_combination=test_per_combination, workers=workers, progress=progress)
    results: dict[str, list[dict]] = {}
    for regime in regimes:
        folder = out / regime
        trials = list(open_dataset(data_of[regime]))
        splits = dataset_split(trials)
        config = base_config
        if reads_images and config.unet_init is None:
            config = replace(config, unet_init=str(_unet(trials, config, folder / "unet", unet_steps, device,
                                                         progress)))
        results[regime] = []
        for seed in seeds:
            seed_dir = folder / f"seed-{seed}"
            _say(progress, f"{regime}, seed {seed}: training {', '.join(models)}")
            evaluate(trials, splits, replace(config, seed=seed), seed_dir, models=list(models), settings=list(settings),
                     max_steps=max_steps, budget_unit=budget_unit, device=device, progress=progress,
                     protocol="dataset")
            runs = {_row_name(m, s, settings): seed_dir / "runs" / splits[0].name.replace("=", "-") / run_name(m, s)
                    for s in settings for m in models}
            results[regime].append(_robustness(seed_dir / ROBUSTNESS_FILE, runs, sweep, ref_row, device, progress,
                                               evaluate_robustness))
    result = aggregate(results, reference=ref_row, severities=list(severities), seeds=list(seeds))
    result.update(spec=spec.to_dict(), max_steps=max_steps, budget_unit=budget_unit, settings=list(settings),
                  test_per_combination=test_per_combination)
    atomic_write_text(out / SHIFT_FILE, json.dumps(result, indent=1))
    atomic_write_text(out / "shift.md", to_markdown(result))
    atomic_write_text(out / "curves.json", json.dumps({"curves": curves(result)}, indent=1))
    return result


def prepare_data(spec: DatasetSpec, out: str | Path, *, regimes: Sequence[str] = ("nominal",),
                 factors: Sequence[str] | None = None, severities: Sequence[int] = (1, 2, 3, 4, 5),
                 test_per_combination: int = 1, workers: int = 1,
                 progress: bool = True) -> tuple[Path, dict[str, Path]]:
    """The protocol's data (steps 1 and 2 of the module notes, without the U-Net); rerunning resumes.

    Returns the test sweep's folder (``OUT/test``) and, per regime, its training dataset's folder
    (``OUT/<regime>/data``).
    """
    from generators.dataset import write_dataset
    from generators.sweep import run_sweep

    out = Path(out)
    tests = held_out_spec(spec, test_per_combination)
    n_factors = len(factors) if factors is not None else "every"
    _say(progress, f"test sweep: {len(tests.trials.surgeons)} surgeon(s) x {len(tests.trials.techniques)} techniques "
                   f"x {test_per_combination}, {n_factors} factor(s) x severities {list(severities)}")
    sweep = run_sweep(tests, out / "test", factors=list(factors) if factors is not None else None,
                      all_factors=factors is None, severities=list(severities), workers=workers, progress=progress)
    data = {}
    for regime in regimes:
        _say(progress, f"{regime}: training data")
        data[regime] = write_dataset(training_spec(spec, regime), out / regime / "data", workers=workers,
                                     progress=progress)
    return sweep, data


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"[shift] {text}", flush=True)


def _row_name(model: str, setting: str, settings: Sequence[str]) -> str:
    return model if len(settings) == 1 or setting == "causal" else f"{model} ({setting})"


def _unet(trials, config, folder: Path, steps: int, device: str, progress: bool) -> Path:
    """The regime's U-Net, trained on its train split (scored on val) unless the same one is there."""
    from stisenet.segmentation import UNET_FILE, SegmentationConfig, train_unet, trained_unet

    m = config.model
    seg = SegmentationConfig(steps=steps, width=m.vis_width, depth=m.vis_depth, image_size=m.image_size,
                             seed=config.seed)
    train = [t for t in trials if t.meta["split"] == "train"]
    val = [t for t in trials if t.meta["split"] == "val"] or None
    if trained_unet(seg, train, folder):
        return folder / UNET_FILE
    _say(progress, f"U-Net: {steps} updates on {len(train)} training episodes")
    train_unet(seg, train, val, folder, device=device, progress=progress)
    return folder / UNET_FILE


def _robustness(path: Path, runs: dict, sweep: Path, reference: str, device: str, progress: bool, score) -> dict:
    """One seed's robustness result, read back when it was made from the same runs on the same sweep levels."""
    wanted = {n: str(Path(p).resolve()) for n, p in runs.items()}
    levels = [lv["dataset"] for lv in json.loads((Path(sweep) / "sweep.json").read_text())["levels"]]
    if path.is_file():
        done = json.loads(path.read_text())
        if ({n: m["run"] for n, m in done.get("models", {}).items()} == wanted and done.get("reference") == reference
                and done.get("sweep_levels") == levels):
            return done
    result = score(runs, [sweep], reference=reference, device=device, progress=progress)
    result["sweep_levels"] = levels
    atomic_write_text(path, json.dumps(result, indent=1))
    return result


def _severity(level: dict) -> int:
    if level["is_nominal"]:
        return 0
    value = level["value"]
    if not (isinstance(value, dict) and set(value) == {"severity"}):
        raise ValueError(f"level {level['label']!r} is not a severity level; a shift sweep has only severities")
    return int(value["severity"])


def _stat(values: list[float | None]) -> tuple[float | None, float | None]:
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if len(vals) != len(values) or not vals:
        return None, None
    return float(np.mean(vals)), float(np.std(vals))


def aggregate(results: dict[str, list[dict]], *, reference: str, severities: list[int], seeds: list[int]) -> dict:
    """The tables of ``shift.json`` from each regime's per-seed robustness results (module notes).

    Parameters
    ----------
    results : dict of str to list of dict
        Regime -> one :func:`eval.robustness.evaluate_robustness` result per seed, all of the same
        models and factors.
    """
    rows, per_factor, summary = [], [], []
    first = next(iter(results.values()))[0]
    models, factors = list(first["models"]), list(first["factors"])
    for regime, seeded in results.items():
        for model in models:
            for factor in factors:
                for severity in [0, *severities]:
                    accs = [next(100.0 - lv["scores"][model]["error"] for lv in r["factors"][factor]["levels"]
                                 if _severity(lv) == severity) for r in seeded]
                    mean, std = _stat(accs)
                    rows.append({"regime": regime, "model": model, "factor": factor, "severity": severity,
                                 "accuracy": mean, "accuracy_std": std, "error": 100.0 - mean})
                ce, ce_std = _stat([r["factors"][factor]["ce"][model] for r in seeded])
                rce, rce_std = _stat([r["factors"][factor]["relative_ce"][model] for r in seeded])
                per_factor.append({"regime": regime, "model": model, "factor": factor, "ce": ce, "ce_std": ce_std,
                                   "relative_ce": rce, "relative_ce_std": rce_std})
            mces, rmces, used = [], [], []
            for r in seeded:
                ces = [r["factors"][f]["ce"][model] for f in factors]
                mces.append(None if None in ces else float(np.mean(ces)))
                rel = [(f, r["factors"][f]["relative_ce"][model]) for f in factors]
                rel = [(f, v) for f, v in rel if v is not None]
                rmces.append(float(np.mean([v for _, v in rel])) if rel else None)
                used.append(len(rel))
            stats = {"clean": _stat([r["summary"][model]["clean"]["accuracy"] for r in seeded]),
                     "perturbed": _stat([r["summary"][model]["perturbed"]["accuracy"] for r in seeded]),
                     "mce": _stat(mces), "relative_mce": _stat(rmces)}
            summary.append({"regime": regime, "model": model,
                            **{k: v for key, (mean, std) in stats.items() for k, v in ((key, mean), (f"{key}_std", std))},
                            "relative_mce_factors": min(used)})
    out = {"format_version": FORMAT_VERSION, "regimes": list(results), "models": models, "reference": reference,
           "factors": factors, "severities": severities, "seeds": seeds,
           "averaging": "per seed: per test trial, then mean over trials; then mean (± std) over seeds",
           "summary": summary, "per_factor": per_factor, "rows": rows}
    return out | {"sensitivity": sensitivity(out)}


def sensitivity(result: dict, regime: str = "nominal", bite: float = BITE) -> list[dict]:
    """Whether each factor bites: its probe model's accuracy by severity (module notes, ``sensitivity``).

    Parameters
    ----------
    result : dict
        ``aggregate`` output (its ``rows``).
    regime : str
        The training regime whose models probe (a factor bites a model not trained against it).
    bite : float
        Points of accuracy the highest severity must cost.

    Returns
    -------
    list of dict
        Per factor whose probe model was trained in ``regime``: ``factor``, ``kind``, ``model``,
        ``accuracy`` (severity 0, then each severity), ``drop``, ``monotone``, ``bites``. Empty
        when the regime was not run.

    Examples
    --------
    >>> rows = [{"regime": "nominal", "model": "na:kin", "factor": "kinematics.noise", "severity": s, "accuracy": a}
    ...         for s, a in ((0, 80.0), (1, 80.0), (3, 75.0), (5, 60.0))]
    >>> [(r["drop"], r["monotone"], r["bites"]) for r in sensitivity({"rows": rows, "factors": ["kinematics.noise"]})]
    [(20.0, True, True)]
    """
    from generators.nuisance import FACTORS

    out = []
    for factor in result["factors"]:
        if factor not in FACTORS:
            continue  # not a nuisance factor of this generator
        kind = FACTORS[factor].kind
        model = PROBES[kind]
        rows = sorted((r for r in result["rows"] if r["regime"] == regime and r["model"] == model
                       and r["factor"] == factor), key=lambda r: r["severity"])
        if not rows:
            continue
        accs = [r["accuracy"] for r in rows]
        drop = round(accs[0] - accs[-1], 2)
        out.append({"factor": factor, "kind": kind, "model": model, "severities": [r["severity"] for r in rows],
                    "accuracy": accs, "drop": drop, "monotone": all(b <= a for a, b in zip(accs, accs[1:])),
                    "bites": drop >= bite})
    return out


def _pm(mean: float | None, std: float | None, digits: int = 1) -> str:
    if mean is None:
        return "—"
    return f"{mean:.{digits}f}" + (f" ± {std:.{digits}f}" if std else "")


def to_markdown(result: dict) -> str:
    """``shift.md``: the summary, the CE of every factor, and accuracy by severity, per regime."""
    sev = result["severities"]
    seeds = result["seeds"]
    seeds = "; ".join(map(str, seeds)) if seeds and isinstance(seeds[0], str) else f"{len(seeds)} seed(s): {seeds}"
    lines = [f"# Train clean, test shifted ({seeds})", "",
             f"Reference for CE: `{result['reference']}`. {result['averaging']}.", ""]
    for regime in result["regimes"]:
        lines += [f"## Trained on {regime} data", "",
                  "| model | clean accuracy | perturbed accuracy | mCE | relative mCE |", "|---|---|---|---|---|"]
        for s in (s for s in result["summary"] if s["regime"] == regime):
            lines.append(f"| {s['model']} | {_pm(s['clean'], s['clean_std'])} | {_pm(s['perturbed'], s['perturbed_std'])}"
                         f" | {_pm(s['mce'], s['mce_std'], 2)} | {_pm(s['relative_mce'], s['relative_mce_std'], 2)}"
                         f" ({s['relative_mce_factors']} factors) |")
        lines += ["", "Accuracy (%) at severity 0 (nominal) .. 5, and CE / relative CE per factor:", "",
                  "| factor | model | " + " | ".join(f"s{s}" for s in [0, *sev]) + " | CE | rel. CE |",
                  "|---|---|" + "---|" * (len(sev) + 3)]
        pf = {(p["model"], p["factor"]): p for p in result["per_factor"] if p["regime"] == regime}
        for factor in result["factors"]:
            for model in result["models"]:
                accs = [r for r in result["rows"] if r["regime"] == regime and r["model"] == model
                        and r["factor"] == factor]
                p = pf[(model, factor)]
                lines.append(f"| {factor} | {model} | " + " | ".join(_pm(r["accuracy"], r["accuracy_std"]) for r in accs)
                             + f" | {_pm(p['ce'], p['ce_std'], 2)} | {_pm(p['relative_ce'], p['relative_ce_std'], 2)} |")
        lines.append("")
    rows = result.get("sensitivity") or []
    if rows:
        sev = rows[0]["severities"]
        lines += ["## Does each factor bite? (models trained on nominal data)", "",
                  f"The probe of a factor is the NA reading only what it changes; it bites when its highest severity "
                  f"costs at least {BITE:g} points.", "",
                  "| factor | kind | probe | " + " | ".join(f"s{s}" for s in sev) + " | drop | monotone | bites |",
                  "|---|---|---|" + "---|" * (len(sev) + 3)]
        std = {(r["model"], r["factor"], r["severity"]): r["accuracy_std"] for r in result["rows"]
               if r["regime"] == "nominal"}
        for r in rows:
            cells = [_pm(a, std.get((r["model"], r["factor"], s))) for s, a in zip(r["severities"], r["accuracy"])]
            lines.append(f"| {r['factor']} | {r['kind']} | {r['model']} | " + " | ".join(cells)
                         + f" | {r['drop']:.1f} | {'yes' if r['monotone'] else 'no'} | {'yes' if r['bites'] else 'no'} |")
        lines.append("")
    return "\n".join(lines)


def curves(result: dict) -> list[dict]:
    """Accuracy against severity, one curve per factor, a series per model and regime (``curves.json``)."""
    out = []
    for factor in result["factors"]:
        series = []
        for regime in result["regimes"]:
            for model in result["models"]:
                rows = [r for r in result["rows"] if r["regime"] == regime and r["model"] == model
                        and r["factor"] == factor]
                series.append({"name": f"{model} ({regime})" if len(result["regimes"]) > 1 else model,
                               "x": [r["severity"] for r in rows], "y": [r["accuracy"] for r in rows],
                               "y_std": [r["accuracy_std"] or 0.0 for r in rows]})
        out.append({"title": f"{factor}: accuracy under shift", "x_label": "severity (0 = nominal)",
                    "y_label": "frame accuracy (%)", "x_log": False, "series": series})
    return out
