"""Datasets on disk (format version 1): spec, planning, the episode worker, writer and executors.

Layout (see DESIGN.md and the README)::

    DATASET/
      dataset.json        format_version, generator version, resolved spec, schema, vocabularies, fps
      index.jsonl         one line per finished episode (id, split, technique, surgeon, seed,
                          n_frames, every sampled nuisance value under flat dotted keys)
      episodes/<id>/
        meta.json         the episode's resolved parameters and seeds
        data.zarr         the arrays of :data:`SCHEMA`

An episode becomes visible only when complete: it is written under ``episodes/.tmp-*`` (its
images streamed in chunk by chunk as they render, so a worker's memory does not grow with the
episode) and renamed into place. ``index.jsonl`` is rebuilt from the finished episodes' ``meta.json`` at every
start, so a run killed at any point resumes by rerunning the same command, and the result equals
an uninterrupted run (same spec + seed -> identical arrays).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import sys
import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from generators.extras import require

FORMAT_VERSION = 1
#: Bumped whenever the same spec would give different arrays, so that resuming never mixes episodes
#: of two generator versions in one dataset. 0.2.0: the thread has 8 links, not 16. 0.3.0: frames
#: are rendered in batches of tiles, which moves a few anti-aliased edge pixels. 0.4.0: sensor noise
#: draws its normal deviates by inverse transform from 16-bit integers, defocus blurs in 8 bits,
#: glare centres are drawn on 8-bit luminance, and trajectories slerp through MuJoCo (1e-15 moves).
GENERATOR_VERSION = "0.4.0"

#: Arrays of an episode's data.zarr: dtype, shape (T frames, H x W image), unit, meaning.
SCHEMA: dict[str, dict[str, str]] = {
    "rgb": {"dtype": "uint8", "shape": "(T, H, W, 3)", "unit": "", "meaning": "endoscope image, after image nuisances"},
    "mask": {"dtype": "uint8", "shape": "(T, H, W)", "unit": "class id",
             "meaning": "0 background, 1 tissue, 2 left instrument, 3 right instrument, 4 needle, 5 thread"},
    "depth": {"dtype": "float16", "shape": "(T, H, W)", "unit": "m", "meaning": "distance along the optical axis"},
    "kinematics": {"dtype": "float32", "shape": "(T, K)", "unit": "see kinematics_columns",
                   "meaning": "38 JIGSAWS-layout PSM columns, then named extras"},
    "events": {"dtype": "uint8", "shape": "(T, E)", "unit": "0/1", "meaning": "see event_names"},
    "state": {"dtype": "int16", "shape": "(T,)", "unit": "state id", "meaning": "S1..S11 as 0..10, -1 unlabelled"},
    "time": {"dtype": "float64", "shape": "(T,)", "unit": "s", "meaning": "simulation time of the frame"},
    "camera_K": {"dtype": "float64", "shape": "(T, 3, 3)", "unit": "px", "meaning": "pinhole intrinsics, OpenCV"},
    "camera_T_world": {"dtype": "float64", "shape": "(T, 4, 4)", "unit": "m",
                       "meaning": "world -> camera, OpenCV axes (x right, y down, z forward)"},
    "needle_pose": {"dtype": "float64", "shape": "(T, 7)", "unit": "m, quaternion wxyz",
                    "meaning": "needle body pose in the world frame (ground truth)"},
}
IMAGE_ARRAYS = ("rgb", "mask", "depth")


class SpecError(ValueError):
    """A dataset spec (or its output folder) is unusable; the message says how to fix it."""


# -- spec ------------------------------------------------------------------------------------------

def _take(d: dict, cls, where: str):
    """Build dataclass `cls` from dict `d`, refusing unknown keys."""
    if not isinstance(d, dict):
        raise SpecError(f"{where} must be an object, got {type(d).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise SpecError(f"unknown key(s) {unknown} in {where}; known: {sorted(names)}")
    try:
        return cls(**d)
    except (TypeError, ValueError) as e:
        raise SpecError(f"{where}: {e}") from None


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
        if not isinstance(d, dict):
            raise SpecError("a dataset spec is a JSON object")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SpecError(f"unknown key(s) {unknown} in the spec; known: {sorted(known)}")
        kw = dict(d)
        kw["trials"] = _take(d.get("trials", {}), TrialsSpec, "trials")
        kw["image"] = _take(d.get("image", {}), ImageSpec, "image")
        kw["splits"] = _take(d.get("splits", {}), SplitSpec, "splits")
        spec = cls(**kw)
        spec.validate()
        return spec

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def scene_config(self):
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


# -- planning --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EpisodePlan:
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


# -- one episode -----------------------------------------------------------------------------------

def index_line(meta: dict) -> dict:
    """The dataset-index record of an episode, from its meta.json."""
    from generators import nuisance as nz

    line = {k: meta[k] for k in ("id", "split", "technique", "surgeon", "seed", "n_frames")}
    line.update(nz.flatten(meta["nuisance"]))
    return line


def episode_setup(spec: DatasetSpec, plan: EpisodePlan):
    """The episode's ``(TaskSpec, SceneConfig)``: its trial, and the scene with its structural
    nuisances applied (parametric and per-frame ones are applied to the compiled scene)."""
    from generators import nuisance as nz
    from generators.suture import TaskSpec, scene_config_for

    tr = spec.trials
    task = TaskSpec(technique=plan.technique, surgeon=plan.surgeon, n_throws=tr.n_throws, fps=tr.fps,
                    control_hz=tr.control_hz, duration_scale=tr.duration_scale)
    return task, nz.apply_structural(scene_config_for(task, spec.scene_config()), plan.nuisance)


def finish_frame(values: dict, seed: int, frame: dict[str, np.ndarray], index: int) -> dict[str, np.ndarray]:
    """Frame `index` of an episode as the dataset stores it: its RGB after the episode's image
    nuisances (`values`, `seed`), its depth as float16; the mask as rendered."""
    from generators import nuisance as nz

    out = dict(frame)
    if "rgb" in out:
        out["rgb"] = nz.corrupt_image(out["rgb"], values, seed, index)
    if "depth" in out:
        out["depth"] = out["depth"].astype(np.float16)
    return out


def _finish_if_even(finish, frame: dict[str, np.ndarray], index: int) -> dict[str, np.ndarray]:
    """The render server's share of :class:`_FrameWriter`'s finishing: the even frames."""
    return frame if index % 2 else finish(frame, index)


class _FrameWriter:
    """Frame sink of an episode: appends whole chunks of finished frames (:func:`finish_frame`) to
    the episode's zarr arrays as they arrive, so an episode's images are never all in memory.

    It also makes the trial's renderer (:meth:`make_renderer`). In-process, the frames come
    through the trial's ``frame_sink`` (this writer's ``__call__``) and are finished here. With
    `remote`, a :class:`~sim.remote.RemoteRenderer` renders them in its server and sends them here
    itself, the last ones possibly after the trial has returned (:meth:`close` waits for them).
    The server finishes the even frames and this writer the odd ones: the server, rendering, is
    the busier process, and a frame's finish depends on its index alone, so where it runs changes
    no byte (at 256² this split gave 59-61 frames/s against 55-57 with the server finishing all).
    """

    def __init__(self, group, chunk: int, finish, remote: bool = False):
        self.group, self.chunk, self.finish, self.remote = group, chunk, finish, remote
        self.n = 0
        self.buffers: dict[str, list[np.ndarray]] = {}
        self.arrays: dict = {}
        self.renderer = None
        self._abandoned = False

    def make_renderer(self, scene, width: int, height: int, modalities: tuple[str, ...]):
        from sim.remote import RemoteRenderer
        from sim.render import Renderer

        if not self.remote:
            return Renderer(scene, width, height, modalities=modalities)
        self.renderer = RemoteRenderer(scene, width, height, modalities=modalities,
                                       postprocess=functools.partial(_finish_if_even, self.finish),
                                       sink=functools.partial(self.__call__, odd_only=True))
        return self.renderer

    def __call__(self, frames: list[dict[str, np.ndarray]], odd_only: bool = False) -> None:
        if self._abandoned:
            return
        self._append([self.finish(f, i) if i % 2 or not odd_only else f for i, f in enumerate(frames, self.n)])

    def close(self) -> None:
        """Wait for the last frames (from a remote renderer), then write the last partial chunks."""
        if self.renderer is not None:
            self.renderer.join()
        self._write(final=True)

    def abandon(self) -> None:
        """Drop every frame from now on (the episode failed; its directory is being removed)."""
        self._abandoned = True
        self.buffers.clear()

    def _append(self, frames: list[dict[str, np.ndarray]]) -> None:
        for f in frames:
            for key, img in f.items():
                self.buffers.setdefault(key, []).append(img)
            self.n += 1
        self._write(final=False)

    def _write(self, final: bool) -> None:
        for key, buf in self.buffers.items():
            while len(buf) >= self.chunk or (final and buf):
                block = np.stack(buf[:self.chunk])
                del buf[:self.chunk]
                if key not in self.arrays:
                    # Image chunks are never all fill value: write_empty_chunks spares zarr's scan of each.
                    self.arrays[key] = self.group.create_array(
                        key, shape=(0,) + block.shape[1:], chunks=(self.chunk,) + block.shape[1:], dtype=block.dtype,
                        config={"write_empty_chunks": True})
                self.arrays[key].append(block, axis=0)


def generate_episode(spec_dict: dict, plan_dict: dict, out_dir: str) -> dict:
    """Generate one episode into ``out_dir/episodes/<id>`` (atomically); return its index line.

    Runs in worker processes: takes and returns plain data only. If the render server (see
    :func:`limit_threads`) dies during the episode, the episode is generated once more, with a new
    server; the arrays are the same (:func:`generate_in_turn` of this one episode).
    """
    (line,) = generate_in_turn([(spec_dict, plan_dict, out_dir)])
    return line


def generate_in_turn(jobs: list[tuple[dict, dict, str]]) -> Iterable[dict]:
    """Generate episodes (:func:`generate_episode`'s arguments) one after another in this process,
    yielding their index lines; a one-worker run's loop.

    Where the frames render in a server (see :func:`limit_threads`), an episode is committed after
    the next one's trial has run: that trial simulates while the server renders the last frames of
    the one before, so neither process waits for the other at an episode's end. Two episodes are
    so under way at a time: an error (or a kill) discards both, and a rerun generates both. If the
    server dies, the episodes whose frames it still owed are generated once more, one by one, with
    a new server.
    """
    from sim.remote import ServerDied, render_server

    if jobs and jobs[0][0]["image"]["modalities"] and thread_budget() >= 2:
        render_server()  # started now, its interpreter starts while the first scene builds
    waiting = None  # (job, second step) of an episode whose last frames are rendering
    try:
        for job in [*jobs, None]:
            started = done = died = None
            lost = []  # jobs that lost frames to a dead server
            try:
                if job is not None:
                    try:
                        started = _start(*job)
                    except ServerDied as e:
                        lost, died = [job], e
                if waiting is not None:
                    before, waiting = waiting, None
                    try:
                        done = _finish(before[1])  # still done if its frames were all in when the server died
                    except ServerDied as e:
                        lost, died = [before[0], *lost], e
                if died is not None and _pending(started):  # its trial ran, its frames died with the server
                    _close(started)
                    started, lost = None, [*lost, job]
            except BaseException:
                _close(started)
                raise
            if _pending(started):
                waiting = (job, started)
            for line in (done, started):
                if isinstance(line, dict):
                    yield line
            if lost:
                print(f"stise: episode(s) {', '.join(j[1]['id'] for j in lost)}: {died}; generating them again",
                      file=sys.stderr)
                for j in lost:
                    yield _finish(_start(*j))
    finally:
        if waiting is not None:
            waiting[1].close()


def _start(spec_dict: dict, plan_dict: dict, out_dir: str):
    """Run an episode's trial: its index line if that finished the episode (or it was done
    already), else its second step (:func:`_finish` it)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    spec = DatasetSpec.from_dict(spec_dict)
    plan = EpisodePlan(**plan_dict)
    final = Path(out_dir) / "episodes" / plan.id
    if final.exists():
        return index_line(json.loads((final / "meta.json").read_text()))
    steps = _episode_steps(spec, plan, final)
    try:
        next(steps)
    except StopIteration as stop:
        return stop.value
    return steps


