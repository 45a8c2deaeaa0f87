"""Kinematics-only baselines (LSTM, TCN) and the evaluation runner (Tables III/IV)."""

import json

import numpy as np
import pytest
import torch

from eval.evaluate import evaluate, make_splits, to_markdown
from sim.recorder import kinematics_columns
from stisenet.baselines import Baseline
from stisenet.config import StiseNetConfig
from stisenet.train import TrainConfig
from stisenet.trial import Trial

COLS = kinematics_columns()[:38]


def synthetic_trial(i: int, rng, technique: str, surgeon: str) -> Trial:
    """Three states that shift the left tooltip's x; a little noise."""
    T = 160
    state = (np.arange(T) // 32 % 3).astype(np.int64)
    kin = rng.normal(0, 0.05, (T, 38)).astype(np.float32)
    kin[:, 0] += state.astype(np.float32)
    kin[:, 3:12] = np.eye(3, dtype=np.float32).ravel()
    return Trial(id=f"t{i:02d}", kinematics=kin, state=state, events=None,
                 meta={"surgeon": surgeon, "technique": technique, "fps": 10.0},
                 kinematics_columns=COLS, state_names=["S1", "S2", "S3"])


@pytest.mark.parametrize("variant", ["lstm", "tcn"])
def test_causal_baselines_do_not_see_the_future(variant):
    torch.manual_seed(0)
    kin = torch.randn(2, 12, 26)
    for causal in (True, False):
        net = Baseline(StiseNetConfig(variant=variant, causal=causal, modalities=("kin",), kin_dim=26, n_classes=5)).eval()
        later = kin.clone()
        later[:, 8:] += 1.0
        a, b = net({"kin": kin})["logits"], net({"kin": later})["logits"]
        assert a.shape == (2, 12, 5)
        if causal:
            assert torch.allclose(a[:, :8], b[:, :8], atol=1e-6)
        else:
            assert not torch.allclose(a[:, :8], b[:, :8], atol=1e-6)


def test_baselines_read_kinematics_only():
    with pytest.raises(ValueError, match="baseline"):
        StiseNetConfig(variant="lstm", modalities=("vis", "kin"))


def test_evaluate_writes_both_tables_and_resumes(tmp_path):
    rng = np.random.default_rng(1)
    trials = [synthetic_trial(i, rng, ["a", "b", "c"][i % 3], f"s{i % 2}") for i in range(6)]
    splits = make_splits(trials, "held_out_technique")
    assert len(splits) == 3
    base = TrainConfig.from_dict({"model": {"modalities": ["kin"], "t_obs": 8, "n_classes": 3}, "batch_size": 8})
    result = evaluate(trials, splits, base, tmp_path, models=("na", "lstm", "tcn"), max_steps=40,
                      progress=False, protocol="held_out_technique")
    assert [t["setting"] for t in result["tables"]] == ["non-causal", "causal", "causal (stream)"]
    for table in result["tables"]:
        assert [r["model"] for r in table["rows"]] == ["na", "lstm", "tcn"]
        for row in table["rows"]:
            assert 0 <= row["accuracy"] <= 100 and row["accuracy"] > 50  # states are easy here
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(result))
    md = (tmp_path / "results.md").read_text()
    assert md == to_markdown(result) and "| lstm |" in md and "## causal (stream)" in md
    assert len(list(tmp_path.glob("runs/*/*/scores.json"))) == 3 * 3 * 2  # window mode, every run
    assert sorted(p.parent.name for p in tmp_path.glob("runs/*/*/scores-stream.json")) == sorted(
        [f"{m}-causal" for m in ("na", "lstm", "tcn")] * 3)  # stream mode, the causal runs only
    assert result["split_source"] == "computed from the trials' metadata"
    _check_per_split_rows(result, splits, tmp_path)
    assert "### causal, per split" in md and f"| {splits[0].name} | na |" in md
    scores = sorted([*tmp_path.glob("runs/*/*/scores.json"), *tmp_path.glob("runs/*/*/scores-stream.json")])
    mtimes = [p.stat().st_mtime_ns for p in scores]
    evaluate(trials, splits, base, tmp_path, models=("na", "lstm", "tcn"), max_steps=40, progress=False)
    assert [p.stat().st_mtime_ns for p in scores] == mtimes  # finished runs are not redone
    results = (tmp_path / "results.json").read_bytes()
    changed = TrainConfig.from_dict({**base.to_dict(), "class_balance": 0.5})
    with pytest.raises(ValueError, match=r"holds a run with another config \(differs in \['train'\]\); pass another "
                                         r"--out, or delete that folder"):
        evaluate(trials, splits, changed, tmp_path, models=("na", "lstm", "tcn"), max_steps=40, progress=False)
    assert (tmp_path / "results.json").read_bytes() == results  # a finished run of another config is not reused


