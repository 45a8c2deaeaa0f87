"""The scripted surgeon: a running suture of N throws, labelled frame by frame.

One throw, in the native vocabulary of :mod:`generators.states` (R = right instrument, the needle
driver; L = left instrument, the assistant):

====  ======================================================================================
S1    R reaches for the needle lying on the tissue and grasps it (sometimes re-grasping)
S6    R lifts it and turns it into the driving pose above the throw's entry point
S2    R brings the needle tip onto the entry point (S6 -> S2 may repeat: re-orienting)
S3    R drives the needle along its own curvature through the tissue; the tip emerges at the exit
S4    optional: L grasps the tissue beyond the exit and pulls it (counter-traction)
S9    L takes the emerged tip; R lets go and backs off (transfer right -> left)
S7    L pulls the needle out along its arc and away, drawing the thread through
S5    R takes the needle from L; L lets go and backs off (transfer left -> right)
S8    R pulls the suture further
S10   R tightens the suture, lays the needle down next to the next throw, lets go
S11   the endoscope re-centres on the throw; may come before any throw's S1
====  ======================================================================================

Every state lasts a drawn duration (around its configured mean times the surgeon's speed, log-normal
spread); motions fill part of it and the rest is holding still (hesitation). ``camera_follow`` is
1 exactly on S11 frames (the endoscope moves only then, and the instruments hold still, as on a
da Vinci); ``clutch`` is 1 during clutch pauses, when every arm holds still.

The surgeon's kinematic style shapes every motion (:class:`generators.styles.SurgeonStyle`): motions
in the air take ``1 / motion_speed`` of their share of a state and the hand holds still for the rest
(the drive through the tissue keeps its pace); lifts,
pulls and rest positions are scaled by ``reach`` and shifted by ``offset`` (backed off towards the
nominal excursion where that is out of reach); the tooltips tremble (``tremor``); the jaws open to
``grip_open``, squeeze to ``-grip_squeeze`` when closed, and an idle instrument (one that neither
holds the needle nor works in the state) rests open or shut and now and then changes its mind
(``idle_open_prob``, ``fidget_rate``).

All randomness comes from named streams of the trial seed (:mod:`generators.seeding`): ``task``
(plan, durations, jitter), ``ik``, ``grip`` (squeezes, idle jaws) and ``tremor.<arm>``.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from generators.seeding import stream
from generators.states import MEAN_DURATIONS, STATE_CODES, STATE_NAMES, state_id
from generators.styles import GRIP_OPEN_MIN, SurgeonStyle, Technique, get_surgeon, get_technique
from sim.ik import UnreachableError, look_at_position
from sim.motion import MotionController, Tremor, grasp_pose, rotation_matrix, slerp
from sim.recorder import Recorder
from sim.render import Renderer
from sim.scene import JAW_SQUEEZE_MAX, PSMS, SceneConfig, SurgicalScene

R_GRASP_PHI = 0.7 * np.pi   # where R holds the needle (fraction of the arc from the tip)
L_GRASP_PHI = 0.12 * np.pi  # where L takes the emerged tip
PUSH_END = np.radians(105.0)      # needle rotation at the end of the drive (tip well out of the exit)
EXTRACT_END = np.radians(255.0)   # rotation when the tail has left the tissue
PRE_ENTRY = np.radians(25.0)      # needle rotation short of the entry when positioning starts
PLAN_MARGIN = np.radians(4.0)     # planned grips keep this far inside the joint limits
#: The instruments each state works with; the others (unless holding the needle) are idle.
ARMS_USED: dict[str, tuple[str, ...]] = {
    "S1": ("psm_right",), "S2": ("psm_right",), "S3": ("psm_right",), "S4": ("psm_left",),
    "S5": PSMS, "S6": ("psm_right",), "S7": ("psm_left",), "S8": ("psm_right",), "S9": PSMS,
    "S10": ("psm_right",), "S11": (),
}


@dataclass(frozen=True)
class TaskSpec:
    """What one trial performs. Durations in seconds.

    Examples
    --------
    >>> spec = TaskSpec(technique="right_to_left", n_throws=2, duration_scale=0.5)
    >>> round(spec.mean_durations()["S3"], 2)
    2.1
    """

    technique: str = "left_to_right"
    surgeon: str = "surgeon_c"
    n_throws: int = 4
    fps: float = 10.0
    control_hz: float = 100.0
    duration_scale: float = 1.0
    durations: dict[str, float] = field(default_factory=dict)  # overrides of the paper's means
    style: dict = field(default_factory=dict)  # overrides of the surgeon's style fields (this trial's draw)

    def __post_init__(self) -> None:
        get_technique(self.technique)
        self.surgeon_style()
        if self.n_throws < 1:
            raise ValueError(f"n_throws must be >= 1, got {self.n_throws}")
        if self.fps <= 0 or self.control_hz <= 0:
            raise ValueError("fps and control_hz must be > 0")
        ratio = self.control_hz / self.fps
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"control_hz ({self.control_hz}) must be a whole multiple of fps ({self.fps})")
        if self.duration_scale <= 0:
            raise ValueError(f"duration_scale must be > 0, got {self.duration_scale}")
        for code, d in self.durations.items():
            state_id(code)
            if d <= 0:
                raise ValueError(f"duration of {code} must be > 0 s, got {d}")

    def surgeon_style(self) -> SurgeonStyle:
        """The style this trial is performed in: the surgeon's, with the `style` overrides."""
        base = get_surgeon(self.surgeon)
        known = {f.name for f in dataclasses.fields(SurgeonStyle)} - {"name"}
        unknown = sorted(set(self.style) - known)
        if unknown:
            raise ValueError(f"unknown style field(s) {unknown}; known: {', '.join(sorted(known))}")
        return dataclasses.replace(base, **self.style)

    def mean_durations(self) -> dict[str, float]:
        """Configured mean duration (s) of every state, after overrides and scaling."""
        return {c: self.durations.get(c, MEAN_DURATIONS[c]) * self.duration_scale for c in STATE_CODES}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def scene_config_for(task: TaskSpec, base: SceneConfig | None = None) -> SceneConfig:
    """The scene a task is performed in: the technique sets the seam direction, the task the throws."""
    base = base or SceneConfig()
    return base.replace(seam_angle=get_technique(task.technique).seam_angle, n_throws=task.n_throws)


