"""stise finetune: weights carried over, read-out mapped through the state map, freezing, errors;
the co-training helpers (relabelling through the state map, the real/sim mix)."""

import doctest
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from generators.dataset import write_dataset
from generators.spec import load_spec
from stisebench.cli import main
from stisenet import transfer
from stisenet.transfer import cotraining_mix, head_map, to_vocabulary
from stisenet.data import open_dataset
from stisenet.runconfig import TrainConfig
from stisenet.train import load_checkpoint


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("ft")
    data = root / "sim"
    write_dataset(load_spec(preset="tiny", overrides={"image": {"modalities": []}}), data, progress=False)
    run = root / "pre"
    assert main(["train", "--data", str(data), "--variant", "na", "--modalities", "kin", "--max-steps", "30",
                 "--batch-size", "8", "--out", str(run), "--no-progress"]) == 0
    return data, run


def weights(run):
    return load_checkpoint(run / "checkpoints" / "last.pt")["model"]


def test_head_map_follows_the_native_to_jigsaws_map():
    native = ["S1 reaching", "S2 positioning", "S3 pushing", "S4 pulling tissue", "S9 transfer"]
    m = head_map(native, ["G1", "G3", "G6", "G7"])
    assert m == {"0": [0], "1": [2, 3], "2": [4], "3": []}


def test_doctests():
    assert doctest.testmod(transfer, raise_on_error=False).failed == 0


def test_to_vocabulary_relabels_simulated_trials_into_gestures(pretrained):
    data, _ = pretrained
    sim = open_dataset(data)[0]
    gestures = [f"G{i}" for i in range(1, 16)]
    mapped = to_vocabulary(sim, gestures)
    codes = [n.split()[0] for n in sim.state_names]
    # frame by frame: a state's gesture (generators.states' map), -1 for S11 and unlabelled frames
    from generators.states import BY_CODE
    want = [gestures.index(BY_CODE[codes[s]].jigsaws) if s >= 0 and BY_CODE[codes[s]].jigsaws else -1
            for s in sim.state]
    assert mapped.state.tolist() == want and mapped.state_names == gestures
    assert mapped.kinematics is sim.kinematics and sim.state_names != gestures  # shared data; the original kept
    unlabelled = to_vocabulary(sim, ["G15"])  # a vocabulary no state maps to: every frame unlabelled
    assert (unlabelled.state == -1).all()


def test_cotraining_mix_repeats_one_side_to_the_share(pretrained):
    data, _ = pretrained
    trials = list(open_dataset(data))
    real, extra = trials[:1], trials[1:]
    seconds = [sum(t.n_frames / t.meta["fps"] for t in ts) for ts in (real, extra)]
    natural = seconds[0] / sum(seconds)

    def share(r_real, r_extra):
        return r_real * seconds[0] / (r_real * seconds[0] + r_extra * seconds[1])

    for wanted in (natural / 3, 0.5, 0.8, 0.95):  # below the trials' own share too: extra repeated
        mix, got = cotraining_mix(real, extra, wanted)
        r_real, r_extra = mix.count(real[0]), mix.count(extra[0])
        assert mix == real * r_real + extra * r_extra and min(r_real, r_extra) == 1
        assert (r_real == 1 or wanted > natural) and (r_extra == 1 or wanted < natural)
        assert r_extra > 1 if wanted == natural / 3 else r_real > 1
        assert got == pytest.approx(share(r_real, r_extra))
        for other in ((r_real - 1, r_extra), (r_real + 1, r_extra), (r_real, r_extra - 1), (r_real, r_extra + 1)):
            if min(other) >= 1 and (other[0] == 1 or other[1] == 1):  # no other count comes nearer the share
                assert abs(share(*other) - wanted) >= abs(got - wanted)
    with pytest.raises(ValueError, match="real_share"):
        cotraining_mix(real, extra, 1.0)
    with pytest.raises(ValueError, match="real and extra"):
        cotraining_mix([], extra, 0.5)


@pytest.mark.parametrize("flags, message", [(["--models", "co-trained"], "scratch must come first"),
                                            (["--models", ""], "scratch must come first"),
                                            (["--models", "scratch,co-trained,co-trained"], "listed twice"),
                                            (["--models", "scratch,mixed"], "mixed is no model"),
                                            (["--real-share", "1.2"], "in (0, 1)")])