def _finish(started) -> dict:
    """The index line of an episode `_start` gave: its second step run (waits for its last frames
    and commits the episode), where it had one."""
    if not _pending(started):
        return started
    try:
        next(started)
    except StopIteration as stop:
        return stop.value
    raise AssertionError("an episode's steps are two")


def _pending(started) -> bool:
    return started is not None and not isinstance(started, dict)


def _close(started) -> None:
    if _pending(started):
        started.close()  # its clean-up runs: nothing of the episode is left on disk


def _episode_steps(spec: DatasetSpec, plan: EpisodePlan, final: Path):
    """Generate an episode in two steps (a generator): the trial, and then, where its frames render
    in a server and so may still be rendering, the wait for them and the commit (the generator's
    return value is the index line). The episode becomes visible only when complete; a failure
    or a ``close()`` between the steps leaves nothing on disk."""
    import zarr

    from generators import nuisance as nz
    from generators.suture import run_trial

    task, cfg = episode_setup(spec, plan)
    values = plan.nuisance
    images = bool(spec.image.modalities)  # a kinematics-only dataset renders nothing
    tmp = final.parent / f".tmp-{plan.id}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    writer = None
    try:
        group = zarr.open_group(str(tmp / "data.zarr"), mode="w")
        # With a core to spare, the frames render (and are finished) in a process beside the trial.
        writer = _FrameWriter(group, spec.chunk_frames, functools.partial(finish_frame, values, plan.seed),
                              remote=images and thread_budget() >= 2)
        res = run_trial(task, plan.seed, scene_config=cfg,
                        image_size=(spec.image.width, spec.image.height) if images else None,
                        modalities=spec.image.modalities,
                        after_build=lambda scene: nz.apply_parametric(scene, values),
                        before_frame=lambda scene, i: nz.on_frame(scene, values, plan.seed, i),
                        frame_sink=writer, make_renderer=writer.make_renderer)
        if writer.renderer is not None:
            yield  # the last frames render while the caller goes on (generate_in_turn: the next trial)
        writer.close()
        arrays = res.arrays
        arrays["kinematics"] = nz.corrupt_kinematics(arrays["kinematics"], res.meta["kinematics_columns"], values,
                                                     plan.seed).astype(np.float32)
        for key, arr in arrays.items():
            chunks = (min(spec.chunk_frames, max(1, len(arr))),) + arr.shape[1:]
            group.create_array(key, data=np.ascontiguousarray(arr), chunks=chunks)
        meta = dict(res.meta)
        meta.update(id=plan.id, split=plan.split, seed=plan.seed, nuisance=values, n_frames=int(len(arrays["time"])),
                    image={"width": spec.image.width, "height": spec.image.height,
                           "modalities": list(spec.image.modalities)},
                    camera_K_fixed=bool(np.all(arrays["camera_K"] == arrays["camera_K"][:1]))
                    if "camera_K" in arrays else None)
        meta["scene"] = _jsonable(cfg.to_dict())
        (tmp / "meta.json").write_text(json.dumps(_jsonable(meta), indent=1))
        os.replace(tmp, final)
    except BaseException:
        if writer is not None:
            writer.abandon()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return index_line(meta)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


