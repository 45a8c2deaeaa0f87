"""Nuisance factors: named, seeded, sweepable variations of the scene, the images, the kinematics and
the surgeon's motion style.

Every factor has a dotted name, a kind (where it acts), a nominal value (the factor is off), a
distribution for ``"random"``, five severity levels (deterministic values, each at least as far
from nominal as the one before, in every component) and its own random stream, so one factor can
be swept while every other value, and the trajectory, stay bit-identical.

=======================  ==========  ============  =======  =============================  ============================
factor                   kind        unit          nominal  levels 1..5                    random
=======================  ==========  ============  =======  =============================  ============================
light.intensity          parametric  x             1        0.75 0.55 0.4 0.28 0.18        logU(0.4, 1.6)
light.direction          parametric  deg           0        12 24 36 48 60                 U(0, 30)
light.color_temperature  parametric  K             6500     5600 4800 4100 3500 3000       U(3000, 8000)
light.count              parametric  lights        0        1 2 2 3 4                      int U{0..4}
camera.pose              parametric  mm, deg       0, 0     2,2 4,4 6,6 9,9 12,12          (U(0, 4), U(0, 4))
camera.fov               parametric  deg           0        6 12 20 30 40                  U(-10, 20)
camera.motion            dynamic     mm, deg       0, 0     1,1 2,2 4,4 7,7 10,10          (U(0, 1), U(0, 1))
tissue.color             parametric  deg, 1, 1     0, 0, 0  k*(8,.08,-.08), k=1..5         (U(-12, 12), U(-.15, .15) x2)
tissue.texture           structural  x             1        1.5 2 2.5 3 4                  U(0.5, 2.5)
tissue.fat               structural  patches       0        2 4 6 9 12                     int U{0..4}
tissue.blood             structural  1             0        0.35 0.5 0.65 0.8 1            U(0, 0.6)
instrument.appearance    parametric  1             0        0.2 0.4 0.6 0.8 1              U(0, 1)
image.haze               image       1             0        0.1 0.2 0.35 0.5 0.65          U(0, 0.3)
image.glare              image       1             0        0.5 1 2 3 5                    U(0, 0.5)
image.vignette           image       1             0        0.2 0.4 0.6 0.8 0.95           U(0, 0.4)
image.blur               image       px @ 256      0        2 4 8 16 24                    U(0, 1.5)
image.motion_blur        image       px @ 256      0        8 16 32 56 80                  U(0, 4)
image.noise              image       8-bit levels  0        6 12 24 40 64                  U(0, 6)
image.jpeg               image       quality       100      50 30 18 10 5                  int U{40..100}
kinematics.noise         kinematic   mm            0        0.25 0.5 1 2 4                 U(0, 0.5)
kinematics.bias          kinematic   mm            0        1.5 3 6 12 24                  U(0, 3)
surgeon.variation        style       1             0        0.2 0.4 0.6 0.8 1              U(0, 1)
=======================  ==========  ============  =======  =============================  ============================

Meaning (``x`` = scale, ``1`` = dimensionless; "per variant": see Values below):

- ``light.intensity``: scale of the endoscope light (the scope's spot light and the headlight that
  fills for it): diffuse, specular and ambient terms.
- ``light.direction``: tilt of the scope light away from the view axis; its azimuth per variant.
- ``light.color_temperature``: colour of the endoscope light, a per-channel gain of equal luminance
  relative to 6500 K (:func:`kelvin_to_rgb`, Helland's fit to black-body colours).
- ``light.count``: extra spot lights switched on (the scene's ``light_0`` ... slots); their pose and
  brightness per variant.
- ``camera.pose``: offset of the camera from the scope tip, in the camera's frame: translation (mm,
  never behind the tip) and rotation (deg), directions per variant. The ECM kinematics are untouched.
- ``camera.fov``: change of the vertical field of view (``cam_fovy``, which ``camera_K`` reads).
- ``camera.motion``: per-axis peak of a smooth shake and drift of the camera relative to the scope,
  translation (mm) and rotation (deg); a sum of sinusoids in the frame index (:func:`camera_motion_offset`).
- ``tissue.color``: hue (deg), saturation and brightness (HSV value) shift of the tissue base colour.
- ``tissue.texture``: scale of the texture's mottling and vessel strength; its pattern per variant
  (fat and blood follow that pattern).
- ``tissue.fat``: fat patches added to the tissue texture.
- ``tissue.blood``: blood staining added to the tissue texture (0 none, 1 heavy; capped at 1).
- ``instrument.appearance``: blend of shaft, metal and jaw colour and specularity from nominal (0)
  to a look per variant (1).
- ``image.*``: see :mod:`generators.corruptions`: smoke opacity, glare peak (x 255), corner
  darkening, Gaussian blur sigma and motion-blur length (px of a 256 px frame, scaled with the
  frame), noise std at white (8-bit levels), JPEG quality (100 = off: not re-encoded).
- ``kinematics.noise``: white PSM sensor noise, position std (mm); rotation 1 deg and velocities
  10 mm/s and 10 deg/s per mm (:mod:`generators.corruptions`).
- ``kinematics.bias``: constant PSM calibration offset per episode: position magnitude (mm), and a
  rotation of 1 deg per mm.
- ``surgeon.variation``: spread of the trial's own kinematic style around its surgeon's (speed,
  motion speed, reach, workspace offset, tremor, grip habits; at 1 the spreads of
  :meth:`generators.styles.SurgeonStyle.varied`, scaled linearly).

``U(a, b)`` is uniform, ``logU`` log-uniform, ``int U{a..b}`` uniform on the integers a..b; vector
factors draw their components independently. Valid ranges are in :data:`FACTORS` (``bounds``).

Kinds, and what a factor's callable does:

- ``structural``: needs a new compiled model; ``apply(cfg, value) -> SceneConfig``.
- ``parametric``: written into the compiled model once per episode; ``apply(scene, value)``
  edits ``scene.model`` (lights, camera offset and field of view, materials).
- ``dynamic``: changes every frame; ``on_frame(scene, value, frame_index, rng)`` edits the
  camera's offset on the scope before the frame is rendered; it never moves the endoscope arm,
  so the recorded ECM kinematics and the ``camera_follow`` event are untouched.
- ``image``: post-render corruption of the RGB frame only (masks, depth untouched);
  ``corrupt(rgb, value, rng)``, see :mod:`generators.corruptions`.
- ``kinematic``: post-record corruption of the PSM columns; ``corrupt(kin, columns, value, rng)``.
- ``style``: changes the surgeon's style the trial is performed in, before it runs;
  ``apply(style, value, rng) -> SurgeonStyle`` (:class:`generators.styles.SurgeonStyle`).

Values
------
A value is a number, or a list of numbers for the vector factors (``camera.pose``,
``camera.motion``, ``tissue.color``). Factors marked "per variant" above have a random layout
(directions, light placement, texture pattern, instrument look) that structural and parametric
factors must carry in their value, because they are applied without the episode seed: their
resolved value is ``[parameter..., variant]``, the parameter (scalar or components) followed by
an integer variant id in [0, 2**31) drawn from the factor's stream. A spec may give either the
parameter alone (the variant is then drawn) or the full list. The variant id seeds
``numpy.random.default_rng(variant)``, from which the factor draws its layout; levels and nominal
values are parameters.

:func:`flatten` names the flat keys of the dataset index ``<factor>`` for a scalar parameter,
``<factor>.<component>`` for vector components (``camera.pose.translation``,
``camera.pose.rotation``, ``camera.motion.translation``, ``camera.motion.rotation``,
``tissue.color.hue``, ``tissue.color.saturation``, ``tissue.color.brightness``) and
``<factor>.variant`` for the variant id.

Randomness
----------
Factor ``f`` draws only from ``stream(seed, "nuisance." + f)`` (:mod:`generators.seeding`): the
first child generator it spawns samples the ``"random"`` value, the second draws the variant id or
the per-episode randomness of dynamic, kinematic and style factors (camera-motion phases, the
noise and the bias, the trial's style draws); image factors draw per frame from
:func:`frame_rng`. A factor at its nominal value is not applied at all, so nominal values give
arrays bit-identical to a run without this module.

Episode flow (what the episode runner calls)::

    values = resolve(spec, seed)                       # every factor, JSON-serialisable
    cfg = apply_structural(cfg, values)                # before building the scene
    style = apply_style(surgeon_style, values, seed)   # the style the trial is performed in
    scene = SurgicalScene(cfg); apply_parametric(scene, values)
    on_frame(scene, values, seed, i)                   # before rendering frame i
    rgb = corrupt_image(rgb, values, seed, i)          # after rendering frame i
    kin = corrupt_kinematics(kin, columns, values, seed)

Examples
--------
>>> values = resolve({"light.intensity": {"severity": 2}, "camera.pose": "random"}, seed=3)
>>> values["light.intensity"], values["image.blur"]
(0.55, 0.0)
>>> flatten(values)["light.intensity"]
0.55
>>> sweep_levels("image.jpeg")
[50, 30, 18, 10, 5]
"""

