"""Tests of stisenet.cluster: technique recovery on synthetic trials, k selection, plot, errors.

The synthetic set has three techniques with six trials each, shaped like the
paper's HERNIA-20 examples: the suture seam is swept left to right, right to
left, or back and forth along a vertical line, with five throws (a small loop
of both tooltips and a gripper open/close each) along it. Every trial has its
own length (15-30 s at 10 Hz), a smooth random speed profile (time warping),
path amplitude, workspace offset per arm, and sensor noise.

The JIGSAWS run reads the sample through conftest's ``jigsaws_suturing`` fixture and skips when
it is absent.
"""

from __future__ import annotations

import doctest
import json

import numpy as np
import pytest

from stisenet import cluster
from stisenet.cluster import (
    DEFAULT_COLUMNS,
    ClusterConfig,
    cluster_trials,
    plot_elbow_silhouette,
    prepare_series,
)
from stisenet.jigsaws import read_jigsaws
from stisenet.trial import Trial


TECHNIQUES = ("left_to_right", "right_to_left", "vertical")
FPS = 10.0
# An extra column per arm checks that clustering selects columns by name.
COLUMNS = [
    f"{arm}.{quantity}"
    for arm in ("psm_left", "psm_right")
    for quantity in ("pos_x", "pos_y", "pos_z", "rot_11", "gripper_angle")
]


def _seam(technique, s):
    """Seam point (x, y) in metres at progress s in [0, 1]."""
    zeros = np.zeros_like(s)
    if technique == "left_to_right":
        return np.stack([-0.03 + 0.06 * s, zeros], axis=1)
    if technique == "right_to_left":
        return np.stack([0.03 - 0.06 * s, zeros], axis=1)
    return np.stack([zeros, 0.03 * np.cos(2 * np.pi * s)], axis=1)


def _synthetic_trial(technique, index, rng):
    n_frames = int(rng.integers(150, 301))
    t = np.linspace(0.0, 1.0, n_frames)
    speed = 1 + 0.5 * np.sin(2 * np.pi * (rng.uniform(0.5, 2.0) * t + rng.uniform()))
    progress = np.cumsum(speed)
    progress = (progress - progress[0]) / (progress[-1] - progress[0])
    phase = 2 * np.pi * 5 * progress  # five throws
    path = _seam(technique, progress) * rng.uniform(0.7, 1.3)
    blocks = []
    for side in (-1, 1):
        offset = rng.normal(0.0, 0.02, 3)
        xyz = np.stack(
            [
                path[:, 0] + side * 0.02 + 0.006 * np.sin(phase) + offset[0],
                path[:, 1] + 0.004 * np.cos(phase) + offset[1],
                0.01 * (1 - np.cos(phase)) / 2 + offset[2],
            ],
            axis=1,
        )
        grip = 0.5 + 0.4 * np.sin(phase + side)
        blocks += [
            xyz + rng.normal(0.0, 0.001, xyz.shape),
            np.ones((n_frames, 1)),
            grip[:, None] + rng.normal(0.0, 0.02, (n_frames, 1)),
        ]
    return Trial(
        f"{technique}_{index}",
        np.concatenate(blocks, axis=1).astype(np.float32),
        np.zeros(n_frames, np.int64),
        None,
        {"surgeon": f"S{index % 3}", "technique": technique, "fps": FPS},
        list(COLUMNS),
        ["S1"],
    )


def _synthetic_trials(seed, per_technique=6):
    rng = np.random.default_rng(seed)
    return [_synthetic_trial(tech, i, rng) for tech in TECHNIQUES for i in range(per_technique)]


SYNTHETIC_CONFIG = ClusterConfig(k_range=range(2, 7), seed=0)


@pytest.fixture(scope="module")
def synthetic():
    trials = _synthetic_trials(seed=0)
    return trials, cluster_trials(trials, SYNTHETIC_CONFIG)


def _constant_trial(trial_id, values, fps=FPS, technique=None, columns=("x",)):
    kinematics = np.asarray(values, np.float32).reshape(len(values), -1)
    return Trial(
        trial_id, kinematics, np.zeros(len(kinematics), np.int64), None,
        {"surgeon": "B", "technique": technique, "fps": fps}, list(columns), ["S1"],
    )


# --------------------------- technique recovery ---------------------------- #
def test_k3_recovers_technique(synthetic):
    trials, result = synthetic
    assert result.ari_by_k[3] >= 0.8
    labels = result.labels_by_k[3]
    for technique in TECHNIQUES:
        members = {int(lab) for lab, t in zip(labels, trials) if t.meta["technique"] == technique}
        assert len(members) == 1  # measured: ARI 1.0, every technique one cluster


