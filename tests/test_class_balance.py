"""The class-balanced state loss (TrainConfig class_balance): weights, the weighted mean, training."""

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from stisenet.losses import class_weights, masked_cross_entropy
from stisenet.runconfig import ResolvedRun, TrainConfig
from stisenet.train import train
from stisenet.windows import WindowDataset
from tests.test_stisenet_training import log_lines, tiny_config, train_config, trials, weights


def test_weights_and_the_weighted_mean_by_hand():
    # 30 frames of class 0, 10 of class 1, none of class 2: N / (C n_c) with C = 2 classes seen
    torch.testing.assert_close(class_weights(torch.tensor([30, 10, 0]), 1.0), torch.tensor([40 / 60, 40 / 20, 1.0]))
    torch.testing.assert_close(class_weights(torch.tensor([30, 10, 0]), 0.5),
                               torch.tensor([(2 / 3) ** 0.5, 2 ** 0.5, 1.0]))
    assert torch.equal(class_weights(torch.tensor([5, 0, 7]), 0.0), torch.ones(3))
    logits = torch.tensor([[[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0], [1.0, 1.0, 1.0]]])  # (1, 4, 3)
    target = torch.tensor([[0, 1, -1, 1]])
    w = torch.tensor([0.5, 2.0, 1.0])
    per_frame = -logits[0].log_softmax(-1)[[0, 1, 3], [0, 1, 1]]  # the labelled frames' terms
    expected = (0.5 * per_frame[0] + 2.0 * per_frame[1] + 2.0 * per_frame[2]) / (0.5 + 2.0 + 2.0)
    torch.testing.assert_close(masked_cross_entropy(logits, target, w), expected)
    torch.testing.assert_close(masked_cross_entropy(logits, target, w),
                               F.cross_entropy(logits[0], target[0], weight=w, ignore_index=-1))
    torch.testing.assert_close(masked_cross_entropy(logits, target), per_frame.mean())
    assert float(masked_cross_entropy(logits, torch.full((1, 4), -1), w)) == 0.0  # nothing labelled


def test_state_counts_count_each_frame_once_not_per_window():
    data = trials(range(2), n_frames=150)
    cfg = train_config(model=tiny_config(modalities="kin", variant="na"))
    resolved = ResolvedRun.from_data(cfg, data, [], 1)
    dataset = WindowDataset(data, resolved.spec, t_obs=8, stride=2)  # windows overlap 4x
    states = torch.cat([torch.from_numpy(resolved.spec.encode(t, images=False)["state"]) for t in data])
    expected = torch.bincount(states[states >= 0], minlength=cfg.model.n_classes)
    assert torch.equal(dataset.state_counts(cfg.model.n_classes), expected)
    assert int(expected.sum()) == int((states >= 0).sum()) and int((expected > 0).sum()) > 1


@pytest.mark.parametrize("variant", ["na", "stisenet"])
def test_balanced_training_weights_the_state_loss_and_resumes_exactly(tmp_path, variant):
    data = trials(range(2), n_frames=150)
    plain = train_config(model=tiny_config(variant=variant), ckpt_every=3)
    balanced = dataclasses.replace(plain, class_balance=1.0)
    train(plain, data, None, tmp_path / "plain", max_steps=6, progress=False)
    straight = weights(train(balanced, data, None, tmp_path / "straight", max_steps=6, progress=False))
    first_plain, first_balanced = log_lines(tmp_path / "plain")[0], log_lines(tmp_path / "straight")[0]
    # the same initial weights and first batch: only the weighting differs
    assert first_balanced["loss_m"] != pytest.approx(first_plain["loss_m"], rel=1e-4)
    train(balanced, data, None, tmp_path / "split", max_steps=3, progress=False)
    resumed = weights(train(balanced, data, None, tmp_path / "split", max_steps=6, progress=False))
    assert all(torch.equal(resumed[k], straight[k]) for k in straight)


def test_bad_class_balance_is_named():
    assert TrainConfig.from_dict(TrainConfig(class_balance=0.5).to_dict()).class_balance == 0.5
    for value in (-0.1, 1.5, "yes", True):
        with pytest.raises(ValueError, match=r"TrainConfig.class_balance is .*use an exponent in \[0, 1\]"):
            TrainConfig(class_balance=value)


def test_a_trial_too_short_for_a_window_is_not_counted():
    data = trials(range(2), n_frames=150) + trials([5], n_frames=15)  # 5 model frames: no 8-frame window
    cfg = train_config(model=tiny_config(modalities="kin", variant="na"))
    resolved = ResolvedRun.from_data(cfg, data, [], 1)
    with_short = WindowDataset(data, resolved.spec, t_obs=8, stride=2)
    without = WindowDataset(data[:2], resolved.spec, t_obs=8, stride=2)
    assert torch.equal(with_short.state_counts(cfg.model.n_classes), without.state_counts(cfg.model.n_classes))