from __future__ import annotations

import colorsys
import dataclasses
import difflib
import math
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from generators import corruptions
from generators.seeding import stream
from sim.appearance import TissueTexture
from sim.scene import PSMS, SceneConfig, SurgicalScene

KINDS = ("structural", "parametric", "dynamic", "image", "kinematic", "style")
N_LEVELS = 5
VARIANT_RANGE = 2 ** 31  # variant ids are integers in [0, VARIANT_RANGE)

SCOPE_LIGHT = "ecm/scope_light"
NOMINAL_COLOR_TEMPERATURE = 6500.0  # K: the nominal light is taken as D65 white

Value = float | int | list

_LIGHT = mujoco.mjtObj.mjOBJ_LIGHT
_MATERIAL = mujoco.mjtObj.mjOBJ_MATERIAL


# -- distributions ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Uniform:
    """Uniform on [low, high)."""

    low: float
    high: float

    def __call__(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low, self.high))

    def __str__(self) -> str:
        return f"U({self.low:g}, {self.high:g})"


@dataclass(frozen=True)
class LogUniform:
    """Log-uniform on [low, high): uniform in log space, for scale factors."""

    low: float
    high: float

    def __call__(self, rng: np.random.Generator) -> float:
        return float(np.exp(rng.uniform(np.log(self.low), np.log(self.high))))

    def __str__(self) -> str:
        return f"logU({self.low:g}, {self.high:g})"


@dataclass(frozen=True)
class Integers:
    """Uniform on the integers low..high (inclusive)."""

    low: int
    high: int

    def __call__(self, rng: np.random.Generator) -> int:
        return int(rng.integers(self.low, self.high + 1))

    def __str__(self) -> str:
        return f"int U{{{self.low}..{self.high}}}"


@dataclass(frozen=True)
class Independent:
    """Independent components, one distribution each; samples a list."""

    parts: tuple

    def __call__(self, rng: np.random.Generator) -> list:
        return [p(rng) for p in self.parts]

    def __str__(self) -> str:
        return "(" + ", ".join(str(p) for p in self.parts) + ")"