def test_the_sim2real_experiment_refuses_bad_models_and_shares(tmp_path, flags, message):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "experiments/sim2real_jigsaws.py", "--jigsaws", str(tmp_path),
                           "--out", str(out), *flags], cwd=Path(__file__).parents[1], capture_output=True, text=True)
    assert proc.returncode == 2 and message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("text, models, message", [
    ('{"freeze": ["extractors.kin"]}', "scratch,co-trained", "no model of --models starts from the pretrained"),
    ("[1, 2]", "scratch,sim-pretrained", "not a JSON object of TrainConfig fields"),
    ('{"kin_dropout": 2}', "scratch,sim-pretrained", "kin_dropout"),
    ('{"freeze": "extractors.kin"}', "scratch,sim-pretrained", 'use a list of module names, e.g. ["extractors.kin"]'),
    ('{"reinit": "M"}', "scratch,sim-pretrained", 'TrainConfig.reinit is the string'),
    ('{"freeze": ["extractor"]}', "scratch,sim-pretrained", "freeze: no P1 module ['extractor']; modules are"),
    (None, "scratch,sim-pretrained", "No such file")])
def test_the_sim2real_experiment_refuses_a_bad_finetune_config(tmp_path, text, models, message):
    config, out = tmp_path / "ft.json", tmp_path / "out"
    if text is not None:
        config.write_text(text)
    proc = subprocess.run([sys.executable, "experiments/sim2real_jigsaws.py", "--jigsaws", str(tmp_path),
                           "--out", str(out), "--models", models, "--finetune-config", str(config)],
                          cwd=Path(__file__).parents[1], capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith("error: --finetune-config") and message in proc.stderr
    assert not out.exists()


def test_a_sim2real_folder_of_plain_fine_tuning_refuses_a_finetune_config(tmp_path):
    """A folder made before --finetune-config (no "finetune" in setup.json) holds runs fine-tuned without it."""
    (tmp_path / "kinematics").mkdir()  # passes the JIGSAWS folder check; the setup check comes before any data
    out = tmp_path / "out"
    (out / "sim-pretrained").mkdir(parents=True)
    setup = {"recipe": {"kin_center": "causal", "kin_noise": 0.2, "kin_scale": 0.2, "kin_offset": 0.2, "model": {}},
             "steps": 600, "pretrain_steps": 3000, "sim": None}
    (out / "setup.json").write_text(json.dumps(setup))
    config = tmp_path / "ft.json"
    config.write_text('{"freeze": ["extractors.kin"]}')
    proc = subprocess.run([sys.executable, "experiments/sim2real_jigsaws.py", "--jigsaws", str(tmp_path),
                           "--out", str(out), "--finetune-config", str(config)],
                          cwd=Path(__file__).parents[1], capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert 'holds runs of another setup (its finetune: {"finetune": {}})' in proc.stderr
    assert json.loads((out / "setup.json").read_text()) == setup  # left as it was


def test_the_sim2real_results_table_is_the_rendering_of_its_numbers(monkeypatch):
    """The committed co-training table is what the script writes from the committed results.json, and its
    gain rows are the right pairs: each model against scratch, then the co-trained ones against their controls."""
    root = Path(__file__).parents[1]
    monkeypatch.syspath_prepend(str(root / "experiments"))
    import sim2real_jigsaws as s2r

    models = ["scratch", "sim-pretrained", "co-trained", "scratch-long", "pretrained-co-trained"]
    assert s2r._pairs(models) == [(m, "scratch") for m in models[1:]] + [
        ("co-trained", "scratch-long"), ("pretrained-co-trained", "scratch-long"),
        ("pretrained-co-trained", "co-trained"), ("pretrained-co-trained", "sim-pretrained")]
    assert s2r._pairs(["scratch", "co-trained"]) == [("co-trained", "scratch")]  # a control only where it ran
    name = root / "experiments" / "results" / "sim2real_jigsaws-camera-users-cotrain"
    res = json.loads(name.with_suffix(".json").read_text())
    assert s2r._markdown(res).strip() == name.with_suffix(".md").read_text().strip()
    for label, by_seed in (("co-trained - scratch-long", ("co-trained", "scratch-long")),
                           ("sim-pretrained", ("sim-pretrained", "scratch"))):
        a, b = (res["per_seed_accuracy"]["by_users"][m]["1"] for m in by_seed)
        assert res["gains"][label]["by_users"]["1"][0] == pytest.approx(np.mean(np.subtract(a, b)), abs=0.01)


def test_same_vocabulary_keeps_the_head_and_freezing_holds(pretrained, tmp_path):
    data, pre = pretrained
    out = tmp_path / "ft"
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--freeze", "extractors.kin",
                 "--max-steps", "0", "--out", str(out), "--no-progress"]) == 0
    a, b = weights(pre), weights(out)
    assert all(torch.equal(a[k], b[k]) for k in a)  # step 0: exactly the pretrained weights
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--freeze", "extractors.kin",
                 "--max-steps", "10", "--out", str(out), "--no-progress"]) == 0
    c = weights(out)
    kin = [k for k in a if k.startswith("extractors.kin")]
    assert kin and all(torch.equal(a[k], c[k]) for k in kin)          # frozen
    assert any(not torch.equal(a[k], c[k]) for k in a if k.startswith("M."))  # the rest trains


