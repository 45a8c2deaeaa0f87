"""Fair budgets (counted in P1 updates), early stopping with the best checkpoint, and the training
diagnostics (D's accuracy, the f1/f2 random-target levels) in the log and the report.

Tiny synthetic trials of ``test_stisenet_training`` (the state is readable from the kinematics).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.evaluate import evaluate, score_predictor
from eval.predictor import as_predictor
from eval.protocols import make_splits
from eval.report import _training_panels, write_report
from stisenet.losses import monitor_terms
from stisenet.model import StiseNet
from stisenet.run import load_run
from stisenet.schedule import ScheduledAdversarialOptimizer
from stisenet.train import load_checkpoint, run_summary, train
from stisenet.variants import P1_PHASES, budget_done, p1_updates, phase_at, updates_for_budget
from test_stisenet_training import log_lines, tiny_config, train_config, trials, weights

REPO = Path(__file__).resolve().parents[1]


def folder_bytes(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def folder_mtimes(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


# budgets --------------------------------------------------------------------------------------

@pytest.mark.parametrize("variant, p1, p2, warmup, adversary", [
    ("stisenet", 1, 5, 0, "alternate"), ("no", 2, 3, 0, "alternate"), ("na", 1, 5, 0, "alternate"),
    ("stisenet", 1, 5, 3, "alternate"), ("stisenet", 1, 5, 2, "reversal")])
def test_budget_counts_follow_the_optimizer_schedule(variant, p1, p2, warmup, adversary):
    cfg = tiny_config(variant=variant, p1_steps=p1, p2_steps=p2, modalities=("kin",), warmup_steps=warmup,
                      adversary=adversary)
    opt = ScheduledAdversarialOptimizer(StiseNet(cfg))
    phases = []
    for opt.n_steps in range(40):
        phases.append(opt.next_phase())
    assert phases == [phase_at(i, cfg) for i in range(40)]
    assert phases[:warmup] == ["warmup"] * warmup and ("joint" in phases) == (adversary == "reversal")
    assert [p1_updates(n, cfg) for n in range(41)] == [sum(p in P1_PHASES for p in phases[:n]) for n in range(41)]
    for budget in range(12):
        n = updates_for_budget(budget, "p1", cfg)
        assert p1_updates(n, cfg) == budget and (budget == 0 or p1_updates(n - 1, cfg) == budget - 1)  # the fewest
        assert budget_done(n, "p1", cfg) == budget and updates_for_budget(budget, "updates", cfg) == budget
    # 1:5 -> PpppppPpppppPpppppP (19), 2:3 -> PPpppPP (7), 3 warm-up then 1:5 -> WWWP (4), reversal: every update
    expected = 4 if variant == "na" or warmup or adversary == "reversal" else {1: 19, 2: 7}[p1]
    assert updates_for_budget(4, "p1", cfg) == expected
    with pytest.raises(ValueError, match="budget unit 'epochs'"):
        updates_for_budget(3, "epochs", cfg)


def test_monitor_terms_measure_d_accuracy_and_the_codes_variance():
    e1 = torch.tensor([[[1.0, 0.0], [3.0, 0.0]], [[1.0, 2.0], [3.0, 2.0]]])  # (B=2, T=2, 2)
    d_logits = torch.tensor([[[2.0, 0.0], [0.0, 2.0]], [[0.0, 2.0], [0.0, 2.0]]])  # picks 0, 1 | 1, 1
    out = {"e1": e1, "e2": torch.full((2, 2, 3), 0.5), "d_logits": d_logits}
    terms = monitor_terms(out, {"technique": torch.tensor([0, 1])})
    assert terms["acc_d"].item() == pytest.approx(75.0)  # 3 of the 4 frames
    assert terms["ref_f1"].item() == 0.0  # e2 is constant: a collapsed code has no level to beat
    assert terms["ref_f2"].item() == pytest.approx(((e1 - e1.mean((0, 1))) ** 2).mean().item())  # (1 + 1) / 2
    assert terms["ref_f2"].item() == pytest.approx(1.0)
    assert math.isnan(monitor_terms(out, {"technique": torch.tensor([-1, -1])})["acc_d"].item())
    assert monitor_terms({"logits": d_logits}, {}) == {}  # no codes (na, baselines): nothing to monitor


def test_variants_in_one_evaluation_get_equal_p1_budgets(tmp_path):
    data = trials(range(4), n_frames=90)  # techniques a, b, a, b
    splits = make_splits(data, "kfold", k=2, seed=1)  # both techniques in each fold's training trials
    base = train_config()
    result = evaluate(data, splits, base, tmp_path / "p1", models=("stisenet", "no", "na"), settings=("causal",),
                      max_steps=4, progress=False, protocol="kfold")
    for run in result["runs"]:
        lines = log_lines(tmp_path / "p1" / run["run"])
        assert sum(line["phase"] == "p1" for line in lines) == run["p1_updates"] == 4, run
        assert len(lines) == run["updates"] == (4 if run["model"] == "na" else 19)  # 1:5 schedule: 3 cycles + 1
        assert run["best_step"] is None and run["wall_s"] > 0 and not run["stopped_early"]
        scores = json.loads((tmp_path / "p1" / run["run"] / "scores.json").read_text())
        assert scores["training"] == {k: v for k, v in run.items() if k not in ("split", "model", "setting", "run")}
    rows = {r["model"]: r for r in result["tables"][0]["rows"]}
    assert rows["stisenet"]["p1_updates"] == rows["na"]["p1_updates"] == 4.0 and rows["no"]["updates"] == 19.0
    assert result["budget_unit"] == "p1" and "4 P1 updates per run" in (tmp_path / "p1" / "results.md").read_text()
    md = (tmp_path / "p1" / "results.md").read_text()
    assert "| P1 updates | updates | best step | wall (s) |" in md
    stisenet_row = next(line for line in md.splitlines() if line.startswith("| stisenet |"))
    assert stisenet_row.split(" | ")[-4:-2] == ["4", "19"]  # P1 updates, then every update

    same_updates = evaluate(data, splits[:1], base, tmp_path / "updates", models=("stisenet", "na"),
                            settings=("causal",), max_steps=6, budget_unit="updates", progress=False)
    assert [(r["updates"], r["p1_updates"]) for r in same_updates["runs"]] == [(6, 1), (6, 6)]


# early stopping ---------------------------------------------------------------------------------

STOPPING = dict(val_every=5, patience=2, keep_checkpoints=True, ckpt_every=1000, seed=1)


def stopping_data():
    """Training and validation trials of the early-stopping runs."""
    return trials(range(6), n_frames=240), trials(range(100, 102), n_frames=150)


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A StiseNet run (1:5 schedule) that validates every 5 P1 updates and stops early well before its
    budget of 200 P1 updates (it improves over several validations first), every checkpoint kept."""
    run = tmp_path_factory.mktemp("stopped") / "run"
    config = train_config(budget_unit="p1", **STOPPING)
    train(config, *stopping_data(), run, max_steps=200, progress=False)
    return config, run