# -- the factor record -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Factor:
    """One nuisance factor.

    Attributes
    ----------
    name : str
        Dotted name, e.g. ``"light.intensity"``.
    kind : str
        One of :data:`KINDS`.
    default : float, int or tuple of float
        Nominal parameter: the factor is off.
    levels : tuple
        The parameters of severities 1..5.
    sampler : callable
        ``sampler(rng) -> parameter``: the distribution of ``"random"`` (:class:`Uniform` ...).
    bounds : tuple of (low, high)
        Valid range of each parameter component (one pair for a scalar).
    unit : str
    description : str
    integer : bool
        Whether the (scalar) parameter is an integer.
    components : tuple of str
        Names of a vector parameter's components; empty for a scalar.
    variant : bool
        Whether the value carries a variant id (see the module docstring).
    apply : callable, optional
        Structural ``apply(cfg, value) -> SceneConfig``, parametric ``apply(scene, value)`` or style
        ``apply(style, value, rng) -> SurgeonStyle``.
    on_frame : callable, optional
        Dynamic ``on_frame(scene, value, frame_index, rng)``.
    corrupt : callable, optional
        Image ``corrupt(rgb, value, rng)`` or kinematic ``corrupt(kin, columns, value, rng)``.
    """

    name: str
    kind: str
    default: float | int | tuple
    levels: tuple
    sampler: Callable[[np.random.Generator], Value]
    bounds: tuple[tuple[float, float], ...]
    unit: str
    description: str
    integer: bool = False
    components: tuple[str, ...] = ()
    variant: bool = False
    apply: Callable | None = None
    on_frame: Callable | None = None
    corrupt: Callable | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"factor {self.name}: kind must be one of {KINDS}, got {self.kind!r}")
        wanted = {"structural": "apply", "parametric": "apply", "dynamic": "on_frame",
                  "image": "corrupt", "kinematic": "corrupt", "style": "apply"}[self.kind]
        given = [k for k in ("apply", "on_frame", "corrupt") if getattr(self, k) is not None]
        if given != [wanted]:
            raise ValueError(f"factor {self.name}: a {self.kind} factor has exactly `{wanted}`, got {given}")
        if len(self.bounds) != max(1, len(self.components)):
            raise ValueError(f"factor {self.name}: one (low, high) bound per component")
        if len(self.levels) != N_LEVELS:
            raise ValueError(f"factor {self.name}: {N_LEVELS} severity levels, got {len(self.levels)}")
        if self.check(self.default) != _export(self.default):
            raise ValueError(f"factor {self.name}: the default must be given in canonical form")
        for level in self.levels:
            self.check(level)
        dist = [self.distance(v) for v in (self.default,) + self.levels]
        steps_ok = all(np.all(b >= a) for a, b in zip(dist, dist[1:]))
        if not (steps_ok and dist[1].sum() > 0 and dist[-1].sum() > dist[1].sum()):
            raise ValueError(f"factor {self.name}: levels must move monotonically away from nominal")

    @property
    def size(self) -> int:
        """Number of parameter components (1 for a scalar)."""
        return max(1, len(self.components))

    def check(self, param: object) -> float | int | list:
        """The canonical parameter (float, int, or list of floats) of `param`, else ValueError."""
        if self.components:
            if not isinstance(param, (list, tuple, np.ndarray)) or len(param) != self.size:
                raise ValueError(f"nuisance factor {self.name!r}: expects a list of {self.size} numbers "
                                 f"({', '.join(self.components)}; {self.unit}), got {param!r}")
            return [self._number(v, self.bounds[i], self.components[i]) for i, v in enumerate(param)]
        return self._number(param, self.bounds[0], None)

    def _number(self, v: object, bounds: tuple[float, float], component: str | None) -> float | int:
        what = f"{self.name!r}" + (f" ({component})" if component else "")
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"nuisance factor {what}: expects a number ({self.unit}), got {v!r}")
        x = float(v)
        if not math.isfinite(x) or not bounds[0] <= x <= bounds[1]:
            raise ValueError(f"nuisance factor {what}: {v!r} is outside its valid range "
                             f"[{bounds[0]:g}, {bounds[1]:g}] {self.unit}")
        if self.integer:
            if not x.is_integer():
                raise ValueError(f"nuisance factor {what}: expects an integer ({self.unit}), got {v!r}")
            return int(x)
        return x

    def distance(self, param: object) -> np.ndarray:
        """Per-component distance of `param` from nominal (for the monotonicity of levels)."""
        return np.abs(np.atleast_1d(np.asarray(self.check(param), float)) -
                      np.atleast_1d(np.asarray(self.default, float)))

    def is_nominal(self, param: object) -> bool:
        return self.check(param) == _export(self.default)


def _export(param: float | int | tuple | list) -> float | int | list:
    """JSON form of a parameter: vectors as lists."""
    return list(param) if isinstance(param, (tuple, list)) else param


# -- per-scene nominal state -----------------------------------------------------------------------

_MODEL_FIELDS = ("light_active", "light_pos", "light_dir", "light_diffuse", "light_specular", "light_ambient",
                 "cam_pos", "cam_quat", "cam_fovy", "mat_rgba", "mat_specular")
_HEADLIGHT_FIELDS = ("ambient", "diffuse", "specular")


@dataclass
class _Baseline:
    """The model fields nuisance factors write, as compiled, and the camera mount after
    :func:`apply_parametric` (the pose that ``camera.motion`` moves about)."""

    fields: dict[str, np.ndarray]
    headlight: dict[str, np.ndarray]
    camera: tuple[np.ndarray, np.ndarray]

    @classmethod
    def capture(cls, scene: SurgicalScene) -> "_Baseline":
        m, cid = scene.model, scene.camera_id
        return cls(fields={f: getattr(m, f).copy() for f in _MODEL_FIELDS},
                   headlight={f: getattr(m.vis.headlight, f).copy() for f in _HEADLIGHT_FIELDS},
                   camera=(m.cam_pos[cid].copy(), m.cam_quat[cid].copy()))

    def restore(self, scene: SurgicalScene) -> None:
        m = scene.model
        for f, v in self.fields.items():
            getattr(m, f)[...] = v
        for f, v in self.headlight.items():
            getattr(m.vis.headlight, f)[...] = v


_BASELINES: "weakref.WeakKeyDictionary[SurgicalScene, _Baseline]" = weakref.WeakKeyDictionary()


def _baseline(scene: SurgicalScene) -> _Baseline:
    """The scene's baseline, captured the first time this module touches the scene."""
    if scene not in _BASELINES:
        _BASELINES[scene] = _Baseline.capture(scene)
    return _BASELINES[scene]


