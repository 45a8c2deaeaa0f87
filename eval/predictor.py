"""The predictor protocol: what the test bed needs of a model, so it can score anyone's.

:func:`eval.evaluate.evaluate` and :func:`eval.robustness.evaluate_robustness` (and ``stise
evaluate`` / ``stise robustness``) score every model through :class:`Predictor`: the runs this
project trains (:class:`RunPredictor` wraps a :class:`stisenet.run.RunModel`) and any outside
model. docs/predictors.md has the whole contract; in short, a predictor is an object with

``predict(trial) -> numpy.ndarray``
    Per-frame state of a :class:`stisenet.trial.Trial` (docs/format.md), at the trial's own frame
    rate: ``(T,)`` integer state ids, or ``(T, C)`` float scores (logits or probabilities; the
    argmax is taken), ``T = trial.n_frames``, ``C`` the number of states of the data.

and, optionally,

``codes(trial) -> dict``
    ``{"e1": (n, D1), "e2": (n, D2)}`` float per-frame codes, for the drift, probe and UMAP parts
    of the robustness analysis; without it those are None for the model.
``code_fps`` : float
    The rate of the rows of ``codes``: ``n`` is the number of frames of the trial resampled to
    that rate (:func:`stisenet.windows.resample_indices`); without it ``n = T``.
``state_names`` : list of str
    The vocabulary of the predicted ids; checked against the data's when given.
``variant``, ``modalities``, ``causal``
    Reported in the results (defaults ``"external"``, None, None); ``causal`` also picks the
    table of :func:`eval.evaluate.evaluate` a predictor's row goes to.

:func:`load_factory` reads ``module:factory`` specs (a ``.py`` file or an importable module) as
the command line's ``--model`` does.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from generators.fileio import DataError

__all__ = ["Predictor", "PredictorError", "RunPredictor", "as_predictor", "call_factory", "check_codes",
           "check_signature", "has_codes", "load_factory", "predict_labels", "spec_name", "unique_names"]

EXTERNAL = "external"


class PredictorError(ValueError):
    """A predictor that cannot be used or gave unusable output: one line naming it and the fix."""


@runtime_checkable
class Predictor(Protocol):
    """A model the test bed can score; see the module notes for the optional members."""

    def predict(self, trial) -> np.ndarray:
        """Per-frame state ids (T,) int, or per-frame state scores (T, C) float, of ``trial``."""
        ...


class RunPredictor:
    """A trained run of this project (:class:`stisenet.run.RunModel`) as a :class:`Predictor`.

    Codes are given at the run's model rate (``code_fps = run.spec.fps``), and only by variants
    that have them (not ``"na"`` nor the baselines: then the instance has no ``codes``). The
    network runs once per trial: ``predict`` keeps that trial's codes for the ``codes`` call
    that follows it.

    Parameters
    ----------
    run : stisenet.run.RunModel
        The loaded run (:func:`stisenet.run.load_run`).
    batch_size : int
        Windows per forward pass.
    mode : {"window", "stream"}, optional
        How whole trials are read (:mod:`stisenet.run`); default the run's ``inference``. Kept,
        resolved, as the attribute ``inference``.
    blank : tuple of str, optional
        Modalities whose input is set to 0 on every frame (:meth:`stisenet.run.RunModel.trial_outputs`):
        the run scored without its kinematics, events or visual features.
    """

    def __init__(self, run, *, batch_size: int = 64, mode: str | None = None, blank: tuple[str, ...] = ()):
        run.check_blank(blank)
        self.run, self.batch_size, self.blank = run, batch_size, tuple(blank)
        self.inference = run.resolve_mode(mode)
        config = run.model.config
        self.state_names = list(run.state_names)
        self.variant, self.causal = config.variant, bool(config.causal)
        self.modalities = list(run.spec.modalities)
        self.code_fps = run.spec.fps
        self._last: tuple[Any, dict[str, np.ndarray]] | None = None
        if getattr(run.model, "E", None) is not None:
            self.codes = self._codes

    def predict(self, trial) -> np.ndarray:
        """(T, C) float32 logits of every frame of the trial, at its own rate."""
        from stisenet.windows import model_frame_of

        keys = ("logits", "e1", "e2") if has_codes(self) else ("logits",)
        out = self.run.trial_outputs(trial, keys, batch_size=self.batch_size, model_rate=True, mode=self.inference,
                                      blank=self.blank)
        self._last = (trial, {k: out[k].float().cpu().numpy() for k in keys[1:]})
        frame = model_frame_of(trial.n_frames, trial.meta["fps"], self.code_fps)
        return out["logits"].float().cpu().numpy()[frame]

    def _codes(self, trial) -> dict[str, np.ndarray]:
        """e1 and e2 (n, D) at the model rate."""
        if self._last is None or self._last[0] is not trial:
            self.predict(trial)
        return self._last[1]


def as_predictor(model, *, batch_size: int = 64, name: str = "model"):
    """``model`` as a :class:`Predictor`: a RunModel is wrapped in :class:`RunPredictor`.

    Raises
    ------
    PredictorError
        If ``model`` is neither a RunModel nor has a ``predict`` method.
    """
    from stisenet.run import RunModel

    if isinstance(model, RunModel):
        return RunPredictor(model, batch_size=batch_size)
    if not callable(getattr(model, "predict", None)):
        raise PredictorError(f"model {name!r} ({type(model).__name__}) has no predict(trial) method; "
                             "give a Predictor (docs/predictors.md)")
    return model


def has_codes(predictor) -> bool:
    """Whether a predictor gives e1/e2 codes."""
    return callable(getattr(predictor, "codes", None))


def predict_labels(predictor, trial, n_states: int, name: str = "model") -> np.ndarray:
    """The predictor's state ids of every frame of a trial, checked: (T,) int64 in ``0 .. n_states - 1``.

    Raises
    ------
    PredictorError
        On output of the wrong length, rank or dtype, with NaN/inf scores, ids out of range or a
        score width other than ``n_states``.
    """
    where = f"model {name!r} on trial {trial.id!r}"
    try:
        out = np.asarray(predictor.predict(trial))
    except (PredictorError, DataError):  # DataError: the trial's stored data, reported as it is
        raise
    except Exception as err:  # an outside model's own failure, reported as one line naming it
        raise PredictorError(f"{where}: predict failed: {type(err).__name__}: {_first_line(err)}") from None
    n = trial.n_frames
    if out.ndim not in (1, 2) or out.shape[0] != n:
        raise PredictorError(f"{where}: predict gave shape {out.shape}; return (T,) ids or (T, C) scores "
                             f"with T = {n} frames")
    if out.ndim == 2:
        if not np.issubdtype(out.dtype, np.floating):
            raise PredictorError(f"{where}: (T, C) scores must be float, got {out.dtype}")
        if out.shape[1] != n_states:
            raise PredictorError(f"{where}: scores have {out.shape[1]} columns; the data has {n_states} states")
        if not np.isfinite(out).all():
            raise PredictorError(f"{where}: scores hold NaN or inf")
        return out.argmax(-1).astype(np.int64)
    if not np.issubdtype(out.dtype, np.integer):
        raise PredictorError(f"{where}: (T,) state ids must be integers, got {out.dtype}; "
                             "return (T, C) float scores instead of float ids")
    if n and (out.min() < 0 or out.max() >= n_states):
        raise PredictorError(f"{where}: state ids span {out.min()}..{out.max()}; the data's are 0..{n_states - 1}")
    return out.astype(np.int64)


def check_codes(predictor, trial, name: str = "model") -> dict[str, np.ndarray]:
    """The predictor's e1/e2 codes of a trial, checked: float (n, D) each, finite, n rows as documented.

    Raises
    ------
    PredictorError
        On a missing code, the wrong rank or number of rows, or NaN/inf.
    """
    from stisenet.windows import resample_indices

    where = f"model {name!r} on trial {trial.id!r}"
    fps = getattr(predictor, "code_fps", None)
    rows = trial.n_frames if fps is None else len(resample_indices(trial.n_frames, trial.meta["fps"], fps))
    try:
        codes = predictor.codes(trial)
    except (PredictorError, DataError):
        raise
    except Exception as err:
        raise PredictorError(f"{where}: codes failed: {type(err).__name__}: {_first_line(err)}") from None
    if not isinstance(codes, dict) or not {"e1", "e2"} <= set(codes):
        raise PredictorError(f"{where}: codes must return a dict with 'e1' and 'e2'")
    out = {}
    for key in ("e1", "e2"):
        value = np.asarray(codes[key])
        if value.ndim != 2 or value.shape[0] != rows:
            raise PredictorError(f"{where}: code {key} has shape {value.shape}; expected ({rows}, D) "
                                 f"(one row per frame{'' if fps is None else f' at code_fps {fps}'})")
        if not np.issubdtype(value.dtype, np.floating) or not np.isfinite(value).all():
            raise PredictorError(f"{where}: code {key} must be finite floats, got {value.dtype}")
        out[key] = value
    return out


# ------------------------------------------------------------------ module:factory specs ---------

def load_factory(spec: str) -> Callable:
    """The factory named by ``spec``: ``path/to/file.py:NAME`` or ``package.module:NAME``.

    Raises
    ------
    PredictorError
        On a spec without ``:``, a missing file or module, a module that fails to import, or a
        missing or non-callable attribute.
    """
    module_part, sep, attr = spec.rpartition(":")
    if not sep or not module_part or not attr:
        raise PredictorError(f"--model {spec!r}: write MODULE:FACTORY, e.g. examples/byom/knn.py:make "
                             "or mypkg.mymodel:make")
    if module_part.endswith(".py"):
        path = Path(module_part)
        if not path.is_file():
            raise PredictorError(f"--model {spec!r}: no file {path}")
        module_name = f"_stise_model_{path.stem}"
        loader = importlib.util.spec_from_file_location(module_name, path)
        module = importlib.util.module_from_spec(loader)
        sys.modules[module_name] = module  # dataclasses and pickling look the module up
        try:
            loader.loader.exec_module(module)
        except Exception as err:
            sys.modules.pop(module_name, None)
            raise PredictorError(f"--model {spec!r}: {path} failed to import: "
                                 f"{type(err).__name__}: {_first_line(err)}") from None
    else:
        try:
            module = importlib.import_module(module_part)
        except ModuleNotFoundError as err:
            raise PredictorError(f"--model {spec!r}: no module {err.name!r}; give a .py file or put the "
                                 "package on PYTHONPATH") from None
        except Exception as err:
            raise PredictorError(f"--model {spec!r}: module {module_part} failed to import: "
                                 f"{type(err).__name__}: {_first_line(err)}") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise PredictorError(f"--model {spec!r}: {module_part} has no callable {attr!r}")
    return factory


def call_factory(factory: Callable, label: str, *args) -> Any:
    """``factory(*args)``, checked: its signature must take ``args`` and it must return a Predictor.

    ``label`` names the factory in errors (``"--model 'knn.py:make'"``, ``"model 'knn'"``).

    Raises
    ------
    PredictorError
        When the factory cannot be called with ``args``, fails, or returns no Predictor.
    """
    check_signature(factory, label, *args)
    try:
        predictor = factory(*args)
    except PredictorError:
        raise
    except Exception as err:
        raise PredictorError(f"{label}: the factory failed: {type(err).__name__}: {_first_line(err)}") from None
    if not callable(getattr(predictor, "predict", None)):
        raise PredictorError(f"{label}: the factory returned a {type(predictor).__name__}, which has no "
                             "predict(trial) method; return a Predictor (docs/predictors.md)")
    return as_predictor(predictor)


def check_signature(factory: Callable, label: str, *args) -> None:
    """Raise :class:`PredictorError` unless ``factory`` can be called with ``args`` (without calling it)."""
    want = "no arguments" if not args else "the training trials (a list of Trial)"
    try:
        inspect.signature(factory).bind(*args)
    except TypeError:
        raise PredictorError(f"{label}: the factory must accept {want}") from None
    except ValueError:  # no signature to read (some builtins): calling it will tell
        pass


def spec_name(spec: str) -> str:
    """A model's default name from its spec: the file's stem or the module's last part (``knn``)."""
    module_part = spec.rpartition(":")[0]
    return Path(module_part).stem if module_part.endswith(".py") else module_part.rsplit(".", 1)[-1]


def unique_names(bases: Sequence[str]) -> list[str]:
    """The names made unique in order with ``-2``, ``-3`` ... suffixes."""
    names: list[str] = []
    for base in bases:
        name, i = base, 1
        while name in names:
            i += 1
            name = f"{base}-{i}"
        names.append(name)
    return names


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else "(no message)"