# -- the writer ------------------------------------------------------------------------------------

def read_json(path: str | Path, error: type[Exception], what: str):
    """The JSON in a file the user named, or `error` (each layer passes its own) with a one-line
    message: ``<what> <path> not found`` or ``<what> <path> is not valid JSON (line L: ...)``."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path} not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise error(f"{what} {path} is not valid JSON (line {e.lineno}: {e.msg})") from None


def read_header(root: Path, error: type[Exception] = SpecError) -> dict:
    """The ``dataset.json`` of the dataset at `root`, checked: the folder exists, the header parses,
    and its format version is :data:`FORMAT_VERSION`. Otherwise raises `error` (each layer passes its
    own error type) with a one-line message that names the fix."""
    root = Path(root)
    if not root.is_dir():
        raise error(f"dataset {root} not found; generate one with `stise generate --out {root}`")
    head = root / "dataset.json"
    if not head.is_file():
        raise error(f"{root} has no dataset.json: not a StiseBench dataset (or generation never started)")
    try:
        header = json.loads(head.read_text())
    except json.JSONDecodeError as e:
        raise error(f"{head} is corrupt (line {e.lineno}: {e.msg}); regenerate the dataset") from None
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise error(f"{root} is format version {version!r}; this StiseBench reads version {FORMAT_VERSION}")
    return header


def dataset_header(spec: DatasetSpec) -> dict:
    """Contents of dataset.json."""
    from generators.states import STATES
    from sim.recorder import EVENT_NAMES, kinematics_columns
    from sim.render import MASK_CLASSES

    return {
        "format_version": FORMAT_VERSION,
        "generator_version": GENERATOR_VERSION,
        "spec": spec.to_dict(),
        "schema": SCHEMA,
        "fps": spec.trials.fps,
        "states": [{"id": s.id, "code": s.code, "name": s.name, "mean_duration": s.mean_duration,
                    "jigsaws": s.jigsaws} for s in STATES],
        "state_names": [f"{s.code} {s.name}" for s in STATES],
        "event_names": list(EVENT_NAMES),
        "kinematics_columns": kinematics_columns(),
        "mask_classes": {str(k): v for k, v in MASK_CLASSES.items()},
        "image": {"width": spec.image.width, "height": spec.image.height, "modalities": list(spec.image.modalities)},
    }


def prepare_output(out: Path, header: dict) -> None:
    """Create or check the output folder without writing anything on failure paths."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise SpecError(f"output {out} exists and is not a folder; choose another --out")
        existing = out / "dataset.json"
        if existing.exists():
            old = json.loads(existing.read_text())
            if old.get("spec") != header["spec"] or old.get("format_version") != header["format_version"]:
                raise SpecError(f"{out} holds a dataset with a different spec; choose another --out or delete it")
            if old.get("generator_version") != header["generator_version"]:
                raise SpecError(f"{out} was written by generator {old.get('generator_version')}, this is "
                                f"{header['generator_version']}: resuming would mix the two; choose another --out "
                                f"or delete it")
        elif any(out.iterdir()):
            raise SpecError(f"{out} is not empty and holds no dataset; choose an empty or new --out")
    else:
        parent = out.resolve().parent
        while not parent.exists():
            parent = parent.parent
        if not os.access(parent, os.W_OK) or not parent.is_dir():
            raise SpecError(f"cannot create {out}: {parent} is not writable; choose another --out")
    try:
        (out / "episodes").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SpecError(f"cannot create {out}: {e.strerror}; choose another --out") from None
    tmp = out / ".dataset.json.tmp"
    tmp.write_text(json.dumps(header, indent=1))
    os.replace(tmp, out / "dataset.json")