# -- helpers for the effects -----------------------------------------------------------------------

def _split_variant(value: list) -> tuple[float | int | list, np.random.Generator]:
    """(parameter, generator of the variant) of a resolved variant value."""
    *param, variant = value
    return (param[0] if len(param) == 1 else param), np.random.default_rng(int(variant))


def _id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, obj, name)
    if i < 0:
        raise ValueError(f"the scene has no {obj.name[6:].lower()} named {name!r}")
    return i


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    angle = float(np.linalg.norm(rotvec))
    if angle > 0:
        mujoco.mju_axisAngle2Quat(q, rotvec / angle, angle)
    return q


def _set_camera(scene: SurgicalScene, mount: tuple[np.ndarray, np.ndarray], translation: np.ndarray,
                rotvec: np.ndarray) -> None:
    """Camera = `mount` (position, quaternion in the scope's frame) followed by an offset expressed in
    the mounted camera's own frame: `translation` (m), then a rotation by `rotvec` (rad)."""
    pos, quat = mount
    cid = scene.camera_id
    shift = np.empty(3)
    mujoco.mju_rotVecQuat(shift, np.asarray(translation, float), quat)
    q = np.empty(4)
    mujoco.mju_mulQuat(q, quat, _quat_from_rotvec(np.asarray(rotvec, float)))
    scene.model.cam_pos[cid] = pos + shift
    scene.model.cam_quat[cid] = q


def _scope_light_scale(scene: SurgicalScene, rgb_scale: np.ndarray | float) -> None:
    """Scale the endoscope light: the scope spot light and the camera headlight that fills for it."""
    m = scene.model
    i = _id(m, _LIGHT, SCOPE_LIGHT)
    for f in ("light_diffuse", "light_specular", "light_ambient"):
        getattr(m, f)[i] *= rgb_scale
    for f in _HEADLIGHT_FIELDS:
        getattr(m.vis.headlight, f)[...] *= rgb_scale


def kelvin_to_rgb(kelvin: float) -> np.ndarray:
    """Approximate sRGB colour (3,) in [0, 1] of a black body at `kelvin` (1000..40000 K).

    Tanner Helland's piecewise fit to Mitchell Charity's black-body table: good to a few percent
    per channel, which is all a light-colour nuisance needs.
    """
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else 0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307
    return np.clip(np.array([r, g, b]), 0.0, 255.0) / 255.0


def color_temperature_gain(kelvin: float) -> np.ndarray:
    """Per-channel gain (3,) that turns the nominal light colour into `kelvin`'s, at equal luminance."""
    gain = kelvin_to_rgb(kelvin) / kelvin_to_rgb(NOMINAL_COLOR_TEMPERATURE)
    return gain / float(gain @ np.array([0.2126, 0.7152, 0.0722]))


def _texture(cfg: SceneConfig) -> TissueTexture:
    """The texture structural factors modify (the default one where the config has a plain colour)."""
    return cfg.tissue_texture if cfg.tissue_texture is not None else TissueTexture()


# -- structural effects ----------------------------------------------------------------------------

def _tissue_texture(cfg: SceneConfig, value: list) -> SceneConfig:
    strength, rng = _split_variant(value)
    tex = _texture(cfg)
    return cfg.replace(tissue_texture=dataclasses.replace(
        tex, seed=int(rng.integers(VARIANT_RANGE)), mottling=tex.mottling * strength, vessels=tex.vessels * strength))


def _tissue_fat(cfg: SceneConfig, value: int) -> SceneConfig:
    tex = _texture(cfg)
    return cfg.replace(tissue_texture=dataclasses.replace(tex, fat_patches=tex.fat_patches + value))


def _tissue_blood(cfg: SceneConfig, value: float) -> SceneConfig:
    tex = _texture(cfg)
    return cfg.replace(tissue_texture=dataclasses.replace(tex, blood=min(1.0, tex.blood + value)))


# -- parametric effects ----------------------------------------------------------------------------

def _light_intensity(scene: SurgicalScene, value: float) -> None:
    _scope_light_scale(scene, value)


def _light_color_temperature(scene: SurgicalScene, value: float) -> None:
    _scope_light_scale(scene, color_temperature_gain(value))


def _light_direction(scene: SurgicalScene, value: list) -> None:
    tilt, rng = _split_variant(value)
    m = scene.model
    i = _id(m, _LIGHT, SCOPE_LIGHT)
    d = _unit(m.light_dir[i].copy())
    e1 = _unit(np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0]))
    e2 = np.cross(d, e1)
    azimuth, theta = rng.uniform(0.0, 2 * np.pi), np.deg2rad(tilt)
    m.light_dir[i] = np.cos(theta) * d + np.sin(theta) * (np.cos(azimuth) * e1 + np.sin(azimuth) * e2)


def _light_count(scene: SurgicalScene, value: list) -> None:
    count, rng = _split_variant(value)
    slots = scene.config.extra_lights
    if count > slots:
        raise ValueError(f"nuisance factor 'light.count': {count} lights need {count} light slots, the scene "
                         f"has {slots}: raise SceneConfig.extra_lights")
    m = scene.model
    for k in range(slots):  # every slot's placement is drawn, so a slot's light is the same at every count
        i = _id(m, _LIGHT, f"light_{k}")
        pos = np.array([rng.uniform(-0.07, 0.07), rng.uniform(-0.09, 0.03), rng.uniform(0.06, 0.16)])
        target = np.array([rng.uniform(-0.025, 0.025), rng.uniform(-0.02, 0.02), 0.0])
        brightness = rng.uniform(0.08, 0.2)
        m.light_pos[i] = pos
        m.light_dir[i] = _unit(target - pos)
        m.light_diffuse[i] = brightness
        m.light_specular[i] = 0.4 * brightness
        m.light_active[i] = k < count


