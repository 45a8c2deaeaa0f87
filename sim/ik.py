"""Inverse kinematics: tooltip (or scope-tip) pose -> joint targets within joint limits.

A damped least-squares (Levenberg-Marquardt) solver on a private ``MjData`` so the live
simulation is never disturbed. Joint limits are enforced by projection at every iterate; a
target the arm cannot reach within its limits is *reported* (``IKResult.success`` False, or
:class:`UnreachableError` from :meth:`IKSolver.solve_or_raise`), never silently clipped.

Orientation targets are rotation matrices of the tooltip site frame (world): for a PSM, z
points out between the jaws, y is the jaw hinge axis. For the endoscope only the tip
position is a target (the scope's axis always passes through its port); its roll is kept
at the seed's value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from sim.scene import ECM, SurgicalScene


class UnreachableError(ValueError):
    """The requested pose lies outside the arm's reachable workspace (within joint limits)."""


@dataclass(frozen=True)
class IKResult:
    """Outcome of one IK solve.

    Attributes
    ----------
    q : ndarray (n,)
        Joint positions within limits (the best iterate found, even when not successful).
    success : bool
        Whether both errors are under the solver's tolerances.
    pos_error : float
        Remaining position error, metres.
    rot_error : float
        Remaining orientation error (geodesic angle), radians; 0 for position-only targets.
    iterations : int
        Total iterations over all restarts.
    """

    q: np.ndarray
    success: bool
    pos_error: float
    rot_error: float
    iterations: int


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,), axis times angle in radians (at most pi), of the rotation matrix `R`."""
    q, v = np.empty(4), np.empty(3)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) of ``R_target @ R.T`` (world frame): the rotation still to go."""
    return rotation_vector(R_target @ R.T)