def test_silhouette_chooses_three(synthetic):
    _, result = synthetic
    assert result.k_values == (2, 3, 4, 5, 6)
    assert result.chosen_k == 3
    assert result.silhouette[3] == max(result.silhouette.values())
    assert result.ari == result.ari_by_k[3] >= 0.8
    assert set(result.labels.values()) == {0, 1, 2}


def test_result_shapes_and_distances(synthetic):
    trials, result = synthetic
    n = len(trials)
    assert result.trial_ids == tuple(t.id for t in trials)
    assert result.distances.shape == (n, n)
    np.testing.assert_allclose(result.distances, result.distances.T)
    np.testing.assert_array_equal(np.diag(result.distances), 0.0)
    # a tenth of the longest 2 Hz series (the longest trial is at most 30 s: 60 frames)
    assert 1 <= result.sakoe_chiba_radius <= 6
    for k in result.k_values:
        assert result.labels_by_k[k].shape == (n,)
        assert sorted(set(result.labels_by_k[k].tolist())) == list(range(k))
        assert result.models[k].n_clusters == k
        assert result.inertia[k] > 0 and -1 <= result.silhouette[k] <= 1
    assert max(result.normalized_inertia.values()) == 1.0


def test_same_seed_same_result(synthetic):
    trials, result = synthetic
    again = cluster_trials(trials, SYNTHETIC_CONFIG)
    for k in result.k_values:
        np.testing.assert_array_equal(again.labels_by_k[k], result.labels_by_k[k])
    assert again.inertia == result.inertia and again.silhouette == result.silhouette
    np.testing.assert_array_equal(again.distances, result.distances)


def test_to_dict_is_json(synthetic):
    trials, result = synthetic
    data = json.loads(json.dumps(result.to_dict()))
    assert data["chosen_k"] == 3
    assert data["labels"] == result.labels and set(data["labels"]) == {t.id for t in trials}
    assert data["ari"] == result.ari
    assert [entry["k"] for entry in data["per_k"]] == [2, 3, 4, 5, 6]
    k3 = data["per_k"][1]
    assert k3["silhouette"] == result.silhouette[3] and k3["ari"] == result.ari_by_k[3]
    assert k3["labels"] == result.labels
    assert data["config"]["k_range"] == [2, 3, 4, 5, 6] and data["config"]["normalize"] == "trial"


def test_plot_is_written(synthetic, tmp_path):
    _, result = synthetic
    path = plot_elbow_silhouette(result, tmp_path / "fig4.png", title="synthetic")
    assert path == tmp_path / "fig4.png"
    data = path.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 1000