@dataclass(frozen=True, eq=False)
class Throw:
    """Geometry and grip plan of one throw (world frame, metres, radians).

    The drive: the needle turns about its normal ``frame[:, 2]`` through ``centre``; at turn 0 its
    tip is on the entry point, at :data:`PUSH_END` the tip stands out of the exit. The needle plane
    contains the entry-exit line, tilted by ``tilt`` from the vertical.
    """

    entry: np.ndarray
    exit: np.ndarray
    centre: np.ndarray
    frame: np.ndarray        # needle rotation at drive start (tip on the entry point)
    tilt: float = 0.0
    r_phi: float = R_GRASP_PHI   # where R holds the needle (jaws along -normal)
    l_phi: float = L_GRASP_PHI   # where L takes the emerged tip
    l_zsign: float = 1.0         # L's jaws along +normal (1) or -normal (-1)
    handoff_theta: float = np.radians(60.0)  # needle turn when L hands it to R

    @property
    def mid(self) -> np.ndarray:
        return 0.5 * (self.entry + self.exit)

    @property
    def out_dir(self) -> np.ndarray:
        """Unit vector from entry to exit (on the surface)."""
        d = self.exit - self.entry
        return d / np.linalg.norm(d)

    @property
    def away(self) -> np.ndarray:
        """Where L carries the needle after pulling it out (offset of its centre)."""
        return 0.012 * self.out_dir + np.array([0.0, 0.0, 0.015])

    def needle_pose(self, theta: float, lift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Needle pose after turning by `theta` about its normal through the drive centre."""
        R = self.frame @ rotation_matrix([0.0, 0.0, -theta])
        return self.centre + np.array([0.0, 0.0, lift]), R

    def handoff_pose(self, s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Needle pose along L's carry from the extraction end (s=0) to the hand-off (s=1)."""
        p, R = self.needle_pose((1 - s) * EXTRACT_END + s * self.handoff_theta)
        return p + s * self.away, R


def _drive_geometry(cfg: SceneConfig, e: np.ndarray, x: np.ndarray, tilt: float):
    r, b = cfg.needle_radius, cfg.bite
    h = np.sqrt(r * r - b * b)
    axis = (x - e) / np.linalg.norm(x - e)
    Rt = rotation_matrix(axis * tilt)
    c = 0.5 * (e + x) + Rt @ np.array([0.0, 0.0, h])
    u = (e - c) / r
    n = np.cross(axis, Rt @ np.array([0.0, 0.0, 1.0]))  # normal of the (tilted) plane through e, x
    if np.dot(-np.cross(n, u), x - e) < 0:  # turning by -theta must move the tip from e towards x
        n = -n
    return c, np.stack([u, np.cross(n, u), n], axis=1)


#: The throw plans made in this process, by :func:`_plan_key`, newest last (at most :data:`PLANS_KEPT`).
_PLANS: OrderedDict[str, list[Throw]] = OrderedDict()
PLANS_KEPT = 64
#: The model arrays forward kinematics and the site Jacobians read (:func:`_plan_key` hashes them).
_KINEMATIC_FIELDS = ("qpos0", "body_parentid", "body_rootid", "body_jntnum", "body_jntadr", "body_dofnum",
                     "body_dofadr", "body_mocapid", "body_sameframe", "body_pos", "body_quat", "body_ipos",
                     "body_iquat", "body_mass", "jnt_type", "jnt_qposadr", "jnt_dofadr", "jnt_bodyid",
                     "jnt_pos", "jnt_axis", "jnt_range", "dof_bodyid", "dof_parentid", "site_bodyid",
                     "site_sameframe", "site_pos", "site_quat")


def plan_throws(scene: SurgicalScene, technique: Technique) -> list[Throw]:
    """Order the stitches as the technique does and choose, per throw, a needle-plane tilt and grips
    that both instruments can execute within their joint limits.

    Candidates are tried in a fixed order (upright plane and the standard grips first); each is
    checked with IK along the drive, the extraction, the hand-off and the lay-down. Raises
    ``ValueError`` naming the throw when nothing fits (a scene whose ports cannot reach it).

    The plan is a function of the scene's kinematics, its stitch points and needle, and the
    technique (the search's IK solvers start from a fixed seed), so a plan made once in this process
    is reused for every later scene that agrees on all of them (:func:`_plan_key`): the episodes of
    a sweep's levels, or of one technique on a nominal scene, plan once. A search takes 0.5 s for
    a horizontal seam and about 9 s for the vertical one, whose first candidates fail.
    """
    key = _plan_key(scene, technique)
    if key not in _PLANS:
        _PLANS[key] = _search_throws(scene, technique)
        while len(_PLANS) > max(PLANS_KEPT, 1):
            _PLANS.popitem(last=False)
    _PLANS.move_to_end(key)
    return copy.deepcopy(_PLANS[key])


def _plan_key(scene: SurgicalScene, technique: Technique) -> str:
    """A digest of everything :func:`_search_throws` reads: the technique's order and entry side, the
    stitch points and needle, the model's kinematic tree, the live joint and mocap poses, and the
    instruments' joint limits and home configurations."""
    cfg, model, data = scene.config, scene.model, scene.data
    digest = hashlib.sha1(repr((technique.direction, technique.entry_side, cfg.needle_radius, cfg.bite,
                                PLAN_MARGIN, PRE_ENTRY, PUSH_END, EXTRACT_END)).encode())
    arrays = [cfg.stitch_points(), data.qpos, data.mocap_pos, data.mocap_quat]
    arrays += [getattr(model, name) for name in _KINEMATIC_FIELDS]
    for arm in PSMS:
        arrays += [scene.arms[arm].lower, scene.arms[arm].upper, scene.home[arm]]
    for a in arrays:
        a = np.ascontiguousarray(a)
        digest.update(f"{a.dtype}{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def _search_throws(scene: SurgicalScene, technique: Technique) -> list[Throw]:
    """:func:`plan_throws`' search, run afresh.

    One function because the checks are closures over the scene's IK solvers and the search is one
    nested loop in a fixed order (tilt, right grip, left side, left grip, hand-off angle) whose order
    is part of the result: the first feasible candidate wins, so the same scene plans the same throws.
    """
    from sim.ik import IKSolver

    cfg = scene.config
    pts = cfg.stitch_points()
    if technique.direction < 0:
        pts = pts[::-1]
    ik = {arm: IKSolver(scene, arm, restarts=3, limit_margin=PLAN_MARGIN) for arm in ("psm_left", "psm_right")}

    def chain(arm, poses) -> bool:
        q = None
        for pose in poses:
            res = ik[arm].solve(*pose, q_init=q)
            if not res.success:
                return False
            q = res.q
        return True

    def drive_ok(t: Throw, phi: float) -> bool:
        thetas = np.linspace(-PRE_ENTRY - 0.2, PUSH_END, 28)
        return chain("psm_right", [grasp_on_needle(cfg, t.needle_pose(th), phi, -1.0) for th in thetas])

    def extract_ok(t: Throw) -> bool:
        thetas = np.linspace(PUSH_END, EXTRACT_END, 30)
        poses = [grasp_on_needle(cfg, t.needle_pose(th), t.l_phi, t.l_zsign) for th in thetas]
        poses += [grasp_on_needle(cfg, t.handoff_pose(s), t.l_phi, t.l_zsign) for s in np.linspace(0, 1, 16)]
        return chain("psm_left", poses)

    def handoff_ok(t: Throw) -> bool:
        return chain("psm_right", [grasp_on_needle(cfg, t.handoff_pose(), t.r_phi, -1.0)])

    throws: list[Throw] = []
    for i, (e, x) in enumerate(pts):
        if technique.entry_side < 0:
            e, x = x, e
        chosen = None
        for tilt in np.radians([0.0, 15.0, -15.0, 30.0, -30.0, 45.0, -45.0]):
            c, frame = _drive_geometry(cfg, e, x, tilt)
            base = Throw(entry=e, exit=x, centre=c, frame=frame, tilt=float(tilt))
            for r_phi in np.pi * np.array([0.7, 0.65, 0.75, 0.6, 0.8]):
                if not drive_ok(base, r_phi):
                    continue
                for l_zsign in (1.0, -1.0):
                    for l_phi in np.pi * np.array([0.12, 0.2, 0.05, 0.3]):
                        for h_theta in np.radians([60.0, 90.0, 30.0, 105.0, 0.0]):
                            t = dataclasses.replace(base, r_phi=float(r_phi), l_phi=float(l_phi),
                                                    l_zsign=l_zsign, handoff_theta=float(h_theta))
                            if extract_ok(t) and handoff_ok(t):
                                chosen = t
                                break
                        if chosen:
                            break
                    if chosen:
                        break
                if chosen:
                    break
            if chosen:
                break
        if chosen is None:
            raise ValueError(f"throw {i}: no needle tilt and grips reachable by both instruments; "
                             f"move the ports or the tissue closer")
        throws.append(chosen)
    return throws


# -- pose helpers ----------------------------------------------------------------------------------

def needle_local_point(cfg: SceneConfig, phi: float) -> tuple[np.ndarray, np.ndarray]:
    """Point and unit tangent (towards the tail) at arc angle `phi` in the needle's body frame."""
    r = cfg.needle_radius
    return r * np.array([np.cos(phi), np.sin(phi), 0.0]), np.array([-np.sin(phi), np.cos(phi), 0.0])


def grasp_on_needle(cfg: SceneConfig, needle: tuple[np.ndarray, np.ndarray], phi: float,
                    zsign: float) -> tuple[np.ndarray, np.ndarray]:
    """Tooltip pose holding a needle in pose `needle` at arc angle `phi`, jaws along ``zsign * normal``."""
    p, R = needle
    lp, lt = needle_local_point(cfg, phi)
    return grasp_pose(p + R @ lp, R @ lt, zsign * R[:, 2])


def relative(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]):
    """Pose of b in a's frame."""
    return a[1].T @ (b[0] - a[0]), a[1].T @ b[1]


def compose(a: tuple[np.ndarray, np.ndarray], rel: tuple[np.ndarray, np.ndarray]):
    """Pose ``a * rel``."""
    return a[0] + a[1] @ rel[0], a[1] @ rel[1]


def invert(rel: tuple[np.ndarray, np.ndarray]):
    return -rel[1].T @ rel[0], rel[1].T


def bezier_path(p0, R0, p1, R1, bulge: np.ndarray) -> Callable[[float], tuple[np.ndarray, np.ndarray]]:
    """Quadratic Bezier from p0 to p1 through the chord midpoint displaced by `bulge`; slerped rotation."""
    mid = 0.5 * (np.asarray(p0) + np.asarray(p1)) + bulge
    rot = slerp(R0, R1)
    return lambda s: ((1 - s) ** 2 * p0 + 2 * s * (1 - s) * mid + s * s * p1, rot(s))


# -- the script ------------------------------------------------------------------------------------

@dataclass
class Segment:
    state: str
    throw: int
    start_frame: int
    end_frame: int  # exclusive


class SutureScript:
    """Performs a :class:`TaskSpec` in a scene and records labelled frames.

    Parameters
    ----------
    scene : SurgicalScene
        Built from :func:`scene_config_for` (the technique's seam) and reset.
    task : TaskSpec
    seed : int
        Trial seed; streams ``"task"`` (plan, durations, jitter) and ``"ik"`` derive from it.
    renderer : Renderer, optional
        Renders every recorded frame when given (snapshotted as it is recorded, rendered in the
        renderer's batches; :meth:`frames` returns them, :meth:`cameras` their camera poses).
    on_frame : callable, optional
        Called after each recorded frame with the frame index (for progress).
    on_tick : callable, optional
        Called after every control tick with the script (to observe the simulation finely).
    before_frame : callable, optional
        ``before_frame(scene, frame_index)`` runs before each frame is recorded and rendered (per-frame
        appearance changes such as camera shake; it must not touch the physics).
    frame_sink : callable, optional
        ``frame_sink(frames)`` receives the rendered frames, in order, as each batch renders (and the
        rest from :meth:`frames`), instead of the script keeping them: a long trial then never holds
        its images in memory.
    """

    def __init__(self, scene: SurgicalScene, task: TaskSpec, seed: int, renderer: Renderer | None = None,
                 on_frame: Callable[[int], None] | None = None,
                 on_tick: Callable[["SutureScript"], None] | None = None,
                 before_frame: Callable[[SurgicalScene, int], None] | None = None,
                 frame_sink: Callable[[list[dict[str, np.ndarray]]], None] | None = None):
        self.scene, self.task, self.seed = scene, task, seed
        self.cfg = scene.config
        self.technique = get_technique(task.technique)
        self.style: SurgeonStyle = task.surgeon_style()
        self.rng = stream(seed, "task")
        self.grip_rng = stream(seed, "grip")
        tremor = {arm: Tremor(self.style.tremor * 1e-3, self.style.tremor_hz, stream(seed, f"tremor.{arm}"))
                  for arm in PSMS} if self.style.tremor > 0 else None
        self.mc = MotionController(scene, control_hz=task.control_hz, rng=stream(seed, "ik"), tremor=tremor)
        self.ticks_per_frame = int(round(task.control_hz / task.fps))
        self.means = task.mean_durations()
        self.throws = plan_throws(scene, self.technique)
        self.renderer, self.on_frame, self.on_tick, self.before_frame = renderer, on_frame, on_tick, before_frame
        self.recorder = Recorder(scene)
        self.labels: list[int] = []
        self.needle_poses: list[np.ndarray] = []
        self._frames: list[dict[str, np.ndarray]] = []
        self._sink = frame_sink if frame_sink is not None else self._frames.extend
        self._cameras: list[tuple[np.ndarray, np.ndarray]] = []
        self.segments: list[Segment] = []
        self._ticks = 0
        self._state = STATE_CODES[0]
        self._throw = 0
        self._events = {"camera_follow": False, "clutch": False}
        self._budget = 0.0
        self._held: dict[str, tuple[np.ndarray, np.ndarray]] = {}   # arm -> needle pose in its tooltip frame
        self._needle_plan: tuple[np.ndarray, np.ndarray] | None = None  # where carrying left the needle
        self._pre: tuple[float, float, np.ndarray] = (0.0, 0.0, np.zeros(3))  # S6 end: theta, lift, offset
        self._jaw = dict.fromkeys(PSMS, 0.0)                 # commanded jaw angle (< 0: squeezed)
        self._fidgets: list[tuple[int, str]] = []            # (tick, arm): idle jaw changes due this state
        home = {arm: self.mc.ik[arm].forward(scene.home[arm]) for arm in ("psm_left", "psm_right")}
        self._rest_rot = {arm: home[arm][1] for arm in home}

    # -- recording -------------------------------------------------------------------------------
    def frames(self) -> list[dict[str, np.ndarray]]:
        """The rendered frames so far (``rgb``/``mask``/``depth`` as the renderer gives them);
        renders any the renderer still holds. With a `frame_sink` they went there, and this returns
        an empty list."""
        self._deliver(flush=True)
        return self._frames

    def cameras(self) -> dict[str, np.ndarray]:
        """Every recorded frame's ``camera_K`` (T, 3, 3) and ``camera_T_world`` (T, 4, 4), as the
        renderer computed them when the frame was recorded; empty without a renderer."""
        if not self._cameras:
            return {}
        K, T = zip(*self._cameras)
        return {"camera_K": np.stack(K), "camera_T_world": np.stack(T)}

    def _deliver(self, flush: bool) -> None:
        if self.renderer is None:
            return
        frames = self.renderer.collect(flush=flush)
        if frames:
            self._sink(frames)

    @property
    def current_state(self) -> str:
        return self._state

    @property
    def current_throw(self) -> int:
        return self._throw

    def _tick(self) -> None:
        self._ticks += 1
        while self._fidgets and self._fidgets[0][0] <= self._ticks:
            self._fidget(self._fidgets.pop(0)[1])
        if self.on_tick is not None:
            self.on_tick(self)
        if self._ticks % self.ticks_per_frame == 0:
            self._capture()

    def _capture(self) -> None:
        if self.before_frame is not None:
            self.before_frame(self.scene, len(self.labels))
        self.recorder.record(**self._events)
        self.labels.append(state_id(self._state))
        d, b = self.scene.data, self.scene.needle_body
        self.needle_poses.append(np.concatenate([d.xpos[b], d.xquat[b]]))
        if self.renderer is not None:
            self.renderer.snapshot()  # rendered in batches, delivered as each batch renders
            self._cameras.append((self.renderer.camera_K(), self.renderer.camera_T_world()))
            self._deliver(flush=False)
        if self.on_frame is not None:
            self.on_frame(len(self.labels) - 1)

    @contextlib.contextmanager
    def state(self, code: str) -> Iterator[None]:
        """Run a state block: draw its duration, hesitate, let the body move, hold out the rest."""
        mean = self.means[code] * self.style.speed
        sigma = self.style.duration_sigma
        duration = mean * float(np.exp(self.rng.normal(-0.5 * sigma * sigma, sigma)))
        self._state, self._budget = code, duration
        self._events["camera_follow"] = code == "S11"
        if not self.labels:
            self._capture()  # frame 0, at t = 0, belongs to the first state
        start_tick, start_frame = self._ticks, len(self.labels) - (1 if self._ticks == 0 else 0)
        end_tick = start_tick + int(round(duration / self.mc.dt))
        self._schedule_fidgets(code, start_tick, end_tick)
        if code != "S11":  # the endoscope moves for the whole of S11
            self.hold(self.style.hesitation)
        yield
        if self._ticks < end_tick:
            self.mc.hold((end_tick - self._ticks) * self.mc.dt, on_tick=self._tick)
        self._fidgets.clear()
        self.segments.append(Segment(code, self._throw, start_frame, len(self.labels)))
        self._events["camera_follow"] = False

    def _t(self, fraction: float) -> float:
        return fraction * self._budget

    def _mt(self, fraction: float) -> float:
        """Duration of a motion given `fraction` of the state: the style's ``motion_speed`` shortens it."""
        return fraction * self._budget / self.style.motion_speed

    def hold(self, fraction: float) -> None:
        if fraction > 0:
            self.mc.hold(self._t(fraction), on_tick=self._tick)

    def move(self, arm: str, pose, fraction: float, curved: bool = False) -> None:
        p0, R0 = self.mc.commanded_pose(arm)
        p1, R1 = pose
        bulge = np.zeros(3)
        if curved:
            chord = np.asarray(p1) - p0
            side = np.cross(chord, [0.0, 0.0, 1.0])
            if np.linalg.norm(side) > 1e-9:
                side /= np.linalg.norm(side)
            lift = self.style.hover * 0.5
            bulge = self.style.curvature * np.linalg.norm(chord) * side * self.rng.choice([-1.0, 1.0]) \
                + np.array([0.0, 0.0, lift])
        path = bezier_path(p0, R0, np.asarray(p1), R1, bulge)
        if self._reachable(arm, path):
            self.mc.follow({arm: path}, self._mt(fraction), on_tick=self._tick)
        else:  # a tooltip-space path through unreachable poses: go there in joint space instead
            q = self.mc.ik[arm].solve_or_raise(p1, R1, q_init=self.scene.data.ctrl[self.scene.arms[arm].actuators])
            self.mc.move_joints({arm: q}, self._mt(fraction), on_tick=self._tick)

    def _pregrasp(self, arm: str, at: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Approach pose `hover` short of a grasp: backed off along the jaws, else straight above."""
        back, up = -at[1][:, 2], np.array([0.0, 0.0, 1.0])
        for d in (back, back + up, up):
            pose = (at[0] + self.style.hover * d / np.linalg.norm(d), at[1])
            if self.mc.ik[arm].solve(*pose, q_init=self.scene.data.ctrl[self.scene.arms[arm].actuators]).success:
                return pose
        raise UnreachableError(f"{arm}: no reachable approach to the grasp at {np.round(at[0], 4).tolist()}")

    def _reachable(self, arm: str, path, samples: int = 12) -> bool:
        q = self.scene.data.ctrl[self.scene.arms[arm].actuators].copy()
        for s in np.linspace(0.0, 1.0, samples)[1:]:
            res = self.mc.ik[arm].solve(*path(float(s)), q_init=q)
            if not res.success:
                return False
            q = res.q
        return True

    def carry(self, arm: str, needle_path: Callable[[float], tuple[np.ndarray, np.ndarray]], fraction: float,
              brisk: bool = True) -> None:
        """Move the needle held by `arm` along a needle-pose path (the tooltip follows rigidly); at the
        style's ``motion_speed`` unless not `brisk` (the drive through the tissue keeps its pace)."""
        inv = invert(self._held[arm])
        duration = self._mt(fraction) if brisk else self._t(fraction)
        self.mc.follow({arm: lambda s: compose(needle_path(s), inv)}, duration, on_tick=self._tick)
        self._needle_plan = needle_path(1.0)

    def jaws(self, arm: str, angle: float, fraction: float = 0.04) -> None:
        self.set_jaws(arm, angle)
        self.hold(fraction)

    def set_jaws(self, arm: str, angle: float) -> None:
        """Command `arm`'s jaw angle now (below 0: shut and squeezed), without waiting."""
        self.scene.set_gripper(arm, angle)
        self._jaw[arm] = angle

    # -- grip habits -----------------------------------------------------------------------------
    def opened(self, scale: float = 1.0) -> float:
        """Jaw angle of an opening: `scale` of the style's ``grip_open`` (never under the minimum)."""
        return max(scale * self.style.grip_open, GRIP_OPEN_MIN)

    def shut(self, firm: bool = True) -> float:
        """Jaw angle of a closing: on the needle or tissue (`firm`) ``-grip_squeeze`` varied by about
        10 %; idle, a lighter squeeze of 20-90 % of it."""
        scale = float(np.exp(self.grip_rng.normal(0.0, 0.1))) if firm else self.grip_rng.uniform(0.2, 0.9)
        return -min(self.style.grip_squeeze * scale, JAW_SQUEEZE_MAX)

    def rest_jaws(self, arm: str) -> None:
        """The jaws of an idle instrument: open (half to fully) or shut, lightly squeezed, by the style."""
        if self.grip_rng.random() < self.style.idle_open_prob:
            self.set_jaws(arm, self.opened(self.grip_rng.uniform(0.5, 1.0)))
        else:
            self.set_jaws(arm, self.shut(firm=False))

    def _schedule_fidgets(self, code: str, start_tick: int, end_tick: int) -> None:
        """Draw when the jaws of each instrument idle in state `code` change (``fidget_rate``)."""
        for arm in PSMS:
            if arm in ARMS_USED[code] or arm in self._held:
                continue
            n = self.grip_rng.poisson(self.style.fidget_rate * (end_tick - start_tick) * self.mc.dt)
            ticks = start_tick + np.round(np.sort(self.grip_rng.uniform(0.0, 1.0, n)) * (end_tick - start_tick))
            self._fidgets += [(int(t), arm) for t in ticks]
        self._fidgets.sort()

    def _fidget(self, arm: str) -> None:
        """An idle instrument opens its shut jaws, or shuts its open ones."""
        self.set_jaws(arm, self.opened(self.grip_rng.uniform(0.5, 1.0)) if self._jaw[arm] <= 0 else self.shut(False))

    def excursion(self, arm: str, origin: np.ndarray, nominal: np.ndarray, rot: np.ndarray,
                  holding: bool = False, fallback: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Goal of a free-space excursion of `arm`: ``origin + reach * nominal + offset`` (the style's
        reach and offset), rotation `rot`; a tooltip pose, or the needle's when `holding`. Where that
        is out of reach, the first reachable of the halfway goal (to `fallback`) and
        ``origin + fallback`` (default: `nominal`, the motion without the style)."""
        reach, offset = self.style.reach, np.asarray(self.style.offset)
        fallback = nominal if fallback is None else fallback
        tool = invert(self._held[arm]) if holding else None
        q = self.scene.data.ctrl[self.scene.arms[arm].actuators]
        for k in (1.0, 0.5):
            goal = (origin + (1 - k) * fallback + k * (reach * nominal + offset), rot)
            if self.mc.ik[arm].solve(*(compose(goal, tool) if holding else goal), q_init=q).success:
                return goal
        return origin + fallback, rot

    def clutch_pause(self, fraction: float) -> None:
        self._events["clutch"] = True
        self.hold(fraction)
        self._events["clutch"] = False

    # -- needle bookkeeping ----------------------------------------------------------------------
    def needle(self) -> tuple[np.ndarray, np.ndarray]:
        d, b = self.scene.data, self.scene.needle_body
        return d.xpos[b].copy(), d.xmat[b].reshape(3, 3).copy()

    def take_needle(self, arm: str) -> None:
        self.scene.grasp(arm)
        self._held = {arm: relative(self.scene.tooltip_pose(arm), self.needle())}
        self._needle_plan = self.needle()

    def rest_pose(self, arm: str, throw: Throw) -> tuple[np.ndarray, np.ndarray]:
        side = -1.0 if arm == "psm_left" else 1.0
        return self.excursion(arm, throw.mid, np.array([0.024 * side, -0.012, 0.02]), self._rest_rot[arm])

    def jitter(self, scale: float = 0.0008) -> np.ndarray:
        return self.rng.normal(0.0, scale, 3)

    # -- states ----------------------------------------------------------------------------------
    def run(self) -> None:
        for arm in PSMS:  # both instruments start idle
            self.rest_jaws(arm)
        for j, throw in enumerate(self.throws):
            self._throw = j
            if self.rng.random() < self.style.camera_prob:
                self.adjust_endoscope(throw)
            self.reach_needle(throw)
            self.orient(throw)
            self.position_tip(throw)
            while self.rng.random() < self.style.reorient_prob:
                self.orient(throw, again=True)
                self.position_tip(throw)
            self.push(throw)
            if self.rng.random() < self.style.pull_tissue_prob:
                self.pull_tissue(throw)
            self.transfer_right_to_left(throw)
            self.pull_suture_left(throw)
            self.transfer_left_to_right(throw)
            self.pull_suture_right(throw)
            nxt = self.throws[j + 1] if j + 1 < len(self.throws) else None
            self.tighten_and_lay_down(throw, nxt)

    def adjust_endoscope(self, throw: Throw) -> None:
        with self.state("S11"):
            target = throw.mid + np.concatenate([self.rng.normal(0, 0.003, 2), [0.0]])
            dist = 0.075 * float(np.exp(self.rng.normal(0, 0.06)))
            goal = look_at_position(self.scene, target, dist)
            p0, R0 = self.mc.commanded_pose("ecm")
            # the scope moves for most of the state and settles on its servos for the rest
            self.mc.follow({"ecm": lambda s: ((1 - s) * p0 + s * goal, None)}, 0.85 * self._budget,
                           on_tick=self._tick)

    def reach_needle(self, throw: Throw) -> None:
        with self.state("S1"):
            self.set_jaws("psm_right", self.opened())
            at = grasp_on_needle(self.cfg, self.needle(), throw.r_phi, -1.0)
            above = self._pregrasp("psm_right", at)
            self.move("psm_right", above, 0.45, curved=True)
            self.move("psm_right", at, 0.2)
            if self.rng.random() < self.style.regrasp_prob:
                self.jaws("psm_right", self.shut())
                self.jaws("psm_right", self.opened(0.75))
            self.jaws("psm_right", self.shut())
            self.take_needle("psm_right")

    def orient(self, throw: Throw, again: bool = False) -> None:
        with self.state("S6"):
            start = self._needle_plan
            up = (start[0] + np.array([0.0, 0.0, self.style.hover + 0.004]), start[1])
            self.carry("psm_right", lambda s: ((1 - s) * start[0] + s * up[0], start[1]), 0.2)
            theta, lift, offset = -PRE_ENTRY - (0.15 if again else 0.0), self.style.hover, self.jitter()
            goal = throw.needle_pose(theta, lift=lift)
            goal = (goal[0] + offset, goal[1])
            self._pre = (theta, lift, offset)
            path = bezier_path(up[0], up[1], goal[0], goal[1], np.array([0.0, 0.0, 0.004]))
            self.carry("psm_right", path, 0.55)

    def position_tip(self, throw: Throw) -> None:
        with self.state("S2"):
            theta, lift, offset = self._pre

            def path(s):
                p, R = throw.needle_pose((1 - s) * theta, lift=(1 - s) * lift)
                return p + (1 - s) * offset, R
            self.carry("psm_right", path, 0.7)

    def push(self, throw: Throw) -> None:
        with self.state("S3"):
            self.carry("psm_right", lambda s: throw.needle_pose(s * PUSH_END), 0.85, brisk=False)

    def pull_tissue(self, throw: Throw) -> None:
        with self.state("S4"):
            p = throw.exit + 0.006 * throw.out_dir + np.array([0.0, 0.0, 0.0012])
            port = self.scene.arms["psm_left"].base_pos
            at = grasp_pose(p, np.cross(throw.out_dir, [0.0, 0.0, 1.0]), p - port, grasp_offset=0.0027)
            above = (at[0] + np.array([0.0, 0.0, self.style.hover]), at[1])
            self.set_jaws("psm_left", self.opened(0.9))
            self.move("psm_left", above, 0.3, curved=True)
            self.move("psm_left", at, 0.15)
            self.jaws("psm_left", self.shut())
            pulled = (at[0] + 0.002 * throw.out_dir + np.array([0.0, 0.0, 0.0015]), at[1])
            self.move("psm_left", pulled, 0.15)
            self.jaws("psm_left", self.opened(0.9))
            self.move("psm_left", above, 0.12)

    def transfer_right_to_left(self, throw: Throw) -> None:
        with self.state("S9"):
            self.set_jaws("psm_left", self.opened())
            at = grasp_on_needle(self.cfg, self.needle(), throw.l_phi, throw.l_zsign)
            above = self._pregrasp("psm_left", at)
            self.move("psm_left", above, 0.35, curved=True)
            self.move("psm_left", at, 0.15)
            self.jaws("psm_left", self.shut())
            self.take_needle("psm_left")
            self.jaws("psm_right", self.opened())
            p, R = self.mc.commanded_pose("psm_right")
            self.move("psm_right", self.excursion("psm_right", p, np.array([0.0, 0.0, self.style.hover + 0.004]), R),
                      0.25)  # and waits, jaws open, to take the needle back

    def pull_suture_left(self, throw: Throw) -> None:
        with self.state("S7"):
            clutch = self.rng.random() < self.style.clutch_prob
            self.carry("psm_left", lambda s: throw.needle_pose(PUSH_END + s * (EXTRACT_END - PUSH_END)),
                       0.35 if not clutch else 0.25)
            if clutch:
                self.clutch_pause(0.2)
            # draw the thread out, past the hand-off pose and back to it (as far as the style reaches)
            hand_off = throw.handoff_pose()
            stretch = (1.0 - 1.0 / self.style.reach) * (throw.away + np.array([0.0, 0.0, 0.015]))
            far = self.excursion("psm_left", hand_off[0], stretch, hand_off[1], holding=True, fallback=np.zeros(3))[0]
            self.carry("psm_left", lambda s: (throw.handoff_pose(s)[0] + s * (far - hand_off[0]),
                                              throw.handoff_pose(s)[1]), 0.3)
            self.carry("psm_left", lambda s: ((1 - s) * far + s * hand_off[0], hand_off[1]), 0.15)

    def transfer_left_to_right(self, throw: Throw) -> None:
        with self.state("S5"):
            self.set_jaws("psm_right", self.opened())
            at = grasp_on_needle(self.cfg, self.needle(), throw.r_phi, -1.0)
            above = self._pregrasp("psm_right", at)
            self.move("psm_right", above, 0.35, curved=True)
            self.move("psm_right", at, 0.15)
            if self.rng.random() < self.style.regrasp_prob:
                self.jaws("psm_right", self.shut())
                self.jaws("psm_right", self.opened(0.75))
            self.jaws("psm_right", self.shut())
            self.take_needle("psm_right")
            self.jaws("psm_left", self.opened())
            self.move("psm_left", self.rest_pose("psm_left", throw), 0.2, curved=True)
            self.rest_jaws("psm_left")

    def pull_suture_right(self, throw: Throw) -> None:
        with self.state("S8"):
            clutch = self.rng.random() < self.style.clutch_prob
            start = self._needle_plan
            suture_dir = self._suture_dir(throw)
            pull = 0.01 * suture_dir + np.array([0.0, 0.0, 0.008])
            goal = self.excursion("psm_right", start[0] + self.jitter(), pull, start[1], holding=True)[0]
            half = 0.35 if clutch else 0.7
            mid = 0.5 * (start[0] + goal)
            self.carry("psm_right", lambda s: ((1 - s) * start[0] + s * (mid if clutch else goal), start[1]), half)
            if clutch:
                self.clutch_pause(0.2)
                self.carry("psm_right", lambda s: ((1 - s) * mid + s * goal, start[1]), half)

    def tighten_and_lay_down(self, throw: Throw, nxt: Throw | None) -> None:
        with self.state("S10"):
            start = self._needle_plan
            tight = self.excursion("psm_right", start[0], 0.006 * self._suture_dir(throw) + np.array([0.0, 0.0, 0.006]),
                                   start[1], holding=True)[0]
            self.carry("psm_right", lambda s: ((1 - s) * start[0] + s * tight, start[1]), 0.2)
            lay = self._lay_down_pose(nxt if nxt is not None else throw, final=nxt is None)
            up = (tight, start[1])
            self.carry("psm_right", bezier_path(up[0], up[1], lay[0], lay[1], np.array([0.0, 0.0, 0.008])), 0.45)
            self.jaws("psm_right", self.opened())
            self.scene.release("psm_right")
            self._held.pop("psm_right", None)
            p, R = self.mc.commanded_pose("psm_right")
            self.move("psm_right", self.excursion("psm_right", p, np.array([0.0, 0.0, self.style.hover]), R), 0.15)
            self.rest_jaws("psm_right")

    def _suture_dir(self, throw: Throw) -> np.ndarray:
        """Direction the suture line advances in (from this throw towards the next), on the surface."""
        idx = self.throws.index(throw)
        other = self.throws[idx + 1] if idx + 1 < len(self.throws) else None
        if other is None:
            d = throw.mid - self.throws[idx - 1].mid if idx > 0 else np.cross([0.0, 0.0, 1.0], throw.out_dir)
        else:
            d = other.mid - throw.mid
        return d / np.linalg.norm(d)

    def _lay_down_pose(self, throw: Throw, final: bool) -> tuple[np.ndarray, np.ndarray]:
        """Needle pose lying flat on the pad on the entry side of `throw` (or beside the last one)."""
        across = throw.entry - throw.exit
        across /= np.linalg.norm(across)
        along = np.cross([0.0, 0.0, 1.0], across)
        centre = throw.entry + across * 0.0065 + (0.006 * along if final else 0.0)
        centre = centre + np.array([0.0, 0.0, self.cfg.needle_wire_radius + 3e-4]) + self.jitter(0.0005) * [1, 1, 0]
        R = np.stack([across, along, np.array([0.0, 0.0, 1.0])], axis=1)
        return centre, R


# -- one trial -------------------------------------------------------------------------------------

@dataclass
class TrialResult:
    """Arrays and metadata of one generated trial (see docs/format.md for the on-disk layout)."""

    arrays: dict[str, np.ndarray]
    segments: list[Segment]
    meta: dict


def run_trial(task: TaskSpec, seed: int, scene_config: SceneConfig | None = None,
              image_size: tuple[int, int] | None = None, modalities: tuple[str, ...] = ("rgb", "mask", "depth"),
              on_frame: Callable[[int], None] | None = None,
              on_tick: Callable[[SutureScript], None] | None = None,
              after_build: Callable[[SurgicalScene], None] | None = None,
              before_frame: Callable[[SurgicalScene, int], None] | None = None,
              frame_sink: Callable[[list[dict[str, np.ndarray]]], None] | None = None,
              make_renderer: Callable[..., Renderer] = Renderer) -> TrialResult:
    """Generate one trial: run the script, record kinematics, events and labels (and images).

    Parameters
    ----------
    task : TaskSpec
    seed : int
        Trial seed (same seed and parameters give bit-identical arrays).
    scene_config : SceneConfig, optional
        Base scene; the technique's seam direction and the throw count are applied on top.
    image_size : (width, height), optional
        Render every frame at this size; None records no images.
    after_build : callable, optional
        ``after_build(scene)`` runs once the scene is compiled and reset (per-episode appearance).
    before_frame, frame_sink : callable, optional
        See :class:`SutureScript`. With a `frame_sink` the image arrays go there, not into the
        result (the cameras stay in it).
    make_renderer : callable, optional
        ``make_renderer(scene, width, height, modalities=...)`` makes the renderer, once the scene is
        built and `after_build` has run (dataset generation passes one that renders in another
        process, :class:`sim.remote.RemoteRenderer`).

    Returns
    -------
    TrialResult
        ``arrays``: ``kinematics`` (T, K) float32, ``events`` (T, E) uint8, ``time`` (T,) float64 s,
        ``state`` (T,) int16, ``needle_pose`` (T, 7) float64 (world position m, quaternion wxyz),
        and with images ``rgb``, ``mask``, ``depth``, ``camera_K`` (T, 3, 3), ``camera_T_world``
        (T, 4, 4). ``meta``: seeds, task, style, scene, vocabularies and the state segments.

    Examples
    --------
    >>> res = run_trial(TaskSpec(n_throws=1, duration_scale=0.2), seed=0)
    >>> res.arrays["state"].shape == res.arrays["time"].shape
    True

    Notes
    -----
    One function because most of its length is this docstring and the ``meta`` record; the body
    is build, script, collect, in that order, and the script itself lives in :class:`SutureScript`.
    """
    cfg = scene_config_for(task, scene_config)
    scene = SurgicalScene(cfg)
    if after_build is not None:
        after_build(scene)
    renderer = make_renderer(scene, *image_size, modalities=modalities) if image_size else None
    try:
        script = SutureScript(scene, task, seed, renderer=renderer, on_frame=on_frame, on_tick=on_tick,
                              before_frame=before_frame, frame_sink=frame_sink)
        script.run()
        frames = script.frames()
    finally:
        if renderer is not None:
            renderer.close()
    arrays = script.recorder.arrays()
    arrays["state"] = np.asarray(script.labels, np.int16)
    arrays["needle_pose"] = np.asarray(script.needle_poses, np.float64)
    arrays.update(script.cameras())
    if frames:
        for key in frames[0]:
            arrays[key] = np.stack([f[key] for f in frames])
    meta = {
        "seed": seed,
        "technique": task.technique,
        "surgeon": task.surgeon,
        "fps": task.fps,
        "task": task.to_dict(),
        "style": script.style.to_dict(),
        "scene": cfg.to_dict(),
        "state_names": list(STATE_NAMES),
        "kinematics_columns": script.recorder.columns,
        "event_names": list(script.recorder.event_names),
        "segments": [dataclasses.asdict(s) for s in script.segments],
        "throws": [{"entry": t.entry.tolist(), "exit": t.exit.tolist()} for t in script.throws],
    }
    return TrialResult(arrays=arrays, segments=script.segments, meta=meta)
