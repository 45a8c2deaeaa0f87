"""Carrying models and trials between state vocabularies: our S1-S11 and JIGSAWS' G1-G15.

Both go through the documented native -> JIGSAWS state map of :mod:`generators.states`:

- :func:`head_map` gives, per target class, the source classes that map to it; ``stise finetune
  --head map`` initialises a read-out from it (sim-pretraining, then real fine-tuning);
- :func:`to_vocabulary` relabels a trial into another vocabulary, and :func:`cotraining_mix` mixes
  real trials with the relabelled ones at a chosen share: ``stise train --cotrain`` (co-training on
  real and simulated trials at once).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from stisenet.trial import Trial

__all__ = ["cotraining_mix", "head_map", "to_vocabulary"]


def head_map(source_names: list[str], target_names: list[str]) -> dict[str, list[int]]:
    """Target class -> source classes, through the native -> JIGSAWS state map (codes first in the names).

    Native states go to their JIGSAWS gesture when the targets are gestures; between two vocabularies
    of one kind the codes are matched as they are.

    Examples
    --------
    >>> head_map(["S1 reach needle", "S2 grasp", "S3 position"], ["G1", "G2"])
    {'0': [0], '1': [1]}
    >>> head_map(["S2 grasp", "S1 reach needle"], ["S1", "S2"])  # native -> native: by code
    {'0': [1], '1': [0]}
    """
    from generators.states import BY_CODE

    src = [n.split()[0] for n in source_names]
    tgt = [n.split()[0] for n in target_names]
    if all(c in BY_CODE for c in src) and not all(c in BY_CODE for c in tgt):  # native -> their JIGSAWS gesture
        src = [BY_CODE[c].jigsaws or "" for c in src]
    return {str(t): [i for i, c in enumerate(src) if c == code] for t, code in enumerate(tgt)}


def to_vocabulary(trial: Trial, target_names: list[str]) -> Trial:
    """``trial`` with its states re-expressed in ``target_names`` through :func:`head_map`.

    A state that maps to no target class (our S11, a gesture ``target_names`` lacks) becomes -1,
    unlabelled, which the state loss skips. Kinematics, events, meta and loaders are shared, not
    copied. It lets simulated trials train beside JIGSAWS ones (co-training), which a run accepts
    only in one state vocabulary. A trial already in ``target_names`` comes back as it is.

    Examples
    --------
    >>> import numpy as np
    >>> from stisenet.trial import Trial
    >>> sim = Trial("t", np.zeros((3, 1), np.float32), np.array([0, 10, 1]), None,
    ...             {"surgeon": "A", "technique": None, "fps": 10.0}, ["x"],
    ...             ["S1 reach needle", "S2 grasp needle", "S3", "S4", "S5", "S6", "S7", "S8", "S9", "S10", "S11"])
    >>> to_vocabulary(sim, ["G1 Reaching for needle", "G2 Positioning needle"]).state.tolist()
    [0, -1, 1]
    """
    if list(trial.state_names) == list(target_names):
        return trial
    lut = np.full(len(trial.state_names) + 1, -1, np.int64)  # the last entry: -1 stays -1
    for target, sources in head_map(list(trial.state_names), list(target_names)).items():
        lut[sources] = int(target)
    return dataclasses.replace(trial, state=lut[np.where(trial.state < 0, len(trial.state_names), trial.state)],
                               state_names=list(target_names))


def cotraining_mix(real: list[Trial], extra: list[Trial], real_share: float) -> tuple[list[Trial], float]:
    """Training trials for co-training: ``real`` beside ``extra``, one of them repeated, so that about
    ``real_share`` of the trial seconds are real.

    Windows are drawn uniformly over the frames, so the share of seconds is, up to each trial's
    last partial window, the share of real windows a run samples. The real trials are repeated
    when the share asked for is above their own; otherwise the extra trials are. The repeat count
    is the integer whose share lies nearest ``real_share``. The trials must share one state
    vocabulary (:func:`to_vocabulary`).

    Returns
    -------
    trials : list of Trial
        ``real`` then ``extra``, one of the two repeated.
    share : float
        The share of trial seconds the real trials reach.

    Examples
    --------
    >>> import numpy as np
    >>> from stisenet.trial import Trial
    >>> def trial(n):
    ...     return Trial(f"t{n}", np.zeros((n, 1), np.float32), np.zeros(n, np.int64), None,
    ...                  {"surgeon": "A", "technique": None, "fps": 10.0}, ["x"], ["G1"])
    >>> mix, share = cotraining_mix([trial(10)], [trial(30), trial(30)], 0.5)  # real 6 times
    >>> len(mix), share
    (8, 0.5)
    >>> mix, share = cotraining_mix([trial(30)], [trial(10)], 0.25)  # extra 9 times
    >>> len(mix), share
    (10, 0.25)
    """
    if not 0 < real_share < 1:
        raise ValueError(f"real_share is {real_share!r}; use a share in (0, 1)")
    if not real or not extra:
        raise ValueError("co-training needs real and extra trials")
    seconds = [sum(t.n_frames / t.meta["fps"] for t in trials) for trials in (real, extra)]
    wanted = real_share / (1 - real_share) * seconds[1] / seconds[0]  # the real repeat that hits the share
    if wanted >= 1:
        reps = [(r, 1) for r in {int(wanted), int(wanted) + 1}]
    else:  # the extra trials' repeat instead
        reps = [(1, r) for r in {max(1, int(1 / wanted)), int(1 / wanted) + 1}]

    def share(r: tuple[int, int]) -> float:
        return r[0] * seconds[0] / (r[0] * seconds[0] + r[1] * seconds[1])

    r_real, r_extra = min(sorted(reps), key=lambda r: abs(share(r) - real_share))
    return [*real] * r_real + list(extra) * r_extra, share((r_real, r_extra))
