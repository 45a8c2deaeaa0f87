"""Training-time augmentation of the kinematic features (TrainConfig kin_noise, kin_scale, kin_offset) and the blanking of whole windows (kin_dropout)."""

import dataclasses

import pytest
import torch

from stisenet.runconfig import TrainConfig
from stisenet.train import augment_kinematics, blank_windows, train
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


@pytest.mark.parametrize("modalities, n_frames, fields", [
    ("kin", 150, {"kin_noise": 0.3, "kin_scale": 0.2, "kin_offset": 0.2}),  # the augmentation
    (("vis", "kin"), 60, {"kin_dropout": 0.5})])  # blanked kinematics, on a fused model
def test_augmented_training_differs_from_plain_and_resumes_exactly(tmp_path, modalities, n_frames, fields):
    data = trials(range(2), n_frames=n_frames, images="vis" in modalities)
    plain = train_config(model=tiny_config(modalities=modalities, variant="na"), ckpt_every=3)
    aug = dataclasses.replace(plain, **fields)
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


def test_blanked_windows_drop_kinematics_and_events_together_and_only_from_their_generator():
    batch = {"kin": torch.randn(64, 5, 3), "evt": torch.ones(64, 5, 2), "vis": torch.randn(64, 5, 4),
             "state": torch.zeros(64, 5, dtype=torch.long)}
    state = torch.get_rng_state()
    out = blank_windows(batch, 0.25, ("kin", "evt"), torch.Generator().manual_seed(1))
    assert torch.equal(torch.get_rng_state(), state)  # no global draw
    keep = torch.rand(64, generator=torch.Generator().manual_seed(1)) >= 0.25  # one draw a window, as by hand
    for key in ("kin", "evt"):
        assert torch.equal(out[key][keep], batch[key][keep]) and not out[key][~keep].any()
    assert 0 < (~keep).sum() < 64 and out["vis"] is batch["vis"] and out["state"] is batch["state"]
    assert blank_windows({"vis": batch["vis"]}, 0.5, ("kin", "evt"), torch.Generator()) == {"vis": batch["vis"]}


def test_kin_dropout_is_refused_where_nothing_reads_images_and_dropped_by_rows_of_one_input():
    from eval.evaluate import model_config

    with pytest.raises(ValueError, match=r"TrainConfig.kin_dropout is 0.5 for a model reading kin\+evt.*vis and kin"):
        TrainConfig(model=tiny_config(), kin_dropout=0.5)
    for value in (1.0, -0.1, True):
        with pytest.raises(ValueError, match=r"TrainConfig.kin_dropout is .*use a probability in \[0, 1\)"):
            TrainConfig(model=tiny_config(modalities=("vis", "kin")), kin_dropout=value)
    base = TrainConfig(model=tiny_config(modalities=("vis", "kin", "evt")), kin_dropout=0.5)
    assert model_config(base, "na", True, True).kin_dropout == 0.5
    assert model_config(base, "na:vis", True, True).kin_dropout == 0.0
    assert model_config(base, "na:kin+evt", True, True).kin_dropout == 0.0
    assert model_config(base, "lstm", True, True).kin_dropout == 0.0


def test_doctests():
    import doctest

    import stisenet.train

    assert doctest.testmod(stisenet.train, raise_on_error=False).failed == 0