def finished_index(out: Path) -> dict[str, dict]:
    """Index lines of the finished episodes on disk; removes stale temporary folders."""
    eps = Path(out) / "episodes"
    lines = {}
    for d in sorted(eps.iterdir()) if eps.exists() else []:
        if d.name.startswith(".tmp-"):
            shutil.rmtree(d, ignore_errors=True)
        elif (d / "meta.json").exists():
            lines[d.name] = index_line(json.loads((d / "meta.json").read_text()))
    return lines


def write_index(out: Path, lines: Iterable[dict]) -> None:
    tmp = Path(out) / ".index.jsonl.tmp"
    with open(tmp, "w") as f:
        for line in sorted(lines, key=lambda l: l["id"]):
            f.write(json.dumps(line) + "\n")
    os.replace(tmp, Path(out) / "index.jsonl")


def write_dataset(spec: DatasetSpec, out: str | Path, *, workers: int = 1, executor: str = "local",
                  ray_address: str | None = None, progress: bool = True,
                  plans: list[EpisodePlan] | None = None) -> Path:
    """Generate (or finish) the dataset of `spec` in `out`; returns `out`.

    Parameters
    ----------
    workers : int
        Worker processes (local) or CPUs asked of Ray.
    executor : {"local", "ray"}
        ``local``: a process pool on this machine; ``ray``: Ray tasks (a local Ray started here, or
        the cluster at `ray_address`), for generation that outgrows one machine.
    plans : list of EpisodePlan, optional
        Episodes to generate instead of ``plan_episodes(spec)`` (sweeps pass theirs).
    """
    if workers < 1:
        raise SpecError(f"--workers must be >= 1, got {workers}")
    if executor not in ("local", "ray"):
        raise SpecError(f"--executor must be local or ray, got {executor!r}")
    if executor == "ray":
        require("ray", "ray", "for --executor ray")  # before anything is written
    plans = plan_episodes(spec) if plans is None else plans
    out = Path(out)
    prepare_output(out, dataset_header(spec))
    done = finished_index(out)
    write_index(out, done.values())
    todo = [p for p in plans if p.id not in done]
    spec_d = spec.to_dict()
    jobs = [(spec_d, dataclasses.asdict(p), str(out)) for p in todo]
    from tqdm import tqdm

    bar = tqdm(total=len(plans), initial=len(plans) - len(todo), desc=f"generate {out.name}", unit="ep",
               disable=not progress)
    run = _run_ray if executor == "ray" else _run_local
    try:
        for line in run(jobs, workers, ray_address):
            done[line["id"]] = line
            with open(out / "index.jsonl", "a") as f:
                f.write(json.dumps(line) + "\n")
            bar.update(1)
    finally:
        bar.close()
    write_index(out, done.values())
    return out


