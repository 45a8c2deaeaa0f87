"""What a dataset is: its spec (:class:`DatasetSpec`, read by :func:`load_spec`) and the plan of its
episodes (:func:`plan_episodes`: each episode's seed, trial, split and nuisance values).

A spec and its seed fix every episode's plan, and an episode's plan fixes its arrays: planning is
pure, so any process (a worker, a resumed run, a sweep) plans the same episodes.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from generators.fileio import strict_from_dict
from generators.format import IMAGE_ARRAYS, read_json


class SpecError(ValueError):
    """A dataset spec (or its output folder) is unusable; the message says how to fix it."""


# -- spec ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrialsSpec:
    """Which trials: every technique x surgeon combination, `per_combination` times."""

    techniques: tuple[str, ...] = ("left_to_right", "right_to_left", "vertical_back_and_forth")
    surgeons: tuple[str, ...] = ("surgeon_a", "surgeon_b", "surgeon_c", "surgeon_d", "surgeon_e")
    per_combination: int = 1
    n_throws: int = 4
    duration_scale: float = 1.0
    fps: float = 10.0
    control_hz: float = 100.0

    def __post_init__(self) -> None:
        from generators.styles import get_surgeon, get_technique

        object.__setattr__(self, "techniques", tuple(self.techniques))
        object.__setattr__(self, "surgeons", tuple(self.surgeons))
        if not self.techniques or not self.surgeons:
            raise ValueError("techniques and surgeons must not be empty")
        for t in self.techniques:
            get_technique(t)
        for s in self.surgeons:
            get_surgeon(s)
        if self.per_combination < 1:
            raise ValueError(f"per_combination must be >= 1, got {self.per_combination}")


@dataclass(frozen=True)
class ImageSpec:
    """Image size and which image arrays (:data:`~generators.format.IMAGE_ARRAYS`) to render."""

    width: int = 256
    height: int = 256
    modalities: tuple[str, ...] = IMAGE_ARRAYS

    def __post_init__(self) -> None:
        object.__setattr__(self, "modalities", tuple(self.modalities))
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if self.width > 1024 or self.height > 1024:
            raise ValueError(f"image size {self.width}x{self.height} above 1024x1024")
        bad = set(self.modalities) - set(IMAGE_ARRAYS)
        if bad:
            raise ValueError(f"unknown modalities {sorted(bad)}; choose from {list(IMAGE_ARRAYS)}")


@dataclass(frozen=True)
class SplitSpec:
    """How episodes are split into train / val / test.

    ``by``: ``"random"`` (``val`` and ``test`` are fractions), ``"surgeon"`` or ``"technique"``
    (``val`` and ``test`` are lists of names), or ``"nuisance"`` (``factor``: a flat nuisance key;
    ``test`` is a ``[low, high]`` range of its value held out for testing, ``val`` a fraction of
    the rest).
    """

    by: str = "random"
    val: object = 0.0
    test: object = 0.0
    factor: str | None = None

    def __post_init__(self) -> None:
        if self.by not in ("random", "surgeon", "technique", "nuisance"):
            raise ValueError(f"splits.by must be random, surgeon, technique or nuisance, got {self.by!r}")
        if self.by == "random":
            for name in ("val", "test"):
                v = getattr(self, name)
                if not isinstance(v, (int, float)) or not 0 <= v < 1:
                    raise ValueError(f"splits.{name} must be a fraction in [0, 1) when splitting at random")
        if self.by in ("surgeon", "technique"):
            for name in ("val", "test"):
                v = getattr(self, name)
                if isinstance(v, (int, float)) and v == 0:
                    object.__setattr__(self, name, ())
                elif not isinstance(v, (list, tuple)):
                    raise ValueError(f"splits.{name} must be a list of {self.by} names")
                else:
                    object.__setattr__(self, name, tuple(v))
        if self.by == "nuisance":
            if not self.factor:
                raise ValueError("splits.factor (a nuisance key such as 'light.intensity') is required")
            if not (isinstance(self.test, (list, tuple)) and len(self.test) == 2 and self.test[0] <= self.test[1]):
                raise ValueError("splits.test must be a [low, high] range of the factor when splitting by nuisance")
            object.__setattr__(self, "test", tuple(float(v) for v in self.test))
            if not isinstance(self.val, (int, float)) or not 0 <= self.val < 1:
                raise ValueError("splits.val must be a fraction in [0, 1)")


@dataclass(frozen=True)
class DatasetSpec:
    """Everything that defines a dataset; JSON round-trips through :meth:`to_dict`/:meth:`from_dict`."""

    name: str = "stisebench"
    seed: int = 0
    trials: TrialsSpec = field(default_factory=TrialsSpec)
    image: ImageSpec = field(default_factory=ImageSpec)
    scene: dict = field(default_factory=dict)        # SceneConfig overrides
    nuisance: dict = field(default_factory=dict)     # see generators.nuisance.resolve
    splits: SplitSpec = field(default_factory=SplitSpec)
    chunk_frames: int = 16

    @classmethod
    def from_dict(cls, d: dict) -> "DatasetSpec":
        """The spec of a :meth:`to_dict` dict (or a user's JSON), validated; :class:`SpecError` if unusable."""
        if not isinstance(d, dict):
            raise SpecError("a dataset spec is a JSON object")
        kw = dict(d)
        for name, part in (("trials", TrialsSpec), ("image", ImageSpec), ("splits", SplitSpec)):
            kw[name] = strict_from_dict(part, d.get(name, {}), f"spec.{name}", SpecError)
        spec = strict_from_dict(cls, kw, "the spec", SpecError)
        spec.validate()
        return spec

    def to_dict(self) -> dict:
        """The spec as plain JSON data."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def scene_config(self):
        """The :class:`~sim.scene.SceneConfig` of :attr:`scene` (its overrides of the defaults)."""
        from sim.scene import SceneConfig

        names = {f.name for f in dataclasses.fields(SceneConfig)}
        unknown = sorted(set(self.scene) - names)
        if unknown:
            raise SpecError(f"unknown scene key(s) {unknown}; known: {sorted(names)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in self.scene.items()}
        if isinstance(kw.get("tissue_texture"), dict):
            from sim.appearance import TissueTexture

            kw["tissue_texture"] = TissueTexture(**kw["tissue_texture"])
        try:
            return SceneConfig(**kw)
        except (TypeError, ValueError) as e:
            raise SpecError(f"scene: {e}") from None

    def validate(self) -> None:
        """Raise :class:`SpecError` for what the parts cannot check alone (e.g. every nuisance value)."""
        if not isinstance(self.seed, int) or self.seed < 0:
            raise SpecError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.chunk_frames < 1:
            raise SpecError(f"chunk_frames must be >= 1, got {self.chunk_frames}")
        cfg = self.scene_config()
        if max(self.image.width, self.image.height) > cfg.max_render_size:
            raise SpecError(f"image size above scene.max_render_size ({cfg.max_render_size})")
        try:
            from generators.suture import TaskSpec

            TaskSpec(n_throws=self.trials.n_throws, fps=self.trials.fps, control_hz=self.trials.control_hz,
                     duration_scale=self.trials.duration_scale)
        except ValueError as e:
            raise SpecError(f"trials: {e}") from None
        s = self.splits
        if s.by in ("surgeon", "technique"):
            pool = self.trials.surgeons if s.by == "surgeon" else self.trials.techniques
            for name in tuple(s.val) + tuple(s.test):
                if name not in pool:
                    raise SpecError(f"splits: {name!r} is not one of the spec's {s.by}s {list(pool)}")
        plan_episodes(self)  # resolves every nuisance value: unknown factors or bad levels fail here


def load_spec(path: str | Path | None = None, preset: str | None = None,
              overrides: dict | None = None) -> DatasetSpec:
    """A spec from a preset (``tiny``, ``demo``, ``default``), then a JSON file at `path` merged
    over it, then `overrides` merged over that (nested objects merge key by key)."""
    from generators.presets import PRESETS

    d: dict = {}
    if preset is not None:
        if preset not in PRESETS:
            raise SpecError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
        d = json.loads(json.dumps(PRESETS[preset]))
    if path is not None:
        d = _merge(d, read_json(path, SpecError, "spec file"))
    if overrides:
        d = _merge(d, overrides)
    return DatasetSpec.from_dict(d)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# -- planning --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EpisodePlan:
    """One episode of a dataset: its id, its place in the dataset, its seed, trial, split and
    resolved nuisance values."""

    id: str
    index: int
    seed: int
    technique: str
    surgeon: str
    split: str
    nuisance: dict


def episode_seed(base_seed: int, index: int) -> int:
    """A well-mixed 32-bit seed for episode `index` of a dataset seeded `base_seed`."""
    return int(np.random.SeedSequence([base_seed, index]).generate_state(1)[0])


def plan_episodes(spec: DatasetSpec, nuisance_override: dict | None = None) -> list[EpisodePlan]:
    """Every episode of `spec`, in order, with its seed, task factors, split and nuisance values."""
    from generators import nuisance as nz

    nspec = spec.nuisance if nuisance_override is None else nuisance_override
    combos = [(t, s) for t in spec.trials.techniques for s in spec.trials.surgeons]
    raw = []
    for i in range(len(combos) * spec.trials.per_combination):
        technique, surgeon = combos[i % len(combos)]
        seed = episode_seed(spec.seed, i)
        try:
            values = nz.resolve(nspec, seed)
        except ValueError as e:
            raise SpecError(f"nuisance: {e}") from None
        raw.append((i, seed, technique, surgeon, values))
    splits = _assign_splits(spec.splits, raw, spec.seed)
    return [EpisodePlan(id=f"ep{i:05d}", index=i, seed=seed, technique=t, surgeon=s, split=sp, nuisance=v)
            for (i, seed, t, s, v), sp in zip(raw, splits)]


def _assign_splits(s: SplitSpec, raw: list, seed: int) -> list[str]:
    from generators import nuisance as nz

    n = len(raw)
    if s.by == "random":
        order = np.random.default_rng([seed, 0x5117]).permutation(n)
        n_test, n_val = int(round(s.test * n)), int(round(s.val * n))
        out = ["train"] * n
        for k, i in enumerate(order):
            out[i] = "test" if k < n_test else "val" if k < n_test + n_val else "train"
        return out
    if s.by in ("surgeon", "technique"):
        col = 3 if s.by == "surgeon" else 2
        return ["test" if r[col] in s.test else "val" if r[col] in s.val else "train" for r in raw]
    flat = [nz.flatten(r[4]) for r in raw]
    if s.factor not in flat[0]:
        raise SpecError(f"splits.factor {s.factor!r} is not a nuisance key; keys: {sorted(flat[0])}")
    lo, hi = s.test
    out = ["test" if lo <= f[s.factor] <= hi else "train" for f in flat]
    rest = [i for i, v in enumerate(out) if v == "train"]
    order = np.random.default_rng([seed, 0x5117]).permutation(len(rest))
    for k in order[: int(round(s.val * len(rest)))]:
        out[rest[k]] = "val"
    return out
