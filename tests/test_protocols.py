"""Tests of eval.protocols: split invariants over random metadata, exact small cases, errors."""

from __future__ import annotations

import doctest
from collections import Counter

import numpy as np
import pytest

from eval import protocols
from eval.protocols import (
    Split,
    held_out_nuisance,
    held_out_technique,
    k_fold,
    leave_one_surgeon_out,
    nuisance_value,
)
from stisenet.trial import Trial


def _trial(trial_id, surgeon="B", technique=None, **meta):
    return Trial(
        trial_id,
        np.zeros((2, 1), np.float32),
        np.zeros(2, np.int64),
        None,
        {"surgeon": surgeon, "technique": technique, "fps": 10.0, **meta},
        ["psm_left.pos_x"],
        ["S1"],
    )


def _random_trials(rng, n_trials, n_surgeons, n_techniques):
    """Trials with random surgeon/technique/nuisance meta; every surgeon and technique present."""
    surgeons = [f"S{i}" for i in range(n_surgeons)]
    techniques = [f"T{i}" for i in range(n_techniques)]
    surgeon_of = np.concatenate([np.arange(n_surgeons), rng.integers(0, n_surgeons, n_trials - n_surgeons)])
    technique_of = np.concatenate(
        [np.arange(n_techniques), rng.integers(0, n_techniques, n_trials - n_techniques)]
    )
    order = rng.permutation(n_trials)
    return [
        _trial(
            f"trial{rng.integers(10**6)}_{i}",
            surgeon=surgeons[surgeon_of[j]],
            technique=techniques[technique_of[j]],
            **{"light.intensity": float(rng.uniform(0, 2))},
        )
        for i, j in enumerate(order)
    ]


def _meta_of(trials):
    return {t.id: t.meta for t in trials}


# ------------------------------ property tests ------------------------------ #
def test_louo_never_trains_on_a_held_out_surgeon():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n_surgeons = int(rng.integers(2, 8))
        trials = _random_trials(rng, int(rng.integers(n_surgeons, 30)), n_surgeons, 1)
        meta = _meta_of(trials)
        splits = leave_one_surgeon_out(trials)
        assert [s.name for s in splits] == [f"surgeon=S{i}" for i in range(n_surgeons)]
        for split, surgeon in zip(splits, sorted({m["surgeon"] for m in meta.values()})):
            assert all(meta[i]["surgeon"] != surgeon for i in split.train_ids)
            assert all(meta[i]["surgeon"] == surgeon for i in split.test_ids)
            assert sorted(split.train_ids + split.test_ids) == sorted(meta)
        tested = Counter(i for s in splits for i in s.test_ids)
        assert tested == Counter(list(meta))  # every trial tested exactly once


def test_held_out_technique_never_trains_on_the_held_out_technique():
    rng = np.random.default_rng(1)
    for _ in range(200):
        n_techniques = int(rng.integers(2, 6))
        trials = _random_trials(rng, int(rng.integers(n_techniques, 25)), 1, n_techniques)
        meta = _meta_of(trials)
        splits = held_out_technique(trials)
        assert len(splits) == n_techniques
        for split in splits:
            technique = split.name.removeprefix("technique=")
            assert split.test_ids and all(meta[i]["technique"] == technique for i in split.test_ids)
            assert all(meta[i]["technique"] != technique for i in split.train_ids)
            assert len(split.train_ids) + len(split.test_ids) == len(trials)


def test_k_fold_tests_every_trial_exactly_once():
    rng = np.random.default_rng(2)
    for _ in range(200):
        n = int(rng.integers(2, 40))
        k = int(rng.integers(2, n + 1))
        trials = _random_trials(rng, n, 1, 1)
        ids = [t.id for t in trials]
        splits = k_fold(trials, k, seed=int(rng.integers(1000)))
        assert len(splits) == k
        assert Counter(i for s in splits for i in s.test_ids) == Counter(ids)
        sizes = [len(s.test_ids) for s in splits]
        assert max(sizes) - min(sizes) <= 1 and min(sizes) >= 1
        for split in splits:
            assert sorted(split.train_ids + split.test_ids) == sorted(ids)
            # both sides keep the input order
            assert list(split.test_ids) == [i for i in ids if i in split.test_ids]
            assert list(split.train_ids) == [i for i in ids if i in split.train_ids]