def _cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


_THREADS: int | None = None  # this process's thread budget, once limit_threads() has set one


def thread_budget() -> int:
    """Threads this process may keep busy: what :func:`limit_threads` set, else every core it may use."""
    return _THREADS if _THREADS is not None else _cpu_count()


def limit_threads(threads: int) -> None:
    """Cap this process's library threads at `threads` (set in every worker, before its first render).

    llvmpipe's rasteriser and OpenCV's filters each start one thread per core by default, so N
    workers on N cores would run N x N threads. ``LP_NUM_THREADS`` and ``OPENCV_FOR_THREADS_NUM``
    set by the user win. With a budget of 2 or more, an episode's frames render in a process of
    their own (:mod:`sim.remote`), beside its simulation.
    """
    global _THREADS
    _THREADS = max(1, int(threads))
    os.environ.setdefault("LP_NUM_THREADS", str(threads))  # read when the first GL context is made
    if "OPENCV_FOR_THREADS_NUM" not in os.environ:
        import cv2

        cv2.setNumThreads(threads)
        os.environ["OPENCV_FOR_THREADS_NUM"] = str(threads)  # for the render server, a fresh interpreter


def _ray_episode(spec_dict: dict, plan_dict: dict, out_dir: str) -> dict:
    limit_threads(1)  # a Ray task has one CPU
    return generate_episode(spec_dict, plan_dict, out_dir)


