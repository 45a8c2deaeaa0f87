"""Evaluation protocols: train/test splits of a list of trials, decided by their metadata.

Every generator takes a sequence of :class:`~stisenet.trial.Trial` (anything
with ``id`` and ``meta`` will do) and returns a list of :class:`Split`. Ids
appear in the order of the input trials on both sides of a split.

* :func:`leave_one_surgeon_out` — one split per surgeon (``meta["surgeon"]``),
  that surgeon's trials held out (JIGSAWS' LOUO protocol, for any source).
* :func:`leave_one_supertrial_out` — one split per repetition number
  (``meta["repetition"]``): the i-th trial of every surgeon held out (JIGSAWS' LOSO protocol).
* :func:`jigsaws_split_files` — the LOUO or LOSO splits as the JIGSAWS release lists them in its
  ``Experimental_setup`` folder (:func:`stisenet.jigsaws.read_split_folder`).
* :func:`k_fold` — k folds over trials, shuffled from an explicit seed.
* :func:`dataset_split` — the generated dataset's own split (``meta["split"]``): train on its
  train and val episodes, test on its test episodes.
* :func:`held_out_technique` — one split per technique (``meta["technique"]``).
* :func:`held_out_nuisance` — train where a nuisance value lies in a closed
  range, test outside it (or the other way round).

:data:`PROTOCOLS` names them (the names ``stise evaluate --protocol`` takes) and
:func:`make_splits` builds the splits of a protocol by name. For trials of a JIGSAWS task folder,
``louo`` and ``loso`` take the release's split files where :func:`stisenet.jigsaws.find_split_folder`
finds them, and compute the splits from the trials present otherwise (``split_files`` decides;
:data:`SPLIT_FILES`); every :class:`Split` says in ``source`` where it came from.
:func:`hold_out_validation` carves
validation trials out of a split's training trials (``stise evaluate --val-fraction``).

Guarantees: a split's train and test ids are disjoint (:class:`Split` checks),
so no trial of a held-out surgeon or technique is ever trained on, and every
trial lands on one side or the other. Impossible requests (a single surgeon, k
above the number of trials, a missing or unknown key, an empty side) raise
``ValueError`` with a one-line message.
"""

from __future__ import annotations

import math
import numbers
import os
import zlib
from collections import Counter
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from stisenet.trial import Trial

__all__ = [
    "COMPUTED",
    "PROTOCOLS",
    "SPLIT_FILES",
    "Split",
    "dataset_split",
    "held_out_nuisance",
    "held_out_technique",
    "jigsaws_split_files",
    "k_fold",
    "leave_one_supertrial_out",
    "leave_one_surgeon_out",
    "make_splits",
    "nuisance_value",
]

#: ``Split.source`` of a split computed from the trials' metadata.
COMPUTED = "computed from the trials' metadata"


@dataclass(frozen=True)
class Split:
    """One train/test split, by trial id.

    Parameters
    ----------
    name : str
        What is held out, e.g. ``"surgeon=B"`` or ``"fold=2/5"``.
    train_ids, test_ids : tuple of str
        Ids of the training and test trials (sequences are stored as tuples).
    source : str
        Where the split comes from: :data:`COMPUTED` (the default), ``"split files in <folder>"``
        for a split read from files, or ``"computed from the trials present (<why no files>)"``
        for JIGSAWS trials without them. Not shown in the repr.

    Raises
    ------
    ValueError
        If an id repeats within a side or appears on both sides.

    Examples
    --------
    >>> Split("surgeon=B", ["C1", "D1"], ["B1"])
    Split(name='surgeon=B', train_ids=('C1', 'D1'), test_ids=('B1',))
    """

    name: str
    train_ids: tuple[str, ...]
    test_ids: tuple[str, ...]
    source: str = field(default=COMPUTED, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "train_ids", tuple(self.train_ids))
        object.__setattr__(self, "test_ids", tuple(self.test_ids))
        for side in ("train_ids", "test_ids"):
            repeated = _repeated(getattr(self, side))
            if repeated:
                raise ValueError(f"split {self.name!r}: {side} repeat {repeated}")
        both = sorted(set(self.train_ids) & set(self.test_ids))
        if both:
            raise ValueError(f"split {self.name!r}: ids in both train and test: {both}")


