"""Windows, training, exact resume, run loading and DDP of StiseNet, on small synthetic Trials.

The synthetic trials follow the JIGSAWS kinematics layout at 30 Hz; their state is readable from
``psm_left.pos_x`` (a clear function of the kinematics), so a tiny model must beat chance on
held-out trials. The JIGSAWS smoke test reads the sample through conftest's
``jigsaws_suturing`` fixture and skips when it is absent.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.metrics import frame_accuracy
from stisenet.config import RECIPES, StiseNetConfig
from stisenet.jigsaws import KINEMATICS_COLUMNS
from stisenet.run import load_run
from stisenet.train import TrainConfig, VisualFeatureStiseNet, load_checkpoint, train
from stisenet.trial import Trial
from stisenet.unet import UNet, to_paper_classes
from stisenet.windows import (
    MANIPULATOR_FIELDS,
    PSM_BLOCKS,
    InputSpec,
    Normalizer,
    WindowDataset,
    compute_visual_features,
    kinematic_features,
    model_frame_of,
    resample_indices,
    rotation_to_euler,
    technique_ids,
    technique_vocabulary,
)

torch.set_num_threads(1)

COLUMNS = [f"{arm}.{f}" for arm in PSM_BLOCKS for f in MANIPULATOR_FIELDS] + ["psm_left.q.insertion", "ecm.pos_x"]
STATES = ["S1", "S2", "S3"]
EVENTS = ["camera_follow", "clutch"]
IMAGE = 16  # model image side in the tests


def euler_to_rotation(angles: np.ndarray) -> np.ndarray:
    """(..., 3) roll, pitch, yaw -> (..., 3, 3) Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    r, p, y = (angles[..., i] for i in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def synthetic_trial(seed: int, *, n_frames: int = 240, fps: float = 30.0, technique: str | None = "a",
                    images: bool = False, image_side: int = IMAGE) -> Trial:
    """A trial whose state (3 classes, segments of 1-3 s) is readable from psm_left.pos_x."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(30, 90, size=n_frames // 30 + 1)
    state = np.repeat(rng.integers(0, len(STATES), size=len(lengths)), lengths)[:n_frames].astype(np.int64)
    state[:4] = -1  # unlabeled lead-in, as in JIGSAWS
    kin = rng.normal(0.0, 1.0, (n_frames, len(COLUMNS)))
    for arm in PSM_BLOCKS:
        rot = euler_to_rotation(rng.uniform(-1.0, 1.0, (n_frames, 3))).reshape(n_frames, 9)
        kin[:, [COLUMNS.index(f"{arm}.rot_{r}{c}") for r in (1, 2, 3) for c in (1, 2, 3)]] = rot
    kin[:, COLUMNS.index("psm_left.pos_x")] = np.maximum(state, 0) + rng.normal(0.0, 0.15, n_frames)
    rgb = rng.integers(0, 256, (n_frames, image_side, image_side, 3), dtype=np.uint8)
    mask = rng.integers(0, 6, (n_frames, image_side, image_side), dtype=np.uint8)
    return Trial(
        id=f"trial{seed:03d}", kinematics=kin.astype(np.float32), state=state,
        events=(rng.random((n_frames, len(EVENTS))) < 0.1).astype(np.uint8),
        meta={"surgeon": f"U{seed % 3}", "technique": technique, "fps": fps},
        kinematics_columns=list(COLUMNS), state_names=list(STATES), event_names=list(EVENTS),
        rgb_loader=(lambda: rgb) if images else None, mask_loader=(lambda: mask) if images else None,
    )


def trials(seeds, **kwargs) -> list[Trial]:
    return [synthetic_trial(s, technique="ab"[s % 2], **kwargs) for s in seeds]


def tiny_config(**model_overrides) -> StiseNetConfig:
    """A tiny model with the paper's adversarial recipe (1:5 alternation), which these tests count on."""
    sizes = dict(t_obs=8, image_size=IMAGE, vis_width=4, vis_depth=2, n_vis=6, n_kin=8, n_evt=4, e1_dim=8, e2_dim=8,
                 m_hidden=8, d_hidden=8, modalities=("kin", "evt"), n_techniques=2, lr=1e-2)
    return StiseNetConfig(**(sizes | RECIPES["paper"] | model_overrides))


def train_config(**overrides) -> TrainConfig:
    model = overrides.pop("model", tiny_config())
    return TrainConfig(**({"model": model, "batch_size": 8, "stride": 4, "ckpt_every": 1000} | overrides))


def weights(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}


def log_lines(run: Path, name: str = "log.jsonl") -> list[dict]:
    return [json.loads(line) for line in (run / name).read_text().splitlines()]


# (a) windows ------------------------------------------------------------------------------------

def test_resampling_30_hz_to_10_hz_takes_every_third_frame_and_its_label():
    trial = synthetic_trial(0, n_frames=100)
    trial.kinematics[:, COLUMNS.index("psm_right.pos_y")] = np.arange(100)  # a frame counter
    assert resample_indices(100, 30.0, 10.0).tolist() == list(range(0, 100, 3))
    assert resample_indices(11, 25.0, 10.0).tolist() == [0, 3, 5, 8, 10]  # nearest, halves up
    assert model_frame_of(100, 30.0, 10.0).tolist() == [i // 3 for i in range(100)]

    spec = InputSpec.fit(tiny_config(), [trial])
    column = spec.kin_features.index("psm_right.pos_y")
    data = WindowDataset([trial], spec, t_obs=8, stride=5)
    # 34 model frames: windows every 5, and one more that ends at the last frame
    assert [start for _, start in data.index] == [0, 5, 10, 15, 20, 25, 26]
    for i, (_, start) in enumerate(data.index):
        item = data[i]
        source = 3 * np.arange(start, start + 8)
        kin = item["kin"][:, column] * spec.normalizer.std[column] + spec.normalizer.mean[column]
        np.testing.assert_allclose(kin.numpy(), source, atol=1e-4)
        assert torch.equal(item["state"], torch.from_numpy(trial.state[source]))
        assert torch.equal(item["evt"], torch.from_numpy(trial.events[source].astype(np.float32)))
        assert item["kin"].dtype == torch.float32 and item["state"].dtype == torch.int64
        assert item["technique"].shape == () and item["trial"] == 0


def test_normalizer_stats_come_from_the_training_trials_only():
    train_set, held_out = trials(range(3)), trials([10])
    held_out[0].kinematics[:] += 100.0
    spec = InputSpec.fit(tiny_config(), train_set)
    features = np.concatenate([
        kinematic_features(t.kinematics[resample_indices(t.n_frames, 30.0, 10.0)], t.kinematics_columns)[0]
        for t in train_set])
    np.testing.assert_allclose(spec.normalizer.mean, features.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(spec.normalizer.std, features.std(0), rtol=1e-5)
    normalised = np.concatenate([spec.kinematics(t)[0] for t in train_set])
    np.testing.assert_allclose(normalised.mean(0), 0, atol=1e-4)
    assert spec.kinematics(held_out[0])[0][:, 0].mean() > 10  # a shifted trial stays shifted
    again = Normalizer.from_dict(json.loads(json.dumps(spec.normalizer.to_dict())))
    assert np.array_equal(again.mean, spec.normalizer.mean) and np.array_equal(again.std, spec.normalizer.std)


def test_technique_labels_from_ground_truth_or_clusters():
    train_set = [synthetic_trial(0, technique="zigzag"), synthetic_trial(1, technique="left_right"),
                 synthetic_trial(2, technique=None)]
    other = [synthetic_trial(3, technique="vertical"), synthetic_trial(4, technique="zigzag")]
    vocabulary = technique_vocabulary(train_set)
    assert vocabulary == ["left_right", "zigzag"]
    assert technique_ids(train_set, vocabulary=vocabulary) == [1, 0, -1]
    assert technique_ids(other, vocabulary=vocabulary) == [-1, 1]  # unseen technique: unknown
    clusters = {"trial000": 2, "trial002": 0}
    assert technique_ids(train_set, vocabulary=vocabulary, clusters=clusters) == [2, -1, 0]
    data = WindowDataset(train_set, InputSpec.fit(tiny_config(), train_set), t_obs=8, stride=8,
                         techniques=technique_ids(train_set, clusters=clusters))
    assert {int(data[i]["trial"]): int(data[i]["technique"]) for i in range(len(data))} == {0: 2, 1: -1, 2: 0}


def test_kinematic_features_position_euler_velocities_gripper():
    angles = np.random.default_rng(0).uniform([-3, -1.5, -3], [3, 1.5, 3], (50, 3))
    np.testing.assert_allclose(rotation_to_euler(euler_to_rotation(angles)), angles, atol=1e-9)

    trial = synthetic_trial(0, n_frames=10)
    features, names = kinematic_features(trial.kinematics, COLUMNS)
    assert features.shape == (10, 26) and features.dtype == np.float32
    assert names[:7] == ["psm_left.pos_x", "psm_left.pos_y", "psm_left.pos_z", "psm_left.roll", "psm_left.pitch",
                         "psm_left.yaw", "psm_left.vel_x"]
    assert names[12] == "psm_left.gripper_angle" and names[13] == "psm_right.pos_x"
    for name in ("psm_right.vel_z", "psm_right.angvel_y", "psm_right.gripper_angle"):
        np.testing.assert_array_equal(features[:, names.index(name)], trial.kinematics[:, COLUMNS.index(name)])
    rot = trial.kinematics[:, [COLUMNS.index(f"psm_right.rot_{r}{c}") for r in (1, 2, 3) for c in (1, 2, 3)]]
    np.testing.assert_allclose(features[:, 16:19], rotation_to_euler(rot.reshape(-1, 3, 3)), atol=1e-6)

    jigsaws = np.zeros((4, 76), np.float32)
    jigsaws[:, [KINEMATICS_COLUMNS.index(f"{m}.rot_{i}{i}") for m in ("mtm_left", "mtm_right", "psm_left",
                                                                     "psm_right") for i in (1, 2, 3)]] = 1.0
    all_features, all_names = kinematic_features(jigsaws, KINEMATICS_COLUMNS, "all")
    assert all_features.shape == (4, 52) and all_names[0] == "mtm_left.pos_x" and all_names[39] == "psm_right.pos_x"
    assert kinematic_features(jigsaws, KINEMATICS_COLUMNS)[1] == names
    with pytest.raises(ValueError, match="psm_right"):
        kinematic_features(trial.kinematics[:, :19], COLUMNS[:19])
    with pytest.raises(ValueError, match="kin_source"):
        kinematic_features(trial.kinematics, COLUMNS, "mtm")


def test_manipulator_fields_match_the_recorder_and_the_jigsaws_reader():
    from sim.recorder import MANIPULATOR_FIELDS as RECORDED

    assert tuple(RECORDED) == MANIPULATOR_FIELDS
    assert KINEMATICS_COLUMNS[38:57] == [f"psm_left.{f}" for f in MANIPULATOR_FIELDS]


def test_images_and_the_frozen_visual_feature_cache(tmp_path):
    torch.manual_seed(0)
    config = tiny_config(modalities=("vis", "kin"))
    train_set = trials(range(2), n_frames=60, images=True)
    spec = InputSpec.fit(config, train_set)
    data = WindowDataset(train_set, spec, t_obs=8, stride=6)
    item, source = data[1], 3 * np.arange(6, 14)  # the second window of trial 0
    assert item["vis"].shape == (8, 4, IMAGE, IMAGE) and item["vis"].dtype == torch.float32
    rgb = torch.from_numpy(train_set[0].rgb[source]).permute(0, 3, 1, 2).float() / 255
    assert torch.equal(item["vis"][:, :3], rgb)
    assert torch.equal(item["vis"][:, 3], torch.from_numpy(to_paper_classes(train_set[0].mask[source])).float() / 2)
    resized = WindowDataset(trials([0], n_frames=60, images=True, image_side=40), spec, t_obs=8, stride=6)[0]
    assert resized["vis"].shape == (8, 4, IMAGE, IMAGE) and set(resized["vis"][:, 3].unique().tolist()) <= {0, .5, 1}
    with pytest.raises(ValueError, match="lacks rgb and mask"):
        WindowDataset(trials([0], n_frames=60), spec, t_obs=8, stride=6)

    model = VisualFeatureStiseNet(dataclasses.replace(config, kin_dim=len(spec.kin_features))).eval()
    cache = compute_visual_features(train_set, spec, model.frame_features, batch_size=7)
    width = model.extractors["vis"].n_features
    assert set(cache) == {"trial000", "trial001"} and cache["trial000"].shape == (20, width)
    torch.save(cache, tmp_path / "features.pt")
    cache = torch.load(tmp_path / "features.pt", weights_only=True)
    cached = WindowDataset(train_set, spec, t_obs=8, stride=6, visual_features=cache)
    assert "vis" not in cached[1] and cached[1]["vis_features"].shape == (8, width)
    with torch.no_grad():
        torch.testing.assert_close(cached[1]["vis_features"], model.frame_features(item["vis"]), atol=1e-5, rtol=1e-5)
        batch = {k: v[None] for k, v in item.items()}
        features_batch = {k: v[None] for k, v in cached[1].items()}
        torch.testing.assert_close(model(features_batch)["logits"], model(batch)["logits"], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="lack trial"):
        WindowDataset(train_set, spec, t_obs=8, stride=6, visual_features={"trial000": cache["trial000"]})


# (b) training beats chance ----------------------------------------------------------------------

def test_training_beats_chance_on_held_out_trials(tmp_path):
    train_set = trials(range(12), n_frames=360)
    config = train_config(model=tiny_config(p2_steps=1), stride=2, batch_size=16, val_every=100, seed=1)
    train(config, train_set, trials(range(100, 102)), tmp_path, max_steps=300, progress=False)
    run = load_run(tmp_path)
    scores = [frame_accuracy(run.predict_trial(t), t.state) for t in trials(range(200, 204))]
    assert np.mean(scores) > 80.0, scores  # chance: about 33 %; 95-99 % over seeds 1-6
    val = log_lines(tmp_path, "val.jsonl")
    assert [v["step"] for v in val] == [100, 200, 300] and val[-1]["accuracy"] > 80.0
    stored = json.loads((tmp_path / "config.json").read_text())
    assert stored["train"]["model"]["kin_dim"] == 26 and stored["train"]["model"]["n_classes"] == 3
    assert stored["technique_vocabulary"] == ["a", "b"] and stored["trials"]["val"] == ["trial100", "trial101"]
    assert stored["inputs"]["normalizer"] == InputSpec.fit(tiny_config(), train_set).normalizer.to_dict()


# (c), (d) exact resume, checkpoints -------------------------------------------------------------

def test_resume_replays_an_uninterrupted_run_exactly(tmp_path):
    data = trials(range(2), n_frames=150)  # 50 model frames, 12 windows a trial: 3 batches an epoch
    config = train_config(model=tiny_config(psi=0.4, p2_steps=2), keep_checkpoints=True, ckpt_every=4)
    # the loader's worker count is not part of the run: the straight run loads in a worker, the split one in-process
    straight = weights(train(dataclasses.replace(config, num_workers=1), data, None, tmp_path / "straight",
                             max_steps=12, progress=False))
    train(config, data, None, tmp_path / "split", max_steps=5, progress=False)  # stops mid-epoch
    resumed = weights(train(config, data, None, tmp_path / "split", max_steps=12, progress=False))
    assert log_lines(tmp_path / "split") == log_lines(tmp_path / "straight")
    assert [line["step"] for line in log_lines(tmp_path / "straight")] == list(range(12))
    assert [line["epoch"] for line in log_lines(tmp_path / "straight")] == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert {line["phase"] for line in log_lines(tmp_path / "straight")} == {"p1", "p2"}
    assert all(torch.equal(resumed[k], straight[k]) for k in straight)

    # killed after step 10 with the last checkpoint at 8: the log is cut back, steps 8-11 replayed
    run = tmp_path / "split"
    (run / "checkpoints" / "step-00000008.pt").replace(run / "checkpoints" / "last.pt")
    again = weights(train(config, data, None, run, max_steps=12, progress=False))
    assert log_lines(run) == log_lines(tmp_path / "straight")
    assert all(torch.equal(again[k], straight[k]) for k in straight)

    with pytest.raises(ValueError, match=r"another config \(differs in \['train'\]\)"):
        train(dataclasses.replace(config, seed=5), data, None, run, max_steps=14, progress=False)


def test_checkpoint_loads_with_weights_only(tmp_path):
    data = trials(range(2), n_frames=90)
    train(train_config(), data, None, tmp_path, max_steps=3, progress=True)
    raw = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=True)
    assert raw["step"] == 3 and raw["world_size"] == 1 and len(raw["rng"]) == 1
    assert set(raw["optimizer"]) == {"n_steps", "p1", "p2"} and raw["optimizer"]["n_steps"] == 3
    assert set(raw["rng"][0]) == {"torch", "cuda", "numpy", "python"}
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["model"].keys() == raw["model"].keys()
    assert not list((tmp_path / "checkpoints").glob("*.tmp"))


def test_zero_steps_and_starting_over(tmp_path):
    data = trials(range(2), n_frames=90)
    initial = weights(train(train_config(), data, None, tmp_path, max_steps=0, progress=False))
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["step"] == 0
    assert all(torch.equal(v, initial[k]) for k, v in load_run(tmp_path).model.state_dict().items())
    train(train_config(), data, None, tmp_path, max_steps=4, progress=False)
    assert len(log_lines(tmp_path)) == 4
    train(train_config(), data, None, tmp_path, max_steps=2, resume=False, progress=False)
    assert [line["step"] for line in log_lines(tmp_path)] == [0, 1]
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["step"] == 2


def test_train_config_round_trip_and_errors():
    config = train_config(technique_clusters={"trial000": 1}, kin_source="all")
    assert TrainConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    with pytest.raises(ValueError, match=r"^TrainConfig\.batch_size .*; "):
        train_config(batch_size=0)
    with pytest.raises(ValueError, match=r"^TrainConfig\.kin_source"):
        train_config(kin_source="mtm")
    with pytest.raises(ValueError, match=r"^TrainConfig\.freeze_vis_trunk needs 'vis'"):
        train_config(freeze_vis_trunk=True)
    with pytest.raises(ValueError, match="unknown key"):
        TrainConfig.from_dict({"lr": 1e-3})


# (e) load_run and whole-trial prediction ---------------------------------------------------------

@pytest.fixture(scope="module")
def causal_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("causal")
    train(train_config(), trials(range(2), n_frames=120), None, run, max_steps=4, progress=False)
    return run


def test_load_run_gives_an_eval_mode_model_returning_logits(causal_run):
    run = load_run(causal_run)
    assert not run.training and not any(p.requires_grad for p in run.parameters())
    batch = {"kin": torch.randn(3, 8, 26), "evt": torch.zeros(3, 8, 2)}
    out = run(batch)
    assert isinstance(out, torch.Tensor) and out.shape == (3, 8, 3)
    assert torch.equal(run(batch), out)  # eval mode: dropout off
    assert run.state_names == STATES and run.event_names == EVENTS


def test_causal_prediction_at_t_ignores_future_frames(causal_run):
    run = load_run(causal_run)
    trial = synthetic_trial(50, n_frames=200)
    changed = synthetic_trial(50, n_frames=200)
    t = 100
    changed.kinematics[t + 1:] = np.random.default_rng(1).normal(size=changed.kinematics[t + 1:].shape)
    before, after = run.trial_logits(trial), run.trial_logits(changed)
    assert before.shape == (200, 3)
    torch.testing.assert_close(before[:t + 1], after[:t + 1], atol=1e-6, rtol=0)
    assert not torch.allclose(before[t + 3:], after[t + 3:])
    assert run.predict_trial(trial).shape == (200,) and run.predict_trial(trial).dtype == np.int64
    short = synthetic_trial(51, n_frames=12)  # 4 model frames, fewer than t_obs: one window
    assert run.predict_trial(short).shape == (12,)


def test_non_causal_prediction_sees_the_future(tmp_path):
    train(train_config(model=tiny_config(causal=False)), trials(range(2), n_frames=120), None, tmp_path,
          max_steps=2, progress=False)
    run = load_run(tmp_path)
    trial, changed = synthetic_trial(50, n_frames=200), synthetic_trial(50, n_frames=200)
    changed.kinematics[101:] += 5.0
    assert not torch.allclose(run.trial_logits(trial)[90:101], run.trial_logits(changed)[90:101])


def test_frozen_trunk_training_and_prediction_from_images(tmp_path):
    torch.manual_seed(0)
    unet = UNet(width=4, depth=2)
    torch.save(unet.state_dict(), tmp_path / "unet.pt")
    config = train_config(model=tiny_config(modalities=("vis", "kin", "evt")), freeze_vis_trunk=True,
                          unet_init=str(tmp_path / "unet.pt"))
    data = trials(range(2), n_frames=60, images=True)
    model = train(config, data, data[:1], tmp_path / "run", max_steps=4, progress=False)
    first_conv = model.extractors["vis"].trunk.blocks[0][0].weight
    assert torch.equal(first_conv[:, :3], unet.encoder.blocks[0][0].weight)  # initialised from the UNet, frozen
    assert not model.extractors["vis"].trunk.blocks[0][0].weight.requires_grad
    run = load_run(tmp_path / "run")
    assert torch.equal(run.model.extractors["vis"].trunk.blocks[0][0].weight, first_conv.cpu())
    data_set = WindowDataset(data, run.spec, t_obs=8, stride=8)
    batch = {k: v[None] for k, v in data_set[0].items()}
    assert run(batch).shape == (1, 8, 3)
    assert run.predict_trial(data[0]).shape == (60,)


def test_mask_channel_from_the_unet_ignores_the_input_masks(tmp_path):
    """mask_channel "unet": the run carries the U-Net, and channel 3 of its input no longer matters."""
    torch.manual_seed(0)
    unet = UNet(width=4, depth=2)
    torch.save(unet.state_dict(), tmp_path / "unet.pt")
    data = trials(range(2), n_frames=60, images=True)
    with pytest.raises(ValueError, match="mask_channel is 'unet' without a U-Net"):
        train(train_config(model=tiny_config(modalities=("vis", "kin"), mask_channel="unet")), data, None,
              tmp_path / "bad", max_steps=1, progress=False)
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="mask_channel is 'unet' without a mask channel"):
        tiny_config(modalities=("kin",), mask_channel="unet")
    config = train_config(model=tiny_config(modalities=("vis", "kin"), mask_channel="unet"), freeze_vis_trunk=True,
                          unet_init=str(tmp_path / "unet.pt"))
    train(config, data, None, tmp_path / "run", max_steps=3, progress=False)
    run = load_run(tmp_path / "run")
    assert all(torch.equal(v, run.model.unet.state_dict()[k]) for k, v in unet.state_dict().items())
    batch = {k: v[None] for k, v in WindowDataset(data, run.spec, t_obs=8, stride=8)[0].items()}
    other = dict(batch, vis=batch["vis"].clone())
    other["vis"][:, :, 3] = 1.0 - other["vis"][:, :, 3]  # another mask channel, the same RGB
    torch.testing.assert_close(run(batch), run(other))
    images = batch["vis"][0]
    torch.testing.assert_close(run.model.frame_features(images), run.model.frame_features(other["vis"][0]))


# (f) DistributedDataParallel ---------------------------------------------------------------------

DDP_SCRIPT = """
import os, sys, torch
torch.set_num_threads(1)
from test_stisenet_training import train_config, trials, tiny_config
from stisenet.train import train
out = sys.argv[1]
model = train(train_config(model=tiny_config(psi=0.4, p2_steps=2)), trials(range(3), n_frames=120), None, out,
              max_steps=6, progress=False)
torch.save(model.state_dict(), f"{out}/rank{os.environ['RANK']}.pt")
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_cpu_processes_end_with_identical_weights(tmp_path):
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT)
    repo = Path(__file__).resolve().parents[1]
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(repo), str(repo / "tests")]), "OMP_NUM_THREADS": "1",
                        "GLOO_SOCKET_IFNAME": "lo"}
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc-per-node=2",
         "--master-addr=127.0.0.1", f"--master-port={free_port()}", str(script), str(tmp_path / "run")],
        env=env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    rank0 = torch.load(tmp_path / "run" / "rank0.pt", weights_only=True)
    rank1 = torch.load(tmp_path / "run" / "rank1.pt", weights_only=True)
    assert all(torch.equal(rank0[k], rank1[k]) for k in rank0)
    lines = log_lines(tmp_path / "run")
    assert [line["phase"] for line in lines] == ["p1", "p2", "p2"] * 2  # both sides trained and synced
    initial = VisualFeatureStiseNet(StiseNetConfig.from_dict(
        json.loads((tmp_path / "run" / "config.json").read_text())["train"]["model"]))
    moved = {k for k, v in initial.state_dict().items() if not torch.equal(v, rank0[k])}
    assert any(k.startswith("D.") for k in moved) and any(k.startswith("M.") for k in moved)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["world_size"] == 2
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["last.pt"]


# (g) real JIGSAWS trials -------------------------------------------------------------------------

def test_jigsaws_sample_kinematics_only_smoke(tmp_path, jigsaws_suturing):
    from stisenet.jigsaws import read_jigsaws

    sample = read_jigsaws(jigsaws_suturing, users=["B", "C"])
    train_set, held_out = sample[:3], sample[4:5]
    config = train_config(model=tiny_config(modalities=("kin",), t_obs=10, variant="no"), stride=10, batch_size=16)
    train(config, train_set, held_out, tmp_path, max_steps=6, progress=False)
    lines = log_lines(tmp_path)
    assert len(lines) == 6 and all(np.isfinite(line["loss_m"]) for line in lines)
    stored = json.loads((tmp_path / "config.json").read_text())
    assert stored["train"]["model"]["kin_dim"] == 26 and stored["train"]["model"]["n_classes"] == 15
    run = load_run(tmp_path)
    pred = run.predict_trial(held_out[0])
    assert pred.shape == (held_out[0].n_frames,) and 0 <= pred.min() and pred.max() < 15
    assert 0.0 <= frame_accuracy(pred, held_out[0].state) <= 100.0
