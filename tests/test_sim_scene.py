"""Scene variants compile and run; joint targets are validated."""

import mujoco
import numpy as np
import pytest

from sim.scene import ARMS, SceneConfig, SurgicalScene

VARIANTS = {
    "default": SceneConfig(),
    "rotated_vertical_seam": SceneConfig(tissue_yaw=0.4, seam_angle=np.pi / 2, tissue_pos=(0.005, -0.004, 0.0)),
    "six_throws_wide_pad": SceneConfig(n_throws=6, throw_spacing=0.006, tissue_size=(0.1, 0.07, 0.012)),
    "narrow_fov_short_thread": SceneConfig(camera_fovy_deg=45.0, thread_segments=12, thread_length=0.06,
                                           psm_left_port=(-0.09, -0.03, 0.12), ecm_port=(0.01, -0.08, 0.13)),
}


def random_targets(scene: SurgicalScene, rng: np.random.Generator) -> None:
    for name, arm in scene.arms.items():
        scene.set_joint_targets(name, rng.uniform(arm.lower, arm.upper))
        if arm.is_psm:
            scene.set_gripper(name, rng.uniform(0.0, 1.0))


@pytest.mark.parametrize("name", VARIANTS)
def test_variant_steps_10s_of_random_targets_without_warnings(name):
    scene = SurgicalScene(VARIANTS[name])
    rng = np.random.default_rng(7)
    steps_per_target = int(0.5 / scene.config.timestep)
    for _ in range(20):  # 20 x 0.5 s = 10 s
        random_targets(scene, rng)
        scene.step(steps_per_target)
        assert np.isfinite(scene.data.qpos).all() and np.isfinite(scene.data.qvel).all()
    assert scene.time == pytest.approx(10.0, abs=1e-6)
    warnings = {mujoco.mjtWarning(i).name: w.number for i, w in enumerate(scene.data.warning) if w.number}
    assert warnings == {}


def test_every_arm_and_prop_is_named():
    scene = SurgicalScene()
    m = scene.model
    for obj, count in ((mujoco.mjtObj.mjOBJ_BODY, m.nbody), (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom),
                       (mujoco.mjtObj.mjOBJ_JOINT, m.njnt), (mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu)):
        unnamed = [i for i in range(1 if obj == mujoco.mjtObj.mjOBJ_BODY else 0, count)
                   if not mujoco.mj_id2name(m, obj, i)]
        assert unnamed == [], f"unnamed {obj.name}: {unnamed}"
    assert set(scene.arms) == set(ARMS)


def test_joint_targets_outside_limits_are_refused():
    scene = SurgicalScene()
    arm = scene.arms["psm_left"]
    q = arm.upper + 0.1
    with pytest.raises(ValueError, match="outside limits"):
        scene.set_joint_targets("psm_left", q)
    with pytest.raises(ValueError, match="takes 6 joint targets"):
        scene.set_joint_targets("psm_left", q[:3])


def test_bad_config_is_a_clear_error():
    with pytest.raises(ValueError, match="bite"):
        SceneConfig(bite=0.02)
    with pytest.raises(ValueError, match="tissue_size"):
        SceneConfig(tissue_size=(0.08, -0.01, 0.01))


def test_stitch_points_follow_tissue_pose():
    cfg = SceneConfig(tissue_yaw=np.pi / 2, tissue_pos=(0.01, 0.0, 0.0), seam_angle=0.0, n_throws=3)
    pts = cfg.stitch_points()
    # seam along the pad's x, which the yaw turns to world y: entries and exits differ in world x only
    np.testing.assert_allclose(pts[:, 0, 1], pts[:, 1, 1], atol=1e-12)
    np.testing.assert_allclose(pts[:, 0, 0] - pts[:, 1, 0], -2 * cfg.bite, atol=1e-12)
    scene = SurgicalScene(cfg)
    site = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, "entry_1")
    np.testing.assert_allclose(scene.data.site_xpos[site], pts[1, 0], atol=1e-9)


def test_refresh_after_a_step_matches_a_full_forward_for_what_sensing_reads():
    """`SurgicalScene.step` refreshes poses and velocities cheaply instead of a full mj_forward."""
    scene = SurgicalScene()
    random_targets(scene, np.random.default_rng(3))
    scene.step(25)
    full = mujoco.MjData(scene.model)
    for field in ("time", "qpos", "qvel", "act", "ctrl", "eq_active"):
        setattr(full, field, getattr(scene.data, field))
    mujoco.mj_forward(scene.model, full)
    for field in ("xpos", "xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat", "light_xpos", "cvel", "cdof"):
        np.testing.assert_array_equal(getattr(scene.data, field), getattr(full, field), err_msg=field)
    v_ours, v_full = np.zeros(6), np.zeros(6)
    site = scene.arms["psm_left"].site
    mujoco.mj_objectVelocity(scene.model, scene.data, mujoco.mjtObj.mjOBJ_SITE, site, v_ours, 0)
    mujoco.mj_objectVelocity(scene.model, full, mujoco.mjtObj.mjOBJ_SITE, site, v_full, 0)
    np.testing.assert_array_equal(v_ours, v_full)


def test_thread_joint_constants_are_per_unit_length():
    """Halving the link length doubles the joint stiffness and damping (EI / link length)."""
    constants = {}
    for n in (8, 16):
        m = SurgicalScene(SceneConfig(thread_segments=n)).model
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "thread_0")
        constants[n] = (m.jnt_stiffness[j], m.dof_damping[m.jnt_dofadr[j]])
    np.testing.assert_allclose(np.array(constants[16]), 2.0 * np.array(constants[8]))
