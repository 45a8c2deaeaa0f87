"""The training plan at the Python level, and the one-definition registries (variants, metrics, protocols, version)."""

from __future__ import annotations

import importlib.metadata
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import fake_jigsaws
from eval.metrics import METRICS, score_trials
from eval.protocols import PROTOCOLS, make_splits
from stisenet.config import StiseNetConfig
from stisenet.plan import PLAN_FILE, PlanError, TrainingPlan, default_modalities, plan_training
from stisenet.runconfig import OPERATIONAL_FIELDS, check_same_run, config_differences
from stisenet.trial import Trial
from stisenet.variants import ADVERSARIAL, BASELINES, REFERENCE, VARIANTS

MODEL = {"t_obs": 10, "n_kin": 8, "m_hidden": 8, "e1_dim": 8, "e2_dim": 8, "d_hidden": 8}


def make_trial(id_: str, meta: dict, *, events: bool = False, images: bool = False) -> Trial:
    frames = np.zeros((4, 8, 8, 3), np.uint8)
    return Trial(id=id_, kinematics=np.zeros((4, 1), np.float32), state=np.zeros(4, np.int64),
                 events=np.zeros((4, 1), np.uint8) if events else None,
                 meta={"surgeon": "B", "technique": None, "fps": 10.0, **meta}, kinematics_columns=["x"],
                 state_names=["S1"], event_names=["clutch"] if events else [],
                 rgb_loader=(lambda: frames) if images else None,
                 mask_loader=(lambda: frames[..., 0]) if images else None)


def test_a_plan_resolves_everything_and_writes_nothing(tmp_path):
    data = f"jigsaws:{fake_jigsaws(tmp_path)}"
    out = tmp_path / "run"
    plan = plan_training(data, out, variant="na", max_steps=3, config={"batch_size": 4, "model": MODEL},
                         seed=2, progress=False)
    assert isinstance(plan, TrainingPlan) and not out.exists()
    assert plan.config.model.modalities == ("kin",) and plan.config.model.variant == "na"
    assert plan.config.seed == 2 and plan.config.batch_size == 4  # the argument over the config, the config kept
    assert [t.id for t in plan.train_trials] == ["Suturing_B001", "Suturing_C001"] and plan.val_trials == []
    assert plan.resolved["source"] == "jigsaws" and plan.resolved["max_steps"] == 3
    assert plan.resolved["train"] == plan.config.to_dict() and plan.pretrain is None

    result = plan.run()
    assert result.is_main and result.unet is None and result.last_val is None
    assert json.loads((out / PLAN_FILE).read_text()) == json.loads(json.dumps(plan.resolved))
    # the same call again is the same run (a longer one continues it); another seed is refused
    assert plan_training(data, out, variant="na", max_steps=5, config={"batch_size": 4, "model": MODEL},
                         seed=2).max_steps == 5
    with pytest.raises(PlanError, match=r"holds a run with another config \(differs in \['train.seed'\]\)"):
        plan_training(data, out, variant="na", config={"batch_size": 4, "model": MODEL}, seed=3)


def test_kin_source_argument_and_flag(tmp_path):
    from stisebench.cli import build_parser

    data = f"jigsaws:{fake_jigsaws(tmp_path)}"
    for kin_source, config in [(None, {}), ("all", {}), ("psm", {"kin_source": "all"})]:
        plan = plan_training(data, tmp_path / "run", variant="na", kin_source=kin_source, config=config)
        assert plan.config.kin_source == (kin_source or config.get("kin_source", "psm"))  # the argument wins
    args = build_parser().parse_args(["train", "--data", data, "--out", "x", "--kin-source", "all"])
    assert args.kin_source == "all"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["evaluate", "--data", data, "--out", "x", "--protocol", "louo",
                                   "--kin-source", "mtm"])