# ------------------------------- preparation ------------------------------- #
def test_prepare_series_selects_downsamples_and_normalises():
    trial = _synthetic_trial("vertical", 0, np.random.default_rng(5))
    [series] = prepare_series([trial], ClusterConfig())
    assert series.shape == (-(-trial.n_frames // 5), len(DEFAULT_COLUMNS))  # 10 Hz -> 2 Hz: blocks of 5
    np.testing.assert_allclose(series.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(series.std(axis=0), 1.0)
    [raw] = prepare_series([trial], ClusterConfig(target_hz=None, normalize="none"))
    picked = [COLUMNS.index(c) for c in DEFAULT_COLUMNS]
    np.testing.assert_array_equal(raw, trial.kinematics[:, picked].astype(np.float64))


def test_block_mean_keeps_a_short_last_block():
    trial = _constant_trial("t", np.arange(7.0), fps=6.0)
    [series] = prepare_series([trial], ClusterConfig(target_hz=2.0, normalize="none", columns=["x"]))
    np.testing.assert_allclose(series.ravel(), [1.0, 4.0, 6.0])  # blocks 0-2, 3-5, 6
    [same] = prepare_series([trial], ClusterConfig(target_hz=10.0, normalize="none", columns=["x"]))
    np.testing.assert_allclose(same.ravel(), np.arange(7.0))  # never upsampled


def test_global_normalisation_pools_trials_and_constant_channels_centre():
    a = _constant_trial("a", [[0.0, 5.0], [2.0, 5.0]], columns=("x", "y"))
    b = _constant_trial("b", [[4.0, 5.0], [6.0, 5.0]], columns=("x", "y"))
    config = ClusterConfig(target_hz=None, normalize="global", columns=("x", "y"))
    sa, sb = prepare_series([a, b], config)
    pooled = np.concatenate([sa, sb])
    np.testing.assert_allclose(pooled[:, 0].mean(), 0.0, atol=1e-12)
    np.testing.assert_allclose(pooled[:, 0].std(), 1.0)
    assert sa[0, 0] < sa[1, 0] < sb[0, 0] < sb[1, 0]  # offsets between trials kept
    np.testing.assert_array_equal(pooled[:, 1], 0.0)  # constant channel: centred only


def test_radius_units():
    trials = [_constant_trial(f"t{i}", np.sin(np.linspace(0, 3, 40 + 10 * i) + i)) for i in range(4)]
    common = {"k_range": [2], "target_hz": None, "columns": ["x"], "n_init": 1, "max_iter": 3}
    assert cluster_trials(trials, ClusterConfig(**common, sakoe_chiba_radius=0.1)).sakoe_chiba_radius == 7
    frames = ClusterConfig(**common, sakoe_chiba_radius=3, radius_unit="frames")
    assert cluster_trials(trials, frames).sakoe_chiba_radius == 3
    assert cluster_trials(trials, ClusterConfig(**common, sakoe_chiba_radius=None)).sakoe_chiba_radius is None


def test_ari_is_none_unless_every_technique_known():
    trials = [_constant_trial(f"t{i}", np.arange(4.0) * (-1) ** i, technique="up" if i else None) for i in range(4)]
    result = cluster_trials(trials, ClusterConfig(k_range=[2], columns=["x"], target_hz=None, n_init=1))
    assert result.ari is None and result.ari_by_k is None
    assert result.to_dict()["ari"] is None and result.to_dict()["per_k"][0]["ari"] is None


# ---------------------------------- errors --------------------------------- #
@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"k_range": [1, 2]}, "k_range must hold numbers of clusters >= 2"),
        ({"k_range": []}, "k_range must hold numbers of clusters >= 2"),
        ({"k_range": [2.5]}, "k_range must hold whole numbers"),
        ({"target_hz": 0}, "target_hz must be a positive number"),
        ({"sakoe_chiba_radius": 1.5}, r"fractional sakoe_chiba_radius must lie in \(0, 1\]"),
        ({"sakoe_chiba_radius": 2.5, "radius_unit": "frames"}, "sakoe_chiba_radius must hold whole numbers"),
        ({"sakoe_chiba_radius": -1, "radius_unit": "frames"}, "sakoe_chiba_radius in frames must be >= 0"),
        ({"radius_unit": "seconds"}, "radius_unit must be 'fraction' or 'frames'"),
        ({"n_init": 0}, "n_init must be >= 1"),
        ({"max_iter": 0}, "max_iter must be >= 1"),
        ({"normalize": "minmax"}, "normalize must be 'trial', 'global' or 'none'"),
        ({"columns": []}, "columns must be a non-empty sequence"),
        ({"columns": ["x", "x"]}, "columns must not repeat"),
    ],
)
def test_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ClusterConfig(**kwargs)


def test_cluster_errors():
    trials = [_constant_trial(f"t{i}", np.arange(4.0)) for i in range(3)]
    with pytest.raises(ValueError, match=r"3 trials allow k <= 2"):
        cluster_trials(trials, ClusterConfig(k_range=[2, 3], columns=["x"]))
    with pytest.raises(ValueError, match=r"repeated: \['t0'\]"):
        cluster_trials([trials[0], *trials], ClusterConfig(k_range=[2], columns=["x"]))
    with pytest.raises(ValueError, match="trial 't0' lacks kinematics column.*psm_left.pos_x"):
        cluster_trials(trials, ClusterConfig(k_range=[2]))
    with pytest.raises(ValueError, match="trial 't0' has 1 frame"):
        cluster_trials(trials, ClusterConfig(k_range=[2], columns=["x"], target_hz=1.0))
    with pytest.raises(ValueError, match="no trials to cluster"):
        prepare_series([], ClusterConfig())


# ------------------------------ real JIGSAWS ------------------------------- #
def test_jigsaws_sample_runs(tmp_path, jigsaws_suturing):
    trials = read_jigsaws(jigsaws_suturing)
    config = ClusterConfig(k_range=range(2, 6), target_hz=0.5, n_init=2)
    result = cluster_trials(trials, config)
    assert result.chosen_k in range(2, 6)
    assert result.ari is None  # JIGSAWS records no technique
    assert set(result.labels) == {t.id for t in trials}
    assert plot_elbow_silhouette(result, tmp_path / "jigsaws.png").stat().st_size > 0


def test_doctests():
    assert doctest.testmod(cluster, raise_on_error=False).failed == 0
