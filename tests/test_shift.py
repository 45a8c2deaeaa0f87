"""The train-clean/test-shifted protocol (eval.shift, stise shift) on a tiny dataset."""

import json

import numpy as np
import pytest

from eval.shift import REGIMES, aggregate, check_shift, default_reference, run_shift, held_out_spec, training_spec
from generators.spec import SpecError, load_spec
from stisebench.cli import main
from stisenet.data import open_dataset
from stisenet.runconfig import TrainConfig

FACTORS = ["image.noise", "kinematics.noise"]
SEVERITIES = [2, 5]
MODELS = ["na:vis", "na:kin", "na", "no"]
#: Two techniques x three surgeons (surgeon_c held out), one short throw each, 32x32.
SPEC = {"trials": {"techniques": ["left_to_right", "right_to_left"], "surgeons": ["surgeon_a", "surgeon_b", "surgeon_c"],
                   "duration_scale": 0.15},
        "image": {"width": 32, "height": 32},
        "splits": {"by": "surgeon", "val": [], "test": ["surgeon_c"]}}


def tiny_base() -> TrainConfig:
    model = {"modalities": ["vis", "kin", "evt"], "image_size": 32, "vis_width": 4, "vis_depth": 2, "vis_grid": 2,
             "t_obs": 6, "n_vis": 6, "n_kin": 6, "e1_dim": 6, "e2_dim": 6, "m_hidden": 6, "d_hidden": 6,
             "mask_channel": "unet"}
    return TrainConfig.from_dict({"model": model, "freeze_vis_trunk": True, "batch_size": 4, "stride": 6,
                                  "ckpt_every": 1000})


@pytest.fixture(scope="module")
def shifted(tmp_path_factory):
    out = tmp_path_factory.mktemp("shift")
    spec = load_spec(preset="tiny", overrides=SPEC)
    result = run_shift(spec, out, tiny_base(), models=MODELS, factors=FACTORS, severities=SEVERITIES, seeds=[0, 1],
                       max_steps=2, unet_steps=2, progress=False)
    return spec, out, result


def test_a_row_for_every_factor_severity_and_model(shifted):
    _, out, result = shifted
    keys = {(r["regime"], r["model"], r["factor"], r["severity"]) for r in result["rows"]}
    assert len(result["rows"]) == len(keys) == len(MODELS) * len(FACTORS) * (len(SEVERITIES) + 1)
    assert keys == {("nominal", m, f, s) for m in MODELS for f in FACTORS for s in [0, *SEVERITIES]}
    assert all(0 <= r["accuracy"] <= 100 and r["accuracy_std"] is not None for r in result["rows"])
    assert {(p["model"], p["factor"]) for p in result["per_factor"]} == {(m, f) for m in MODELS for f in FACTORS}
    assert result["reference"] == "na" and all(p["ce"] == 1.0 for p in result["per_factor"] if p["model"] == "na"
                                               and p["ce"] is not None)
    assert [s["model"] for s in result["summary"]] == MODELS
    assert json.loads((out / "shift.json").read_text())["rows"] == result["rows"]
    md = (out / "shift.md").read_text()
    assert all(f"| {f} | {m} |" in md for f in FACTORS for m in MODELS)
    bite = {r["factor"]: r for r in result["sensitivity"]}  # each factor probed by the NA reading what it changes
    assert bite["image.noise"]["model"] == "na:vis" and bite["kinematics.noise"]["model"] == "na:kin"
    for factor, r in bite.items():
        accs = [next(x["accuracy"] for x in result["rows"] if x["model"] == r["model"] and x["factor"] == factor
                     and x["severity"] == s) for s in [0, *SEVERITIES]]
        assert r["accuracy"] == accs and r["drop"] == pytest.approx(accs[0] - accs[-1], abs=0.01)
        assert r["bites"] == (r["drop"] >= 10.0) and r["monotone"] == all(b <= a for a, b in zip(accs, accs[1:]))
    assert "Does each factor bite?" in md and "| image.noise | image | na:vis |" in md
    curves = json.loads((out / "curves.json").read_text())["curves"]
    assert [c["title"].split(":")[0] for c in curves] == FACTORS
    assert all(s["x"] == [0, *SEVERITIES] for c in curves for s in c["series"])
    from eval.report import _section_shift

    section = _section_shift(out)
    assert "Trained on nominal data" in section and all(f">{f}<" in section for f in FACTORS)
    assert "Does each factor bite?" in section
    for seed in (0, 1):  # every seed trained every model
        runs = json.loads((out / "nominal" / f"seed-{seed}" / "results.json").read_text())["runs"]
        assert sorted(r["model"] for r in runs) == sorted(MODELS)
        assert len({r["p1_updates"] for r in runs}) == 1  # equal predictor budgets