def _run_local(jobs, workers: int, _address) -> Iterable[dict]:
    if workers == 1:
        yield from generate_in_turn(jobs)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    threads = max(1, _cpu_count() // workers)
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=limit_threads, initargs=(threads,)) as pool:
        futures = [pool.submit(generate_episode, *job) for job in jobs]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _run_ray(jobs, workers: int, address: str | None) -> Iterable[dict]:
    import ray

    started = not ray.is_initialized()
    if started:
        env = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        kwargs = {"address": address} if address else {"num_cpus": workers, "include_dashboard": False}
        ray.init(runtime_env={"env_vars": env}, log_to_driver=False, configure_logging=False, **kwargs)
    try:
        remote = ray.remote(num_cpus=1)(_ray_episode)
        pending = [remote.remote(*job) for job in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()


def load_spec(path_or_preset: str | Path | None = None, preset: str | None = None,
              overrides: dict | None = None) -> DatasetSpec:
    """A spec from a JSON file and/or a preset (``tiny``, ``demo``, ``default``), then `overrides`."""
    from generators.presets import PRESETS

    d: dict = {}
    if preset is not None:
        if preset not in PRESETS:
            raise SpecError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
        d = json.loads(json.dumps(PRESETS[preset]))
    if path_or_preset is not None:
        d = _merge(d, read_json(path_or_preset, SpecError, "spec file"))
    if overrides:
        d = _merge(d, overrides)
    return DatasetSpec.from_dict(d)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