def _camera_pose(scene: SurgicalScene, value: list) -> None:
    (translation_mm, rotation_deg), rng = _split_variant(value)
    direction, axis = (_unit(v) for v in rng.normal(size=(2, 3)))
    direction[2] = -abs(direction[2])  # never behind the scope tip (MuJoCo cameras look along -z)
    cid = scene.camera_id
    mount = (scene.model.cam_pos[cid].copy(), scene.model.cam_quat[cid].copy())
    _set_camera(scene, mount, translation_mm * 1e-3 * direction, np.deg2rad(rotation_deg) * axis)


def _camera_fov(scene: SurgicalScene, value: float) -> None:
    cid = scene.camera_id
    fovy = float(scene.model.cam_fovy[cid]) + value
    if not 1.0 < fovy < 170.0:
        raise ValueError(f"nuisance factor 'camera.fov': {value:+g} deg gives a field of view of {fovy:g} deg; "
                         f"it must stay in (1, 170)")
    scene.model.cam_fovy[cid] = fovy


def _tissue_color(scene: SurgicalScene, value: list) -> None:
    dh, ds, dv = value
    m = scene.model
    i = _id(m, _MATERIAL, "tissue")
    h, s, v = colorsys.rgb_to_hsv(*m.mat_rgba[i, :3])
    m.mat_rgba[i, :3] = colorsys.hsv_to_rgb((h + dh / 360.0) % 1.0, min(1.0, max(0.0, s + ds)),
                                            min(1.0, max(0.0, v + dv)))


def _instrument_appearance(scene: SurgicalScene, value: list) -> None:
    amount, rng = _split_variant(value)
    m = scene.model
    for arm in PSMS:  # a look per instrument: shaft colour and gloss, a tint and gloss for the metal parts
        shaft = np.clip(rng.uniform(0.08, 0.5) + rng.normal(0.0, 0.04, 3), 0.0, 1.0)
        shaft_specular = rng.uniform(0.1, 1.0)
        metal = np.clip(rng.uniform(0.35, 0.9) * (1.0 + rng.normal(0.0, 0.1, 3)), 0.0, 1.0)
        metal_specular = rng.uniform(0.2, 1.0)
        for part, rgb, spec in (("psm_shaft", shaft, shaft_specular), ("psm_metal", metal, metal_specular),
                                ("psm_jaw", metal, metal_specular)):
            i = _id(m, _MATERIAL, f"{arm}/{part}")
            m.mat_rgba[i, :3] += amount * (rgb - m.mat_rgba[i, :3])
            m.mat_specular[i] += amount * (spec - m.mat_specular[i])


# -- dynamic effects -------------------------------------------------------------------------------

# camera.motion: per axis, a sum of three sinusoids with these weights (summing to 1, so `value` is
# the per-axis peak) and frequencies drawn from these bands, in cycles per frame (at 10 Hz: a
# 0.05-0.2 Hz drift and 0.5-2.5 Hz shake).
_MOTION_WEIGHTS = np.array([0.6, 0.25, 0.15])
_MOTION_BANDS = ((0.005, 0.02), (0.05, 0.12), (0.12, 0.25))