def _check_per_split_rows(result, splits, out):
    """Per split and model a row equal to its run's scores.json (scores-stream.json for the stream
    table); a model's row is their mean, and its
    pooled accuracy is correct / labelled frames over every split."""
    from eval.metrics import METRICS

    for table in result["tables"]:
        per_split = table["per_split"]
        assert [(r["split"], r["model"]) for r in per_split] == [(s.name, m) for s in splits
                                                                 for m in ("na", "lstm", "tcn")]
        for row in table["rows"]:
            mine = [r for r in per_split if r["model"] == row["model"]]
            setting, cache = ("causal", "scores-stream.json") if table["setting"] == "causal (stream)" else (
                table["setting"], "scores.json")
            runs = [json.loads((out / "runs" / s.name.replace("=", "-") / f"{row['model']}-{setting}"
                                / cache).read_text()) for s in splits]
            for r, run, split in zip(mine, runs, splits):
                assert r["accuracy"] == round(run["accuracy"], 2) and r["n_trials"] == len(split.test_ids)
                assert r["accuracy_pooled"] == round(100 * run["n_correct"] / run["n_frames"], 2)
                assert r["n_frames"] == run["n_frames"] == 160 * len(split.test_ids)
            for m in METRICS:
                assert row[m] == pytest.approx(np.mean([run[m] for run in runs]), abs=0.006)
            pooled = 100 * sum(run["n_correct"] for run in runs) / sum(run["n_frames"] for run in runs)
            assert row["accuracy_pooled"] == round(pooled, 2)


def test_pooled_accuracy_weights_frames_not_trials():
    from eval.evaluate import score_predictor

    class Zero:
        causal = False

        def predict(self, trial):
            return np.zeros(len(trial.state), np.int64)

    rng = np.random.default_rng(0)
    short, long = synthetic_trial(0, rng, "a", "s0"), synthetic_trial(1, rng, "a", "s0")
    short.state[:] = 0  # all right
    long = Trial(id="t01", kinematics=np.tile(long.kinematics, (3, 1)), state=np.ones(480, np.int64), events=None,
                 meta=long.meta, kinematics_columns=COLS, state_names=["S1", "S2", "S3"])  # all wrong, 3x longer
    scores = score_predictor(Zero(), [short, long])
    assert scores["accuracy"] == 50.0 and scores["accuracy_pooled"] == 25.0
    assert (scores["n_correct"], scores["n_frames"], scores["n_trials"]) == (160, 640, 2)


def test_baseline_rows_drop_the_visual_options():
    from eval.evaluate import model_config

    base = TrainConfig.from_dict({"model": {"modalities": ["vis", "kin"], "image_size": 32}, "freeze_vis_trunk": True,
                                  "unet_init": "/somewhere/unet.pt"})
    row = model_config(base, "lstm", True, has_events=False)
    assert row.model.modalities == ("kin",) and not row.freeze_vis_trunk and row.unet_init is None
    assert model_config(base, "no", False, has_events=False).freeze_vis_trunk


def test_held_out_nuisance_splits_on_the_factor():
    rng = np.random.default_rng(2)
    trials = [synthetic_trial(i, rng, "a", "s0") for i in range(4)]
    for i, t in enumerate(trials):
        t.meta["nuisance"] = {"light.intensity": [0.5, 0.7, 1.2, 1.5][i]}
    (split,) = make_splits(trials, "held_out_nuisance", factor="light.intensity", test_range=(0.4, 0.8))
    assert sorted(split.test_ids) == ["t00", "t01"] and sorted(split.train_ids) == ["t02", "t03"]


def test_protocol_names_are_checked():
    with pytest.raises(ValueError, match="unknown protocol"):
        make_splits([], "leave_one_out")
    with pytest.raises(ValueError, match="factor"):
        make_splits([], "held_out_nuisance")


def test_evaluate_scores_each_causal_run_windowed_and_streamed(tmp_path):
    from eval.metrics import score_trials
    from eval.protocols import Split
    from stisenet.run import load_run

    rng = np.random.default_rng(3)
    trials = [synthetic_trial(i, rng, "a", "s0") for i in range(3)]
    split = Split("fold=1/1", ("t00", "t01"), ("t02",))
    base = TrainConfig.from_dict({"model": {"modalities": ["kin"], "t_obs": 8, "n_classes": 3, "inference": "stream"},
                                  "chunk_length": 40, "stride": 20, "batch_size": 4})
    result = evaluate(trials, [split], base, tmp_path, models=("lstm",), max_steps=4, progress=False)
    tables = {t["setting"]: t["rows"] for t in result["tables"]}
    assert list(tables) == ["non-causal", "causal", "causal (stream)"]
    run = load_run(tmp_path / "runs" / "fold-1-1" / "lstm-causal")
    assert run.run_config["train"]["chunk_length"] == 40
    noncausal = json.loads((tmp_path / "runs" / "fold-1-1" / "lstm-non-causal" / "config.json").read_text())
    assert noncausal["train"]["chunk_length"] is None and noncausal["train"]["model"]["inference"] == "window"
    for table, mode in (("causal", "window"), ("causal (stream)", "stream")):
        expected = score_trials([run.predict_trial(trials[2], mode=mode)], [trials[2].state])
        assert tables[table][0]["accuracy"] == round(expected["accuracy"], 2)