def test_held_out_nuisance_partitions_by_range():
    rng = np.random.default_rng(3)
    for _ in range(100):
        trials = _random_trials(rng, int(rng.integers(4, 30)), 1, 1)
        values = sorted(t.meta["light.intensity"] for t in trials)
        low, high = values[0], values[len(values) // 2]  # inside: the lower half, ends included
        for train_inside in (True, False):
            [split] = held_out_nuisance(trials, "light.intensity", low, high, train_inside=train_inside)
            inside = {t.id for t in trials if low <= t.meta["light.intensity"] <= high}
            assert set(split.train_ids if train_inside else split.test_ids) == inside
            assert set(split.train_ids) | set(split.test_ids) == {t.id for t in trials}


# --------------------------------- exact cases -------------------------------- #
def test_louo_small_case_keeps_input_order():
    trials = [_trial("C1", "C"), _trial("B1", "B"), _trial("C2", "C"), _trial("D1", "D")]
    assert leave_one_surgeon_out(trials) == [
        Split("surgeon=B", ("C1", "C2", "D1"), ("B1",)),
        Split("surgeon=C", ("B1", "D1"), ("C1", "C2")),
        Split("surgeon=D", ("C1", "B1", "C2"), ("D1",)),
    ]


def test_k_fold_is_deterministic_and_seed_dependent():
    trials = [_trial(f"t{i}") for i in range(12)]
    assert k_fold(trials, 4, seed=7) == k_fold(trials, 4, seed=7)
    assert k_fold(trials, 4, seed=7) != k_fold(trials, 4, seed=8)
    assert [s.name for s in k_fold(trials, 4, seed=7)] == ["fold=1/4", "fold=2/4", "fold=3/4", "fold=4/4"]
    # k == n is leave-one-trial-out
    assert sorted(s.test_ids for s in k_fold(trials, 12, seed=0)) == sorted((t.id,) for t in trials)


def test_held_out_nuisance_names_and_bounds_are_inclusive():
    trials = [_trial(f"t{i}", **{"light.intensity": v}) for i, v in enumerate([0.5, 1.0, 1.5, 2.0])]
    [inside] = held_out_nuisance(trials, "light.intensity", 1.0, 1.5)
    assert inside == Split("light.intensity train in [1, 1.5]", ("t1", "t2"), ("t0", "t3"))
    [outside] = held_out_nuisance(trials, "light.intensity", 1.0, 1.5, train_inside=False)
    assert outside == Split("light.intensity train outside [1, 1.5]", ("t0", "t3"), ("t1", "t2"))


@pytest.mark.parametrize(
    "meta",
    [
        {"light.intensity": 0.7},
        {"nuisance": {"light.intensity": 0.7}},
        {"light": {"intensity": 0.7}},
        {"nuisance": {"light": {"intensity": 0.7}}},
    ],
)
def test_nuisance_value_lookup_places(meta):
    assert nuisance_value(_trial("t", **meta), "light.intensity") == 0.7


def test_nuisance_value_flat_key_wins_over_nested():
    trial = _trial("t", **{"light.intensity": 1.0, "nuisance": {"light.intensity": 2.0}, "light": {"intensity": 3.0}})
    assert nuisance_value(trial, "light.intensity") == 1.0
    trial = _trial("t", nuisance={"light.intensity": 2.0}, light={"intensity": 3.0})
    assert nuisance_value(trial, "light.intensity") == 2.0


def test_held_out_nuisance_reads_nested_meta():
    trials = [
        _trial("lo", nuisance={"light": {"intensity": 0.1}}),
        _trial("hi", nuisance={"light": {"intensity": 0.9}}),
    ]
    [split] = held_out_nuisance(trials, "light.intensity", 0.0, 0.5)
    assert (split.train_ids, split.test_ids) == (("lo",), ("hi",))


# ----------------------------------- errors ----------------------------------- #
def _one_line(excinfo):
    message = str(excinfo.value)
    assert "\n" not in message
    return message


def test_louo_needs_two_surgeons():
    with pytest.raises(ValueError, match="at least 2 surgeons") as excinfo:
        leave_one_surgeon_out([_trial("B1", "B"), _trial("B2", "B")])
    _one_line(excinfo)


def test_held_out_technique_errors():
    with pytest.raises(ValueError, match="at least 2 techniques"):
        held_out_technique([_trial("a", technique="x"), _trial("b", technique="x")])
    with pytest.raises(ValueError, match="trial 'b' has no technique"):
        held_out_technique([_trial("a", technique="x"), _trial("b", technique=None)])


@pytest.mark.parametrize("k", [1, 4, 0, 2.5, True])
def test_k_fold_bad_k(k):
    trials = [_trial(f"t{i}") for i in range(3)]
    with pytest.raises(ValueError, match=r"whole number of folds in \[2, 3\]") as excinfo:
        k_fold(trials, k, seed=0)
    _one_line(excinfo)


@pytest.mark.parametrize("generator", [leave_one_surgeon_out, held_out_technique, lambda t: k_fold(t, 2, 0)])
def test_every_generator_rejects_empty_and_repeated_ids(generator):
    with pytest.raises(ValueError, match="no trials"):
        generator([])
    with pytest.raises(ValueError, match=r"repeated: \['a'\]"):
        generator([_trial("a", "B", "x"), _trial("a", "C", "y"), _trial("b", "C", "y")])


def test_held_out_nuisance_errors():
    trials = [_trial("a", **{"light.intensity": 0.2}), _trial("b", **{"light.intensity": 0.8})]
    with pytest.raises(ValueError, match="trial 'a' has no nuisance value 'camera.fov'") as excinfo:
        held_out_nuisance(trials, "camera.fov", 0, 1)
    _one_line(excinfo)
    with pytest.raises(ValueError, match="no trial left for test"):
        held_out_nuisance(trials, "light.intensity", 0, 1)
    with pytest.raises(ValueError, match="no trial left for train"):
        held_out_nuisance(trials, "light.intensity", 5, 6)
    with pytest.raises(ValueError, match="empty range"):
        held_out_nuisance(trials, "light.intensity", 1, 0)
    with pytest.raises(ValueError, match="low must be a finite number"):
        held_out_nuisance(trials, "light.intensity", float("nan"), 1)
    bad = [*trials, _trial("c", **{"light.intensity": "bright"})]
    with pytest.raises(ValueError, match="trial 'c': nuisance 'light.intensity' must be a finite number"):
        held_out_nuisance(bad, "light.intensity", 0, 0.5)


def test_split_rejects_overlap_and_repeats():
    with pytest.raises(ValueError, match=r"ids in both train and test: \['a'\]"):
        Split("x", ["a", "b"], ["a"])
    with pytest.raises(ValueError, match=r"train_ids repeat \['b'\]"):
        Split("x", ["b", "b"], ["a"])


def test_doctests():
    assert doctest.testmod(protocols, raise_on_error=False).failed == 0


def test_dataset_split_keeps_the_generated_split():
    trials = [_trial("a", split="train"), _trial("b", split="val"), _trial("c", split="test"), _trial("d", split="train")]
    (split,) = protocols.make_splits(trials, "dataset")
    assert split.name == "split=test" and split.train_ids == ("a", "b", "d") and split.test_ids == ("c",)
    with pytest.raises(ValueError, match="have no train/val/test split"):
        protocols.dataset_split([_trial("a"), _trial("c", split="test")])
    with pytest.raises(ValueError, match="0 test trials"):
        protocols.dataset_split([_trial("a", split="train")])
