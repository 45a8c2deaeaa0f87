"""StiseBench-C: a fixed, versioned benchmark suite for anyone's surgical-state model.

The suite freezes the train-clean/test-shifted protocol (:mod:`eval.shift`) as data, the way
ImageNet-C freezes its corruptions: one spec and seed, held-out test episodes at the nominal
level and at every factor × severity 1..5, a nominal training split for those who train on it,
and a fixed reference whose per-factor errors are stored with the suite. Any predictor
(docs/predictors.md) is scored on it into a leaderboard row: clean accuracy, CE per factor, mCE
and relative mCE against that reference.

**Definition** (:data:`SUITES`): ``stisebench-c`` is the ``invariance`` preset (3 techniques × 5
surgeons × 3 sutures, 64 × 64, seed 0; surgeon_e held out), tested on one held-out episode per
technique (seeded ``seed + 1``, :func:`eval.shift.held_out_spec`) at every one of the 22 factors
× 5 severities, plus nominal: 111 test datasets of 3 episodes. ``tiny`` is a toy of the same
layout for tests.

**Version** (:func:`suite_version`): ``"<revision>-<generator version>"``. The revision
(:data:`REVISION`) is bumped when the definition changes; the generator version whenever the
same spec would give other arrays (:data:`generators.format.GENERATOR_VERSION`). So the version
changes whenever the suite's data would, and a score names the version it was made on.

**Reference** (``reference.json``): per factor, the error at every severity (0 = nominal) of the
single-input NA that reads what the factor changes (the probes of :data:`eval.shift.PROBES`: the
vision-only NA for image, light, camera, tissue and instrument factors, the kinematics-only NA
for kinematic and style factors), causal, trained on the suite's training split, mean over the
definition's seeds. It is made once per version (:func:`make_reference`, ``stise suite
reference``) and shipped under ``eval/suites/<name>-<version>.reference.json`` for the suite
versions this project has measured, from where :func:`build_suite` copies it. A CE below 1 means
a model errs less under a factor than the model that reads only what the factor changes; the
relative CE compares the degradation alone, and is defined where the reference degrades.

Folder (every step resumes):

.. code-block:: text

    SUITE/
      suite.json          name, version, generator version, spec, test spec, factors, severities, sizes
      test/               the test sweep: nominal/ and <factor>=s<S>/ (stise sweep's layout)
      nominal/data/       the training split (the spec's train and val episodes, every factor nominal)
      reference.json      the reference's error per factor and severity
      nominal/unet/, nominal/seed-<k>/   the reference's runs, where it was made here

Examples
--------
>>> sorted(SUITES)
['stisebench-c', 'tiny']
>>> suite_version(SUITES["stisebench-c"]).startswith(f"{REVISION}-")
True
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from generators.fileio import atomic_write_text

__all__ = ["REVISION", "SUITES", "SuiteDef", "SuiteError", "build_suite", "leaderboard", "leaderboard_markdown",
           "make_reference", "read_reference", "read_suite", "score_suite", "suite_version",
           "write_leaderboard"]

#: Bumped whenever a suite's definition (spec, episodes, factors, severities, reference recipe) changes.
REVISION = 1
SUITE_FILE = "suite.json"
REFERENCE_FILE = "reference.json"
#: The shipped references, ``<name>-<version>.reference.json``.
SHIPPED = Path(__file__).parent / "suites"
#: The name of the stored reference inside the CE computation (no model may take it).
REF = "reference"


class SuiteError(ValueError):
    """A suite folder or request that cannot be used: one line naming it and the fix."""


@dataclass(frozen=True)
class SuiteDef:
    """A suite's frozen definition (module notes).

    Parameters
    ----------
    name : str
    preset : str
        The dataset preset (:data:`generators.presets.PRESETS`); its split must hold out surgeons.
    overrides : mapping
        Spec overrides merged over the preset.
    test_episodes : int
        Held-out episodes per technique and test surgeon.
    factors : tuple of str, optional
        Factors swept (default: every factor).
    severities : tuple of int
    reference_steps : int
        Updates of each reference probe.
    reference_seeds : tuple of int
        Training seeds of the reference probes (their errors are averaged).
    unet_steps : int
        U-Net pre-training updates of the visual probe.
    train : mapping
        TrainConfig fields of the reference probes (merged as ``stise shift --train-config``).
    """

    name: str
    preset: str
    overrides: Mapping = field(default_factory=dict)
    test_episodes: int = 1
    factors: tuple[str, ...] | None = None
    severities: tuple[int, ...] = (1, 2, 3, 4, 5)
    reference_steps: int = 2400
    reference_seeds: tuple[int, ...] = (0, 1, 2)
    unet_steps: int = 150
    train: Mapping = field(default_factory=dict)

    def spec(self):
        """The suite's :class:`~generators.spec.DatasetSpec`."""
        from generators.spec import load_spec

        return load_spec(preset=self.preset, overrides=json.loads(json.dumps(self.overrides)) or None)