def leave_one_surgeon_out(trials: Sequence[Trial]) -> list[Split]:
    """Leave-one-surgeon-out: each surgeon's trials form the test set once.

    Parameters
    ----------
    trials : sequence of Trial
        Trials with unique ids and ``meta["surgeon"]`` set (not None).

    Returns
    -------
    list of Split
        One per surgeon, in sorted order of surgeon, named ``"surgeon=<s>"``;
        its test ids are that surgeon's trials, its train ids everybody else's.

    Raises
    ------
    ValueError
        If there are no trials, ids repeat, a trial has no surgeon, or fewer
        than two surgeons are present.

    Examples
    --------
    >>> from types import SimpleNamespace as T
    >>> trials = [T(id="B1", meta={"surgeon": "B"}), T(id="C1", meta={"surgeon": "C"}),
    ...           T(id="B2", meta={"surgeon": "B"})]
    >>> [(s.name, s.train_ids, s.test_ids) for s in leave_one_surgeon_out(trials)]
    [('surgeon=B', ('C1',), ('B1', 'B2')), ('surgeon=C', ('B1', 'B2'), ('C1',))]
    """
    return _leave_one_group_out(trials, "surgeon")


def leave_one_supertrial_out(trials: Sequence[Trial]) -> list[Split]:
    """Leave-one-supertrial-out: the i-th trial of every surgeon forms the test set once.

    Parameters
    ----------
    trials : sequence of Trial
        Trials with unique ids and ``meta["repetition"]`` set (JIGSAWS: the trial number of the
        file name, ``Suturing_B003`` -> 3).

    Returns
    -------
    list of Split
        One per repetition number, in increasing order, named ``"supertrial=<i>"``; its test ids
        are the trials of that number, its train ids all others.

    Raises
    ------
    ValueError
        If there are no trials, ids repeat, a trial has no repetition, or fewer than two
        repetition numbers are present.

    Examples
    --------
    >>> from types import SimpleNamespace as T
    >>> trials = [T(id=f"{u}00{r}", meta={"repetition": r}) for u in "BC" for r in (1, 2)]
    >>> [(s.name, s.test_ids) for s in leave_one_supertrial_out(trials)]
    [('supertrial=1', ('B001', 'C001')), ('supertrial=2', ('B002', 'C002'))]
    """
    missing = next((t.id for t in trials if t.meta.get("repetition") is None), None)
    if missing is not None:
        raise ValueError(f"trial {missing!r} has no repetition (meta['repetition'], the trial number JIGSAWS file "
                         "names give): leave-one-supertrial-out needs it; use another protocol for these trials")
    return _leave_one_group_out(trials, "repetition", "supertrial")


def jigsaws_split_files(trials: Sequence[Trial], protocol: str, *, required: bool = False) -> list[Split] | None:
    """The splits of ``louo`` or ``loso`` as the JIGSAWS release's split files list them.

    Parameters
    ----------
    trials : sequence of Trial
        Trials read by :func:`stisenet.jigsaws.read_jigsaws` from one task folder (their
        ``meta["kinematics_file"]`` locates it).
    protocol : {"louo", "loso"}
        ``louo`` reads the ``UserOut`` files, ``loso`` the ``SuperTrialOut`` ones.
    required : bool
        True: no split files is an error. False: it returns None.

    Returns
    -------
    list of Split or None
        One per ``<k>_Out`` folder, named ``"UserOut/<k>_Out"`` (or ``SuperTrialOut/...``), with
        ``source = "split files in <folder>"``; None when the trials are not JIGSAWS trials or no
        split files are found (and ``required`` is False).

    Raises
    ------
    ValueError
        If ``required`` and there are no split files, or the trials come from several task folders.
    DataError
        If the split files are bad (:func:`stisenet.jigsaws.read_split_folder`).
    """
    from stisenet.jigsaws import find_split_folder, read_split_folder

    if protocol not in _JIGSAWS_SCHEMES:
        raise ValueError(f"JIGSAWS split files hold {', '.join(_JIGSAWS_SCHEMES)}, not {protocol!r}")
    scheme = _JIGSAWS_SCHEMES[protocol]
    ids = _ids(trials)
    place = _jigsaws_task(trials)
    if place is None:
        if required:
            raise ValueError("split files exist for JIGSAWS task folders only (--data jigsaws:PATH); "
                             "use --split-files auto or ignore to compute the splits")
        return None
    task_folder, task = place
    folder = find_split_folder(task_folder, task, scheme)
    if folder is None:
        if required:
            raise ValueError(f"no split files for {task_folder}: looked for Experimental_setup/{task}/"
                             f"{{unBalanced,Balanced}}/GestureRecognition/{scheme} in {task_folder.parent} and "
                             f"{task_folder.parent.parent}; put the release's Experimental_setup folder beside "
                             "the task folder, or use --split-files auto to compute the splits")
        return None
    source = f"split files in {folder}"
    return [Split(name, train, test, source) for name, train, test in read_split_folder(folder, ids)]