def camera_motion_offset(value: Sequence[float], frame_index: int,
                         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The camera-motion offset at `frame_index`: translation (3,) mm and rotation vector (3,) deg,
    in the camera's frame (MuJoCo axes: x right, y up, looking along -z).

    Each of the six axes is ``peak * sum_j w_j sin(2 pi f_j k + phi_j)`` with frequencies and phases
    drawn from `rng` (a fresh copy of the same generator at every call), so the offset is a smooth,
    deterministic function of the frame index k. Along the view axis the translation is mapped to
    [0, peak] forward, so the camera never moves behind the scope tip (it would see the scope).
    """
    freq = np.stack([rng.uniform(lo, hi, 6) for lo, hi in _MOTION_BANDS], axis=1)   # (6 axes, 3)
    phase = rng.uniform(0.0, 2 * np.pi, (6, 3))
    wave = np.sin(2 * np.pi * freq * frame_index + phase) @ _MOTION_WEIGHTS           # (6,) in [-1, 1]
    translation = value[0] * wave[:3]
    translation[2] = -0.5 * value[0] * (wave[2] + 1.0)
    return translation, value[1] * wave[3:]


def _camera_motion(scene: SurgicalScene, value: list, frame_index: int, rng: np.random.Generator) -> None:
    t_mm, r_deg = camera_motion_offset(value, frame_index, rng)
    _set_camera(scene, _baseline(scene).camera, t_mm * 1e-3, np.deg2rad(r_deg))


# -- the registry ----------------------------------------------------------------------------------

def _surgeon_variation(style, spread: float, rng: np.random.Generator):
    return style.varied(rng, spread)


def _registry() -> dict[str, Factor]:
    """Every factor, by name, in application order within each kind.

    One function because it is a table: one ``Factor(...)`` row a factor, in the order and with the
    values of the module docstring's table, which is easier to check against it kept whole.
    """
    fl, vec, slots = (0.0, 1.0), Independent, SceneConfig().extra_lights
    factors = [
        Factor("light.intensity", "parametric", 1.0, (0.75, 0.55, 0.4, 0.28, 0.18), LogUniform(0.4, 1.6),
               ((0.05, 4.0),), "x", "scale of the endoscope light (scope spot light and headlight fill)",
               apply=_light_intensity),
        Factor("light.direction", "parametric", 0.0, (12.0, 24.0, 36.0, 48.0, 60.0), Uniform(0.0, 30.0),
               ((0.0, 80.0),), "deg", "tilt of the scope light away from the view axis; azimuth per variant",
               variant=True, apply=_light_direction),
        Factor("light.color_temperature", "parametric", NOMINAL_COLOR_TEMPERATURE,
               (5600.0, 4800.0, 4100.0, 3500.0, 3000.0), Uniform(3000.0, 8000.0), ((1500.0, 15000.0),), "K",
               "colour temperature of the endoscope light at equal luminance", apply=_light_color_temperature),
        Factor("light.count", "parametric", 0, (1, 2, 2, 3, 4), Integers(0, slots), ((0, slots),), "lights",
               "extra spot lights switched on; their placement per variant", integer=True, variant=True,
               apply=_light_count),
        Factor("camera.pose", "parametric", (0.0, 0.0), ((2.0, 2.0), (4.0, 4.0), (6.0, 6.0), (9.0, 9.0), (12.0, 12.0)),
               vec((Uniform(0.0, 4.0), Uniform(0.0, 4.0))), ((0.0, 20.0), (0.0, 30.0)), "mm, deg",
               "camera offset from the scope tip (translation, rotation); directions per variant",
               components=("translation", "rotation"), variant=True, apply=_camera_pose),
        Factor("camera.fov", "parametric", 0.0, (6.0, 12.0, 20.0, 30.0, 40.0), Uniform(-10.0, 20.0),
               ((-40.0, 60.0),), "deg", "change of the vertical field of view", apply=_camera_fov),
        Factor("camera.motion", "dynamic", (0.0, 0.0),
               ((1.0, 1.0), (2.0, 2.0), (4.0, 4.0), (7.0, 7.0), (10.0, 10.0)),
               vec((Uniform(0.0, 1.0), Uniform(0.0, 1.0))), ((0.0, 20.0), (0.0, 20.0)), "mm, deg",
               "per-axis peak of smooth camera shake and drift relative to the scope (translation, rotation)",
               components=("translation", "rotation"), on_frame=_camera_motion),
        Factor("tissue.color", "parametric", (0.0, 0.0, 0.0),
               ((8.0, 0.08, -0.08), (16.0, 0.16, -0.16), (24.0, 0.24, -0.24), (32.0, 0.32, -0.32), (40.0, 0.4, -0.4)),
               vec((Uniform(-12.0, 12.0), Uniform(-0.15, 0.15), Uniform(-0.15, 0.15))),
               ((-180.0, 180.0), (-1.0, 1.0), (-1.0, 1.0)), "deg, 1, 1",
               "hue, saturation and brightness (HSV value) shift of the tissue base colour",
               components=("hue", "saturation", "brightness"), apply=_tissue_color),
        Factor("tissue.texture", "structural", 1.0, (1.5, 2.0, 2.5, 3.0, 4.0), Uniform(0.5, 2.5), ((0.0, 5.0),), "x",
               "mottling and vessel strength of the tissue texture; its pattern per variant",
               variant=True, apply=_tissue_texture),
        Factor("tissue.fat", "structural", 0, (2, 4, 6, 9, 12), Integers(0, 4), ((0, 12),), "patches",
               "fat patches added to the tissue texture", integer=True, apply=_tissue_fat),
        Factor("tissue.blood", "structural", 0.0, (0.35, 0.5, 0.65, 0.8, 1.0), Uniform(0.0, 0.6), (fl,), "1",
               "blood staining added to the tissue texture (0 none, 1 heavy)", apply=_tissue_blood),
        Factor("instrument.appearance", "parametric", 0.0, (0.2, 0.4, 0.6, 0.8, 1.0), Uniform(0.0, 1.0), (fl,), "1",
               "blend of shaft, metal and jaw colour and specularity towards a look per variant",
               variant=True, apply=_instrument_appearance),
        # Image corruptions run in this order: scene medium, optics, sensor, encoding.
        Factor("image.haze", "image", 0.0, (0.1, 0.2, 0.35, 0.5, 0.65), Uniform(0.0, 0.3), (fl,), "1",
               "surgical smoke: mean opacity of a smooth grey-white layer", corrupt=corruptions.haze),
        Factor("image.glare", "image", 0.0, (0.5, 1.0, 2.0, 3.0, 5.0), Uniform(0.0, 0.5), ((0.0, 6.0),), "1",
               "specular glare: peak of additive white spots on bright pixels (x 255)", corrupt=corruptions.glare),
        Factor("image.vignette", "image", 0.0, (0.2, 0.4, 0.6, 0.8, 0.95), Uniform(0.0, 0.4), (fl,), "1",
               "radial darkening at the image corners", corrupt=corruptions.vignette),
        Factor("image.blur", "image", 0.0, (2.0, 4.0, 8.0, 16.0, 24.0), Uniform(0.0, 1.5), ((0.0, 40.0),), "px @ 256",
               "defocus: Gaussian blur sigma", corrupt=corruptions.gaussian_blur),
        Factor("image.motion_blur", "image", 0.0, (8.0, 16.0, 32.0, 56.0, 80.0), Uniform(0.0, 4.0), ((0.0, 128.0),),
               "px @ 256", "linear motion blur length; direction per frame", corrupt=corruptions.motion_blur),
        Factor("image.noise", "image", 0.0, (6.0, 12.0, 24.0, 40.0, 64.0), Uniform(0.0, 6.0), ((0.0, 128.0),),
               "8-bit levels", "sensor noise std at white (read noise + shot noise)", corrupt=corruptions.sensor_noise),
        Factor("image.jpeg", "image", 100, (50, 30, 18, 10, 5), Integers(40, 100), ((1, 100),), "quality",
               "JPEG quality; 100 = off (the frame is not re-encoded)", integer=True, corrupt=corruptions.jpeg),
        Factor("kinematics.noise", "kinematic", 0.0, (0.25, 0.5, 1.0, 2.0, 4.0), Uniform(0.0, 0.5), ((0.0, 20.0),),
               "mm", "white PSM sensor noise: position std (rotation, velocities scaled)",
               corrupt=corruptions.kinematics_noise),
        Factor("kinematics.bias", "kinematic", 0.0, (1.5, 3.0, 6.0, 12.0, 24.0), Uniform(0.0, 3.0), ((0.0, 50.0),),
               "mm", "constant PSM calibration offset: position magnitude (rotation scaled)",
               corrupt=corruptions.kinematics_bias),
        Factor("surgeon.variation", "style", 0.0, (0.2, 0.4, 0.6, 0.8, 1.0), Uniform(0.0, 1.0), ((0.0, 2.0),), "1",
               "spread of the trial's kinematic style around its surgeon's (speed, reach, offset, tremor, grip)",
               apply=_surgeon_variation),
    ]
    return {f.name: f for f in factors}


#: Every factor, by name, in application order within each kind.
FACTORS: dict[str, Factor] = _registry()


# -- resolving specs -------------------------------------------------------------------------------

def _factor(name: object) -> Factor:
    if name not in FACTORS:
        close = difflib.get_close_matches(str(name), FACTORS, n=1)
        hint = f"did you mean {close[0]!r}?" if close else f"known factors: {', '.join(FACTORS)}"
        raise ValueError(f"unknown nuisance factor {name!r}: {hint}")
    return FACTORS[name]


def _streams(seed: int, name: str) -> tuple[np.random.Generator, np.random.Generator]:
    """(sampling, effect) generators of factor `name`: children of ``stream(seed, "nuisance." + name)``."""
    sample, effect = stream(seed, f"nuisance.{name}").spawn(2)
    return sample, effect


def _severity(label: str, entry: Mapping) -> int:
    """The severity 1..5 of a ``{"severity": s}`` entry of `label` (for messages), else ValueError."""
    if set(entry) != {"severity"}:
        raise ValueError(f"{label}: a mapping entry is {{'severity': 1..{N_LEVELS}}}, got {dict(entry)!r}")
    s = entry["severity"]
    if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 1 <= s <= N_LEVELS:
        raise ValueError(f"{label}: severity must be an integer 1..{N_LEVELS}, got {s!r}")
    return int(s)


def _parse(f: Factor, entry: object) -> tuple[float | int | list, int | None]:
    """(canonical parameter, variant id or None) of an explicit value: the parameter alone, or for a
    variant factor also ``[parameter..., variant]``."""
    if f.variant and isinstance(entry, (list, tuple, np.ndarray)) and len(entry) == f.size + 1:
        *param, variant = entry
        if (isinstance(variant, (bool, np.bool_)) or not isinstance(variant, (int, float, np.integer, np.floating))
                or not float(variant).is_integer() or not 0 <= variant < VARIANT_RANGE):
            raise ValueError(f"nuisance factor {f.name!r}: the variant id (last element) must be an integer in "
                             f"[0, {VARIANT_RANGE}), got {variant!r}")
        return f.check(param if f.components else param[0]), int(variant)
    try:
        return f.check(entry), None
    except ValueError as e:
        if f.variant:
            raise ValueError(f"{e}; or [parameter..., variant id]") from None
        raise


def _canonical(f: Factor, param: float | int | list, variant: int | None) -> Value:
    if not f.variant:
        return param
    return (param if f.components else [param]) + [variant]


def _resolve_entry(f: Factor, entry: object, seed: int) -> Value:
    sample_rng, effect_rng = _streams(seed, f.name)
    variant = None
    if isinstance(entry, str):
        if entry == "default":
            param = _export(f.default)
        elif entry == "random":
            param = f.check(f.sampler(sample_rng))
        else:
            raise ValueError(f"nuisance factor {f.name!r}: unknown entry {entry!r}; use 'default', 'random', "
                             f"{{'severity': 1..{N_LEVELS}}} or a value ({f.unit})")
    elif isinstance(entry, Mapping):
        param = _export(f.levels[_severity(f"nuisance factor {f.name!r}", entry) - 1])
    else:
        param, variant = _parse(f, entry)
    if f.variant and variant is None:
        variant = int(effect_rng.integers(VARIANT_RANGE))
    return _canonical(f, param, variant)


def resolve(spec: Mapping[str, object] | None, seed: int) -> dict[str, Value]:
    """The per-episode value of every factor.

    Parameters
    ----------
    spec : mapping or None
        Entries by factor name: absent or ``"default"`` (nominal), ``"random"`` (drawn from the
        factor's distribution and stream), ``{"severity": s}`` (level s, 1..5), or a value (a number,
        or a list for vector factors; for variant factors optionally with the variant id last).
        A top-level ``"*"`` (``"default"``, ``"random"`` or ``{"severity": s}``) is the entry of
        every factor not named.
    seed : int
        Episode seed (non-negative).

    Returns
    -------
    dict
        Factor name -> value (float, int or list; JSON-serialisable), for every factor of
        :data:`FACTORS`, in registry order.

    Raises
    ------
    ValueError
        Unknown factor names, bad entries or out-of-range values, in one line naming the factor.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"nuisance seeds are non-negative integers, got {seed!r}")
    spec = {} if spec is None else spec
    if not isinstance(spec, Mapping):
        raise ValueError(f"a nuisance spec is a mapping of factor name -> entry, got {type(spec).__name__}")
    for name in spec:
        if name != "*":
            _factor(name)
    star = spec.get("*", "default")
    if isinstance(star, Mapping):
        _severity("nuisance spec '*'", star)
    elif star not in ("default", "random"):
        raise ValueError(f"nuisance spec '*' must be 'default', 'random' or {{'severity': 1..{N_LEVELS}}}, "
                         f"got {star!r}")
    return {name: _resolve_entry(f, spec.get(name, star), int(seed)) for name, f in FACTORS.items()}