class IKSolver:
    """Damped least-squares IK for one arm of a scene.

    Parameters
    ----------
    scene : SurgicalScene
    arm : str
        ``"psm_left"``, ``"psm_right"`` or ``"ecm"``.
    pos_tol, rot_tol : float
        Success tolerances: metres and radians.
    rot_weight : float
        Metres per radian when mixing orientation and position errors.
    max_iters : int
        Iterations per attempt.
    restarts : int
        Further attempts from random joint seeds (drawn from `rng`) if the first fails.
    rng : numpy.random.Generator, optional
        Source of restart seeds; default ``np.random.default_rng(0)`` (deterministic).
    limit_margin : float
        Keep this far inside every joint limit (rad, or m for slides): planners use a margin so that
        the executed motion, which tracks slightly differently, stays within the true limits.

    Examples
    --------
    >>> scene = SurgicalScene()
    >>> ik = IKSolver(scene, "psm_left")
    >>> p, R = scene.tooltip_pose("psm_left")
    >>> res = ik.solve(p + [0.005, 0.0, -0.003], R)
    >>> res.success
    True
    """

    def __init__(self, scene: SurgicalScene, arm: str, *, pos_tol: float = 2e-5, rot_tol: float = 2e-4,
                 rot_weight: float = 0.02, max_iters: int = 60, restarts: int = 12,
                 rng: np.random.Generator | None = None, limit_margin: float = 0.0):
        self.scene, self.arm = scene, scene.arms[arm]
        a = self.arm
        margin = np.where(a.lower == a.upper, 0.0, limit_margin)
        margin[2] = min(limit_margin, 0.01)  # the insertion slide is in metres
        self.lower, self.upper = a.lower + margin, a.upper - margin
        self.pos_tol, self.rot_tol, self.rot_weight = pos_tol, rot_tol, rot_weight
        self.max_iters, self.restarts = max_iters, restarts
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._data = mujoco.MjData(scene.model)
        self._jacp = np.zeros((3, scene.model.nv))
        self._jacr = np.zeros((3, scene.model.nv))

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site position (3,) and rotation (3, 3) at joint positions `q` (others as in the live data)."""
        d = self._data
        d.qpos[:] = self.scene.data.qpos
        d.qpos[self.arm.qpos_adr] = q
        mujoco.mj_kinematics(self.scene.model, d)
        return d.site_xpos[self.arm.site].copy(), d.site_xmat[self.arm.site].reshape(3, 3).copy()

    def _jacobian(self) -> tuple[np.ndarray, np.ndarray]:
        mujoco.mj_comPos(self.scene.model, self._data)
        mujoco.mj_jacSite(self.scene.model, self._data, self._jacp, self._jacr, self.arm.site)
        cols = self.arm.dof_adr
        return self._jacp[:, cols], self._jacr[:, cols]

    def _attempt(self, q: np.ndarray, pos: np.ndarray, rot: np.ndarray | None):
        lo, hi = self.lower, self.upper
        q = np.clip(q, lo, hi)
        lam, w = 1e-4, self.rot_weight
        m, d, site, adr = self.scene.model, self._data, self.arm.site, self.arm.qpos_adr
        d.qpos[:] = self.scene.data.qpos  # the other joints stay as in the live data throughout
        eye = np.eye(3 if rot is None else 6)

        def residual(qq):  # as forward(qq), without copying the live state each time
            d.qpos[adr] = qq
            mujoco.mj_kinematics(m, d)
            e = pos - d.site_xpos[site]
            if rot is None:
                return e, 0.0
            er = rotation_error(rot, d.site_xmat[site].reshape(3, 3))
            return np.concatenate([e, w * er]), math.sqrt(er @ er)

        e, rerr = residual(q)
        for it in range(1, self.max_iters + 1):
            if math.sqrt(e[:3] @ e[:3]) < self.pos_tol and rerr < self.rot_tol:
                return q, e, rerr, it
            jp, jr = self._jacobian()  # at q: the last residual evaluated was the accepted one
            J = jp if rot is None else np.vstack([jp, w * jr])
            JJt = J @ J.T
            norm = math.sqrt(e @ e)
            while True:
                dq = J.T @ np.linalg.solve(JJt + lam * eye, e)
                q_new = np.clip(q + dq, lo, hi)
                e_new, rerr_new = residual(q_new)
                if math.sqrt(e_new @ e_new) < norm:
                    q, e, rerr, lam = q_new, e_new, rerr_new, max(lam * 0.3, 1e-9)
                    break
                lam *= 10.0
                if lam > 1e3:
                    return q, e, rerr, it
        return q, e, rerr, self.max_iters

    def solve(self, pos: np.ndarray, rot: np.ndarray | None = None, q_init: np.ndarray | None = None) -> IKResult:
        """Solve for the joint positions that put the site at `pos` (and `rot`, PSMs only).

        Parameters
        ----------
        pos : array (3,)
            Target position, world frame, metres.
        rot : array (3, 3), optional
            Target rotation of the site frame; None for position only (always None for the ECM).
        q_init : array (n,), optional
            Seed; default the arm's current joint positions.
        """
        pos = np.asarray(pos, float)
        if self.arm.name == ECM and rot is not None:
            raise ValueError("the endoscope takes a position target only (its axis passes through its port)")
        seed = self.scene.joint_positions(self.arm.name) if q_init is None else np.asarray(q_init, float)
        best, total = None, 0
        seeds = [seed, self.scene.home[self.arm.name]]
        for k in range(self.restarts + 2):
            if k >= len(seeds):
                s = self.rng.uniform(self.lower, self.upper)
                if self.arm.name == ECM:
                    s[3] = seed[3]
                seeds.append(s)
            q, e, rerr, it = self._attempt(seeds[k], pos, None if rot is None else np.asarray(rot, float))
            total += it
            perr = float(np.linalg.norm(e[:3]))
            cand = IKResult(q=q, success=perr < self.pos_tol and rerr < self.rot_tol,
                            pos_error=perr, rot_error=rerr, iterations=total)
            if best is None or (cand.pos_error + self.rot_weight * cand.rot_error
                                < best.pos_error + self.rot_weight * best.rot_error):
                best = cand
            if best.success:
                break
        return IKResult(q=best.q, success=best.success, pos_error=best.pos_error,
                        rot_error=best.rot_error, iterations=total)

    def solve_or_raise(self, pos: np.ndarray, rot: np.ndarray | None = None,
                       q_init: np.ndarray | None = None) -> np.ndarray:
        """Like :meth:`solve` but returns ``q`` or raises :class:`UnreachableError`."""
        res = self.solve(pos, rot, q_init)
        if not res.success:
            raise UnreachableError(
                f"{self.arm.name}: pose at {np.round(pos, 4).tolist()} unreachable within joint limits "
                f"(best error {res.pos_error * 1000:.2f} mm, {np.degrees(res.rot_error):.2f} deg)")
        return res.q


def look_at_position(scene: SurgicalScene, point: np.ndarray, distance: float) -> np.ndarray:
    """Scope-tip position that views `point` from `distance` (m) along the line from the ECM port."""
    port = scene.arms[ECM].base_pos
    d = np.asarray(point, float) - port
    return np.asarray(point, float) - distance * d / np.linalg.norm(d)
