"""Rendering: classes in view, locality of changes, cross-modal consistency, camera model."""

import mujoco
import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from sim.ik import IKSolver
from sim.motion import MotionController, grasp_pose
from sim.render import MASK_CLASSES, Renderer
from sim.scene import PSMS, SurgicalScene


@pytest.fixture(scope="module")
def scene():
    return SurgicalScene()


def random_workspace_pose(scene, arm, rng):
    """Joints of a reachable tooltip pose in view above the tissue, pointing away from its port."""
    ik = IKSolver(scene, arm, restarts=2)
    while True:
        p = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.025), rng.uniform(0.003, 0.03)])
        approach = p - scene.arms[arm].base_pos + rng.normal(0, 0.03, 3)
        wire = np.cross(approach, rng.normal(size=3))
        pose = grasp_pose(p, wire, approach, grasp_offset=0.0)
        res = ik.solve(*pose)
        if res.success:
            return res.q


def test_default_view_shows_all_six_classes(scene):
    with Renderer(scene, 256, 256) as r:
        mask = r.render()["mask"]
    assert set(np.unique(mask)) == set(MASK_CLASSES)


def test_modalities_and_dtypes(scene):
    with Renderer(scene, 64, 48, modalities=("mask", "depth")) as r:
        f = r.render()
    assert set(f) == {"mask", "depth"}
    assert f["mask"].shape == (48, 64) and f["mask"].dtype == np.uint8
    assert f["depth"].dtype == np.float32 and np.all(f["depth"] > 0)
    with pytest.raises(ValueError, match="unknown modalities"):
        Renderer(scene, 64, 64, modalities=("rgb", "normals"))
    with pytest.raises(ValueError, match="max_render_size"):
        Renderer(scene, 4096, 64)


def test_moving_one_instrument_changes_pixels_only_where_it_is(scene):
    """Set only psm_right's joints (no physics step), re-render: every changed RGB or mask pixel
    lies on psm_right in one of the two images (1 px margin for anti-aliased edges)."""
    data0 = mujoco.MjData(scene.model)
    data0.qpos[:], data0.qvel[:] = scene.data.qpos, scene.data.qvel
    with Renderer(scene, 128, 128) as r:
        before = r.render()
        a = scene.arms["psm_right"]
        scene.data.qpos[a.qpos_adr] += np.array([0.05, -0.04, 0.01, 0.5, 0.3, -0.2])
        mujoco.mj_forward(scene.model, scene.data)
        after = r.render()
        scene.data.qpos[:] = data0.qpos
        mujoco.mj_forward(scene.model, scene.data)
    right = (before["mask"] == 3) | (after["mask"] == 3)
    allowed = binary_dilation(right, iterations=1)
    rgb_changed = np.any(before["rgb"] != after["rgb"], axis=-1)
    mask_changed = before["mask"] != after["mask"]
    assert rgb_changed.sum() > 50 and mask_changed.sum() > 50
    assert not np.any(rgb_changed & ~allowed)
    assert not np.any(mask_changed & ~right)


def test_tooltips_project_onto_their_own_instrument():
    """docs/format.md: (u, v) = (K (T [p, 1])[:3]) / z lands within 3 px of the instrument's own class
    whenever the tooltip is in view and not hidden behind something else."""
    scene = SurgicalScene()
    mc = MotionController(scene)
    rng = np.random.default_rng(11)
    checked = 0
    with Renderer(scene, 128, 128) as r:
        for _ in range(12):
            targets = {arm: random_workspace_pose(scene, arm, rng) for arm in PSMS}
            mc.move_joints(targets, duration=0.3)
            f = r.render()
            K, T = r.camera_K(), r.camera_T_world()
            for cls, arm in ((2, "psm_left"), (3, "psm_right")):
                p, _ = scene.tooltip_pose(arm)
                pc = T[:3, :3] @ p + T[:3, 3]
                u, v = (K @ pc)[:2] / pc[2]
                iu, iv = int(round(u)), int(round(v))
                if not (0 <= iu < 128 and 0 <= iv < 128 and pc[2] > 0):
                    continue
                win = (slice(max(iv - 3, 0), iv + 4), slice(max(iu - 3, 0), iu + 4))
                occluded = f["depth"][iv, iu] < pc[2] - 0.003 and f["mask"][iv, iu] not in (cls, 1)
                if occluded:
                    continue
                checked += 1
                assert np.any(f["mask"][win] == cls), f"{arm} tooltip at ({u:.1f}, {v:.1f}) not on its mask"
                # and the depth there agrees with the tooltip's distance along the optical axis
                d = f["depth"][win][f["mask"][win] == cls]
                assert np.min(np.abs(d - pc[2])) < 0.004
    assert checked >= 16


