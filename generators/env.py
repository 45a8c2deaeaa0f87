"""A Gymnasium environment for the suturing scene, and the scripted surgeon as a policy.

:class:`SuturingEnv` (registered as ``"StiseBench/Suturing-v0"`` by :func:`register_envs`) puts
an agent in the place of the scripted surgeon: two PSM-like instruments and an endoscope above a
tissue pad with a seam, a curved needle and a thread (:mod:`sim.scene`).

Registration
------------
Gymnasium 1.x no longer loads ``gymnasium.envs`` entry points by itself; ``import generators``
registers the id (:mod:`generators.registration`, without importing MuJoCo)::

    import gymnasium as gym
    import generators

    gym.register_envs(generators)
    env = gym.make("StiseBench/Suturing-v0", width=64, height=64)

Several environments side by side: ``gym.make_vec("StiseBench/Suturing-v0", num_envs=2,
vectorization_mode="sync", width=64, height=64)``; ``vectorization_mode="async"`` with
``vector_kwargs={"context": "spawn"}`` runs each in its own process (spawned, not forked: a forked
worker inherits the parent's EGL state and hangs once the parent has rendered).

Observation (``Dict``)
----------------------
``rgb``          (H, W, 3) uint8   endoscope image (:class:`sim.render.Renderer`)
``mask``         (H, W) uint8      segmentation class ids 0-5 (:data:`sim.render.MASK_CLASSES`)
``kinematics``   (K,) float32      the dataset's kinematics columns
                                   (:func:`sim.recorder.kinematics_columns`, K = 57), measured
``events``       (E,) int8         ``MultiBinary``: :data:`sim.recorder.EVENT_NAMES`;
                                   ``camera_follow`` is 1 after a step that moved the endoscope,
                                   ``clutch`` is always 0 (the environment has no master console)

Action (``Box``, float32, 17 values, physical units)
---------------------------------------------------
Per instrument, ``psm_left`` then ``psm_right`` (7 values each, :data:`ACTION_NAMES`):

- ``dpos_x, dpos_y, dpos_z``: tooltip position change (m, world frame), at most
  ``max_speed / fps`` per axis;
- ``drot_x, drot_y, drot_z``: tooltip rotation change, an axis-angle vector in the world frame
  (rad), applied as ``R_new = exp([drot]) @ R``, at most ``max_angular_speed / fps`` per axis;
- ``jaw``: target gripper angle (rad, 0 = closed, up to :data:`sim.scene.JAW_OPEN_MAX`).

Then the endoscope: ``ecm.dpos_x/y/z``, the scope-tip position change (m), at most
``max_scope_speed / fps`` per axis. The space's bounds are these limits; values outside them
are clipped (``info["action_clipped"]``); non-finite values raise ``ValueError``.

The deltas act on the *setpoint* (the commanded tooltip pose, ``info["setpoint"]``), not on the
measured pose, so servo lag does not accumulate. One step is one frame (``task.fps``, 10 Hz by
default): the setpoint moves to its new value along a straight line with slerped rotation over
``control_hz / fps`` control ticks of :class:`sim.motion.MotionController` (IK at every tick).
A target the arm cannot reach within its joint limits leaves that arm where it was (its setpoint
unchanged; its jaw command still applies) and is reported in ``info["unreachable"]``; it never
raises. An arm whose six deltas are all zero is not commanded and holds still.

Grasping
--------
Checked after every control tick, on the *measured* gripper angle: jaws that were open (angle
above :data:`JAW_OPEN`) and close (below :data:`JAW_CLOSED`) while their grasp point is within
``SurgicalScene.GRASP_TOLERANCE`` (3 mm) of the needle wire grasp it (``scene.grasp``; a grasp
by the other instrument is a hand-off). Jaws that close away from the needle hold nothing until
they open again. Opening the jaws of the holding instrument above :data:`JAW_OPEN` releases the
needle (``scene.release``: held by the tissue when inside it, else it falls). Closings are
processed before openings, so a hand-off within one tick never drops the needle.

Reward
------
Throws are the scene's stitch points (``SceneConfig.stitch_points``) in the technique's order
(:func:`throw_targets`, the order the scripted surgeon sews them). For the current throw the
target is its entry point until the needle tip has pierced the tissue there, then its exit point.

- shaping: ``PROGRESS_SCALE`` (100 per metre) times the decrease, over the step, of the needle
  tip's distance to the target in force at the step's start;
- ``ENTRY_BONUS`` (1) the first time the tip goes ``PIERCE_DEPTH`` (0.5 mm) into the pad having
  last been above the surface within ``TARGET_TOLERANCE`` (3 mm, horizontally) of the entry point;
- ``THROW_BONUS`` (5) when, after that, the tip comes back above the surface within
  ``TARGET_TOLERANCE`` of the exit point: the throw is done (``info["throw_completed"]``), the next
  throw becomes current. A tip that comes out anywhere else cancels the entry (no penalty);
- ``-LOST_PENALTY`` (5) when the needle is lost: free and fallen off the pad.

Termination and truncation
--------------------------
``terminated`` is True when every throw is done (``info["success"]``; unless
``terminate_on_success=False``) or when the needle is lost (``info["needle_lost"]``). The
environment never truncates by itself; the registered id wraps it in ``TimeLimit`` with
``max_episode_steps`` = :data:`MAX_EPISODE_STEPS` (about twice the scripted surgeon's mean time for
the default four-throw suture at 10 Hz).

Info (returned by ``reset`` and ``step``; new objects every call)
---------------------------------------------------------------
``frame`` (steps since reset), ``time`` (s), ``holder`` (``"psm_left"``, ``"psm_right"``,
``"tissue"`` or None), ``throw`` / ``throws_completed`` (index of the current throw = throws
done), ``entered`` (the tip is in the current throw's bite), ``entry_passed`` and
``throw_completed`` (this step), ``success``, ``needle_lost``, ``unreachable`` (tuple of arm
names), ``action_clipped``, ``grasped`` / ``released`` (tuples of arms, this step), ``setpoint``
(``{arm: {"pos": (3,), "rot": (3, 3)}}`` for the PSMs and the endoscope), ``needle_tip`` (3,) and
``target`` (3,) (world, m).

Reset
-----
``reset(seed=...)`` resets the scene to its home pose (deterministic) and draws, from the
environment's ``np_random``, a horizontal offset of the needle's resting place (uniform within
``needle_jitter`` per axis, 1.5 mm by default; ``options={"needle_offset": (dx, dy)}`` sets it)
and the seed of the IK solvers' restarts. The same seed gives the same observations.

The scripted surgeon as a policy
--------------------------------
:class:`ScriptedPolicy` replays :class:`generators.suture.SutureScript` through this API: it runs
the script once on a private copy of the scene set up exactly as the environment's episode (same
scene, same needle offset), records per frame the commanded tooltip poses of all three arms
(the forward kinematics of the joint targets), the jaw commands and who holds the needle, and
then returns, step by step, the deltas from the environment's setpoints to the next recorded
poses. It is closed-loop where the physics can differ from the script: a grasp is done in two
steps (arrive with the jaws open, then close), is retried if missed, and a hand-off never opens
the giving jaw before the taking jaw holds the needle. Its episode therefore runs a few steps
longer than the script's frames.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses  # noqa: E402
from collections.abc import Mapping  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from generators.registration import ENV_ID, MAX_EPISODE_STEPS, max_episode_steps, register_envs  # noqa: E402
from generators.styles import get_technique  # noqa: E402
from generators.suture import SutureScript, TaskSpec, scene_config_for  # noqa: E402
from sim.ik import UnreachableError  # noqa: E402
from sim.motion import MotionController, rotation_matrix, slerp  # noqa: E402
from sim.recorder import EVENT_NAMES, Recorder, kinematics_columns  # noqa: E402
from sim.render import MASK_CLASSES, Renderer  # noqa: E402
from sim.scene import ECM, JAW_OPEN_MAX, PSMS, SceneConfig, SurgicalScene  # noqa: E402

__all__ = [
    "ACTION_NAMES",
    "ENV_ID",
    "MAX_EPISODE_STEPS",
    "ScriptedPolicy",
    "SuturingEnv",
    "register_envs",
    "reset_scene",
    "throw_targets",
]

#: Jaws count as closed at or below this measured gripper angle (rad).
JAW_CLOSED = 0.15
#: Jaws count as open above this measured gripper angle (rad): arms a grasp, releases a held needle.
JAW_OPEN = 0.3
#: Depth (m) below the pad surface at which the needle tip counts as having pierced it.
PIERCE_DEPTH = 5e-4
#: Horizontal distance (m) within which the tip must pierce at the entry and emerge at the exit.
TARGET_TOLERANCE = 3e-3
#: Reward per metre of progress of the needle tip towards the current target.
PROGRESS_SCALE = 100.0
ENTRY_BONUS = 1.0
THROW_BONUS = 5.0
LOST_PENALTY = 5.0

_ACTION_FIELDS = ("dpos_x", "dpos_y", "dpos_z", "drot_x", "drot_y", "drot_z", "jaw")
#: Names of the action vector's components, in order.
ACTION_NAMES: tuple[str, ...] = tuple(f"{arm}.{f}" for arm in PSMS for f in _ACTION_FIELDS) + tuple(
    f"{ECM}.dpos_{a}" for a in "xyz")
_N_PSM = len(_ACTION_FIELDS)


def throw_targets(cfg: SceneConfig, technique: str) -> np.ndarray:
    """Entry and exit point of every throw, world frame, in the order `technique` sews them.

    The same order and entry sides as :func:`generators.suture.plan_throws`.

    Returns
    -------
    ndarray, shape (n_throws, 2, 3)
        ``[i, 0]`` the entry point of the i-th throw sewn, ``[i, 1]`` its exit point.
    """
    t = get_technique(technique)
    pts = cfg.stitch_points()
    if t.direction < 0:
        pts = pts[::-1]
    if t.entry_side < 0:
        pts = pts[:, ::-1]
    return np.ascontiguousarray(pts)


def reset_scene(scene: SurgicalScene, needle_offset=(0.0, 0.0)) -> None:
    """Reset `scene` (home pose, needle at rest) with the needle moved by `needle_offset` (m, world xy).

    Deterministic: the environment and :class:`ScriptedPolicy` set up their scenes with it.
    """
    scene.reset()
    off = np.asarray(needle_offset, float)
    if off.shape != (2,) or not np.all(np.isfinite(off)):
        raise ValueError(f"needle_offset must be two finite numbers (m), got {needle_offset!r}")
    if np.any(off != 0.0):
        adr = scene.needle_qpos_adr
        scene.data.qpos[adr:adr + 2] += off
        scene.data.qvel[:] = 0.0
        mujoco.mj_forward(scene.model, scene.data)
        scene.step(100)  # let the needle and thread settle again
        scene.data.time = 0.0


class SuturingEnv(gym.Env):
    """The suturing scene as a Gymnasium environment; see the module notes for the contract.

    Parameters
    ----------
    task : TaskSpec or dict, optional
        Technique and throw count (the scene), ``fps`` (one step a frame) and ``control_hz`` (IK
        ticks); surgeon and durations matter only to :class:`ScriptedPolicy`. Default
        ``TaskSpec()``.
    scene_config : SceneConfig, optional
        Base scene; the technique's seam and the throw count are applied on top
        (:func:`generators.suture.scene_config_for`).
    width, height : int
        Image size in pixels.
    render_mode : {None, "rgb_array"}
        ``render()`` returns the latest RGB observation in ``"rgb_array"`` mode.
    needle_jitter : float
        Half-range (m) of the needle's random horizontal offset at reset.
    max_speed, max_angular_speed, max_scope_speed : float
        Per-axis action limits as rates (m/s, rad/s, m/s); the per-step bounds are these
        divided by ``fps``.
    terminate_on_success : bool
        End the episode once every throw is done.
    **task_overrides
        ``technique``, ``surgeon``, ``n_throws``, ``fps``, ``control_hz``, ``duration_scale``:
        replace those fields of `task` (convenient through ``gymnasium.make``).

    Examples
    --------
    >>> env = SuturingEnv(n_throws=1, width=32, height=32)
    >>> obs, info = env.reset(seed=0)
    >>> obs["rgb"].shape, obs["kinematics"].dtype, env.action_space.shape
    ((32, 32, 3), dtype('float32'), (17,))
    >>> obs, reward, terminated, truncated, info = env.step(np.zeros(17, np.float32))
    >>> info["unreachable"], terminated
    ((), False)
    >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: TaskSpec | Mapping | None = None, *, scene_config: SceneConfig | None = None,
                 width: int = 64, height: int = 64, render_mode: str | None = None,
                 needle_jitter: float = 0.0015, max_speed: float = 0.3, max_angular_speed: float = 10.0,
                 max_scope_speed: float = 0.05, terminate_on_success: bool = True, **task_overrides: Any):
        if task is None:
            task = TaskSpec()
        elif isinstance(task, Mapping):
            task = TaskSpec(**task)
        elif not isinstance(task, TaskSpec):
            raise TypeError(f"task must be a TaskSpec or a dict, got {type(task).__name__}")
        known = {"technique", "surgeon", "n_throws", "fps", "control_hz", "duration_scale"}
        unknown = sorted(set(task_overrides) - known)
        if unknown:
            raise TypeError(f"unknown SuturingEnv argument(s) {unknown}; task fields: {sorted(known)}")
        if task_overrides:
            task = dataclasses.replace(task, **task_overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if needle_jitter < 0 or min(max_speed, max_angular_speed, max_scope_speed) <= 0:
            raise ValueError("needle_jitter must be >= 0 and the speed limits > 0")
        self.task = task
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, render_fps=task.fps)
        self.needle_jitter = float(needle_jitter)
        self.terminate_on_success = bool(terminate_on_success)
        self.scene = SurgicalScene(scene_config_for(task, scene_config))
        self.renderer = Renderer(self.scene, width, height, modalities=("rgb", "mask"))
        self.recorder = Recorder(self.scene)
        self.targets = throw_targets(self.scene.config, task.technique)
        self.ticks_per_step = int(round(task.control_hz / task.fps))

        lim_p, lim_r, lim_e = max_speed / task.fps, max_angular_speed / task.fps, max_scope_speed / task.fps
        psm_lo = [-lim_p] * 3 + [-lim_r] * 3 + [0.0]
        psm_hi = [lim_p] * 3 + [lim_r] * 3 + [JAW_OPEN_MAX]
        self.action_space = spaces.Box(np.array(psm_lo * 2 + [-lim_e] * 3, np.float32),
                                       np.array(psm_hi * 2 + [lim_e] * 3, np.float32), dtype=np.float32)
        k = len(kinematics_columns())
        self.observation_space = spaces.Dict({
            "rgb": spaces.Box(0, 255, (height, width, 3), np.uint8),
            "mask": spaces.Box(0, max(MASK_CLASSES), (height, width), np.uint8),
            "kinematics": spaces.Box(-np.inf, np.inf, (k,), np.float32),
            "events": spaces.MultiBinary(len(EVENT_NAMES)),
        })
        self.kinematics_columns = kinematics_columns()
        self.needle_offset = np.zeros(2)
        self.episode = 0            # increments at every reset (ScriptedPolicy re-plans on change)
        self._mc: MotionController | None = None
        self._last_rgb: np.ndarray | None = None

    # -- Gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; see the module notes. ``options``: ``{"needle_offset": (dx, dy)}``."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"needle_offset"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; known: ['needle_offset']")
        offset = self.np_random.uniform(-self.needle_jitter, self.needle_jitter, 2)
        ik_seed = int(self.np_random.integers(2 ** 63))
        if "needle_offset" in options:
            offset = np.asarray(options["needle_offset"], float)
        reset_scene(self.scene, offset)
        self.needle_offset = np.array(offset, float)
        self.episode += 1
        self._mc = MotionController(self.scene, control_hz=self.task.control_hz,
                                    rng=np.random.default_rng(ik_seed))
        self._setpoint = {arm: self._mc.commanded_pose(arm) for arm in PSMS}
        self._setpoint[ECM] = (self._mc.commanded_pose(ECM)[0], None)
        self._armed = {arm: self.scene.gripper_angle(arm) > JAW_OPEN for arm in PSMS}
        self._frame = 0
        self._throw = 0
        self._entered = False
        self._entry_rewarded = False
        self._tip_above = self._tip_pad()[:2].copy()  # tip xy (pad frame) when last above the surface
        self._success = False
        obs = self._observe(camera_follow=False)
        return obs, self._info(unreachable=(), clipped=False, grasped=(), released=(),
                               entered_now=False, completed_now=False, lost=False)

    def step(self, action):
        """Advance one frame; returns ``(obs, reward, terminated, truncated, info)``.

        The action becomes per-arm goals (:meth:`_goals`), the goals joint-space plans
        (:meth:`_plan`), and the plans are run over the step's control ticks (:meth:`_run`).
        """
        if self._mc is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        clipped = np.clip(a, self.action_space.low, self.action_space.high)
        unreachable, plans = self._plan(self._goals(clipped))
        tip0, target0 = self._tip_world(), self._current_target()
        grasped, released, entered_now, completed_now = self._run(plans)
        self._frame += 1

        reward = 0.0
        if target0 is not None:
            reward += PROGRESS_SCALE * (np.linalg.norm(tip0 - target0) - np.linalg.norm(self._tip_world() - target0))
        reward += ENTRY_BONUS * entered_now + THROW_BONUS * completed_now
        lost = self._needle_lost()
        if lost:
            reward -= LOST_PENALTY
        terminated = bool(lost or (self._success and self.terminate_on_success))
        obs = self._observe(camera_follow=ECM in plans)
        info = self._info(unreachable=tuple(unreachable), clipped=bool(np.any(clipped != a)), grasped=grasped,
                          released=released, entered_now=entered_now, completed_now=completed_now, lost=lost)
        return obs, float(reward), terminated, False, info

    def _goals(self, clipped: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
        """Set the jaws; the pose goal (position, rotation or None) of every arm the action moves."""
        sc = self.scene
        goals: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        for i, arm in enumerate(PSMS):
            block = clipped[i * _N_PSM:(i + 1) * _N_PSM]
            sc.set_gripper(arm, float(np.clip(block[6], 0.0, JAW_OPEN_MAX)))
            if np.any(block[:6] != 0.0):
                p0, R0 = self._setpoint[arm]
                goals[arm] = (p0 + block[:3], rotation_matrix(block[3:6]) @ R0)
        d_ecm = clipped[2 * _N_PSM:]
        if np.any(d_ecm != 0.0):
            goals[ECM] = (self._setpoint[ECM][0] + d_ecm, None)
        return goals

    def _plan(self, goals: Mapping) -> tuple[list[str], dict]:
        """The arms whose goal IK cannot reach, and ``arm -> (q0, q1, p0, p1, turn)`` for the others."""
        sc, mc = self.scene, self._mc
        unreachable, plans = [], {}
        for arm, (p1, R1) in goals.items():
            q0 = sc.data.ctrl[sc.arms[arm].actuators].copy()
            res = mc.ik[arm].solve(p1, R1, q_init=q0)
            if not res.success:
                unreachable.append(arm)
                continue
            q1 = res.q
            if arm == ECM:
                q1[3] = q0[3]
            p0, R0 = self._setpoint[arm]
            turn = None if R1 is None else slerp(R0, R1)
            plans[arm] = (q0, q1, p0, p1, turn)
        return unreachable, plans

    def _run(self, plans: Mapping) -> tuple[tuple[str, ...], tuple[str, ...], bool, bool]:
        """Run the plans over the step's ticks (Cartesian, joint space where the path is unreachable);
        returns the arms that grasped and released the needle, and whether a throw was entered or
        completed."""
        mc = self._mc
        grasped, released = [], []
        entered_now = completed_now = False
        n = self.ticks_per_step
        for k in range(1, n + 1):
            s = k / n
            for arm, (q0, q1, p0, p1, turn) in plans.items():
                pos = (1.0 - s) * p0 + s * p1
                rot = None if turn is None else turn(s)
                try:
                    mc.command(arm, pos, rot)
                except UnreachableError:  # a reachable goal through an unreachable path: go in joint space
                    mc.command_joints(arm, (1.0 - s) * q0 + s * q1)
            mc.tick()
            g, r = self._update_grasps()
            grasped += g
            released += r
            e, c = self._update_throw()
            entered_now |= e
            completed_now |= c
        for arm, (_, _, _, p1, turn) in plans.items():
            self._setpoint[arm] = (p1.copy(), None if turn is None else turn(1.0))
        return tuple(grasped), tuple(released), entered_now, completed_now

    def render(self):
        """The latest RGB frame (H, W, 3) uint8 in ``"rgb_array"`` mode; None otherwise."""
        if self.render_mode != "rgb_array" or self._last_rgb is None:
            return None
        return self._last_rgb.copy()

    def close(self) -> None:
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
            self.renderer = None

    # -- internals -----------------------------------------------------------------------------
    def _observe(self, camera_follow: bool) -> dict[str, np.ndarray]:
        if self.renderer is None:
            raise RuntimeError("the environment is closed")
        frame = self.renderer.render()
        self._last_rgb = frame["rgb"]
        return {
            "rgb": frame["rgb"].copy(),
            "mask": frame["mask"].copy(),
            "kinematics": self.recorder.sample().astype(np.float32),
            "events": np.array([camera_follow, False], np.int8),
        }

    def _info(self, *, unreachable, clipped, grasped, released, entered_now, completed_now, lost) -> dict:
        target = self._current_target()
        setpoint = {arm: {"pos": p.copy(), "rot": (self._mc.commanded_pose(arm)[1] if R is None else R).copy()}
                    for arm, (p, R) in self._setpoint.items()}
        return {
            "frame": self._frame,
            "time": float(self.scene.time),
            "holder": self.scene.needle_holder(),
            "throw": self._throw,
            "throws_completed": self._throw,
            "entered": self._entered,
            "entry_passed": bool(entered_now),
            "throw_completed": bool(completed_now),
            "success": self._success,
            "needle_lost": bool(lost),
            "unreachable": unreachable,
            "action_clipped": clipped,
            "grasped": grasped,
            "released": released,
            "setpoint": setpoint,
            "needle_tip": self._tip_world(),
            "target": (self.targets[-1, 1] if target is None else target).copy(),
        }

    def _tip_world(self) -> np.ndarray:
        return self.scene.data.site_xpos[self.scene.sites["needle_tip"]].copy()

    def _tip_pad(self) -> np.ndarray:
        cfg = self.scene.config
        return (self._tip_world() - np.asarray(cfg.tissue_pos)) @ cfg.tissue_rotation()

    def _current_target(self) -> np.ndarray | None:
        if self._throw >= len(self.targets):
            return None
        return self.targets[self._throw, 1 if self._entered else 0]

    def _update_grasps(self) -> tuple[list[str], list[str]]:
        """Grasp / release by the jaws' measured angles (closings first); see the module notes."""
        sc = self.scene
        grasped, released = [], []
        angles = {arm: sc.gripper_angle(arm) for arm in PSMS}
        for arm in PSMS:
            if angles[arm] < JAW_CLOSED and self._armed[arm]:
                self._armed[arm] = False
                if sc.grasp_distance(arm) <= sc.GRASP_TOLERANCE:
                    sc.grasp(arm)
                    grasped.append(arm)
        for arm in PSMS:
            if angles[arm] > JAW_OPEN:
                self._armed[arm] = True
                if sc.needle_holder() == arm:
                    sc.release(arm)
                    released.append(arm)
        return grasped, released

    def _update_throw(self) -> tuple[bool, bool]:
        """Track the needle tip through the current throw's entry and exit; (entered, completed) now."""
        if self._throw >= len(self.targets):
            return False, False
        cfg = self.scene.config
        p = self._tip_pad()
        sx, sy, th = cfg.tissue_size
        targets_pad = (self.targets[self._throw] - np.asarray(cfg.tissue_pos)) @ cfg.tissue_rotation()
        entered_now = completed_now = False
        if p[2] >= 0.0:
            if self._entered:
                self._entered = False
                if np.linalg.norm(p[:2] - targets_pad[1, :2]) <= TARGET_TOLERANCE:
                    completed_now = True
                    self._throw += 1
                    self._entry_rewarded = False
                    self._success = self._throw >= len(self.targets)
            self._tip_above = p[:2].copy()
        elif (not self._entered and -th < p[2] < -PIERCE_DEPTH and abs(p[0]) < sx / 2 and abs(p[1]) < sy / 2
              and np.linalg.norm(self._tip_above - targets_pad[0, :2]) <= TARGET_TOLERANCE):
            self._entered = True
            entered_now = not self._entry_rewarded
            self._entry_rewarded = True
        return entered_now, completed_now

    def _needle_lost(self) -> bool:
        """Free and below the pad's underside (fallen off the pad onto the cavity floor)."""
        if self.scene.needle_holder() is not None:
            return False
        z = self.scene.data.xpos[self.scene.needle_body][2] - self.scene.config.tissue_pos[2]
        return bool(z < -(self.scene.config.tissue_size[2] + 0.005))


# -- the scripted surgeon as a policy ---------------------------------------------------------------

@dataclasses.dataclass
class _Plan:
    """The scripted trial's per-frame commands (N frames)."""

    pos: dict[str, np.ndarray]      # arm -> (N, 3) commanded tooltip / scope-tip positions
    rot: dict[str, np.ndarray]      # PSM -> (N, 3, 3) commanded tooltip rotations
    jaw: dict[str, np.ndarray]      # PSM -> (N,) commanded gripper angles
    holder: list[str | None]        # who holds the needle at each frame
    state: np.ndarray               # (N,) native state ids
    throw: np.ndarray               # (N,) throw index

    def __len__(self) -> int:
        return len(self.state)


class ScriptedPolicy:
    """The scripted surgeon (:class:`generators.suture.SutureScript`) as a policy for :class:`SuturingEnv`.

    Call it with each observation and info; it returns the next action. It plans (runs the
    script on a private copy of the scene) whenever the environment has started a new episode.
    See the module notes for how it follows the script.

    Parameters
    ----------
    env : SuturingEnv or a wrapper of it
        The environment it acts in (its task, scene and current needle offset are used).
    seed : int
        Trial seed of the script (its durations, habits and jitter).
    max_grasp_tries : int
        Close attempts per grasp before moving on regardless.

    Attributes
    ----------
    done : bool
        The script has been replayed to its last frame (the policy now holds still).
    current_state : int
        Native state id (:mod:`generators.states`) of the script frame being replayed.
    script : SutureScript
        The shadow run (its ``labels``, ``segments`` and ``throws``).

    Examples
    --------
    >>> env = SuturingEnv(n_throws=1, duration_scale=0.2, width=32, height=32)   # doctest: +SKIP
    >>> obs, info = env.reset(seed=0)                                            # doctest: +SKIP
    >>> policy = ScriptedPolicy(env)                                             # doctest: +SKIP
    >>> while not (policy.done or info["success"]):                              # doctest: +SKIP
    ...     obs, reward, terminated, truncated, info = env.step(policy(obs, info))
    """

    def __init__(self, env: gym.Env, seed: int = 0, max_grasp_tries: int = 3):
        base = env.unwrapped
        if not isinstance(base, SuturingEnv):
            raise TypeError(f"ScriptedPolicy drives a SuturingEnv, got {type(base).__name__}")
        self.env, self.seed, self.max_grasp_tries = base, int(seed), int(max_grasp_tries)
        self.plan: _Plan | None = None
        self.script: SutureScript | None = None
        self._episode = None

    # -- planning --------------------------------------------------------------------------------
    def _make_plan(self) -> None:
        env = self.env
        scene = SurgicalScene(env.scene.config)
        reset_scene(scene, env.needle_offset)
        rows: list[dict] = []
        script: SutureScript | None = None

        def on_frame(_index: int) -> None:
            row = {arm: script.mc.commanded_pose(arm) for arm in PSMS + (ECM,)}
            row["jaw"] = {arm: 2.0 * float(scene.data.ctrl[scene.arms[arm].jaw_actuator]) for arm in PSMS}
            row["holder"] = scene.needle_holder()
            row["state"], row["throw"] = script.labels[-1], script.current_throw
            rows.append(row)

        script = SutureScript(scene, env.task, self.seed, on_frame=on_frame)
        script.run()
        arms = PSMS + (ECM,)
        self.plan = _Plan(
            pos={arm: np.array([r[arm][0] for r in rows]) for arm in arms},
            rot={arm: np.array([r[arm][1] for r in rows]) for arm in PSMS},
            jaw={arm: np.array([r["jaw"][arm] for r in rows]) for arm in PSMS},
            holder=[r["holder"] for r in rows],
            state=np.array([r["state"] for r in rows]),
            throw=np.array([r["throw"] for r in rows]),
        )
        self.script = script
        self._episode = env.episode
        self.cursor = 0           # plan frame the environment's setpoints correspond to
        self._grasp_phase = None  # None, "approach" or "close" while a planned grasp is pending
        self._grasp_tries = 0

    @property
    def done(self) -> bool:
        return self.plan is not None and self._episode == self.env.episode and self.cursor >= len(self.plan) - 1

    @property
    def current_state(self) -> int:
        self._ensure_plan()
        return int(self.plan.state[self.cursor])

    def _ensure_plan(self) -> None:
        if self._episode != self.env.episode or self.plan is None:
            if self.env.episode == 0:
                raise RuntimeError("reset the environment before asking the policy for actions")
            self._make_plan()

    # -- acting ----------------------------------------------------------------------------------
    def __call__(self, obs: Mapping | None, info: Mapping) -> np.ndarray:
        """The action (17,) float32 for the environment's current step, given its latest `info`."""
        self._ensure_plan()
        plan, c = self.plan, self.cursor
        last = len(plan) - 1
        if c >= last:
            return self._action(info, {arm: last for arm in PSMS + (ECM,)}, {a: plan.jaw[a][last] for a in PSMS})
        nxt = c + 1
        taker = plan.holder[nxt]
        giver = plan.holder[c]
        if taker in PSMS and taker != giver and info["holder"] != taker:
            if self._grasp_tries >= self.max_grasp_tries:  # give up on this grasp; follow the script
                self._grasp_phase, self._grasp_tries = None, 0
            else:
                return self._grasp_step(info, c, nxt, taker, giver)
        self._grasp_phase, self._grasp_tries = None, 0
        self.cursor = nxt
        frames = {arm: nxt for arm in PSMS + (ECM,)}
        jaws = {arm: plan.jaw[arm][nxt] for arm in PSMS}
        return self._action(info, frames, jaws)

    def _grasp_step(self, info: Mapping, c: int, nxt: int, taker: str, giver: str | None) -> np.ndarray:
        """One step of a pending planned grasp by `taker`: arrive with the jaws open, then close.

        A close that missed (the next call still sees no grasp) starts over: open, close again.
        """
        plan = self.plan
        frames = {arm: nxt for arm in PSMS + (ECM,)}
        jaws = {arm: plan.jaw[arm][c] for arm in PSMS}
        if giver in PSMS:  # the giving instrument holds still, jaws closed, until the hand-off is done
            frames[giver] = c
        if self._grasp_phase != "approach":
            self._grasp_phase = "approach"
            jaws[taker] = max(plan.jaw[taker][c], 2.0 * JAW_OPEN)
        else:
            self._grasp_phase = "close"
            self._grasp_tries += 1
            jaws[taker] = 0.0
        return self._action(info, frames, jaws)

    def _action(self, info: Mapping, frames: Mapping[str, int], jaws: Mapping[str, float]) -> np.ndarray:
        plan = self.plan
        a = np.zeros(len(ACTION_NAMES), np.float64)
        for i, arm in enumerate(PSMS):
            sp = info["setpoint"][arm]
            f = frames[arm]
            a[i * _N_PSM:i * _N_PSM + 3] = plan.pos[arm][f] - sp["pos"]
            a[i * _N_PSM + 3:i * _N_PSM + 6] = Rotation.from_matrix(plan.rot[arm][f] @ sp["rot"].T).as_rotvec()
            a[i * _N_PSM + 6] = np.clip(jaws[arm], 0.0, JAW_OPEN_MAX)
        a[2 * _N_PSM:] = plan.pos[ECM][frames[ECM]] - info["setpoint"][ECM]["pos"]
        return a.astype(np.float32)