def test_reinit_modules_start_as_a_fresh_run_and_the_rest_as_pretrained(pretrained, tmp_path, capsys):
    data, pre = pretrained
    out, fresh = tmp_path / "ft", tmp_path / "fresh"
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--reinit", "extractors.kin",
                 "--max-steps", "0", "--out", str(out), "--no-progress"]) == 0
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--reinit", "extractors.kin,M",
                 "--max-steps", "0", "--out", str(fresh), "--no-progress"]) == 0
    a, b, c = weights(pre), weights(out), weights(fresh)  # c: every P1 module afresh, a scratch start
    kin = [k for k in a if k.startswith("extractors.kin")]
    assert kin and all(torch.equal(b[k], c[k]) and not torch.equal(a[k], b[k]) for k in kin)
    assert all(torch.equal(a[k], b[k]) for k in a if k.startswith("M."))  # the rest: the pretrained weights
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--reinit", "extractor",
                 "--max-steps", "0", "--out", str(tmp_path / "bad"), "--no-progress"]) == 2
    assert "reinit: no P1 module ['extractor']; modules are ['M', 'extractors.kin']" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()  # refused before anything is written
    for name in ("reinit", "freeze"):
        with pytest.raises(ValueError, match=f"TrainConfig.{name} is set without init_from"):
            TrainConfig(**{name: ["M"]})


def test_a_reinitialised_estimator_keeps_its_fresh_read_out_under_a_head_map(pretrained, tmp_path):
    from stisenet.train import train

    data, pre = pretrained
    trials = list(open_dataset(data, split="train"))
    base = json.loads((pre / "config.json").read_text())["train"]
    mapped = {"0": [0, 1], "1": [2]}  # a non-empty map: rows averaged from the source head, unless M is fresh
    for name, reinit in (("fresh", ["extractors.kin", "M"]), ("mapped", ["extractors.kin"])):
        config = TrainConfig.from_dict({**base, "init_from": str(pre), "head_map": mapped, "reinit": reinit})
        train(config, trials, None, tmp_path / name, max_steps=0, progress=False)
    a, fresh, kept = weights(pre), weights(tmp_path / "fresh"), weights(tmp_path / "mapped")
    assert torch.allclose(kept["M.head.weight"][0], a["M.head.weight"][[0, 1]].mean(0))
    assert not torch.allclose(fresh["M.head.weight"][0], a["M.head.weight"][[0, 1]].mean(0))
    assert torch.equal(fresh["M.head.weight"][2:], kept["M.head.weight"][2:])  # unmapped rows: the same fresh start


def test_bad_finetune_calls(pretrained, tmp_path, capsys):
    data, pre = pretrained
    assert main(["finetune", "--pretrained", str(tmp_path), "--data", str(data), "--out", str(tmp_path / "x")]) == 2
    assert "not a training run" in capsys.readouterr().err
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--modalities", "vis",
                 "--out", str(tmp_path / "y")]) == 2
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--freeze", "nothing",
                 "--max-steps", "1", "--out", str(tmp_path / "z"), "--no-progress"]) == 2
    assert "freeze" in capsys.readouterr().err
    assert not any((tmp_path / d).exists() for d in "xyz")


