"""Streaming causal inference (one frame in, one state out) and long-chunk training.

Model-level tests run on tiny random tensors; run-level ones train a tiny kinematics+events model
for a few updates on the synthetic trials of test_stisenet_training.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from stisenet.baselines import Baseline
from stisenet.config import StiseNetConfig
from stisenet.losses import stisenet_losses
from stisenet.run import load_run
from stisenet.runconfig import ResolvedRun, TrainConfig, config_differences
from stisenet.train import build_model, train
from stisenet.windows import InputSpec, WindowDataset, pad_windows
from test_stisenet_training import log_lines, synthetic_trial, tiny_config, train_config, trials, weights

torch.set_num_threads(1)

B, K, E, S = 2, 6, 2, 16


def small(**overrides) -> StiseNetConfig:
    sizes = dict(image_size=S, vis_width=4, vis_depth=2, t_obs=5, kin_dim=K, evt_dim=E, n_vis=6, n_kin=6, n_evt=4,
                 e1_dim=8, e2_dim=8, m_hidden=8, d_hidden=8, n_classes=3, n_techniques=2)
    return StiseNetConfig(**(sizes | overrides))


def frames(T: int, seed: int = 0, modalities=("vis", "kin", "evt")) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    batch = {"vis": torch.rand(B, T, 4, S, S, generator=g), "kin": torch.randn(B, T, K, generator=g),
             "evt": torch.randint(0, 2, (B, T, E), generator=g).float()}
    return {m: batch[m] for m in modalities}


def stepped(model, batch: dict[str, torch.Tensor]) -> tuple[list[dict], list]:
    """Every frame's outputs and the state after it, fed one frame at a time from init_state."""
    T = next(iter(batch.values())).shape[1]
    state, outs, states = model.init_state(B), [], []
    with torch.no_grad():
        for t in range(T):
            out, state = model.step({k: v[:, t] for k, v in batch.items()}, state)
            outs.append(out)
            states.append(state)
    return outs, states


def leaves(state) -> list[torch.Tensor]:
    """The tensors of a nested state (dicts, tuples, lists), in a fixed order."""
    if isinstance(state, torch.Tensor):
        return [state]
    items = state.values() if isinstance(state, dict) else state
    return [t for item in items for t in leaves(item)]


MODELS = [("stisenet", ("vis", "kin", "evt")), ("no", ("kin",)), ("na", ("kin", "evt")), ("lstm", ("kin",)),
          ("tcn", ("kin",))]


# the stateful API ----------------------------------------------------------------------------------