def _params(values: Mapping[str, object], kind: str) -> list[tuple[Factor, Value]]:
    """The non-nominal factors of `kind` in `values` (validated), with their canonical values.

    Factors missing from `values` are nominal."""
    for name in values:
        _factor(name)
    out = []
    for name, f in FACTORS.items():
        if f.kind != kind or name not in values:
            continue
        param, variant = _parse(f, values[name])
        if f.variant and variant is None:
            raise ValueError(f"nuisance factor {name!r}: a resolved value carries its variant id "
                             f"([parameter..., variant]); pass the output of resolve()")
        if not f.is_nominal(param):
            out.append((f, _canonical(f, param, variant)))
    return out


def flatten(values: Mapping[str, object]) -> dict[str, float | int]:
    """Flat index keys of resolved `values`: ``<factor>`` for a scalar, ``<factor>.<component>`` for a
    vector component, ``<factor>.variant`` for a variant id.

    Examples
    --------
    >>> flat = flatten(resolve({"camera.pose": [2.0, 1.0, 7]}, seed=0))
    >>> flat["camera.pose.translation"], flat["camera.pose.rotation"], flat["camera.pose.variant"]
    (2.0, 1.0, 7)
    """
    out: dict[str, float | int] = {}
    for name, value in values.items():
        f = _factor(name)
        param, variant = _parse(f, value)
        if f.components:
            out.update({f"{name}.{c}": v for c, v in zip(f.components, param)})
        else:
            out[name] = param
        if variant is not None:
            out[f"{name}.variant"] = variant
    return out