def test_intrinsics_match_mujoco_projection(scene):
    """The recorded pose and intrinsics agree with MuJoCo's own camera: the optical axis hits the
    image centre and the field of view spans the image height."""
    with Renderer(scene, 96, 64) as r:
        T = r.camera_T_world()
        cam = scene.camera_id
        ahead = scene.data.cam_xpos[cam] - 0.05 * scene.data.cam_xmat[cam].reshape(3, 3)[:, 2]
        uv, z = r.project(ahead[None])
        np.testing.assert_allclose(uv[0], [(96 - 1) / 2, (64 - 1) / 2], atol=1e-9)
        np.testing.assert_allclose(z, [0.05])
        half = np.tan(np.deg2rad(scene.model.cam_fovy[cam]) / 2)
        up_edge = ahead + 0.05 * half * scene.data.cam_xmat[cam].reshape(3, 3)[:, 1]
        uv, _ = r.project(up_edge[None])
        assert uv[0, 1] == pytest.approx(-0.5, abs=1e-9)  # top edge of the top pixel row
        R = T[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def _bare_frame(scene, g: mujoco.Renderer, classes: np.ndarray) -> dict:
    """rgb, mask and depth of the current state from a plain mujoco.Renderer, three passes."""
    g.update_scene(scene.data, camera=scene.camera_id)
    rgb = g.render()
    g.enable_segmentation_rendering()
    seg = g.render()
    g.disable_segmentation_rendering()
    g.enable_depth_rendering()
    depth = g.render()
    g.disable_depth_rendering()
    mask = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), classes[np.maximum(seg[..., 0], 0)], 0)
    return {"rgb": rgb, "mask": mask.astype(np.uint8), "depth": depth}


def test_batched_snapshots_match_a_plain_renderer_frame_by_frame():
    """Batch 1 is bit-identical to mujoco.Renderer's three passes (mask and depth come from one
    pass here); tiles of a batch differ from it only at a few anti-aliased edge pixels. A snapshot
    keeps its state although the scene moves on before the batch renders."""
    from sim.render import geom_classes

    scene = SurgicalScene()
    rng = np.random.default_rng(5)
    poses = [random_workspace_pose(scene, "psm_right", rng) for _ in range(6)]
    g = mujoco.Renderer(scene.model, 48, 64)
    classes = geom_classes(scene)
    a = scene.arms["psm_right"]
    bare = []
    with Renderer(scene, 64, 48, batch=1) as one, Renderer(scene, 64, 48, batch=4) as four:
        for q in poses:
            scene.data.qpos[a.qpos_adr] = q
            mujoco.mj_forward(scene.model, scene.data)
            bare.append(_bare_frame(scene, g, classes))
            single = one.render()
            for key in ("rgb", "mask", "depth"):
                np.testing.assert_array_equal(single[key], bare[-1][key], err_msg=key)
            four.snapshot()  # 6 snapshots: one full batch of 4, then 2 rendered by collect()
        batched = four.collect()
        assert four.collect() == [] and len(batched) == len(poses)
        with pytest.raises(RuntimeError, match="collect"):
            four.snapshot()
            four.render()
        four.collect()
    g.close()
    for b, f in zip(bare, batched):
        assert (f["mask"] != b["mask"]).mean() < 0.002
        assert (np.abs(f["rgb"].astype(int) - b["rgb"]).max(-1) > 0).mean() < 0.005
        np.testing.assert_allclose(f["depth"], b["depth"], atol=1e-5)
    assert len({f["mask"].tobytes() for f in batched}) == len(poses)  # each tile is its own state


def test_renderers_of_a_thread_share_one_gl_context_and_keep_their_own_framebuffers():
    """Episode after episode a worker makes a renderer per scene: all use the thread's one OpenGL
    context, interleaving two leaves each one's frames as they are alone, and closing one leaves the
    context to the next (a new thread gets its own)."""
    import threading

    a, b = SurgicalScene(), SurgicalScene()
    b.step(40)
    with Renderer(a, 64, 48) as ra:
        alone = ra.render()
    with Renderer(a, 64, 48) as ra, Renderer(b, 32, 32) as rb:
        assert ra._gl is rb._gl
        first_b = rb.render()
        again = ra.render()
    for key in alone:
        np.testing.assert_array_equal(again[key], alone[key], err_msg=key)
    with Renderer(b, 32, 32) as rb2:
        np.testing.assert_array_equal(rb2.render()["mask"], first_b["mask"])
        gl = rb2._gl
    other = []
    t = threading.Thread(target=lambda: other.append(Renderer(a, 16, 16)._gl))
    t.start()
    t.join()
    assert other[0] is not gl


def test_doctests():
    import doctest

    import sim.render

    assert doctest.testmod(sim.render, raise_on_error=False).failed == 0
