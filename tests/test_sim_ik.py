"""Inverse kinematics accuracy, limits and unreachable targets."""

import numpy as np
import pytest

from sim.ik import IKSolver, UnreachableError, look_at_position
from sim.scene import PSMS, SurgicalScene


@pytest.fixture(scope="module")
def scene():
    return SurgicalScene()


@pytest.mark.parametrize("arm", PSMS)
def test_200_random_reachable_poses(scene, arm):
    """Targets are forward kinematics of random joint vectors within limits: reachable by construction.
    Each is solved from the home configuration, not from the joints that produced it."""
    ik = IKSolver(scene, arm)
    a = scene.arms[arm]
    rng = np.random.default_rng(3)
    pos_err, rot_err = [], []
    for _ in range(200):
        p, R = ik.forward(rng.uniform(a.lower, a.upper))
        res = ik.solve(p, R, q_init=scene.home[arm])
        assert np.all(res.q >= a.lower - 1e-12) and np.all(res.q <= a.upper + 1e-12)
        pos_err.append(res.pos_error)
        rot_err.append(res.rot_error)
    assert np.median(pos_err) < 0.5e-3
    assert np.degrees(np.median(rot_err)) < 1.0
    assert np.mean(np.asarray(pos_err) < 0.5e-3) > 0.95


def test_solution_reproduces_the_pose(scene):
    ik = IKSolver(scene, "psm_right")
    p, R = scene.tooltip_pose("psm_right")
    target = p + np.array([-0.01, 0.008, -0.004])
    q = ik.solve_or_raise(target, R)
    p2, R2 = ik.forward(q)
    np.testing.assert_allclose(p2, target, atol=1e-4)
    np.testing.assert_allclose(R2, R, atol=2e-3)


def test_unreachable_position_is_reported_not_clipped(scene):
    ik = IKSolver(scene, "psm_left", restarts=3)
    far = np.array([0.6, 0.0, 0.0])  # beyond the 24 cm insertion range
    res = ik.solve(far)
    assert not res.success and res.pos_error > 0.1
    with pytest.raises(UnreachableError, match="unreachable"):
        ik.solve_or_raise(far)


def test_unreachable_orientation_is_reported(scene):
    """A tooltip pointing back at its own port needs wrist angles beyond +-80 degrees."""
    ik = IKSolver(scene, "psm_left", restarts=3)
    p, R = scene.tooltip_pose("psm_left")
    flipped = R @ np.diag([1.0, -1.0, -1.0])
    res = ik.solve(p, flipped)
    assert not res.success and np.degrees(res.rot_error) > 5


def test_endoscope_ik_and_look_at(scene):
    ik = IKSolver(scene, "ecm")
    a = scene.arms["ecm"]
    rng = np.random.default_rng(5)
    errs = []
    for _ in range(50):
        p, _ = ik.forward(rng.uniform(a.lower, a.upper))
        errs.append(ik.solve(p, q_init=scene.home["ecm"]).pos_error)
    assert np.median(errs) < 0.5e-3
    target = look_at_position(scene, np.array([0.01, 0.005, 0.0]), 0.07)
    q = ik.solve_or_raise(target)
    p, R = ik.forward(q)
    view_dir = R[:, 2]  # the scope looks along its tip frame's z
    to_point = np.array([0.01, 0.005, 0.0]) - p
    assert np.degrees(np.arccos(view_dir @ to_point / np.linalg.norm(to_point))) < 0.1
    with pytest.raises(ValueError, match="position target only"):
        ik.solve(p, R)