def sweep_levels(name: str) -> list:
    """The parameters of severities 1..5 of factor `name`."""
    return [_export(v) for v in _factor(name).levels]


def validate_levels(name: str, levels: Sequence[object]) -> list:
    """`levels` (values of factor `name`, e.g. a custom sweep), validated and in canonical form.

    Raises
    ------
    ValueError
        If the factor is unknown, `levels` is empty, or a level is not a valid value; the message
        names the factor, the level and the valid range.
    """
    f = _factor(name)
    if isinstance(levels, (str, Mapping)) or not isinstance(levels, Sequence) or len(levels) == 0:
        raise ValueError(f"levels of nuisance factor {name!r} must be a non-empty list of values, got {levels!r}")
    out = []
    for k, level in enumerate(levels, 1):
        try:
            param, variant = _parse(f, level)
        except ValueError as e:
            raise ValueError(f"level {k} of {name!r}: {e}") from None
        out.append(param if variant is None else _canonical(f, param, variant))
    return out


# -- applying values -------------------------------------------------------------------------------

def _frame_index(frame_index: object) -> int:
    if isinstance(frame_index, bool) or not isinstance(frame_index, (int, np.integer)) or frame_index < 0:
        raise ValueError(f"frame indices are non-negative integers, got {frame_index!r}")
    return int(frame_index)


def frame_rng(seed: int, factor_name: str, frame_index: int) -> np.random.Generator:
    """Generator of factor `factor_name` for frame `frame_index` of episode `seed`:
    ``stream(seed, f"nuisance.{factor_name}.frame{frame_index}")``."""
    _factor(factor_name)
    return stream(seed, f"nuisance.{factor_name}.frame{_frame_index(frame_index)}")


def apply_structural(cfg: SceneConfig, values: Mapping[str, object]) -> SceneConfig:
    """`cfg` with the structural factors of `values` applied (a new config; nominal ones skipped)."""
    for f, value in _params(values, "structural"):
        cfg = f.apply(cfg, value)
    return cfg


def apply_parametric(scene: SurgicalScene, values: Mapping[str, object]) -> None:
    """Write the parametric factors of `values` into ``scene.model`` (once per episode).

    The fields these factors write (lights, headlight, camera offset and field of view, materials) are
    first reset to the scene's compiled values, so calling this again replaces the previous values,
    and all-nominal values restore the compiled model exactly. Physics is untouched; only the
    camera and light poses of ``scene.data`` are recomputed (``mj_camlight``).
    """
    params = _params(values, "parametric")
    base = _baseline(scene)
    base.restore(scene)
    for f, value in params:
        f.apply(scene, value)
    cid = scene.camera_id
    base.camera = (scene.model.cam_pos[cid].copy(), scene.model.cam_quat[cid].copy())
    mujoco.mj_camlight(scene.model, scene.data)


def on_frame(scene: SurgicalScene, values: Mapping[str, object], seed: int, frame_index: int) -> None:
    """Apply the dynamic factors of `values` for frame `frame_index`, before it is rendered.

    Only the camera's offset on the scope changes (about the mount :func:`apply_parametric` left);
    with every dynamic factor nominal, nothing is touched.
    """
    params = _params(values, "dynamic")
    if not params:
        return
    index = _frame_index(frame_index)
    for f, value in params:
        f.on_frame(scene, value, index, _streams(seed, f.name)[1])
    mujoco.mj_camlight(scene.model, scene.data)


def corrupt_image(rgb: np.ndarray, values: Mapping[str, object], seed: int, frame_index: int) -> np.ndarray:
    """Frame `frame_index`'s RGB image (H, W, 3) uint8 after the image factors of `values`, in registry
    order, each drawing from its :func:`frame_rng`. Returns a new array."""
    out = np.array(rgb, copy=True)
    corruptions.check_rgb(out)
    for f, value in _params(values, "image"):
        out = f.corrupt(out, value, frame_rng(seed, f.name, frame_index))
    return out


def apply_style(style, values: Mapping[str, object], seed: int):
    """The style a trial of `seed` is performed in: `style` (a :class:`generators.styles.SurgeonStyle`)
    after the style factors of `values`, each drawing from its effect stream; `style` itself when
    they are nominal."""
    for f, value in _params(values, "style"):
        style = f.apply(style, value, _streams(seed, f.name)[1])
    return style


def corrupt_kinematics(kin: np.ndarray, columns: Sequence[str], values: Mapping[str, object],
                       seed: int) -> np.ndarray:
    """The episode's kinematics (T, K) after the kinematic factors of `values`, as float32.

    Only the PSM blocks' position, rotation and velocity columns change (see
    :mod:`generators.corruptions`); with every kinematic factor nominal the array is returned as a
    float32 copy, unchanged.
    """
    out = np.array(kin, np.float32)
    if out.ndim != 2 or out.shape[1] != len(columns):
        raise ValueError(f"kinematics must be (T, {len(columns)}) to match the column names, got {out.shape}")
    for f, value in _params(values, "kinematic"):
        out = f.corrupt(out, columns, value, _streams(seed, f.name)[1])
    return out