def test_plan_errors_are_one_line_value_errors(tmp_path):
    data = f"jigsaws:{fake_jigsaws(tmp_path)}"
    for kwargs, message in [({"variant": "full"}, "unknown variant 'full'"),
                            ({"max_steps": -1}, "--max-steps"),
                            ({"modalities": "kin,evt"}, "no events"),
                            ({"config": {"model": []}, "config_source": "cfg.json"}, "cfg.json: \"model\"")]:
        with pytest.raises(PlanError, match=message) as info:
            plan_training(data, tmp_path / "run", **kwargs)
        assert isinstance(info.value, ValueError) and "\n" not in str(info.value)
    assert not (tmp_path / "run").exists()


def test_default_modalities_follow_the_data():
    def trial(events, images):
        return make_trial("t", {}, events=events, images=images)

    assert default_modalities([trial(False, False)]) == ("kin",)
    assert default_modalities([trial(True, False)]) == ("kin", "evt")
    assert default_modalities([trial(True, True), trial(True, True)]) == ("vis", "kin", "evt")
    assert default_modalities([trial(True, True), trial(True, False)]) == ("kin", "evt")


def test_the_same_run_check_ignores_operational_keys(tmp_path):
    stored = {"data": "a", "train": {"seed": 0, "num_workers": 0, "model": {"lr": 1.0}}}
    path = tmp_path / "config.json"
    path.write_text(json.dumps(stored))
    assert "num_workers" in OPERATIONAL_FIELDS
    same = {"data": "b", "train": {"seed": 0, "num_workers": 4, "model": {"lr": 1.0}}}
    check_same_run(path, same, where="RUN", fix="fix it", ignore=("data",))
    other = {"data": "a", "train": {"seed": 0, "num_workers": 0, "model": {"lr": 2.0}}}
    assert config_differences(stored, other) == ["train.model.lr"]
    assert config_differences(stored, other, depth=1) == ["train"]
    with pytest.raises(ValueError, match=r"^RUN holds a run with another config \(differs in \['train'\]\); fix it$"):
        check_same_run(path, other, where="RUN", fix="fix it", depth=1)
    path.write_text("{torn")
    with pytest.raises(ValueError, match="unreadable"):
        check_same_run(path, other, where="RUN", fix="fix it")
    check_same_run(tmp_path / "absent.json", other, where="RUN", fix="fix it")


def test_the_variant_registry_is_what_the_model_config_accepts():
    assert set(ADVERSARIAL) | set(BASELINES) | {REFERENCE} <= set(VARIANTS)
    assert not set(ADVERSARIAL) & set(BASELINES) and REFERENCE not in ADVERSARIAL
    for variant in VARIANTS:
        modalities = ("kin",) if variant in BASELINES else ("kin", "evt")
        assert StiseNetConfig(variant=variant, modalities=modalities).variant == variant
    with pytest.raises(ValueError, match="variant"):
        StiseNetConfig(variant="full")


def test_metrics_and_protocols_registries():
    assert list(score_trials([[0, 0, 1]], [[0, 1, 1]])) == list(METRICS)
    assert METRICS["f1@50"]([0, 0, 1], [0, 0, 1]) == 100.0
    trials = [make_trial(f"{s}{i}", {"surgeon": s, "technique": tech, "nuisance": {"light": {"intensity": x}},
                                     "repetition": 1 + i // 2, "split": "test" if s == "D" else "train"})
              for i, (s, tech, x) in enumerate([("B", "a", 0.1), ("C", "b", 0.5), ("D", "a", 0.9), ("B", "b", 0.6)])]
    for protocol in PROTOCOLS:
        splits = make_splits(trials, protocol, k=2, factor="light.intensity", test_range=(0.4, 0.7))
        assert splits and all(s.train_ids and s.test_ids for s in splits), protocol
    with pytest.raises(ValueError, match="unknown protocol"):
        make_splits(trials, "leave_one_out")


def test_one_version():
    import stisebench
    from stisebench.cli import build_parser

    assert stisebench.__version__ == importlib.metadata.version("stisebench")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--version"])
