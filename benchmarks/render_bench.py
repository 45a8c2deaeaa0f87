"""RGB + mask frames per second through :class:`sim.render.Renderer` against a bare
``mujoco.Renderer`` doing the same two passes on the same compiled model, interleaved in
blocks so that both see the same machine load. Target: ratio >= 0.9. Ours is measured frame by
frame (``render``, the ratio) and in batches (``snapshot``/``collect``, as generation uses it)."""

from __future__ import annotations

import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from sim.render import Renderer  # noqa: E402
from sim.scene import SurgicalScene  # noqa: E402


def _states(scene: SurgicalScene, n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    q = np.repeat(scene.data.qpos[None], n, axis=0)
    for arm in ("psm_left", "psm_right"):
        a = scene.arms[arm]
        q[:, a.qpos_adr] += rng.normal(0, 0.03, (n, len(a.qpos_adr)))
    return q


def run(size: int = 256, frames: int = 40, blocks: int = 5) -> dict:
    scene = SurgicalScene()
    ours = Renderer(scene, size, size, modalities=("rgb", "mask"))
    batched = Renderer(scene, size, size, modalities=("rgb", "mask"), batch=16)
    bare = mujoco.Renderer(scene.model, size, size)
    cam = scene.camera_id
    states = _states(scene, frames)

    def ours_block():
        for q in states:
            scene.data.qpos[:] = q
            mujoco.mj_kinematics(scene.model, scene.data)
            ours.render()

    def batched_block():
        for q in states:
            scene.data.qpos[:] = q
            mujoco.mj_kinematics(scene.model, scene.data)
            batched.snapshot()
        batched.collect()

    def bare_block():
        for q in states:
            scene.data.qpos[:] = q
            mujoco.mj_kinematics(scene.model, scene.data)
            bare.update_scene(scene.data, camera=cam)
            bare.render()
            bare.enable_segmentation_rendering()
            bare.render()
            bare.disable_segmentation_rendering()

    ours_block(), batched_block(), bare_block()  # warm-up
    t_ours, t_batched, t_bare = [], [], []
    for _ in range(blocks):
        for fn, acc in ((ours_block, t_ours), (batched_block, t_batched), (bare_block, t_bare)):
            t0 = time.perf_counter()
            fn()
            acc.append(time.perf_counter() - t0)
    ours.close()
    batched.close()
    bare.close()
    fps_ours = frames / float(np.median(t_ours))
    fps_bare = frames / float(np.median(t_bare))
    fps_batched = frames / float(np.median(t_batched))
    return {"size": size, "frames_per_block": frames, "blocks": blocks,
            "fps_project_renderer": round(fps_ours, 2), "fps_bare_mujoco_renderer": round(fps_bare, 2),
            "ratio": round(fps_ours / fps_bare, 3), "target_ratio": 0.9,
            "fps_project_renderer_batched_16": round(fps_batched, 2),
            "ratio_batched": round(fps_batched / fps_bare, 3)}