def test_sim_pretrained_to_jigsaws_maps_the_read_out(pretrained, tmp_path, jigsaws_suturing):
    _, pre = pretrained
    out = tmp_path / "jig"
    assert main(["finetune", "--pretrained", str(pre), "--data", f"jigsaws:{jigsaws_suturing}", "--users", "B",
                 "--max-steps", "0", "--out", str(out), "--no-progress"]) == 0
    a, b = weights(pre), weights(out)
    w_src, w = a["M.head.weight"], b["M.head.weight"]
    assert w.shape[0] == 15 and w_src.shape[0] == 11
    # G3 (id 2) <- S3 and S4 (ids 2, 3); G6 (id 5) <- S7 and S9 (ids 6, 8)
    assert torch.allclose(w[2], w_src[[2, 3]].mean(0)) and torch.allclose(w[5], w_src[[6, 8]].mean(0))
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith("M.head"))
    assert main(["finetune", "--pretrained", str(pre), "--data", f"jigsaws:{jigsaws_suturing}", "--users", "B",
                 "--max-steps", "5", "--out", str(out), "--no-progress"]) == 0


def test_cotrain_mixes_relabelled_sim_trials_into_jigsaws(pretrained, tmp_path, jigsaws_suturing, capsys):
    data, _ = pretrained
    out = tmp_path / "co"
    assert main(["train", "--data", f"jigsaws:{jigsaws_suturing}", "--users", "B", "--variant", "na",
                 "--cotrain", str(data), "--real-share", "0.5", "--max-steps", "3", "--batch-size", "4",
                 "--config", str(_short_windows(tmp_path)), "--out", str(out), "--no-progress"]) == 0
    sim, real = list(open_dataset(data)), list(open_dataset(f"jigsaws:{jigsaws_suturing}", where={"surgeon": ["B"]}))
    mix, reached = cotraining_mix(real, sim, 0.5)
    r_real, r_sim = mix.count(real[0]), mix.count(sim[0])  # the short tiny sutures: the sim side repeated
    assert f"{len(real)} training trials ×{r_real} with {len(sim)} co-trained ones ×{r_sim}, real share" \
        in capsys.readouterr().out
    plan = json.loads((out / "train.config.json").read_text())
    assert plan["trials"]["train"] == [t.id for t in real] * r_real + [f"cotrain:{t.id}" for t in sim] * r_sim
    assert plan["cotrain"] == {"data": str(data), "real_share": 0.5, "trials": len(sim),
                               "reached": pytest.approx(reached, abs=1e-4),
                               "repeats": {"real": r_real, "cotrain": r_sim}}
    run = json.loads((out / "config.json").read_text())
    assert run["state_names"] == list(real[0].state_names)  # the gestures: the sim trials were relabelled


def _short_windows(tmp_path):
    path = tmp_path / "short.json"
    path.write_text(json.dumps({"model": {"t_obs": 10}}))
    return path


@pytest.mark.parametrize("verb, bad_share", [(["train", "--variant", "na", "--modalities", "kin"], "1.5"),
                                             (["evaluate", "--protocol", "kfold", "--k", "2", "--models", "na"], "0")])