_TINY_MODEL = {"image_size": 32, "vis_width": 4, "vis_depth": 2, "vis_grid": 2, "t_obs": 6, "n_vis": 6, "n_kin": 6,
               "e1_dim": 6, "e2_dim": 6, "m_hidden": 6, "d_hidden": 6}
#: The suites this project defines.
SUITES: dict[str, SuiteDef] = {
    "stisebench-c": SuiteDef("stisebench-c", "invariance", reference_seeds=(0,)),
    "tiny": SuiteDef("tiny", "tiny", {"trials": {"techniques": ["left_to_right", "right_to_left"],
                                                 "surgeons": ["surgeon_a", "surgeon_b", "surgeon_c"],
                                                 "duration_scale": 0.15},
                                      "image": {"width": 32, "height": 32},
                                      "splits": {"by": "surgeon", "val": [], "test": ["surgeon_c"]}},
                     factors=("image.noise", "kinematics.noise"), severities=(1, 5), reference_steps=2,
                     reference_seeds=(0,), unet_steps=2,
                     train={"model": _TINY_MODEL, "batch_size": 4, "stride": 6, "ckpt_every": 1000}),
}


def suite_version(suite: SuiteDef) -> str:
    """``"<REVISION>-<generator version>"``: it changes whenever the suite's data would."""
    from generators.format import GENERATOR_VERSION

    return f"{REVISION}-{GENERATOR_VERSION}"


def _suite(name: str) -> SuiteDef:
    if name not in SUITES:
        raise SuiteError(f"unknown suite {name!r}; suites: {', '.join(SUITES)}")
    return SUITES[name]


def _manifest(suite: SuiteDef) -> dict[str, Any]:
    from eval.shift import held_out_spec
    from generators import nuisance
    from generators.format import GENERATOR_VERSION

    spec = suite.spec()
    return {"format_version": 1, "name": suite.name, "version": suite_version(suite),
            "generator_version": GENERATOR_VERSION, "revision": REVISION, "spec": spec.to_dict(),
            "test_spec": held_out_spec(spec, suite.test_episodes).to_dict(),
            "factors": list(suite.factors or nuisance.FACTORS), "severities": list(suite.severities),
            "test_episodes": suite.test_episodes,
            "reference_recipe": {"probes": "eval.shift.PROBES", "steps": suite.reference_steps,
                                 "seeds": list(suite.reference_seeds), "unet_steps": suite.unet_steps,
                                 "train": json.loads(json.dumps(suite.train))}}


def read_suite(folder: str | Path, *, complete: bool = True) -> dict[str, Any]:
    """The ``suite.json`` of a built suite (``complete``: its build finished); else :class:`SuiteError`."""
    path = Path(folder) / SUITE_FILE
    if not path.is_file():
        raise SuiteError(f"{folder} is not a benchmark suite (no {SUITE_FILE}); build one with "
                         "`stise suite build --out DIR`")
    manifest = json.loads(path.read_text())
    if complete and not manifest.get("complete"):
        raise SuiteError(f"the suite in {folder} is not finished; rerun `stise suite build --name "
                         f"{manifest.get('name')} --out {folder}` to finish it")
    return manifest