def dataset_split(trials: Sequence[Trial]) -> list[Split]:
    """The dataset's own split: train on its ``train`` and ``val`` episodes, test on its ``test`` ones.

    A generated dataset assigns every episode a split (its spec's ``splits``, e.g. the demo's
    held-out ``surgeon_e``); this protocol keeps it, so one model per setting is trained.

    Parameters
    ----------
    trials : sequence of Trial
        Trials whose ``meta["split"]`` is ``"train"``, ``"val"`` or ``"test"``.

    Returns
    -------
    list of Split
        One split named ``"split=test"``.

    Raises
    ------
    ValueError
        If a trial has no split, or either side is empty.

    Examples
    --------
    >>> from types import SimpleNamespace as T
    >>> trials = [T(id="a", meta={"split": "train"}), T(id="b", meta={"split": "val"}), T(id="c", meta={"split": "test"})]
    >>> dataset_split(trials)
    [Split(name='split=test', train_ids=('a', 'b'), test_ids=('c',))]
    """
    missing = [t.id for t in trials if t.meta.get("split") not in ("train", "val", "test")]
    if missing:
        raise ValueError(f"trial(s) {missing[:3]} have no train/val/test split; the 'dataset' protocol needs a "
                         "generated dataset (use louo, kfold ... for other trials)")
    train = [t.id for t in trials if t.meta["split"] in ("train", "val")]
    test = [t.id for t in trials if t.meta["split"] == "test"]
    if not train or not test:
        raise ValueError(f"the dataset's split has {len(train)} train/val and {len(test)} test trials; the 'dataset' "
                         "protocol needs both (set the spec's splits.test)")
    return [Split("split=test", train, test)]


def held_out_technique(trials: Sequence[Trial]) -> list[Split]:
    """Held-out technique: each technique's trials form the test set once.

    Parameters
    ----------
    trials : sequence of Trial
        Trials with unique ids and a known ``meta["technique"]`` (not None):
        a trial of unknown technique could belong to the held-out one.

    Returns
    -------
    list of Split
        One per technique, in sorted order, named ``"technique=<t>"``; test ids
        are that technique's trials, train ids all other trials.

    Raises
    ------
    ValueError
        If there are no trials, ids repeat, a trial's technique is unknown, or
        fewer than two techniques are present.

    Examples
    --------
    >>> from types import SimpleNamespace as T
    >>> trials = [T(id="a", meta={"technique": "left_to_right"}), T(id="b", meta={"technique": "vertical"})]
    >>> [s.name for s in held_out_technique(trials)]
    ['technique=left_to_right', 'technique=vertical']
    """
    return _leave_one_group_out(trials, "technique")


