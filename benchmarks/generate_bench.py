"""Dataset generation: end-to-end frames/s against the bare renderer on the same scene (target
>= 0.85), two workers against one (target >= 1.7x), and bytes per frame on disk.

The bare renderer replays the generated episodes themselves: for every frame of every episode it
sets the simulated state (and the frame's camera motion) on the episode's own scene (its
structural and parametric nuisances applied) and renders the same rgb + segmentation + depth
passes with a plain ``mujoco.Renderer``, nothing else. Generation is the ``stise generate``
command, timed from outside: interpreter and worker start-up, planning, simulation, IK, rendering,
image and kinematics corruptions and the zarr writes are all inside its time.

A per-frame breakdown says where the rest goes: ``simulate`` is the trial run with no images
(physics, IK, labels, recording), ``render`` the bare replay, and ``rest`` whatever generation
spends beyond those two (corruptions, compression and writing, worker start-up, scene builds).

Every timing is taken :data:`REPEATS` times, the two sides of each comparison in turn, and the
fastest of each is the figure (other load on a shared machine only ever adds time, and it comes
and goes over tens of seconds, so it would otherwise move one side and not the other); every
run's figures are kept beside it (``*_runs``).

Two workers are compared with one twice: as run (one worker may use every core: its frames
render, with llvmpipe's rasteriser threads, in a render server process beside the trial), and
with one core per worker (the same command pinned to one core, then two to two), which measures how the
worker pool scales apart from how much of the machine one worker can use. The 2-worker run is
also set against the bare renderer (``ratio_generation_2_workers_vs_bare``): what the whole
machine generates against what it renders bare.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from generators import nuisance as nz  # noqa: E402
from generators.episode import episode_setup  # noqa: E402
from generators.spec import DatasetSpec, EpisodePlan, load_spec, plan_episodes  # noqa: E402
from generators.suture import run_trial  # noqa: E402

SPEC = {"name": "bench", "seed": 3,
        "trials": {"techniques": ["left_to_right", "right_to_left"], "surgeons": ["surgeon_c", "surgeon_a"],
                   "per_combination": 2, "n_throws": 1, "duration_scale": 0.3},
        "image": {"width": 256, "height": 256}, "nuisance": {"*": "random"}}
SIZES = (256, 128)  # 256: the `default` preset's (the paper's) size; 128 for comparison
REPEATS = 3  # runs of each timing, taken in turn; the fastest counts


def _spec(size: int) -> DatasetSpec:
    return load_spec(overrides={**SPEC, "image": {"width": size, "height": size}})


def _simulate(spec: DatasetSpec, plan: EpisodePlan) -> tuple[float, list[np.ndarray]]:
    """Seconds for the episode's trial without images (as generation runs it), and its frames' qpos."""
    values = plan.nuisance
    task, cfg = episode_setup(spec, plan)
    states: list[np.ndarray] = []

    def before_frame(scene, i):
        nz.on_frame(scene, values, plan.seed, i)
        states.append(scene.data.qpos.copy())

    t0 = time.perf_counter()
    run_trial(task, plan.seed, scene_config=cfg, image_size=None, modalities=(),
              after_build=lambda scene: nz.apply_parametric(scene, values), before_frame=before_frame)
    return time.perf_counter() - t0, states


def _bare_replay(spec: DatasetSpec, plan: EpisodePlan, states: list[np.ndarray]) -> float:
    """Seconds for a plain ``mujoco.Renderer`` to render the episode's frames: rgb, segmentation, depth."""
    from sim.scene import SurgicalScene

    values = plan.nuisance
    scene = SurgicalScene(episode_setup(spec, plan)[1])
    nz.apply_parametric(scene, values)
    m, d = scene.model, scene.data
    r = mujoco.Renderer(m, spec.image.height, spec.image.width)
    try:
        t0 = time.perf_counter()
        for i, q in enumerate(states):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            nz.on_frame(scene, values, plan.seed, i)
            mujoco.mj_camlight(m, d)
            r.update_scene(d, camera=scene.camera_id)
            r.render()
            r.enable_segmentation_rendering()
            r.render()
            r.disable_segmentation_rendering()
            r.enable_depth_rendering()
            r.render()
            r.disable_depth_rendering()
        return time.perf_counter() - t0
    finally:
        r.close()


class Run(NamedTuple):
    """One timed ``stise generate`` (ordered by its time, so ``min`` of runs is the fastest)."""

    seconds: float  # wall time of the command
    frames: int  # frames it wrote
    cores_busy: float  # user + system CPU time of the command and its workers over its wall time
    rss_mb: float  # peak resident memory of the command's own process (where one worker generates)
    server_rss_mb: float  # that of its render server where it has one, else of its largest worker
    bytes_on_disk: int  # of its episodes


def _generate(spec: DatasetSpec, out: Path, workers: int, cpus: set[int] | None = None) -> Run:
    """``stise generate --workers N`` timed as a user runs it: a fresh process, interpreter start-up
    and imports included. With `cpus`, the command (and so its workers) may run on those cores
    only. The dataset is removed afterwards."""
    cfg = out.with_suffix(".json")
    cfg.write_text(json.dumps(spec.to_dict()))
    # Pinned in the child's own first line: a preexec_fn would fork this threaded process.
    pin = f"import os; os.sched_setaffinity(0, {sorted(cpus)}); " if cpus else ""
    cmd = [sys.executable, "-c", pin + _CLI_REPORTING_RSS, "generate", "--config", str(cfg), "--out", str(out),
           "--workers", str(workers), "--no-progress"]
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    rss_kb, server_kb = map(int, proc.stderr.strip().splitlines()[-1].split()[-2:])  # ru_maxrss: kB on Linux
    frames = sum(json.loads(line)["n_frames"] for line in (out / "index.jsonl").read_text().splitlines())
    run = Run(dt, frames, cpu / dt, rss_kb / 1024, server_kb / 1024, _du(out / "episodes"))
    shutil.rmtree(out)
    return run