def build_suite(name: str, out: str | Path, *, workers: int = 1, progress: bool = True,
                adopt: bool = False) -> Path:
    """Build (or finish) suite `name` in `out`; returns `out`. Rerunning resumes; nothing is regenerated.

    With `adopt`, `out` may instead be the folder of a ``stise shift`` run made with the suite's
    settings (``--preset invariance --train nominal --severities 1,2,3,4,5 --test-episodes 1``,
    every factor, as ``experiments/sensitivity.py`` runs it): its datasets become the suite's and
    the rest is generated. It is checked first (:func:`_check_adoptable`), and refused with
    nothing written, unless its test sweep's base spec and levels, its nominal training data's spec
    and the generator that wrote them are the suite's. (:func:`make_reference` on such a folder
    rewrites the run's ``shift.json``, ``shift.md`` and ``curves.json`` with its own results.)

    Raises :class:`SuiteError` when `out` holds another suite or version, or (without `adopt`)
    other files.
    """
    from eval.shift import prepare_data

    suite = _suite(name)
    out = Path(out)
    manifest = _manifest(suite)
    if (out / SUITE_FILE).is_file():
        old = read_suite(out, complete=False)
        if (old.get("name"), old.get("version")) != (manifest["name"], manifest["version"]):
            raise SuiteError(f"{out} holds suite {old.get('name')} version {old.get('version')}, not "
                             f"{manifest['name']} {manifest['version']}; choose another --out")
    elif out.exists() and any(out.iterdir()):
        if not adopt:
            raise SuiteError(f"{out} is not empty and holds no suite; choose a new or empty --out "
                             "(or --adopt it, if it is a `stise shift` run with the suite's settings)")
        _check_adoptable(suite, out, manifest)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / SUITE_FILE, json.dumps(manifest | {"complete": False}, indent=1))
    sweep, data = prepare_data(suite.spec(), out, regimes=("nominal",), factors=suite.factors,
                               severities=suite.severities, test_per_combination=suite.test_episodes,
                               workers=workers, progress=progress)
    shipped = SHIPPED / f"{suite.name}-{manifest['version']}.reference.json"
    if shipped.is_file() and not (out / REFERENCE_FILE).is_file():
        atomic_write_text(out / REFERENCE_FILE, shipped.read_text())
    manifest["sizes"] = _sizes(sweep, data["nominal"])
    atomic_write_text(out / SUITE_FILE, json.dumps(manifest | {"complete": True}, indent=1))
    return out


def _check_adoptable(suite: SuiteDef, out: Path, manifest: dict) -> None:
    """Raise :class:`SuiteError` unless `out` is a ``stise shift`` folder with the suite's data so far:
    a test sweep of the suite's test spec and nominal training data of its spec, by this generator
    (every sweep level and episode derives from those two specs, and each is checked again as it
    resumes)."""
    from eval.shift import training_spec
    from generators.format import GENERATOR_VERSION

    def fail(why: str) -> None:
        raise SuiteError(f"{out} cannot be adopted as suite {manifest['name']} {manifest['version']}: {why}; "
                         "build the suite in a new folder")

    def as_stored(spec: dict) -> dict:
        return json.loads(json.dumps(spec))

    paths = {"sweep": out / "test" / "sweep.json", "train": out / "nominal" / "data" / "dataset.json",
             "test": out / "test" / "nominal" / "dataset.json"}
    for path in paths.values():
        if not path.is_file():
            fail(f"it has no {path.relative_to(out)} (not a `stise shift` run of the nominal regime?)")
    sweep, train, test = (json.loads(paths[k].read_text()) for k in ("sweep", "train", "test"))
    if sweep.get("base_spec") != as_stored(manifest["test_spec"]):
        fail("its test sweep is of another spec (the suite's is `stise shift --preset invariance "
             f"--test-episodes {suite.test_episodes}`)")
    levels = ["nominal"] + [f"{f}=s{s}" for f in manifest["factors"] for s in manifest["severities"]]
    if [lv.get("dataset") for lv in sweep.get("levels", [])] != levels:
        fail("its test sweep has other factors or severities than the suite's (every factor of "
             f"{len(manifest['factors'])} at severities {','.join(map(str, manifest['severities']))})")
    if train.get("spec") != as_stored(training_spec(suite.spec(), "nominal").to_dict()):
        fail("its nominal training data is of another spec")
    for key, header in (("train", train), ("test", test)):
        if header.get("generator_version") != GENERATOR_VERSION:
            fail(f"{paths[key].parent.relative_to(out)} was written by generator "
                 f"{header.get('generator_version')}, this is {GENERATOR_VERSION}")


def _sizes(sweep: Path, train: Path) -> dict[str, Any]:
    def count(folder: Path) -> tuple[int, int]:
        rows = [json.loads(line) for line in (folder / "index.jsonl").read_text().splitlines() if line.strip()]
        return len(rows), sum(int(r.get("n_frames", 0)) for r in rows)

    levels = json.loads((sweep / "sweep.json").read_text())["levels"]
    episodes, frames = count(sweep / levels[0]["dataset"])
    train_episodes, train_frames = count(train)
    size = sum(f.stat().st_size for folder in (sweep, train) for f in folder.rglob("*") if f.is_file())
    return {"test_datasets": len(levels), "test_episodes_per_dataset": episodes, "test_frames_per_dataset": frames,
            "train_episodes": train_episodes, "train_frames": train_frames, "bytes": size}