def k_fold(trials: Sequence[Trial], k: int, seed: int) -> list[Split]:
    """k-fold cross-validation over trials: every trial is tested exactly once.

    Parameters
    ----------
    trials : sequence of Trial
        Trials with unique ids.
    k : int
        Number of folds, ``2 <= k <= len(trials)``.
    seed : int
        Seed of the shuffle (``numpy.random.default_rng(seed).permutation``);
        same trials, k and seed give the same folds.

    Returns
    -------
    list of Split
        ``k`` splits named ``"fold=<i>/<k>"`` (i from 1); fold sizes differ by
        at most one (``numpy.array_split`` of the shuffled trials).

    Raises
    ------
    ValueError
        If there are no trials, ids repeat, or k is not a whole number in
        ``[2, len(trials)]``.

    Examples
    --------
    >>> from types import SimpleNamespace as T
    >>> trials = [T(id=f"t{i}", meta={}) for i in range(5)]
    >>> sorted(len(s.test_ids) for s in k_fold(trials, 2, seed=0))
    [2, 3]
    """
    ids = _ids(trials)
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or not 2 <= k <= len(ids):
        raise ValueError(f"k-fold needs a whole number of folds in [2, {len(ids)}] for {len(ids)} trials, got {k!r}")
    order = np.random.default_rng(seed).permutation(len(ids))
    splits = []
    for fold, members in enumerate(np.array_split(order, k), start=1):
        held_out = set(members.tolist())
        splits.append(
            Split(
                f"fold={fold}/{k}",
                [i for n, i in enumerate(ids) if n not in held_out],
                [i for n, i in enumerate(ids) if n in held_out],
            )
        )
    return splits


def held_out_nuisance(
    trials: Sequence[Trial], key: str, low: float, high: float, *, train_inside: bool = True
) -> list[Split]:
    """Held-out nuisance range: train on one side of ``[low, high]``, test on the other.

    Parameters
    ----------
    trials : sequence of Trial
        Trials with unique ids and a numeric value for ``key`` (see
        :func:`nuisance_value` for where it is looked up).
    key : str
        Dotted nuisance name, e.g. ``"light.intensity"``.
    low, high : float
        Closed range ``low <= value <= high``, ``low <= high``.
    train_inside : bool
        True: train on trials inside the range, test on those outside (a test
        of extrapolation). False: the other way round (interpolation).

    Returns
    -------
    list of Split
        A single split, named ``"<key> train in [low, high]"`` or
        ``"<key> train outside [low, high]"``.

    Raises
    ------
    ValueError
        If there are no trials, ids repeat, a trial lacks the key or its value
        is not a finite number, the range is empty, or one side of the split
        has no trial.

    Examples
    --------
    >>> from types import SimpleNamespace as T
    >>> trials = [T(id=f"t{i}", meta={"light.intensity": v}) for i, v in enumerate([0.2, 0.5, 0.9])]
    >>> held_out_nuisance(trials, "light.intensity", 0.0, 0.6)
    [Split(name='light.intensity train in [0, 0.6]', train_ids=('t0', 't1'), test_ids=('t2',))]
    """
    ids = _ids(trials)
    for name, bound in (("low", low), ("high", high)):
        if not _is_finite_number(bound):
            raise ValueError(f"held-out nuisance: {name} must be a finite number, got {bound!r}")
    if low > high:
        raise ValueError(f"held-out nuisance: empty range, low {low!r} > high {high!r}")
    inside = []
    for trial in trials:
        value = nuisance_value(trial, key)
        if not _is_finite_number(value):
            raise ValueError(f"trial {trial.id!r}: nuisance {key!r} must be a finite number, got {value!r}")
        inside.append(low <= value <= high)
    train = [i for i, is_in in zip(ids, inside) if is_in == train_inside]
    test = [i for i, is_in in zip(ids, inside) if is_in != train_inside]
    name = f"{key} train {'in' if train_inside else 'outside'} [{low:g}, {high:g}]"
    for side, members in (("train", train), ("test", test)):
        if not members:
            raise ValueError(f"held-out nuisance {name!r}: no trial left for {side}")
    return [Split(name, train, test)]


def nuisance_value(trial: Trial, key: str) -> Any:
    """Look up a nuisance value in a trial's metadata.

    Places tried, first hit wins: ``meta[key]`` (a flat dotted key, as our
    datasets' ``index.jsonl`` writes them), then ``meta["nuisance"][key]``,
    then the dotted path through nested dicts (``meta["light"]["intensity"]``),
    then the same path under ``meta["nuisance"]``.

    Parameters
    ----------
    trial : Trial
        The trial.
    key : str
        Dotted nuisance name, e.g. ``"light.intensity"``.

    Returns
    -------
    object
        The stored value, as stored.

    Raises
    ------
    ValueError
        If none of the places holds the key.

    Examples
    --------
    >>> from types import SimpleNamespace as T
    >>> nuisance_value(T(id="t", meta={"nuisance": {"light": {"intensity": 0.7}}}), "light.intensity")
    0.7
    """
    nested = trial.meta.get("nuisance")
    sources = [trial.meta, nested] if isinstance(nested, Mapping) else [trial.meta]
    for source in sources:
        if key in source:
            return source[key]
    for source in sources:
        found, value = _walk(source, key.split("."))
        if found:
            return value
    raise ValueError(f"trial {trial.id!r} has no nuisance value {key!r} (looked in meta and meta['nuisance'])")