def test_early_stopping_keeps_and_reloads_the_best_checkpoint(stopped_run):
    config, run = stopped_run
    summary = run_summary(run)
    val = log_lines(run, "val.jsonl")
    accuracy = [v["accuracy"] for v in val]
    assert summary["stopped_early"] and summary["updates"] == val[-1]["step"] == len(log_lines(run))
    assert summary["p1_updates"] == sum(line["phase"] == "p1" for line in log_lines(run)) < 200
    assert summary["best_step"] == val[int(np.argmax(accuracy))]["step"]  # the first of the best
    assert max(accuracy[-STOPPING["patience"]:]) <= summary["best_accuracy"] == max(accuracy)
    assert len(val) > STOPPING["patience"] and summary["best_step"] == val[-1 - STOPPING["patience"]]["step"]
    best = load_checkpoint(run / "checkpoints" / "best.pt")
    assert best["step"] == summary["best_step"] and best["early_stopping"]["best_step"] == best["step"]
    kept = load_checkpoint(run / "checkpoints" / f"step-{best['step']:08d}.pt")  # last.pt at that step
    assert all(torch.equal(kept["model"][k], v) for k, v in best["model"].items())
    loaded = load_run(run, checkpoint=run / "checkpoints" / "best.pt").model.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in best["model"].items())
    assert not all(torch.equal(loaded[k], v) for k, v in load_checkpoint(run / "checkpoints" / "last.pt")
                   ["model"].items())