def test_a_shifted_test_episode_differs_from_its_nominal_only_in_the_factor_outputs(shifted):
    _, out, _ = shifted
    nominal = {t.id: t for t in open_dataset(out / "test" / "nominal")}
    image = {t.id: t for t in open_dataset(out / "test" / "image.noise=s5")}
    kin = {t.id: t for t in open_dataset(out / "test" / "kinematics.noise=s5")}
    assert nominal.keys() == image.keys() == kin.keys() and len(nominal) == 2
    for i, clean in nominal.items():
        for t in (image[i], kin[i]):
            np.testing.assert_array_equal(t.state, clean.state)
            np.testing.assert_array_equal(t.events, clean.events)
            np.testing.assert_array_equal(t.mask, clean.mask)
        assert not np.array_equal(image[i].rgb, clean.rgb)  # the image factor: pixels only
        np.testing.assert_array_equal(image[i].kinematics, clean.kinematics)
        np.testing.assert_array_equal(kin[i].rgb, clean.rgb)  # the kinematic factor: kinematics only
        assert not np.array_equal(kin[i].kinematics, clean.kinematics)


def test_test_episodes_are_held_out_and_nominal(shifted):
    spec, out, _ = shifted
    train = list(open_dataset(out / "nominal" / "data"))
    test = list(open_dataset(out / "test" / "nominal"))
    assert {t.meta["surgeon"] for t in test} == {"surgeon_c"}
    assert {t.meta["surgeon"] for t in train if t.meta["split"] != "test"} == {"surgeon_a", "surgeon_b"}
    assert held_out_spec(spec).seed == spec.seed + 1 and held_out_spec(spec).nuisance == REGIMES["nominal"]
    assert training_spec(spec, "random").nuisance == REGIMES["random"]


def test_rerunning_a_finished_protocol_trains_nothing(shifted):
    spec, out, result = shifted
    checkpoints = sorted(out.glob("nominal/seed-*/runs/*/*/checkpoints/last.pt"))
    assert len(checkpoints) == 2 * len(MODELS)
    stamps = [p.stat().st_mtime_ns for p in checkpoints]
    again = run_shift(spec, out, tiny_base(), models=MODELS, factors=FACTORS, severities=SEVERITIES, seeds=[0, 1],
                      max_steps=2, unet_steps=2, progress=False)
    assert again["rows"] == result["rows"]
    assert [p.stat().st_mtime_ns for p in checkpoints] == stamps


def test_a_seeds_scores_are_reused_only_for_the_same_runs_on_the_same_sweep_levels(tmp_path):
    from eval.shift import _robustness

    sweep = tmp_path / "test"
    sweep.mkdir()
    levels = lambda *names: json.dumps({"levels": [{"dataset": n} for n in names]})  # noqa: E731
    (sweep / "sweep.json").write_text(levels("nominal", "image.noise=s1"))
    calls = []

    def score(runs, sweeps, **kw):
        calls.append(list(runs))
        return {"models": {n: {"run": str(p.resolve())} for n, p in runs.items()}, "reference": kw["reference"]}

    runs = {"na": tmp_path / "na"}
    path = tmp_path / "shift-robustness.json"
    for _ in range(2):
        _robustness(path, runs, sweep, "na", "cpu", False, score)
    assert len(calls) == 1
    (sweep / "sweep.json").write_text(levels("nominal", "image.noise=s1", "image.noise=s5"))
    assert _robustness(path, runs, sweep, "na", "cpu", False, score)["sweep_levels"][-1] == "image.noise=s5"
    assert len(calls) == 2