#: Every protocol by name -> what it holds out, in the order of the paper's tables.
PROTOCOLS: dict[str, str] = {
    "louo": "leave one surgeon (user) out; JIGSAWS: the release's UserOut split files where found",
    "loso": "leave one supertrial out (the i-th trial of every user); JIGSAWS: the SuperTrialOut split "
            "files where found",
    "kfold": "k folds over the trials (k, seed)",
    "dataset": "the dataset's own split: train on its train and val episodes, test on its test episodes",
    "held_out_technique": "one split per technique",
    "held_out_nuisance": "test inside a nuisance range, train outside it (factor, test_range)",
}


#: ``split_files`` of :func:`make_splits`, for ``louo`` and ``loso``: use the JIGSAWS split files
#: where found and compute the splits otherwise, insist on the files, or always compute.
SPLIT_FILES: tuple[str, ...] = ("auto", "require", "ignore")

#: The JIGSAWS split-file scheme (:data:`stisenet.jigsaws.SPLIT_SCHEMES`) of a protocol.
_JIGSAWS_SCHEMES = {"louo": "UserOut", "loso": "SuperTrialOut"}


def make_splits(trials: Sequence[Trial], protocol: str, *, k: int = 5, seed: int = 0, factor: str | None = None,
                test_range: tuple[float, float] | None = None, split_files: str = "auto") -> list[Split]:
    """The splits of ``protocol`` (one of :data:`PROTOCOLS`) over ``trials``.

    ``k`` and ``seed`` are those of ``kfold``; ``factor`` (a nuisance key) and ``test_range``
    (low, high) those of ``held_out_nuisance``, which tests inside the range. ``split_files``
    (one of :data:`SPLIT_FILES`) decides, for ``louo`` and ``loso``, whether JIGSAWS split files
    are read (:func:`jigsaws_split_files`); splits computed for JIGSAWS trials in their absence
    say so in ``source``.
    """
    if split_files not in SPLIT_FILES:
        raise ValueError(f"split_files is {split_files!r}; use one of {', '.join(SPLIT_FILES)}")
    if protocol in _JIGSAWS_SCHEMES:
        splits = None
        if split_files != "ignore":
            splits = jigsaws_split_files(trials, protocol, required=split_files == "require")
        if splits is not None:
            return splits
        compute = leave_one_surgeon_out if protocol == "louo" else leave_one_supertrial_out
        splits = compute(trials)
        place = _jigsaws_task(trials)
        if place is not None:
            why = ("split files ignored" if split_files == "ignore" else
                   f"no Experimental_setup split files beside or above {place[0]}")
            splits = [replace(s, source=f"computed from the trials present ({why})") for s in splits]
        return splits
    if protocol == "kfold":
        return k_fold(trials, k, seed)
    if protocol == "held_out_technique":
        return held_out_technique(trials)
    if protocol == "dataset":
        return dataset_split(trials)
    if protocol == "held_out_nuisance":
        if factor is None or test_range is None:
            raise ValueError("held_out_nuisance needs a factor key and a test range [low, high]")
        return held_out_nuisance(trials, factor, *test_range, train_inside=False)
    raise ValueError(f"unknown protocol {protocol!r}; choose from {', '.join(PROTOCOLS)}")


