"""Dataset generation: end-to-end frames/s against the bare renderer on the same scene (target
>= 0.85), two workers against one (target >= 1.7x), and bytes per frame on disk."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from generators.dataset import load_spec, plan_episodes, write_dataset  # noqa: E402
from generators.suture import TaskSpec, scene_config_for  # noqa: E402
from sim.scene import SurgicalScene  # noqa: E402

SPEC = {"name": "bench", "seed": 3,
        "trials": {"techniques": ["left_to_right", "right_to_left"], "surgeons": ["surgeon_c", "surgeon_a"],
                   "per_combination": 1, "n_throws": 1, "duration_scale": 0.3},
        "image": {"width": 128, "height": 128}, "nuisance": {"*": "random"}}


def _bare_fps(size: int, frames: int) -> float:
    """The bare renderer: rgb + segmentation + depth passes of the same scene, nothing else."""
    spec = load_spec(overrides=SPEC)
    scene = SurgicalScene(scene_config_for(TaskSpec(n_throws=1), spec.scene_config()))
    r = mujoco.Renderer(scene.model, size, size)
    rng = np.random.default_rng(0)
    q0 = scene.data.qpos.copy()
    t0 = time.perf_counter()
    for _ in range(frames):
        scene.data.qpos[:] = q0
        a = scene.arms["psm_right"]
        scene.data.qpos[a.qpos_adr] += rng.normal(0, 0.02, len(a.qpos_adr))
        mujoco.mj_kinematics(scene.model, scene.data)
        r.update_scene(scene.data, camera=scene.camera_id)
        r.render()
        r.enable_segmentation_rendering()
        r.render()
        r.disable_segmentation_rendering()
        r.enable_depth_rendering()
        r.render()
        r.disable_depth_rendering()
    dt = time.perf_counter() - t0
    r.close()
    return frames / dt


def _generate(out: Path, workers: int) -> tuple[float, int]:
    spec = load_spec(overrides=SPEC)
    t0 = time.perf_counter()
    write_dataset(spec, out, workers=workers, progress=False)
    dt = time.perf_counter() - t0
    frames = sum(json.loads(line)["n_frames"] for line in (out / "index.jsonl").read_text().splitlines())
    return dt, frames


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def run() -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="stise-bench-"))
    try:
        t1, frames = _generate(tmp / "w1", 1)
        t2, _ = _generate(tmp / "w2", 2)
        fps_gen = frames / t1
        fps_bare = _bare_fps(128, 120)
        size = _du(tmp / "w1" / "episodes")
        return {
            "episodes": len(plan_episodes(load_spec(overrides=SPEC))), "frames": frames, "image": "128x128",
            "fps_generation_1_worker": round(fps_gen, 2),
            "fps_bare_renderer_rgb_mask_depth": round(fps_bare, 2),
            "ratio_generation_vs_bare": round(fps_gen / fps_bare, 3), "target_ratio": 0.85,
            "seconds_1_worker": round(t1, 2), "seconds_2_workers": round(t2, 2),
            "speedup_2_workers": round(t1 / t2, 3), "target_speedup": 1.7,
            "bytes_per_frame": int(size / frames),
            "note": "episode planning, process start-up and dataset writing are all inside the generation time",
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