def make_reference(folder: str | Path, *, device: str = "cpu", progress: bool = True) -> dict[str, Any]:
    """Train the suite's reference probes on its training split and store their errors (``reference.json``).

    Runs :func:`eval.shift.run_shift` in the suite folder with the probe models only (the data
    is the suite's: nothing is regenerated; training resumes). Returns what ``reference.json`` holds:
    ``suite``, ``version``, ``model`` (in words), ``probes`` (factor -> model), ``seeds``,
    ``steps`` and ``errors`` (factor -> severity (str, "0" nominal) -> error %, mean over seeds).
    """
    from eval.shift import PROBES, base_config, run_shift
    from generators import nuisance

    folder = Path(folder)
    manifest = read_suite(folder)
    suite = _suite(manifest["name"])
    if manifest["version"] != suite_version(suite):
        raise SuiteError(f"the suite in {folder} is version {manifest['version']}, this code makes "
                         f"{suite_version(suite)}; build a new one with `stise suite build`")
    spec = suite.spec()
    probes = {f: PROBES[nuisance.FACTORS[f].kind] for f in manifest["factors"]}
    models = sorted(set(probes.values()))
    result = run_shift(spec, folder, base_config(spec, dict(suite.train)), models=models, regimes=("nominal",),
                       factors=suite.factors, severities=suite.severities, seeds=suite.reference_seeds,
                       max_steps=suite.reference_steps, unet_steps=suite.unet_steps,
                       test_per_combination=suite.test_episodes, reference=models[0], device=device,
                       progress=progress)
    errors = {f: {str(r["severity"]): r["error"] for r in result["rows"] if r["model"] == probes[f] and r["factor"] == f}
              for f in manifest["factors"]}
    reference = {"suite": manifest["name"], "version": manifest["version"],
                 "model": f"per factor, the causal NA reading what the factor changes ({', '.join(models)}), "
                          f"{suite.reference_steps} updates on the training split, mean over seeds "
                          f"{list(suite.reference_seeds)}",
                 "probes": probes, "seeds": list(suite.reference_seeds), "steps": suite.reference_steps,
                 "errors": errors}
    atomic_write_text(folder / REFERENCE_FILE, json.dumps(reference, indent=1))
    return reference


def read_reference(folder: str | Path, manifest: dict | None = None) -> dict[str, Any]:
    """A built suite's ``reference.json``, checked against its version, factors and severities; else SuiteError."""
    folder = Path(folder)
    manifest = manifest or read_suite(folder)
    path = folder / REFERENCE_FILE
    if not path.is_file():
        raise SuiteError(f"the suite in {folder} has no {REFERENCE_FILE}: make it with `stise suite reference "
                         f"--suite {folder}` (or build a version this project ships a reference for)")
    reference = json.loads(path.read_text())
    if reference.get("version") != manifest["version"]:
        raise SuiteError(f"{path} is for version {reference.get('version')}, the suite is {manifest['version']}; "
                         f"remake it with `stise suite reference --suite {folder}`")
    missing = [f for f in manifest["factors"] if f not in reference["errors"]
               or set(reference["errors"][f]) != {"0", *map(str, manifest["severities"])}]
    if missing:
        raise SuiteError(f"{path} has no errors for factor(s) {missing}; remake it with `stise suite reference`")
    return reference


def score_suite(folder: str | Path, models: Mapping[str, Any], *, device: str = "cpu", batch_size: int = 64,
                progress: bool = True) -> dict[str, Any]:
    """Score predictors (or runs) on a built suite: :func:`eval.robustness.evaluate_robustness` on its
    test sweep, then :func:`leaderboard` against its stored reference.

    Parameters
    ----------
    folder : str or pathlib.Path
        A built suite with its ``reference.json``.
    models : mapping of str to Predictor, RunModel or path
        As :func:`eval.robustness.evaluate_robustness` takes them.

    Returns
    -------
    dict
        ``suite``, ``version``, ``reference`` (its ``model``), ``rows`` (per model, sorted by mCE:
        ``model``, ``clean``, ``perturbed``, ``mce``, ``relative_mce``, ``relative_mce_factors``),
        ``per_factor`` (model -> factor -> {``ce``, ``relative_ce``, ``accuracy``: severity -> %}),
        ``robustness`` (the full evaluate_robustness result).
    """
    from eval.robustness import evaluate_robustness

    folder = Path(folder)
    manifest = read_suite(folder)
    reference = read_reference(folder, manifest)
    if REF in models:
        raise SuiteError(f"a model may not be named {REF!r} (the stored reference's name); rename it")
    result = evaluate_robustness(models, [folder / "test"], batch_size=batch_size, device=device, progress=progress)
    return leaderboard(result, reference, manifest) | {"robustness": result}