@pytest.mark.parametrize("variant, modalities", MODELS)
def test_step_by_step_equals_the_full_forward(variant, modalities):
    torch.manual_seed(0)
    model = build_model(small(variant=variant, modalities=modalities)).eval()
    batch = frames(13, modalities=modalities)  # longer than t_obs: the history is a sliding window
    with torch.no_grad():
        full = model(batch)
        first, state = model.stream({k: v[:, :6] for k, v in batch.items()})  # in two chunks
        second, _ = model.stream({k: v[:, 6:] for k, v in batch.items()}, state)
    outs, _ = stepped(model, batch)
    assert set(outs[0]) == set(full)
    for key, value in full.items():
        torch.testing.assert_close(torch.stack([o[key] for o in outs], dim=1), value, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(torch.cat([first[key], second[key]], dim=1), value, atol=1e-5, rtol=1e-5)


def test_streaming_cached_visual_features_equals_images():
    torch.manual_seed(0)
    model = build_model(small()).eval()
    batch = frames(7)
    with torch.no_grad():
        features = model.frame_features(batch["vis"].flatten(0, 1)).unflatten(0, (B, 7))
        cached, _ = stepped(model, {"vis_features": features, "kin": batch["kin"], "evt": batch["evt"]})
    images, _ = stepped(model, batch)
    for a, b in zip(cached, images):
        torch.testing.assert_close(a["logits"], b["logits"], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("variant, modalities", MODELS)
def test_output_and_state_at_t_ignore_later_frames(variant, modalities):
    torch.manual_seed(0)
    model = build_model(small(variant=variant, modalities=modalities)).eval()
    batch, t = frames(10, modalities=modalities), 4
    changed = {k: torch.cat([v[:, :t + 1], torch.rand_like(v[:, t + 1:]) * 3 - 1], dim=1) for k, v in batch.items()}
    (outs, states), (outs2, states2) = stepped(model, batch), stepped(model, changed)
    for s in range(t + 1):
        assert all(torch.equal(outs[s][k], outs2[s][k]) for k in outs[s])
        assert all(torch.equal(a, b) for a, b in zip(leaves(states[s]), leaves(states2[s])))
    assert not torch.allclose(outs[t + 1]["logits"], outs2[t + 1]["logits"])


def test_history_holds_the_last_t_obs_minus_1_frames():
    model = build_model(small(modalities=("kin",), variant="na")).eval()
    batch = frames(9, modalities=("kin",))
    _, states = stepped(model, batch)
    assert torch.equal(states[0]["kin"]["history"], batch["kin"][:, :1].expand(B, 4, K))  # the first frame, repeated
    assert torch.equal(states[8]["kin"]["history"], batch["kin"][:, 5:9])


def test_stream_mode_needs_a_causal_model():
    with pytest.raises(ValueError, match=r"^StiseNetConfig\.inference is 'stream' with causal=False .*; ") as err:
        small(causal=False, inference="stream")
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"^StiseNetConfig\.inference is 'online'; use one of"):
        small(inference="online")
    assert StiseNetConfig.from_dict(json.loads(json.dumps(small(inference="stream").to_dict()))).inference == "stream"
    for model in (build_model(small(causal=False)), Baseline(small(causal=False, variant="tcn", modalities=("kin",)))):
        with pytest.raises(ValueError, match="streaming needs a causal model"):
            model.step({"kin": torch.zeros(B, K), "evt": torch.zeros(B, E), "vis": torch.zeros(B, 4, S, S)})
        with pytest.raises(ValueError, match="streaming needs a causal model"):
            model.init_state(B)


# whole trials in both modes ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def causal_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("stream")
    train(train_config(), trials(range(2), n_frames=120), None, run, max_steps=4, progress=False)
    return run


def test_stream_over_one_window_equals_the_windowed_result(causal_run):
    run = load_run(causal_run)
    trial = synthetic_trial(60, n_frames=24)  # 8 model frames at 10 Hz: exactly one t_obs window
    assert run.model.config.t_obs == 8 and len(run.spec.encode(trial)["state"]) == 8
    window, stream = run.trial_outputs(trial, mode="window"), run.trial_outputs(trial, mode="stream")
    for key in ("logits", "e1", "e2"):
        torch.testing.assert_close(stream[key], window[key], atol=1e-5, rtol=1e-5)
    assert run.resolve_mode() == "window"  # the run's own mode, the default


def test_stream_mode_reads_the_whole_past_frame_by_frame(causal_run):
    run = load_run(causal_run)
    trial = synthetic_trial(61, n_frames=150)  # 50 model frames
    stream = run.trial_logits(trial, mode="stream")
    window = run.trial_logits(trial, mode="window")
    torch.testing.assert_close(stream[:24], window[:24], atol=1e-5, rtol=1e-5)  # the first window: same frames seen
    assert not torch.allclose(stream[30:], window[30:], atol=1e-3)  # later, the stream has seen more
    inputs = {k: torch.from_numpy(v) for k, v in run.spec.encode(trial).items() if k in ("kin", "evt")}
    state, logits = None, []
    for t in range(50):  # the real-time use: one model frame in, its logits out
        out, state = run.step({k: v[t:t + 1] for k, v in inputs.items()}, state)
        logits.append(out[0])
    at_model_rate = run.trial_outputs(trial, ("logits",), mode="stream", model_rate=True)["logits"]
    torch.testing.assert_close(torch.stack(logits), at_model_rate, atol=1e-5, rtol=1e-5)
    assert run.predict_trial(trial, mode="stream").shape == (150,)


def test_a_stream_run_streams_by_default_and_modes_are_checked(tmp_path, causal_run):
    config = train_config(model=tiny_config(inference="stream"))
    train(config, trials(range(2), n_frames=120), None, tmp_path, max_steps=0, progress=False)
    run, trial = load_run(tmp_path), synthetic_trial(62, n_frames=90)
    assert torch.equal(run.trial_logits(trial), run.trial_logits(trial, mode="stream"))
    with pytest.raises(ValueError, match=r"inference mode 'online': use one of"):
        run.trial_logits(trial, mode="online")
    train(train_config(model=tiny_config(causal=False)), trials(range(2), n_frames=120), None, tmp_path / "nc",
          max_steps=0, progress=False)
    with pytest.raises(ValueError, match="streaming needs a causal model"):
        load_run(tmp_path / "nc").predict_trial(trial, mode="stream")


def test_blanked_inputs_are_zero_after_normalisation_and_checked(causal_run):
    from eval.predictor import RunPredictor

    run = load_run(causal_run)
    a, b = synthetic_trial(63, n_frames=90), synthetic_trial(64, n_frames=90)
    both = ("kin", "evt")
    blanked = run.trial_outputs(a, ("logits",), blank=both)["logits"]
    # nothing of the trial is left, so another trial of the same length gives the same logits
    torch.testing.assert_close(run.trial_outputs(b, ("logits",), blank=both)["logits"], blanked)
    seq = run.spec.encode(a)
    n = len(seq["state"])
    zeros = {k: torch.zeros(seq[k].shape) for k in both}  # the model's inputs, after normalisation
    torch.testing.assert_close(run._windowed(zeros, n, ("logits",), 64)["logits"],
                               run.trial_outputs(a, ("logits",), blank=both, model_rate=True)["logits"])
    streamed = run.model.stream({k: v[None] for k, v in zeros.items()})[0]["logits"][0]  # (n, C), zero inputs
    torch.testing.assert_close(run.trial_outputs(a, ("logits",), blank=both, model_rate=True, mode="stream")["logits"],
                               streamed)
    assert not torch.allclose(run.trial_outputs(a, ("logits",), blank=("evt",))["logits"], run.trial_logits(a))
    with pytest.raises(ValueError, match=r"cannot blank \['vis'\]: the run reads \['kin', 'evt'\]"):
        run.trial_outputs(a, blank=("vis",))
    with pytest.raises(ValueError, match=r"blank='kin' is a string: pass a tuple of modalities, e.g. \('kin',\)"):
        run.trial_outputs(a, blank="kin")
    with pytest.raises(ValueError, match=r"cannot blank \['vis'\]"):
        RunPredictor(run, blank=("vis",))
    logits = RunPredictor(run, blank=both).predict(a)
    np.testing.assert_allclose(logits, blanked.numpy(), atol=1e-6)


# long-chunk training -----------------------------------------------------------------------------

def test_short_trials_are_whole_windows_padded_in_their_batch():
    data = [synthetic_trial(70, n_frames=60), synthetic_trial(71, n_frames=150)]  # 20 and 50 model frames
    spec = InputSpec.fit(tiny_config(), data)
    assert [s for _, s in WindowDataset(data, spec, t_obs=30, stride=10).index] == [0, 10, 20]  # the short one dropped
    dataset = WindowDataset(data, spec, t_obs=30, stride=10, keep_short=True)
    assert dataset.index == [(0, 0), (1, 0), (1, 10), (1, 20)]
    batch = pad_windows([dataset[0], dataset[1]])
    assert batch["kin"].shape == (2, 30, 26) and batch["state"].shape == (2, 30) and batch["technique"].shape == (2,)
    assert batch["valid"].tolist() == [[True] * 20 + [False] * 10, [True] * 30]
    assert torch.equal(batch["state"][0, 20:], torch.full((10,), -1)) and not batch["kin"][0, 20:].any()
    assert torch.equal(batch["kin"][0, :20], dataset[0]["kin"])


def test_padding_changes_no_loss_term():
    torch.manual_seed(0)
    model = build_model(small(modalities=("kin", "evt"))).eval()  # eval: no dropout, the same codes twice
    g = torch.Generator().manual_seed(3)
    items = [{"kin": torch.randn(n, K, generator=g), "evt": torch.zeros(n, E), "state": torch.randint(0, 3, (n,), generator=g),
              "technique": torch.tensor(i), "trial": torch.tensor(i)} for i, n in enumerate((9, 6))]
    tight = pad_windows(items)  # (2, 9): the second window padded by 3 frames
    more = 5  # the same windows padded by 5 more frames, of garbage inputs
    loose = {k: torch.cat([v, torch.rand(2, more, *v.shape[2:], generator=g) * 9 - 3], dim=1) for k, v in tight.items()
             if k in ("kin", "evt")}
    loose |= {"state": torch.cat([tight["state"], torch.full((2, more), -1)], dim=1), "technique": tight["technique"],
              "valid": torch.cat([tight["valid"], torch.zeros(2, more, dtype=torch.bool)], dim=1)}
    first = {k: v[:1] for k, v in tight.items()}  # the 9-frame window alone: no padding
    plain = {k: v for k, v in first.items() if k != "valid"}
    with torch.no_grad():
        a, b = (stisenet_losses(model(x), x, model.config) for x in (tight, loose))
        masked, unmasked = (stisenet_losses(model(x), x, model.config) for x in (first, plain))
    for term in ("loss_m", "loss_r", "loss_f1", "loss_f2", "loss_d", "adv_d"):  # adv_f*: random targets
        torch.testing.assert_close(a[term], b[term], atol=1e-6, rtol=1e-5)  # the padding is not read
        torch.testing.assert_close(masked[term], unmasked[term], atol=1e-6, rtol=1e-5)  # all valid: as without


def test_long_chunk_training_runs_and_resumes_exactly(tmp_path):
    data = [synthetic_trial(80, n_frames=60), *trials(range(2), n_frames=150)]  # 20, 50, 50 model frames
    config = train_config(model=tiny_config(psi=0.4, p2_steps=2), chunk_length=30, stride=10, batch_size=3,
                          keep_checkpoints=True, ckpt_every=4)
    straight = weights(train(config, data, data[1:], tmp_path / "straight", max_steps=9, progress=False))
    train(config, data, data[1:], tmp_path / "split", max_steps=5, progress=False)
    resumed = weights(train(config, data, data[1:], tmp_path / "split", max_steps=9, progress=False))
    lines = log_lines(tmp_path / "straight")
    assert log_lines(tmp_path / "split") == lines and len(lines) == 9
    assert [line["epoch"] for line in lines] == [0, 0, 0, 1, 1, 1, 2, 2, 2]  # 7 windows a epoch: 3 batches
    assert all(np.isfinite(line["loss_p1"]) for line in lines if line["phase"] == "p1")
    assert all(torch.equal(resumed[k], straight[k]) for k in straight)
    assert log_lines(tmp_path / "straight", "val.jsonl")[-1]["step"] == 9
    stored = json.loads((tmp_path / "straight" / "config.json").read_text())
    assert stored["train"]["chunk_length"] == 30 and stored["train"]["model"]["t_obs"] == 8


def test_chunk_length_is_checked():
    assert TrainConfig().chunk_length is None
    with pytest.raises(ValueError, match=r"^TrainConfig\.chunk_length is 4; use an integer >= model\.t_obs \(8\)"):
        train_config(chunk_length=4)
    with pytest.raises(ValueError, match=r"^TrainConfig\.chunk_length is set for a bidirectional model"):
        train_config(model=tiny_config(causal=False), chunk_length=40)


def test_runs_written_before_the_new_fields_are_the_same_run():
    data = trials(range(2), n_frames=60)
    current = ResolvedRun.from_data(train_config(), data, [], 1).to_dict()
    stored = json.loads(json.dumps(current))
    del stored["train"]["chunk_length"], stored["train"]["model"]["inference"]
    assert config_differences(stored, current) == []
    changed = ResolvedRun.from_data(dataclasses.replace(train_config(), chunk_length=20), data, [], 1).to_dict()
    assert config_differences(stored, changed) == ["train.chunk_length"]