def test_early_stopped_run_resumes_exactly_and_a_rerun_changes_nothing(stopped_run, tmp_path):
    config, straight = stopped_run
    data, val = stopping_data()
    steps = sorted(load_checkpoint(p)["step"] for p in (straight / "checkpoints").glob("step-*.pt"))
    improvements = [s for s in steps if load_checkpoint(straight / "checkpoints" / f"step-{s:08d}.pt")
                    ["early_stopping"]["best_step"] == s]
    assert len(improvements) >= 2, improvements
    # killed at the second new best between writing last.pt and best.pt: best.pt is still the first's
    run = tmp_path / "killed"
    shutil.copytree(straight, run)
    kept = run / "checkpoints"
    shutil.copyfile(kept / f"step-{improvements[1]:08d}.pt", kept / "last.pt")
    shutil.copyfile(kept / f"step-{improvements[0]:08d}.pt", kept / "best.pt")
    for later in (s for s in steps if s > improvements[1]):
        (kept / f"step-{later:08d}.pt").unlink()
    train(config, data, val, run, max_steps=200, progress=False)
    assert log_lines(run) == log_lines(straight) and log_lines(run, "val.jsonl") == log_lines(straight, "val.jsonl")
    for name in ("best.pt", "last.pt"):
        ours, theirs = load_checkpoint(kept / name), load_checkpoint(straight / "checkpoints" / name)
        assert ours["step"] == theirs["step"] and ours["early_stopping"] == theirs["early_stopping"]
        assert all(torch.equal(ours["model"][k], v) for k, v in theirs["model"].items())
    assert {k: v for k, v in run_summary(run).items() if k != "wall_s"} == \
        {k: v for k, v in run_summary(straight).items() if k != "wall_s"}

    before = folder_bytes(run)
    stamps = {k: v for k, v in folder_mtimes(run).items() if k.startswith("checkpoints")}
    model = weights(train(config, data, val, run, max_steps=400, progress=False))  # a larger budget: still stopped
    assert folder_bytes(run) == before
    assert {k: v for k, v in folder_mtimes(run).items() if k.startswith("checkpoints")} == stamps
    assert all(torch.equal(model[k], v) for k, v in load_checkpoint(kept / "last.pt")["model"].items())


DDP_SCRIPT = """
import os, sys, torch
torch.set_num_threads(1)
from test_stisenet_training import train_config, trials
from stisenet.train import train
out = sys.argv[1]
model = train(train_config(val_every=1, patience=1, budget_unit="p1", seed=1), trials(range(3), n_frames=120),
              trials(range(100, 101), n_frames=120), out, max_steps=40, progress=False)
torch.save(model.state_dict(), f"{out}/rank{os.environ['RANK']}.pt")
"""