def leaderboard(result: dict, reference: dict, manifest: dict) -> dict[str, Any]:
    """The leaderboard of an :func:`eval.robustness.evaluate_robustness` result against a stored reference.

    Per factor f: ``CE_f = sum_s E(m, f, s) / sum_s E(ref, f, s)`` and the relative CE
    ``sum_s (E(m, f, s) - E(m, clean)) / sum_s (E(ref, f, s) - E(ref, clean))`` (None where the
    reference does not degrade), the same definitions as :mod:`eval.robustness`, with the
    reference's errors read from ``reference["errors"]``; mCE and relative mCE are their means.

    Examples
    --------
    >>> level = lambda s, e: {"label": f"s{s}", "value": {"severity": s} if s else "nominal", "is_nominal": s == 0,
    ...                       "scores": {"mine": {"accuracy": 100 - e, "error": e}}}
    >>> result = {"models": {"mine": {}}, "factors": {"image.noise": {"levels": [level(0, 20), level(5, 30)]}}}
    >>> ref = {"model": "probe", "errors": {"image.noise": {"0": 20.0, "5": 60.0}}}
    >>> board = leaderboard(result, ref, {"name": "t", "version": "1-0", "severities": [5]})
    >>> board["rows"][0]["mce"], board["rows"][0]["relative_mce"]
    (0.5, 0.25)
    """
    from eval.robustness import _ce
    from eval.shift import _severity

    names = list(result["models"])
    per_factor: dict[str, dict] = {n: {} for n in names}
    for factor, entry in result["factors"].items():
        ref_errors = reference["errors"][factor]
        levels = [dict(lv, scores=dict(lv["scores"], **{REF: {"error": ref_errors[str(_severity(lv))]}}))
                  for lv in entry["levels"]]
        ce = _ce(levels, names + [REF], REF, relative=False)
        rce = _ce(levels, names + [REF], REF, relative=True)
        for n in names:
            per_factor[n][factor] = {"ce": ce[n], "relative_ce": rce[n],
                                     "accuracy": {str(_severity(lv)): lv["scores"][n]["accuracy"] for lv in levels}}
    rows = []
    for n in names:
        cells = per_factor[n].values()
        ces = [c["ce"] for c in cells]
        rces = [c["relative_ce"] for c in cells if c["relative_ce"] is not None]
        accs = [a for c in cells for s, a in c["accuracy"].items() if s != "0"]
        cleans = [c["accuracy"]["0"] for c in cells if "0" in c["accuracy"]]
        rows.append({"model": n, "clean": cleans[0] if cleans else None, "perturbed": sum(accs) / len(accs),
                     "mce": None if None in ces else sum(ces) / len(ces),
                     "relative_mce": sum(rces) / len(rces) if rces else None, "relative_mce_factors": len(rces)})
    rows.sort(key=lambda r: math.inf if r["mce"] is None else r["mce"])
    return {"suite": manifest["name"], "version": manifest["version"], "reference": reference["model"],
            "severities": manifest["severities"], "rows": rows, "per_factor": per_factor}


def _num(value: float | None, digits: int) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def leaderboard_markdown(board: dict) -> str:
    """``leaderboard.md``: one row per model (sorted by mCE), then the CE of every factor."""
    names = [r["model"] for r in board["rows"]]
    lines = [f"# {board['suite']} {board['version']}", "",
             f"Reference: {board['reference']}. CE and mCE against it (below 1: errs less than the reference).", "",
             "| model | clean accuracy | perturbed accuracy | mCE | relative mCE |", "|---|---|---|---|---|"]
    for r in board["rows"]:
        lines.append(f"| {r['model']} | {_num(r['clean'], 1)} | {_num(r['perturbed'], 1)} | {_num(r['mce'], 3)} | "
                     f"{_num(r['relative_mce'], 3)} ({r['relative_mce_factors']} factors) |")
    lines += ["", "CE per factor:", "", "| factor | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    factors = list(board["per_factor"][names[0]]) if names else []
    for f in factors:
        lines.append(f"| `{f}` | " + " | ".join(_num(board["per_factor"][n][f]["ce"], 2) for n in names) + " |")
    return "\n".join(lines) + "\n"


def write_leaderboard(board: dict, out: str | Path) -> Path:
    """``OUT/leaderboard.json`` (the board; the robustness result as ``OUT/robustness.json``) and ``leaderboard.md``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    board = dict(board)
    robustness = board.pop("robustness", None)
    if robustness is not None:
        atomic_write_text(out / "robustness.json", json.dumps(robustness, indent=1))
    atomic_write_text(out / "leaderboard.json", json.dumps(board, indent=1))
    atomic_write_text(out / "leaderboard.md", leaderboard_markdown(board))
    return out / "leaderboard.md"


