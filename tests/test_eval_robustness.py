"""Robustness sweeps, representation analysis and the HTML report, on a tiny sweep and two tiny runs.

The sweep is the ``tiny`` preset cut to one episode (32x32), rendered at the nominal light
intensity and at 0.5 and 1.5. Two runs train for 20 updates on the nominal level: ``vis`` reads
images and kinematics (variant "no", so it has e1/e2 and the light matters to it), ``na`` reads
kinematics only (variant "na", the default CE reference, unaffected by light).
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from eval.metrics import score_trials
from eval.representation import analyze_representation, silhouette
from eval.report import render_report
from eval.robustness import _ce, _probe, _Rendering, evaluate_robustness, sweep_levels
from stisebench.cli import main
from stisenet.config import StiseNetConfig
from stisenet.data import open_dataset
from stisenet.run import load_run
from stisenet.train import TrainConfig, train

torch.set_num_threads(1)

LEVELS = ["nominal", "0.5", "1.5"]


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """Folder with a sweep and two trained runs: (root, sweep, {name: run folder})."""
    from generators.spec import load_spec
    from generators.sweep import run_sweep

    root = tmp_path_factory.mktemp("robustness")
    spec = load_spec(preset="tiny", overrides={"trials": {"techniques": ["left_to_right"], "surgeons": ["surgeon_c"]},
                                               "image": {"width": 32, "height": 32}})
    sweep = run_sweep(spec, root / "sweep", factor="light.intensity", levels=[0.5, 1.5], progress=False)
    trials = list(open_dataset(sweep / "nominal"))
    runs = {}
    for name, modalities, variant in (("vis", ("vis", "kin"), "no"), ("na", ("kin",), "na")):
        model = StiseNetConfig(t_obs=8, image_size=32, vis_width=4, vis_depth=2, n_vis=6, n_kin=8, e1_dim=8,
                               e2_dim=8, m_hidden=8, d_hidden=8, modalities=modalities, variant=variant, lr=1e-2)
        runs[name] = root / "runs" / name
        train(TrainConfig(model=model, batch_size=8, stride=4, ckpt_every=1000), trials, None, runs[name],
              max_steps=20, progress=False)
    return root, sweep, runs


@pytest.fixture(scope="module")
def robustness(bench):
    """``stise robustness`` on the bench: (output folder, robustness.json)."""
    root, sweep, runs = bench
    out = root / "robustness"
    assert main(["robustness", "--runs", f"{runs['vis']},{runs['na']}", "--sweep", str(sweep), "--out", str(out),
                 "--umap-unit", "frame", "--no-progress"]) == 0
    return out, json.loads((out / "robustness.json").read_text())


def test_run_outputs_match_trial_logits(bench):
    _, sweep, runs = bench
    run = load_run(runs["vis"])
    trial = open_dataset(sweep / "light.intensity=0.5")[0]
    out = run.trial_outputs(trial, ("logits", "e1", "e2"))
    assert torch.equal(out["logits"], run.trial_logits(trial))
    assert out["e1"].shape == (trial.n_frames, 8) and out["e2"].shape == (trial.n_frames, 8)
    at_model_rate = run.trial_outputs(trial, ("e1",), model_rate=True)["e1"]
    assert at_model_rate.shape[0] == len(run.spec.encode(trial, images=False)["state"])
    with pytest.raises(ValueError, match="no output"):
        load_run(runs["na"]).trial_outputs(trial, ("e1",))


def test_robustness_json_covers_every_factor_level_and_model(robustness):
    out, result = robustness
    assert list(result["factors"]) == ["light.intensity"]
    factor = result["factors"]["light.intensity"]
    assert [lv["label"] for lv in factor["levels"]] == LEVELS
    assert [lv["is_nominal"] for lv in factor["levels"]] == [True, False, False]
    assert set(result["models"]) == {"vis", "na"} and result["models"]["vis"]["has_codes"]
    for level in factor["levels"]:
        assert level["n_trials"] == 1
        for model in ("vis", "na"):
            scores = level["scores"][model]
            assert set(scores) == {"accuracy", "edit", "f1@10", "f1@25", "f1@50", "error"}
            assert all(0 <= v <= 100 for v in scores.values())
            assert scores["error"] == pytest.approx(100 - scores["accuracy"])
    assert "per trial" in result["averaging"]
    for name in ("accuracy.png", "drift.png", "umap_vis.png", "umap_vis.json", "robustness.config.json"):
        assert (out / name).is_file(), name
    assert result["representation"]["vis"]["figure"] == "umap_vis.png"
    assert "no e1/e2" in result["representation"]["na"]["note"]


def test_reference_ce_is_one_and_the_formula_is_imagenet_cs(robustness):
    _, result = robustness
    assert result["reference"] == "na" and "na" in result["reference_rule"]
    factor = result["factors"]["light.intensity"]
    assert factor["ce"]["na"] == 1.0 and result["summary"]["na"]["mce"] == 1.0
    perturbed = [lv for lv in factor["levels"] if not lv["is_nominal"]]
    expected = sum(lv["scores"]["vis"]["error"] for lv in perturbed) / sum(lv["scores"]["na"]["error"]
                                                                           for lv in perturbed)
    assert factor["ce"]["vis"] == pytest.approx(expected)
    # the kinematics-only reference does not degrade under light: no relative CE
    assert factor["relative_ce"] == {"vis": None, "na": None}

    def level(nominal, errors):
        return {"is_nominal": nominal, "scores": {m: {"error": e} for m, e in errors.items()}}

    entries = [level(True, {"m": 10, "r": 5}), level(False, {"m": 20, "r": 10}), level(False, {"m": 30, "r": 10})]
    assert _ce(entries, ["m", "r"], "r", relative=False) == {"m": 2.5, "r": 1.0}
    assert _ce(entries, ["m", "r"], "r", relative=True) == {"m": 3.0, "r": 1.0}  # (10 + 20) / (5 + 5)


def test_drift_is_zero_at_the_nominal_level_and_images_move_the_vis_codes(robustness):
    _, result = robustness
    levels = result["factors"]["light.intensity"]["levels"]
    assert levels[0]["drift"]["vis"] == {"e1": 0.0, "e2": 0.0}
    for level in levels[1:]:
        assert level["drift"]["vis"]["e1"] > 0 and level["drift"]["vis"]["e2"] > 0
    assert all(level["drift"]["na"] is None for level in levels)
    probe = result["factors"]["light.intensity"]["probe"]
    assert probe["na"] is None
    assert probe["vis"]["chance"] == pytest.approx(100 / 3) and probe["vis"]["n_levels"] == 3
    assert 0 <= probe["vis"]["e1"] <= 100 and 0 <= probe["vis"]["e2"] <= 100
    assert "contiguous blocks" in probe["vis"]["cv"]  # one trial: folds over time blocks


def test_probe_decodes_the_level_from_the_code_that_holds_it(rng):
    # four trials at three levels: e2 shifts with the level, e1 is the same at every level
    n_levels, n_trials, n = 3, 4, 60
    base = [rng.normal(size=(n, 6)) for _ in range(n_trials)]
    levels = [[_Rendering(np.zeros(n, np.int64), {"e1": b, "e2": b + 10.0 * lv * np.eye(6)[0]}) for b in base]
              for lv in range(n_levels)]
    probe = _probe(levels, probe_frames=30, folds=5, seed=0)
    assert probe["cv"] == "GroupKFold over trials, 4 folds" and probe["n_samples"] == n_levels * n_trials * 30
    assert probe["e2"] == 100.0 and probe["chance"] == pytest.approx(100 / 3)
    assert probe["e1"] == pytest.approx(100 / 3)  # the same code at every level: one guess for all three


def test_a_factor_that_retimes_the_suture_has_no_drift_and_a_probe_at_matched_fractions(rng):
    # a style factor (surgeon.variation) changes each trial's length: no frame pairs for drift, and the
    # probe takes the same number of frames per trial at every level, at the same fractions of its length
    from eval.robustness import Level, _level_entry, _spreads

    lengths = {"nominal": [50, 40], "s5": [37, 61]}
    renderings = {name: {"m": [_Rendering(np.zeros(n, np.int64), {"e1": rng.normal(size=(n, 4)) + (name == "s5"),
                                                                   "e2": rng.normal(size=(n, 4))}) for n in ns]}
                  for name, ns in lengths.items()}
    gts = {name: [np.zeros(n, np.int64) for n in ns] for name, ns in lengths.items()}
    clean = (renderings["nominal"], _spreads(renderings["nominal"], {"m": True}))
    level = Level("surgeon.variation", "s5", 5.0, "s5")
    entry = _level_entry(level, renderings, gts, ["m"], clean)
    assert entry["drift"]["m"] is None and entry["scores"]["m"]["accuracy"] == 100.0
    probe = _probe([renderings["nominal"]["m"], renderings["s5"]["m"]], probe_frames=30, folds=2, seed=0)
    assert probe["n_samples"] == 2 * (30 + 30)
    probe = _probe([renderings["nominal"]["m"], renderings["s5"]["m"]], probe_frames=45, folds=2, seed=0)
    assert probe["n_samples"] == 2 * (37 + 40)  # each trial's shortest rendering bounds its frames


def test_metric_averaging_matches_score_trials(bench, robustness):
    _, sweep, runs = bench
    _, result = robustness
    for name in ("vis", "na"):
        run = load_run(runs[name])
        for level in result["factors"]["light.intensity"]["levels"]:
            trials = list(open_dataset(level["dataset"]))
            expected = score_trials([run.predict_trial(t) for t in trials], [t.state for t in trials])
            got = {k: v for k, v in level["scores"][name].items() if k != "error"}
            assert got == pytest.approx(expected, abs=1e-9)
    clean = result["summary"]["vis"]["clean"]
    assert clean == pytest.approx({k: v for k, v in result["factors"]["light.intensity"]["levels"][0]["scores"]["vis"]
                                   .items() if k != "error"})


def test_evaluate_robustness_in_python_with_a_given_reference(bench):
    _, sweep, runs = bench
    nominal, factors = sweep_levels(sweep)
    assert nominal.is_nominal and [lv.label for lv in factors["light.intensity"]] == ["0.5", "1.5"]
    result = evaluate_robustness({"a": runs["vis"], "b": runs["na"]}, [sweep], reference="a", progress=False)
    assert result["factors"]["light.intensity"]["ce"]["a"] == 1.0 and result["reference_rule"] == "given"
    json.dumps(result)  # serialisable as returned
    with pytest.raises(ValueError, match="reference"):
        evaluate_robustness({"a": runs["vis"]}, [sweep], reference="zzz", progress=False)


def test_representation_umap_and_silhouette(bench, tmp_path):
    _, sweep, runs = bench
    run = load_run(runs["vis"])
    trials = list(open_dataset(sweep / "nominal"))
    result = analyze_representation(run, trials, tmp_path, unit="frame", title="vis on nominal")
    assert result.unit == "frame" and result.n_points > 10 and result.embedding["e1"].shape == (result.n_points, 2)
    for view in ("e1", "e2", "e1_vs_e2"):
        assert -1 <= result.silhouette[view] <= 1 and -1 <= result.silhouette_umap[view] <= 1
    stored = json.loads((tmp_path / "umap.json").read_text())
    assert stored["silhouette"] == result.silhouette and stored["figure"] == "umap.png"
    assert (tmp_path / "umap.png").read_bytes()[:4] == b"\x89PNG"
    again = analyze_representation(run, trials, unit="frame")  # fixed random_state: reproducible
    assert np.array_equal(again.embedding["e1"], result.embedding["e1"])
    segments = analyze_representation(run, trials)  # one point per state instance
    assert segments.unit == "segment" and segments.n_points == len(segments.states)  # each state once here
    assert segments.silhouette["e1"] is None  # every label alone: undefined
    assert silhouette(np.array([[0.0], [0.1], [5.0], [5.1]]), np.array([0, 0, 1, 1])) > 0.9


def test_report_gathers_every_part_into_one_self_contained_page(bench, robustness, tmp_path, capsys):
    root, _, _ = bench
    (root / "eval").mkdir(exist_ok=True)
    (root / "eval" / "results.json").write_text(json.dumps({
        "protocol": "louo", "averaging": "per trial, then mean",
        "tables": [{"setting": "non-causal", "rows": [{"model": "stisenet", "accuracy": 90.2, "accuracy_std": 1.5,
                                                       "edit": 80.0, "f1@10": 85.0, "f1@25": 82.0, "f1@50": 70.0}]},
                   {"setting": "causal", "rows": [{"model": "lstm", "accuracy": 80.5, "edit": 70.1}]}]}))
    clusters = root / "clusters"
    clusters.mkdir(exist_ok=True)
    (clusters / "clusters.json").write_text(json.dumps({
        "chosen_k": 2, "ari": 1.0, "data": "somewhere", "n_trials": 4, "labels": {"a": 0, "b": 0, "c": 1, "d": 1},
        "truth": {t: {"technique": tech, "surgeon": "s"} for t, tech in zip("abcd", ["x", "x", "y", "y"])},
        "per_k": [{"k": 2, "inertia": 1.0, "normalized_inertia": 1.0, "silhouette": 0.5, "ari": 1.0},
                  {"k": 3, "inertia": 0.5, "normalized_inertia": 0.5, "silhouette": 0.2, "ari": 0.5}]}))
    (clusters / "curves.json").write_text(json.dumps({"curves": [{"title": "t", "series": [
        {"name": "a", "x": [1, 2], "y": [3.0, 4.0]}]}]}))
    (root / "eval" / "shift.json").write_text(json.dumps({
        "regimes": ["nominal"], "reference": "na", "seeds": [0], "summary": [
            {"regime": "nominal", "model": "na", "clean": 80.0, "perturbed": 60.0, "mce": 1.0, "relative_mce": 1.0,
             "relative_mce_factors": 1}],
        "per_factor": [{"regime": "nominal", "model": "na", "factor": "image.haze", "ce": 1.0, "relative_ce": 1.0}]}))
    out = tmp_path / "report.html"
    assert main(["report", str(root), "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    page = out.read_text()
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    # the tables
    assert "90.2 ± 1.5" in page and "Table III" in page and "Table IV" in page
    assert "light.intensity" in page and "mCE" in page and "chance (%)" in page
    assert "cluster \\ technique" in page and "Chosen k = <b>2</b>" in page
    assert "loss_m" in page and "loss_f1" in page  # the training terms of both runs
    assert "umap_vis.json" in page
    assert "Trained on nominal data" in page and "image.haze" in page  # the shift section
    # embedded images, nothing external
    images = re.findall(r'<img [^>]*src="([^"]*)"', page)
    assert len(images) >= 6 and all(src.startswith("data:image/png;base64,") for src in images)
    assert not re.search(r"https?://|<link|<script|\bsrc=\"(?!data:)|url\(", page)
    assert all(h.startswith("#") for h in re.findall(r'href="([^"]*)"', page))
    assert 'class="note"' not in page  # every part is there


def test_report_notes_what_to_run_for_missing_parts(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 0
    page = (tmp_path / "empty" / "report.html").read_text()
    assert page.count('class="note"') == 7
    for command in ("stise train", "stise evaluate", "stise robustness", "stise shift", "stise cluster",
                    "analyze_representation", "curves.json"):
        assert command in page, command
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "robustness.json").write_text("{not json")
    assert main(["report", str(tmp_path / "broken")]) == 0
    assert "could not read" in (tmp_path / "broken" / "report.html").read_text()
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert main(["report", str(tmp_path / "empty"), "--out", str(tmp_path / "x.pdf")]) == 2
    assert capsys.readouterr().err.count("stise report: error:") == 2


def test_report_draws_curves_files(tmp_path):
    curve = {"title": "data efficiency", "x_label": "trials", "y_label": "accuracy (%)", "x_log": True,
             "series": [{"name": "scratch", "x": [1, 2, 4], "y": [40.0, 45.5, 50.25], "y_std": [1.0, 2.0, 1.5]},
                        {"name": "pretrained", "x": [1, 2, 4], "y": [44.0, 48.0, 51.0]}]}
    (tmp_path / "exp").mkdir()
    (tmp_path / "exp" / "curves.json").write_text(json.dumps({"curves": [curve]}))
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "curves.json").write_text(json.dumps({"series": []}))
    page = render_report(tmp_path)
    section = page[page.index('id="curves"'):]
    assert section.count("data:image/png;base64,") == 1  # one figure for the one curve
    assert "4: 50.2" in section and "pretrained" in section
    assert 'not a curves file (no "curves" list)' in section


def test_robustness_refuses_bad_input_in_one_line(bench, tmp_path, capsys):
    _, sweep, runs = bench
    assert main(["robustness", "--runs", str(tmp_path), "--sweep", str(sweep), "--out", str(tmp_path / "o")]) == 2
    assert main(["robustness", "--runs", str(runs["na"]), "--sweep", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert main(["robustness", "--runs", str(runs["na"]), "--sweep", str(sweep), "--out", str(tmp_path / "o"),
                  "--reference", "nobody"]) == 2
    err = capsys.readouterr().err
    assert err.count("stise robustness: error:") == 3 and "Traceback" not in err
    assert "not a training run" in err and "not a sweep" in err and "none of the runs" in err
    assert not (tmp_path / "o").exists()
