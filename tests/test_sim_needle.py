"""Needle grasp, rigid carry, hand-off, release (fall or lodge), and determinism."""

import numpy as np
import pytest

from sim.motion import MotionController, grasp_pose
from sim.recorder import Recorder
from sim.render import Renderer
from sim.scene import GraspError, SurgicalScene


def needle_in_jaw(scene, arm):
    """Needle body origin in the jaw (wrist yaw link) frame, and relative rotation."""
    jb = scene.model.site_bodyid[scene.grasp_sites[arm]]
    R1, p1 = scene.data.xmat[jb].reshape(3, 3), scene.data.xpos[jb]
    R2, p2 = scene.data.xmat[scene.needle_body].reshape(3, 3), scene.data.xpos[scene.needle_body]
    return R1.T @ (p2 - p1), R1.T @ R2


def approach_and_grasp(scene, mc, arm, fraction, approach, lift=0.008):
    """Open the jaws, come down onto the needle point at `fraction` of its length (0 = tip), close, grasp."""
    pts = scene.needle_points()
    i = int(round(fraction * (len(pts) - 1)))
    point, wire = pts[i], pts[min(i + 1, len(pts) - 1)] - pts[max(i - 1, 0)]
    above, R = grasp_pose(point - lift * np.asarray(approach) / np.linalg.norm(approach), wire, approach)
    at, _ = grasp_pose(point, wire, approach)
    scene.set_gripper(arm, 0.8)
    mc.move({arm: (above, R)}, 0.6)
    mc.move({arm: (at, R)}, 0.3)
    scene.set_gripper(arm, 0.0)
    mc.hold(0.15)
    scene.grasp(arm)
    return at, R


@pytest.fixture
def held():
    """psm_left holds the needle, lifted 2 cm above the pad."""
    scene = SurgicalScene()
    mc = MotionController(scene)
    at, R = approach_and_grasp(scene, mc, "psm_left", 0.7, [0.3, 0.2, -1.0])
    mc.move({"psm_left": (at + [0.004, -0.006, 0.02], R)}, 0.5)
    return scene, mc


def test_grasp_far_from_the_needle_is_refused():
    scene = SurgicalScene()
    with pytest.raises(GraspError, match="mm from the needle"):
        scene.grasp("psm_right")
    assert scene.needle_holder() is None


def test_grasped_needle_moves_rigidly_with_the_jaw(held):
    scene, mc = held
    assert scene.needle_holder() == "psm_left"
    p0, R0 = needle_in_jaw(scene, "psm_left")
    start = scene.data.xpos[scene.needle_body].copy()
    drift = []
    p, R = scene.tooltip_pose("psm_left")
    for target in (p + [0.01, 0.0, 0.0], p + [0.0, 0.01, -0.005], p):
        mc.move({"psm_left": (target, R)}, 0.4, on_tick=lambda: drift.append(
            np.linalg.norm(needle_in_jaw(scene, "psm_left")[0] - p0)))
    assert max(drift) < 5e-5  # 0.05 mm while carried around
    _, Rrel = needle_in_jaw(scene, "psm_left")
    assert np.degrees(np.arccos(np.clip((np.trace(Rrel.T @ R0) - 1) / 2, -1, 1))) < 0.1
    assert np.linalg.norm(scene.data.xpos[scene.needle_body] - start) < 1e-3  # back where it was


def test_left_to_right_hand_off_leaves_it_in_the_right_jaw(held):
    scene, mc = held
    approach_and_grasp(scene, mc, "psm_right", 0.2, [-1.0, 0.2, -0.3])
    assert scene.needle_holder() == "psm_right"
    scene.set_gripper("psm_left", 0.8)
    p, R = scene.tooltip_pose("psm_left")
    rel0, _ = needle_in_jaw(scene, "psm_right")
    mc.move({"psm_left": (p + [-0.012, -0.01, 0.01], R)}, 0.5)
    rel1, _ = needle_in_jaw(scene, "psm_right")
    assert np.linalg.norm(rel1 - rel0) < 5e-5
    assert scene.grasp_distance("psm_left") > 0.008  # the left jaw is well away
    assert scene.grasp_distance("psm_right") < 1e-3


def test_released_in_the_air_it_falls_without_a_jump(held):
    scene, mc = held
    z0 = scene.data.xpos[scene.needle_body].copy()
    scene.release("psm_left")
    assert scene.needle_holder() is None
    traj = [z0]
    for _ in range(int(0.4 / scene.config.timestep)):  # 0.4 s, one physics step at a time
        scene.step(1)
        traj.append(scene.data.xpos[scene.needle_body].copy())
    traj = np.array(traj)
    steps = np.linalg.norm(np.diff(traj, axis=0), axis=1)
    dt, g = scene.config.timestep, 9.81
    assert steps[0] < g * dt * dt + 1e-5                       # no jump at the release: one step of fall
    assert np.all(steps <= g * dt * dt * np.arange(1, len(steps) + 1) + 2e-4)  # never faster than free fall
    assert traj[-1, 2] < z0[2] - 0.01                          # it fell ...
    assert traj[-1, 2] > -0.001                                 # ... onto the pad, not through it
    assert np.all(np.isfinite(scene.data.qpos))


def test_released_inside_the_tissue_it_stays_put(held):
    scene, mc = held
    p, R = scene.tooltip_pose("psm_left")
    # press the needle into the pad until part of it is under the surface
    mc.move({"psm_left": (p - [0.0, 0.0, scene.needle_points()[:, 2].min() + 0.003], R)}, 0.6)
    assert scene.needle_in_tissue()
    scene.release("psm_left")
    assert scene.needle_holder() == "tissue"
    x0 = scene.data.xpos[scene.needle_body].copy()
    scene.set_gripper("psm_left", 0.8)
    mc.move({"psm_left": (p + [0.0, -0.01, 0.01], R)}, 0.5)
    assert np.linalg.norm(scene.data.xpos[scene.needle_body] - x0) < 5e-5


def run_episode(seed):
    scene = SurgicalScene()
    mc = MotionController(scene, rng=np.random.default_rng(seed))
    rec = Recorder(scene)
    rng = np.random.default_rng(seed)
    frames = []
    with Renderer(scene, 64, 64) as r:
        for _ in range(5):
            targets = {}
            for arm in ("psm_left", "psm_right"):
                p, R = scene.tooltip_pose(arm)
                targets[arm] = (p + rng.uniform(-0.004, 0.004, 3), R)
            mc.move(targets, 0.1)
            rec.record(camera_follow=bool(rng.integers(2)))
            frames.append(r.render())
    out = rec.arrays()
    for key in ("rgb", "mask", "depth"):
        out[key] = np.stack([f[key] for f in frames])
    out["qpos"] = scene.data.qpos.copy()
    return out


def test_same_parameters_and_seed_give_bit_identical_arrays():
    a, b, c = run_episode(4), run_episode(4), run_episode(5)
    for key in a:
        assert a[key].tobytes() == b[key].tobytes(), key
    assert a["kinematics"].tobytes() != c["kinematics"].tobytes()