def test_ddp_ranks_stop_early_together(tmp_path):
    from test_stisenet_training import free_port

    script = tmp_path / "ddp_stop.py"
    script.write_text(DDP_SCRIPT)
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")]), "OMP_NUM_THREADS": "1",
                        "GLOO_SOCKET_IFNAME": "lo"}
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc-per-node=2",
         "--master-addr=127.0.0.1", f"--master-port={free_port()}", str(script), str(tmp_path / "run")],
        env=env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]  # a rank that went on alone would hang its collectives
    rank0, rank1 = (torch.load(tmp_path / "run" / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert all(torch.equal(rank0[k], rank1[k]) for k in rank0)
    summary = run_summary(tmp_path / "run")
    assert summary["stopped_early"] and summary["p1_updates"] < 40
    val = log_lines(tmp_path / "run", "val.jsonl")
    assert summary["updates"] == len(log_lines(tmp_path / "run")) == val[-1]["step"]
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "best.pt")["step"] == summary["best_step"]


def test_early_stopping_needs_validation():
    with pytest.raises(ValueError, match=r"^TrainConfig\.patience is 2 with val_every 0"):
        train_config(patience=2)
    with pytest.raises(ValueError, match="needs validation trials"):
        train(train_config(patience=2, val_every=1), trials(range(2), n_frames=90), None, "/nonexistent/run",
              max_steps=1, progress=False)


def test_evaluate_validates_on_training_trials_and_scores_the_best_checkpoint(tmp_path):
    data = trials(range(6), n_frames=120)
    splits = make_splits(data, "kfold", k=2, seed=0)
    base = train_config(model=tiny_config(variant="na"), val_every=2, patience=1)
    with pytest.raises(ValueError, match="needs validation trials"):
        evaluate(data, splits, base, tmp_path / "none", models=("na",), settings=("causal",), progress=False)
    kwargs = dict(models=("na",), settings=("causal",), max_steps=60, val_fraction=0.34, progress=False)
    result = evaluate(data, splits, base, tmp_path / "eval", **kwargs)
    by_id = {t.id: t for t in data}
    for split, record in zip(splits, result["runs"]):
        run = tmp_path / "eval" / record["run"]
        ids = json.loads((run / "config.json").read_text())["trials"]
        assert len(ids["val"]) == 1 and set(ids["val"]) < set(split.train_ids)  # carved from training, one of 3
        assert sorted(ids["train"] + ids["val"]) == sorted(split.train_ids)  # the test trials are never used
        best = load_checkpoint(run / "checkpoints" / "best.pt")
        assert record["checkpoint"] == "best.pt" and record["best_step"] == best["step"]
        scores = json.loads((run / "scores.json").read_text())
        expected = score_predictor(as_predictor(load_run(run, checkpoint=run / "checkpoints" / "best.pt")),
                                   [by_id[i] for i in split.test_ids])
        assert {k: scores[k] for k in expected} == expected
    assert any(r["stopped_early"] for r in result["runs"]), result["runs"]
    assert "Validation: 0.34 of each split's training trials" in (tmp_path / "eval" / "results.md").read_text()
    before, stamps = folder_bytes(tmp_path / "eval"), folder_mtimes(tmp_path / "eval" / "runs")
    assert evaluate(data, splits, base, tmp_path / "eval", **kwargs) == result  # rerun: nothing retrains
    assert folder_bytes(tmp_path / "eval") == before and folder_mtimes(tmp_path / "eval" / "runs") == stamps


def test_evaluate_reuses_a_finished_run_only_at_its_own_budget(tmp_path):
    data = trials(range(4), n_frames=90)
    splits = make_splits(data, "kfold", k=2, seed=0)
    base = train_config(model=tiny_config(variant="na"))
    kwargs = dict(models=("na",), settings=("causal",), budget_unit="updates", progress=False)
    result = evaluate(data, splits, base, tmp_path / "eval", max_steps=3, **kwargs)
    before = folder_bytes(tmp_path / "eval")
    with pytest.raises(ValueError, match=r"was trained for 3 updates and this evaluation asks for 5 \(--max-steps 5"):
        evaluate(data, splits, base, tmp_path / "eval", max_steps=5, **kwargs)
    assert folder_bytes(tmp_path / "eval") == before  # nothing rewritten: results.json still states 3
    assert evaluate(data, splits, base, tmp_path / "eval", max_steps=3, **kwargs) == result


def test_evaluate_cli_refuses_bad_budget_and_validation_flags(tmp_path, capsys):
    from conftest import fake_jigsaws
    from stisebench.cli import main

    out = tmp_path / "out"
    base = ["evaluate", "--data", f"jigsaws:{fake_jigsaws(tmp_path / 'jigsaws')}", "--protocol", "louo",
            "--models", "lstm", "--out", str(out), "--no-progress"]
    cases = [(["--patience", "2", "--val-every", "1"], "needs validation trials; give --val-fraction"),
             (["--patience", "2", "--val-fraction", "0.5"], "TrainConfig.patience is 2 with val_every 0"),
             (["--val-fraction", "1.5"], "--val-fraction is 1.5"),
             (["--val-every", "-1"], "--val-every is -1"),
             (["--val-fraction", "0.5"], "has 1 training trial(s)")]  # two users: one trial to train on
    for extra, message in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err, (extra, err)
        assert not out.exists(), extra


# the log columns and the report -------------------------------------------------------------------

def test_log_columns_are_documented_and_the_report_draws_the_diagnostics(stopped_run, tmp_path):
    _, run = stopped_run
    no_run = tmp_path / "no"
    train(train_config(model=tiny_config(variant="no")), trials(range(2), n_frames=90), None, no_run, max_steps=6,
          progress=False)
    columns = {"stisenet": set(log_lines(run)[0]), "no": set(log_lines(no_run)[0])}
    assert {"acc_d", "ref_f1", "ref_f2", "loss_f1", "loss_f2", "loss_d"} <= columns["stisenet"]
    assert {"ref_f1", "ref_f2"} <= columns["no"] and "acc_d" not in columns["no"]
    documented = (REPO / "docs" / "format.md").read_text()
    from stisenet import train as train_module

    for key in columns["stisenet"] | columns["no"]:
        assert f"`{key}`" in documented, key
        assert (f'"{key}"' if key in ("step", "epoch", "phase") else f"``{key}``") in train_module.__doc__, key

    log, val = log_lines(run), log_lines(run, "val.jsonl")
    terms = sorted({k for line in log for k in line} - {"step", "epoch", "phase"})
    names = [name for name, _ in _training_panels(log, val, terms, {"best": 1, "stop": 2, "chance": 50.0})]
    assert names[:5] == ["val accuracy", "val loss_m", "D accuracy on e1 (%) vs chance",
                         "f1 error vs random-target level", "f2 error vs random-target level"]
    assert "acc_d" not in names and "loss_d" in names  # the monitors are drawn against what they measure
    page = write_report(run.parent, tmp_path / "report.html").read_text()
    assert "How to read them" in page and "Collapsed" in page and "failed to render" not in page
    assert page.count("data:image/png;base64,") == 1 and "stopped early" in page