# `stise generate`, then on stderr's last line its own peak RSS and its render server's (stopped first).
_CLI_REPORTING_RSS = ("import resource, sys; from stisebench.cli import main; rc = main(sys.argv[1:]); "
                      "import sim.remote; sim.remote.shutdown(); "
                      "print('maxrss_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "
                      "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); "
                      "sys.exit(rc)")


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _at_size(size: int, tmp: Path, two_workers: bool) -> dict:
    spec = _spec(size)
    plans = plan_episodes(spec)
    t_sim, replays = 0.0, []
    for plan in plans:
        ts, states = _simulate(spec, plan)
        t_sim += ts
        replays.append((plan, states))
    bare, gen = [], []
    for r in range(REPEATS):  # in turn, so that a slow spell of the machine falls on both sides
        bare.append(sum(_bare_replay(spec, plan, states) for plan, states in replays))
        gen.append(_generate(spec, tmp / f"w1-{size}-{r}", 1))
    t_bare, one = min(bare), min(gen)
    t1, frames = one.seconds, one.frames
    ms = 1e3 / frames
    out = {
        "image": f"{size}x{size}", "episodes": len(plans), "frames": frames, "repeats": REPEATS,
        "fps_generation_1_worker": round(frames / t1, 2), "cpu_cores_busy_1_worker": round(one.cores_busy, 2),
        "fps_bare_renderer_rgb_mask_depth": round(frames / t_bare, 2),
        "ratio_generation_vs_bare": round(t_bare / t1, 3), "target_ratio": 0.85,
        "ratio_runs": [round(b / g.seconds, 3) for b, g in zip(bare, gen)],  # each run's bare / generation, side by side
        "fps_runs": {"bare": [round(frames / b, 1) for b in bare], "generation_1_worker": [round(frames / g.seconds, 1) for g in gen]},
        "ms_per_frame": {"generation": round(t1 * ms, 2), "simulate": round(t_sim * ms, 2),
                         "render": round(t_bare * ms, 2), "rest": round((t1 - t_sim - t_bare) * ms, 2)},
        "bytes_per_frame": int(one.bytes_on_disk / frames),
        "peak_rss_mb_1_worker": round(max(g.rss_mb for g in gen), 1),
        "peak_rss_mb_1_worker_render_server": round(max(g.server_rss_mb for g in gen), 1),
    }
    if two_workers:
        pinnable = hasattr(os, "sched_getaffinity")  # Linux; elsewhere the pinned runs are skipped
        cpus = sorted(os.sched_getaffinity(0)) if pinnable else []
        two, one_c, two_c = [], [], []
        for r in range(REPEATS):
            two.append(_generate(spec, tmp / f"w2-{size}-{r}", 2))
            if len(cpus) >= 2:  # scaling at a fixed core per worker: 1 worker on 1 core against 2 on 2
                one_c.append(_generate(spec, tmp / f"w1c-{size}-{r}", 1, cpus={cpus[0]}))
                two_c.append(_generate(spec, tmp / f"w2c-{size}-{r}", 2, cpus=set(cpus[:2])))
        t2 = min(two).seconds
        out.update(seconds_1_worker=round(t1, 2), seconds_2_workers=round(t2, 2),
                   fps_generation_2_workers=round(frames / t2, 2),
                   cpu_cores_busy_2_workers=round(min(two).cores_busy, 2),
                   cpu_cores_available=len(cpus) if pinnable else os.cpu_count(),
                   speedup_2_workers=round(t1 / t2, 3), target_speedup=1.7,
                   # the machine's generation throughput (both cores, as 2 workers) against the same baseline
                   ratio_generation_2_workers_vs_bare=round(t_bare / t2, 3))
        out["fps_runs"]["generation_2_workers"] = [round(frames / g.seconds, 1) for g in two]
        if one_c:
            a, b = min(one_c), min(two_c)
            out.update(cpus_pinned=cpus[:2],  # logical CPUs: on an SMT machine they may share a core
                       fps_generation_1_worker_on_1_core=round(frames / a.seconds, 2),
                       fps_generation_2_workers_on_2_cores=round(frames / b.seconds, 2),
                       cpu_cores_busy_one_core_each=[round(a.cores_busy, 2), round(b.cores_busy, 2)],
                       speedup_2_workers_one_core_each=round(a.seconds / b.seconds, 3),
                       speedup_runs_one_core_each=[round(x.seconds / y.seconds, 3) for x, y in zip(one_c, two_c)])
    return out


def run() -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="stise-bench-"))
    try:
        by_size = {str(size): _at_size(size, tmp, two_workers=(k == 0)) for k, size in enumerate(SIZES)}
        return {"trials": dataclasses.asdict(_spec(SIZES[0]).trials), "nuisance": "every factor random",
                "sizes": by_size,
                "note": "every timing is the fastest of `repeats` runs, taken in turn with the one it is "
                        "compared with (*_runs: each run's); "
                        "bare renderer = plain mujoco.Renderer replaying the generated frames' states on each "
                        "episode's own scene; generation = the stise generate command timed from outside "
                        "(start-up, planning, corruptions and writing included); ms_per_frame.rest = "
                        "generation - simulate - render; a worker with cores to spare uses them (its frames "
                        "render and are corrupted in a render server beside the trial), so the 2-worker speedup "
                        "as run is near cpu_cores_available / cpu_cores_busy_1_worker; "
                        "_one_core_each: the same commands pinned to 1 core, then to 2, so that every "
                        "worker has one core in both"}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
