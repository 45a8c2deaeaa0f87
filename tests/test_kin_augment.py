"""Training-time augmentation of the kinematic features (TrainConfig kin_noise, kin_scale, kin_offset)."""

import dataclasses

import pytest
import torch

from stisenet.runconfig import TrainConfig
from stisenet.train import augment_kinematics, train
from tests.test_stisenet_training import log_lines, tiny_config, train_config, trials, weights


def test_augmentation_by_hand_and_only_from_its_generator():
    kin = torch.arange(12, dtype=torch.float32).reshape(1, 4, 3)
    g = torch.Generator().manual_seed(3)
    draws = torch.randn(1, 1, 3, generator=g), torch.randn(1, 1, 3, generator=g), torch.randn(1, 4, 3, generator=g)
    out = augment_kinematics(kin, noise=0.1, scale=0.2, offset=0.3, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(out, kin * (1 + 0.2 * draws[0]) + 0.3 * draws[1] + 0.1 * draws[2])
    state = torch.get_rng_state()
    again = augment_kinematics(kin, noise=0.1, scale=0.2, offset=0.3, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again, out) and torch.equal(torch.get_rng_state(), state)  # the global RNG is untouched
    assert torch.equal(kin, torch.arange(12, dtype=torch.float32).reshape(1, 4, 3))  # the input is not modified


def test_augmented_training_differs_from_plain_and_resumes_exactly(tmp_path):
    data = trials(range(2), n_frames=150)
    plain = train_config(model=tiny_config(modalities="kin", variant="na"), ckpt_every=3)
    aug = dataclasses.replace(plain, kin_noise=0.3, kin_scale=0.2, kin_offset=0.2)
    base = weights(train(plain, data, None, tmp_path / "plain", max_steps=6, progress=False))
    straight = weights(train(aug, data, None, tmp_path / "straight", max_steps=6, progress=False))
    assert any(not torch.equal(base[k], straight[k]) for k in base)
    train(aug, data, None, tmp_path / "split", max_steps=3, progress=False)
    resumed = weights(train(aug, data, None, tmp_path / "split", max_steps=6, progress=False))
    assert all(torch.equal(resumed[k], straight[k]) for k in straight)
    assert log_lines(tmp_path / "split") == log_lines(tmp_path / "straight")


def test_bad_augmentation_values_are_named():
    assert TrainConfig.from_dict(TrainConfig(kin_noise=0.1).to_dict()).kin_noise == 0.1
    for name, value in (("kin_noise", -0.1), ("kin_scale", "big"), ("kin_offset", True)):
        with pytest.raises(ValueError, match=rf"TrainConfig.{name} is .*use a standard deviation in z units"):
            TrainConfig(**{name: value})