def test_aggregate_means_and_relative_mce_over_the_factors_where_the_reference_degrades():
    def seed(acc_a, acc_ref, rel):
        levels = lambda a: [{"is_nominal": True, "value": "nominal", "label": "nominal", "scores": {
            "a": {"error": 100 - a[0]}, "na": {"error": 100 - a[1]}}}] + [
            {"is_nominal": False, "value": {"severity": 1}, "label": "s1",
             "scores": {"a": {"error": 100 - a[2]}, "na": {"error": 100 - a[3]}}}]
        return {"models": {"a": {}, "na": {}},
                "factors": {"f": {"levels": levels(acc_a), "ce": {"a": 2.0, "na": 1.0}, "relative_ce": rel},
                            "g": {"levels": levels(acc_ref), "ce": {"a": 1.0, "na": 1.0},
                                  "relative_ce": {"a": None, "na": None}}},
                "summary": {"a": {"clean": {"accuracy": 90.0}, "perturbed": {"accuracy": 60.0}},
                            "na": {"clean": {"accuracy": 80.0}, "perturbed": {"accuracy": 70.0}}}}

    results = {"nominal": [seed((90, 80, 60, 70), (90, 80, 90, 80), {"a": 0.5, "na": 1.0}),
                           seed((92, 80, 62, 70), (90, 80, 90, 80), {"a": 1.5, "na": 1.0})]}
    out = aggregate(results, reference="na", severities=[1], seeds=[0, 1])
    row = next(r for r in out["rows"] if r["model"] == "a" and r["factor"] == "f" and r["severity"] == 1)
    assert row["accuracy"] == pytest.approx(61.0) and row["accuracy_std"] == pytest.approx(1.0)
    a = next(s for s in out["summary"] if s["model"] == "a")
    assert a["mce"] == pytest.approx(1.5) and a["relative_mce"] == pytest.approx(1.0)  # (0.5 + 1.5) / 2 over f only
    assert a["relative_mce_std"] == pytest.approx(0.5) and a["relative_mce_factors"] == 1


def test_a_model_name_may_carry_its_own_inputs():
    from eval.evaluate import model_config, parse_model, run_name

    assert parse_model("na:kin+evt") == ("na", ("kin", "evt")) and parse_model("no") == ("no", None)
    base = tiny_base()
    kin = model_config(base, "na:kin", True, has_events=True)
    assert kin.model.modalities == ("kin",) and kin.model.mask_channel == "input" and not kin.freeze_vis_trunk
    vis = model_config(base, "na:vis", True, has_events=True)
    assert vis.model.modalities == ("vis",) and vis.model.mask_channel == "unet" and vis.freeze_vis_trunk
    assert model_config(base, "stisenet", False, has_events=False).model.modalities == ("vis", "kin")
    with pytest.raises(ValueError, match="reads events, which the trials lack"):
        model_config(base, "na:kin+evt", True, has_events=False)
    assert run_name("na:kin+evt", "causal") == "na-kin-evt-causal"


def test_bad_arguments_are_refused_before_anything_is_written(tmp_path, capsys):
    assert default_reference(["na:vis", "na:kin"]) == "na:vis" and default_reference(["no", "na"]) == "na"
    for kwargs, message in [
        (dict(models=["na", "xx"]), "unknown model 'xx'"),
        (dict(models=["na:vis+foo"]), "join distinct modalities"),
        (dict(regimes=["clean"]), "use nominal and/or random"),
        (dict(severities=[0, 6]), "use integers 1..5"),
        (dict(factors=["light.bogus"]), "unknown factor"),
        (dict(reference="stisenet"), "is not one of the models"),
    ]:
        args = dict(models=["na"], regimes=["nominal"], severities=[1], seeds=[0], factors=None, reference=None,
                    settings=["causal"]) | kwargs
        with pytest.raises(ValueError, match=message):
            check_shift(**args)
    with pytest.raises(SpecError, match="tests on held-out surgeons"):
        held_out_spec(load_spec(preset="tiny"))
    for argv, message in [
        (["--preset", "tiny"], "tests on held-out surgeons"),
        (["--preset", "invariance", "--models", "na,bogus"], "unknown model 'bogus'"),
        (["--preset", "invariance", "--severities", "1,9"], "use integers 1..5"),
        (["--preset", "invariance", "--test-episodes", "0"], "--test-episodes is 0"),
    ]:
        out = tmp_path / "out"
        assert main(["shift", *argv, "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
        assert not out.exists()