def test_bad_cotrain_calls_write_nothing(pretrained, tmp_path, capsys, verb, bad_share):
    data, _ = pretrained
    for flags, message in ((["--real-share", "0.5"], "give --cotrain DATA"),
                           (["--cotrain", str(tmp_path / "none")], "--cotrain"),
                           (["--cotrain", str(data), "--real-share", bad_share], "in (0, 1)")):
        out = tmp_path / "run"
        assert main([verb[0], "--data", str(data), *verb[1:], "--max-steps", "1",
                     "--out", str(out), "--no-progress", *flags]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_evaluate_refuses_cotraining_it_cannot_do(pretrained, small_dataset, tmp_path, capsys):
    sim, _ = pretrained  # kinematics and events, no images
    knn = Path(__file__).resolve().parents[1] / "examples" / "byom" / "knn.py"
    listed = tmp_path / "listed.json"
    listed.write_text(json.dumps({"model": {"modalities": ["vis", "kin"]}}))
    for flags, message in ((["--models", "", "--model", f"{knn}:make"], "give --models too"),  # nothing would co-train
                           (["--models", "na", "--modalities", "kin,vis"], "co-trained trial cotrain:"),
                           (["--models", "na", "--config", str(listed)], "co-trained trial cotrain:"),
                           (["--models", "na,na:vis"], "co-trained trial cotrain:")):  # a row's own inputs
        out = tmp_path / "eval"
        assert main(["evaluate", "--data", str(small_dataset), "--protocol", "kfold", "--k", "2", "--settings",
                     "causal", "--max-steps", "1", "--cotrain", str(sim), "--out", str(out), "--no-progress",
                     *flags]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_evaluate_cotraining_over_seeds_defaults_to_the_inputs_both_offer(pretrained, small_dataset, tmp_path):
    sim, _ = pretrained  # small_dataset offers vis, kin and evt; the sim data kin and evt only
    out = tmp_path / "seeds"
    assert main(["evaluate", "--data", str(small_dataset), "--protocol", "kfold", "--k", "2", "--models", "na",
                 "--settings", "causal", "--max-steps", "1", "--config", str(_short_windows(tmp_path)),
                 "--val-fraction", "0.3", "--cotrain", str(sim), "--seeds", "0,1", "--out", str(out),
                 "--no-progress"]) == 0
    per_seed = [json.loads((out / f"seed-{s}" / "results.json").read_text())["cotrain"]["reached"] for s in (0, 1)]
    assert per_seed[0] != per_seed[1]  # each seed validates on other trials, so its mix differs
    result = json.loads((out / "results.json").read_text())
    assert result["cotrain"]["reached"] == [min(r[0] for r in per_seed), max(r[1] for r in per_seed)]
    assert "Co-training: every run trained beside" in (out / "results.md").read_text()
    run = json.loads((out / "seed-0" / "results.json").read_text())["runs"][0]["run"]
    assert json.loads((out / "seed-0" / run / "config.json").read_text())["train"]["model"]["modalities"] == ["kin", "evt"]


def test_cotraining_on_data_of_one_vocabulary_keeps_the_labels(pretrained, tmp_path):
    data, _ = pretrained
    trials = list(open_dataset(data))
    assert to_vocabulary(trials[0], list(trials[0].state_names)) is trials[0]
    out = tmp_path / "same"
    assert main(["train", "--data", str(data), "--variant", "na", "--modalities", "kin", "--max-steps", "2",
                 "--batch-size", "4", "--cotrain", str(data), "--out", str(out), "--no-progress"]) == 0
    plan = json.loads((out / "train.config.json").read_text())
    assert plan["cotrain"]["trials"] == len(trials) and 0 < plan["cotrain"]["reached"] < 1
    own = plan["trials"]["train"]
    assert [i for i in own if i.startswith("cotrain:")] == [f"cotrain:{t.id}" for t in trials]  # apart from --data's
    run = json.loads((out / "config.json").read_text())
    assert run["state_names"] == list(trials[0].state_names)


def test_evaluate_cotrains_inside_every_split(pretrained, small_dataset, tmp_path):
    from eval.protocols import hold_out_validation, make_splits

    from stisenet.plan import cotraining_trials

    sim, _ = pretrained  # co-trained beside small_dataset's 6 trials (3 of them train a fold, 1 validates)
    trials = list(open_dataset(small_dataset))
    extra = cotraining_trials(str(sim), list(trials[0].state_names), 0.8)
    assert [t.id for t in extra] == [f"cotrain:{t.id}" for t in open_dataset(sim)]
    out = tmp_path / "eval"
    assert main(["evaluate", "--data", str(small_dataset), "--protocol", "kfold", "--k", "2", "--models", "na",
                 "--settings", "causal", "--modalities", "kin", "--max-steps", "2", "--config",
                 str(_short_windows(tmp_path)), "--val-fraction", "0.3", "--cotrain", str(sim), "--real-share", "0.8",
                 "--out", str(out), "--no-progress"]) == 0
    result = json.loads((out / "results.json").read_text())
    reached = []
    for split in make_splits(trials, "kfold", k=2, seed=0):
        split, val_ids = hold_out_validation(split, 0.3, 0)  # as evaluate carves it, before the mix
        own = [t for t in trials if t.id in set(split.train_ids)]
        mix, share = cotraining_mix(own, extra, 0.8)
        reached.append(share)
        run = next(r for r in result["runs"] if r["split"] == split.name)
        plan = json.loads((out / run["run"] / "config.json").read_text())  # the run as it trained
        r_real, r_co = mix.count(own[0]), mix.count(extra[0])
        assert r_real > 1 and r_co == 1  # the split's own trials repeated to reach 0.8
        assert plan["trials"]["train"] == [t.id for t in own] * r_real + [t.id for t in extra] * r_co
        assert plan["trials"]["val"] == list(val_ids) and val_ids  # the split's own, no co-trained trial
    assert result["cotrain"] == {"data": str(sim), "real_share": 0.8, "trials": len(extra),
                                 "reached": [pytest.approx(min(reached), abs=1e-4), pytest.approx(max(reached), abs=1e-4)]}
    assert "Co-training: every run trained beside" in (out / "results.md").read_text()

