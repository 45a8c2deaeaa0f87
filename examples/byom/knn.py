"""A model written outside StiseBench's packages: k-nearest neighbours on per-frame kinematics.

It implements the predictor protocol (docs/predictors.md): ``predict(trial)`` returns one state id
per frame. Each frame is described by the trial's kinematics z-normalised per trial (so a surgeon's
or a technique's offsets drop out) next to their mean over a window of ``2 * half_window + 1``
frames; a scikit-learn k-NN classifier, fit on every ``stride``-th labelled frame of the training
trials, reads them. It has no e1/e2 codes, so robustness reports no drift or probe for it.

Use it from the command line::

    BYOM_TRAIN=runs/demo/data stise robustness --model examples/byom/knn.py:make --sweep SWEEP --out OUT
    stise evaluate --data DATA --protocol held_out_technique --model examples/byom/knn.py:make --out OUT

``stise robustness`` calls ``make()`` with no arguments (it trains on the ``train`` split of the
dataset named by ``$BYOM_TRAIN``); ``stise evaluate`` calls ``make(train_trials)`` once per split.
"""

from __future__ import annotations

import os

import numpy as np
from scipy.ndimage import uniform_filter1d
from sklearn.neighbors import KNeighborsClassifier


def frame_features(kinematics: np.ndarray, half_window: int) -> np.ndarray:
    """(T, 2K) per-frame features: per-trial z-scores and their moving mean."""
    kin = kinematics.astype(np.float64)
    z = (kin - kin.mean(0)) / (kin.std(0) + 1e-6)
    return np.hstack([z, uniform_filter1d(z, size=2 * half_window + 1, axis=0, mode="nearest")])


class KNNPredictor:
    """k-NN state estimation from kinematic windows.

    Parameters
    ----------
    n_neighbors : int
        Neighbours that vote.
    half_window : int
        Frames on either side of the moving mean (the model is non-causal).
    stride : int
        Keep every ``stride``-th labelled training frame.
    """

    variant = "knn"
    causal = False
    modalities = ("kin",)

    def __init__(self, n_neighbors: int = 15, half_window: int = 10, stride: int = 4):
        self.n_neighbors, self.half_window, self.stride = n_neighbors, half_window, stride
        self.state_names: list[str] | None = None
        self.classifier: KNeighborsClassifier | None = None

    def fit(self, trials) -> KNNPredictor:
        """Fit on the labelled frames of some trials (unlabelled frames, state -1, are left out)."""
        trials = list(trials)
        if not trials:
            raise ValueError("KNNPredictor.fit needs at least one training trial")
        x, y = [], []
        for trial in trials:
            keep = np.flatnonzero(trial.state >= 0)[::self.stride]
            x.append(frame_features(trial.kinematics, self.half_window)[keep])
            y.append(trial.state[keep])
        x, y = np.concatenate(x), np.concatenate(y)
        self.classifier = KNeighborsClassifier(n_neighbors=min(self.n_neighbors, len(y))).fit(x, y)
        self.state_names = list(trials[0].state_names)
        return self

    def predict(self, trial) -> np.ndarray:
        """(T,) int64 state ids of every frame of the trial."""
        if self.classifier is None:
            raise RuntimeError("KNNPredictor is not fitted; call fit(trials) first")
        return self.classifier.predict(frame_features(trial.kinematics, self.half_window)).astype(np.int64)


def make(train_trials=None) -> KNNPredictor:
    """The factory of ``--model examples/byom/knn.py:make``.

    Parameters
    ----------
    train_trials : list of Trial, optional
        The training trials (``stise evaluate`` gives each split's); without them, the ``train``
        split of the dataset folder in ``$BYOM_TRAIN``.
    """
    if train_trials is None:
        from stisenet.data import open_dataset

        folder = os.environ.get("BYOM_TRAIN")
        if not folder:
            raise ValueError("set BYOM_TRAIN to the dataset folder to train the k-NN model on")
        train_trials = list(open_dataset(folder, split="train"))
    return KNNPredictor().fit(train_trials)