def hold_out_validation(split: Split, fraction: float, seed: int = 0) -> tuple[Split, tuple[str, ...]]:
    """Carve validation trials out of a split's training trials; its test trials are never touched.

    Rule: ``max(1, round(fraction * n))`` of the split's ``n`` training trials, drawn by a
    permutation seeded by ``seed`` and the split's name (so each split draws its own, and the
    same inputs draw the same); at least one training trial must remain.

    Parameters
    ----------
    split : Split
    fraction : float
        Share of the training trials to validate on, in (0, 1).
    seed : int
        With the split's name, the seed of the draw.

    Returns
    -------
    (Split, tuple of str)
        The split without those trials in ``train_ids`` (same name, same test ids), and the
        validation ids; both in the split's order.

    Raises
    ------
    ValueError
        If ``fraction`` is not in (0, 1) or the split has fewer than two training trials.

    Examples
    --------
    >>> split, val = hold_out_validation(Split("fold=1/2", ["a", "b", "c", "d"], ["e"]), 0.25)
    >>> len(split.train_ids), len(val), split.test_ids, set(val) <= {"a", "b", "c", "d"}
    (3, 1, ('e',), True)
    """
    if not (_is_finite_number(fraction) and 0 < fraction < 1):
        raise ValueError(f"validation fraction {fraction!r}: use a number in (0, 1)")
    ids = split.train_ids
    if len(ids) < 2:
        raise ValueError(f"split {split.name!r} has {len(ids)} training trial(s): none can be held out to "
                         "validate on; validate without it (fraction 0)")
    n_val = min(len(ids) - 1, max(1, round(fraction * len(ids))))
    rng = np.random.default_rng([seed, zlib.crc32(split.name.encode("utf-8"))])
    chosen = set(rng.permutation(len(ids))[:n_val].tolist())
    val = tuple(i for n, i in enumerate(ids) if n in chosen)
    return Split(split.name, [i for n, i in enumerate(ids) if n not in chosen], split.test_ids), val


def _jigsaws_task(trials: Sequence[Trial]) -> tuple[Path, str] | None:
    """(task folder, task) of trials read from one JIGSAWS task folder; None for trials of another source."""
    if not trials or not all(t.meta.get("source") == "jigsaws" and t.meta.get("kinematics_file") for t in trials):
        return None
    places = {(Path(os.path.abspath(t.meta["kinematics_file"])).parents[2], t.meta["task"]) for t in trials}
    if len(places) > 1:
        raise ValueError(f"split files belong to one task folder, the trials come from {len(places)}; "
                         "evaluate one task folder at a time")
    return next(iter(places))


def _leave_one_group_out(trials: Sequence[Trial], key: str, label: str | None = None) -> list[Split]:
    """One split per value of ``meta[key]``, that value's trials held out, named ``<label>=<value>``."""
    label = label or key
    ids = _ids(trials)
    groups: list[Hashable] = []
    for trial in trials:
        value = trial.meta.get(key)
        if value is None:
            raise ValueError(f"trial {trial.id!r} has no {key} (meta[{key!r}] is missing or None)")
        groups.append(value)
    values = sorted(set(groups), key=_group_order)
    if len(values) < 2:
        raise ValueError(f"leave-one-{label}-out needs trials of at least 2 {label}s, got {[str(v) for v in values]}")
    return [
        Split(
            f"{label}={value}",
            [i for i, group in zip(ids, groups) if group != value],
            [i for i, group in zip(ids, groups) if group == value],
        )
        for value in values
    ]


def _group_order(value: Hashable) -> tuple:
    """Sort key of group values: numbers by value (2 before 10), then everything else by its text."""
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return (0, float(value), "")
    return (1, 0.0, f"{value}\x00{value!r}")


def _ids(trials: Sequence[Trial]) -> list[str]:
    """The trials' ids, checked to be present and unique."""
    if not trials:
        raise ValueError("no trials to split")
    ids = [trial.id for trial in trials]
    repeated = _repeated(ids)
    if repeated:
        raise ValueError(f"trial ids must be unique, repeated: {repeated}")
    return ids


def _repeated(ids: Sequence[str]) -> list[str]:
    return sorted(i for i, n in Counter(ids).items() if n > 1)


def _walk(source: Mapping, parts: list[str]) -> tuple[bool, Any]:
    """Follow ``parts`` through nested mappings: (found, value)."""
    value: Any = source
    for part in parts:
        if not isinstance(value, Mapping) or part not in value:
            return False, None
        value = value[part]
    return True, value


def _is_finite_number(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
