"""Post-render image corruptions and post-record kinematics corruptions.

Pure array functions, no scene and no global state; :mod:`generators.nuisance` names them, gives
them nominal values and severity levels, and hands each the generator it may draw from.

Image corruptions, ``f(rgb, value, rng) -> rgb``, take an RGB frame (H, W, 3) uint8 and return a
new uint8 frame of the same shape. Pixel quantities (blur widths) are given at the reference size
of :data:`REFERENCE_SIZE` px and scale with the frame's shorter edge, so a severity means the same
at every render size. Intensities are in 8-bit levels. They corrupt the RGB frame only; masks and
depth are never passed here.

Kinematics corruptions, ``f(kin, columns, value, rng) -> kin``, take a (T, K) kinematics array and
its column names (:func:`sim.recorder.kinematics_columns`) and change only the PSM blocks'
position, rotation and velocity columns (``psm_left.pos_x`` ...); gripper angles, joint columns
and the endoscope's columns pass through unchanged. They return float32.

Examples
--------
>>> rgb = np.full((64, 64, 3), 128, np.uint8)
>>> out = sensor_noise(rgb, 8.0, np.random.default_rng(0))
>>> out.shape, out.dtype, bool((out != rgb).any())
((64, 64, 3), dtype('uint8'), True)
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from sim.recorder import manipulator_columns
from sim.scene import PSMS

#: Image edge (px) at which pixel-valued corruption parameters are specified.
REFERENCE_SIZE = 256

#: Rotation noise and bias per millimetre of position noise and bias (degrees per mm).
ROTATION_DEG_PER_MM = 1.0
#: Velocity noise per millimetre of position noise (1/s): linear in mm/s, angular in deg/s.
VELOCITY_PER_MM = 10.0

_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)  # Rec. 709
_GLARE_SPOTS = (2, 5)           # spots per frame, inclusive range
_GLARE_RADIUS = (0.015, 0.05)   # spot radius as a fraction of the shorter edge
_GLARE_EXTENT = 4.3             # radii: a spot is evaluated out to where exp(-d^2 / 2r^2) < 1e-4
#: Glare centre weight of each 8-bit luminance: (L / 255)**4, plus a floor so dark frames still get spots.
_GLARE_WEIGHT = (np.arange(256) / 255.0) ** 4 + 1e-6


# -- image corruptions -----------------------------------------------------------------------------

def check_rgb(rgb: np.ndarray) -> None:
    """Raise ValueError unless `rgb` is an RGB frame (H, W, 3) uint8."""
    if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3):
        got = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise ValueError(f"image corruptions take an RGB frame (H, W, 3) uint8, got {got}")


def _scale(rgb: np.ndarray) -> float:
    """Pixel scale of `rgb` relative to :data:`REFERENCE_SIZE`."""
    return min(rgb.shape[:2]) / REFERENCE_SIZE


def _to_uint8(img: np.ndarray) -> np.ndarray:
    """Round half to even and saturate to uint8 (clamps the float array `img` at 0 in place)."""
    np.maximum(img, 0, out=img)
    return cv2.convertScaleAbs(img)  # rounds half to even, as np.rint, and saturates at 255


def gaussian_blur(rgb: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Defocus: Gaussian blur of standard deviation `sigma` px at 256 px.

    Parameters
    ----------
    rgb : ndarray (H, W, 3) uint8
    sigma : float
        Blur standard deviation in pixels of a 256 px frame; scaled with the frame size.
    rng : numpy.random.Generator
        Unused (deterministic); part of the common signature.
    """
    check_rgb(rgb)
    s = sigma * _scale(rgb)
    if s <= 0:
        return rgb.copy()
    return cv2.GaussianBlur(rgb, (0, 0), s, borderType=cv2.BORDER_REFLECT)  # OpenCV's bit-exact 8-bit path


def motion_kernel(length: float, angle: float) -> np.ndarray:
    """Normalised line kernel of `length` px (sub-pixel lengths allowed) at `angle` rad.

    The segment is sampled densely and splatted bilinearly, so the kernel varies smoothly with
    `length` and `angle`; its shape is (k, k) with k odd.
    """
    half = 0.5 * length
    k = 2 * int(np.ceil(half)) + 1
    c = k // 2
    t = np.linspace(-half, half, max(2, int(np.ceil(4 * length)) + 1))
    x, y = c + t * np.cos(angle), c + t * np.sin(angle)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    kernel = np.zeros((k + 1, k + 1))
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(kernel, (y0 + dy, x0 + dx), w)
    kernel = kernel[:k, :k]
    return (kernel / kernel.sum()).astype(np.float32)


def motion_blur(rgb: np.ndarray, length: float, rng: np.random.Generator) -> np.ndarray:
    """Linear motion blur over `length` px at 256 px, in a direction drawn from `rng` per frame."""
    check_rgb(rgb)
    angle = rng.uniform(0.0, np.pi)
    n = length * _scale(rgb)
    if n <= 0:
        return rgb.copy()
    # 8-bit in and out: OpenCV filters in float and rounds to nearest, as a float round trip would
    return cv2.filter2D(rgb, -1, motion_kernel(n, angle), borderType=cv2.BORDER_REFLECT)


def sensor_noise(rgb: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian read noise plus signal-dependent shot noise, independent per pixel and channel.

    The noise variance at intensity ``I`` (8-bit) is ``std**2 * (0.25 + 0.75 * I / 255)``: read noise
    of ``std / 2`` and a shot-noise part (Gaussian approximation of Poisson) growing with the signal,
    so `std` is the total noise standard deviation at full white. The standard-normal draws are
    made by inverse transform from uniform 16-bit integers (:func:`normal_table`), several times
    cheaper than ``Generator.standard_normal`` and, once rounded to 8 bits, indistinguishable.
    """
    check_rgb(rgb)
    z = normal_table().take(rng.integers(0, 1 << 16, rgb.shape, dtype=np.uint16))  # (H, W, 3) float32
    z *= _noise_sd(float(std)).take(rgb)  # per-pixel std from a 256-entry table
    z += rgb
    return _to_uint8(z)


@functools.lru_cache(maxsize=64)
def _noise_sd(std: float) -> np.ndarray:
    levels = np.arange(256, dtype=np.float32)
    return (std * np.sqrt(0.25 + 0.75 * levels / 255.0)).astype(np.float32)


@functools.cache
def normal_table() -> np.ndarray:
    """Standard-normal quantiles at the 65536 probabilities ``(k + 0.5) / 65536``, float32.

    ``normal_table()[u]`` for a uniform 16-bit integer ``u`` is a standard-normal draw by inverse
    transform, quantised to 2**-16 in probability: its tails end at +-4.32 and its variance is
    within 1e-3 of 1.

    >>> z = normal_table()
    >>> z.shape, bool(abs(z.mean()) < 1e-6), bool(abs(z.var() - 1) < 1e-3)
    ((65536,), True, True)
    """
    from scipy.special import ndtri

    table = ndtri((np.arange(1 << 16) + 0.5) / (1 << 16)).astype(np.float32)
    table.flags.writeable = False
    return table


def smooth_field(rng: np.random.Generator, height: int, width: int, cells: int = 4) -> np.ndarray:
    """A spatially smooth random field in [0, 1], shape (height, width) float32: a `cells` x `cells`
    grid of uniform values, bicubically upsampled (OpenCV's ``INTER_CUBIC`` weights, applied as two
    small matrix products)."""
    grid = rng.uniform(0.0, 1.0, (cells, cells)).astype(np.float32)
    field = _cubic_upsampling(height, cells) @ grid @ _cubic_upsampling(width, cells).T
    return np.clip(field, 0.0, 1.0, out=field)


@functools.lru_cache(maxsize=32)
def _cubic_upsampling(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) float32 matrix of bicubic resampling from `n_in` to `n_out` samples, as
    ``cv2.resize(..., interpolation=cv2.INTER_CUBIC)``: pixel centres aligned, Keys' kernel with
    a = -0.75, borders replicated."""
    a = -0.75
    f = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
    s = np.floor(f)
    x = f - s
    w = np.stack([((a * (x + 1) - 5 * a) * (x + 1) + 8 * a) * (x + 1) - 4 * a,
                  ((a + 2) * x - (a + 3)) * x * x + 1,
                  ((a + 2) * (1 - x) - (a + 3)) * (1 - x) * (1 - x) + 1], axis=1)
    w = np.concatenate([w, 1.0 - w.sum(axis=1, keepdims=True)], axis=1)
    taps = np.clip(s[:, None].astype(int) + np.arange(-1, 3), 0, n_in - 1)
    m = np.zeros((n_out, n_in))
    np.add.at(m, (np.repeat(np.arange(n_out), 4), taps.ravel()), w.ravel())
    m = m.astype(np.float32)
    m.flags.writeable = False
    return m


def haze(rgb: np.ndarray, density: float, rng: np.random.Generator) -> np.ndarray:
    """Surgical smoke: blend towards a grey-white layer whose opacity varies smoothly over the frame.

    The opacity is ``density * (0.7 + 0.6 * field)`` (clipped to [0, 1]) with a smooth random field
    in [0, 1]; the smoke colour is a slightly warm grey-white, its brightness drawn per frame.
    """
    check_rgb(rgb)
    h, w = rgb.shape[:2]
    keep = 1.0 - np.clip(density * (0.7 + 0.6 * smooth_field(rng, h, w)), 0.0, 1.0)  # 1 - opacity
    colour = tuple(float(c) for c in 255.0 * rng.uniform(0.82, 0.95) * np.array([1.0, 0.98, 0.95], np.float32))
    x = rgb.astype(np.float32)
    cv2.subtract(x, colour + (0.0,), dst=x)         # x (1 - alpha) + alpha colour = colour + (x - colour) keep
    cv2.multiply(x, cv2.merge([keep] * 3), dst=x)
    cv2.add(x, colour + (0.0,), dst=x)
    return _to_uint8(x)


def glare(rgb: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Specular glare: a few additive white Gaussian spots, preferably on already bright pixels.

    Spot centres are drawn with probability proportional to luminance**4 (highlights on wet tissue
    and metal; Rec. 709 luminance rounded to 8 bits), 2-5 spots a frame with radii of 1.5-5 % of the
    shorter edge; each adds up to ``strength * 255`` at its centre (overlaps saturate at that). A
    spot is evaluated within :data:`_GLARE_EXTENT` radii of its centre, where it has fallen below
    1e-4 of its peak, and pixels outside every spot's window are returned unchanged.
    """
    check_rgb(rgb)
    h, w = rgb.shape[:2]
    n = int(rng.integers(_GLARE_SPOTS[0], _GLARE_SPOTS[1] + 1))
    cdf = np.cumsum(_GLARE_WEIGHT.take(cv2.transform(rgb, _LUMA[None]).ravel()))  # luminance, 8-bit
    centres = cdf.searchsorted(rng.random(n) * cdf[-1], side="right")  # inverse transform
    radii = rng.uniform(*_GLARE_RADIUS, n) * min(h, w)
    spots = np.zeros((h, w), np.float32)
    box = [h, 0, w, 0]  # y0, y1, x0, x1 of the union of the spots' windows
    for c, r in zip(centres, radii):
        cy, cx = divmod(int(c), w)
        e = int(np.ceil(_GLARE_EXTENT * r))
        y0, y1, x0, x1 = max(cy - e, 0), min(cy + e + 1, h), max(cx - e, 0), min(cx + e + 1, w)
        gy = np.exp(-((np.arange(y0, y1, dtype=np.float32) - cy) ** 2) / np.float32(2.0 * r * r))
        gx = np.exp(-((np.arange(x0, x1, dtype=np.float32) - cx) ** 2) / np.float32(2.0 * r * r))
        spots[y0:y1, x0:x1] += np.outer(gy, gx)  # separable Gaussian
        box = [min(box[0], y0), max(box[1], y1), min(box[2], x0), max(box[3], x1)]
    ys, xs = slice(box[0], box[1]), slice(box[2], box[3])
    x = rgb[ys, xs].astype(np.float32)
    add = np.minimum(spots[ys, xs], 1.0)
    add *= strength * 255.0
    cv2.add(x, cv2.merge([add] * 3), dst=x)
    out = rgb.copy()
    out[ys, xs] = _to_uint8(x)
    return out


def jpeg(rgb: np.ndarray, quality: int, rng: np.random.Generator) -> np.ndarray:
    """JPEG round trip (OpenCV's encoder, 4:2:0) at `quality` 1..100; `rng` is unused."""
    check_rgb(rgb)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])


def vignette(rgb: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Radial darkening: gain ``1 - strength * rho**2``, rho = distance from the centre relative to the
    corner distance (so the corners are scaled by ``1 - strength``); `rng` is unused."""
    check_rgb(rgb)
    h, w = rgb.shape[:2]
    return cv2.multiply(rgb, _vignette_gain(h, w, float(strength)), dtype=cv2.CV_8U)  # rounds half to even


@functools.lru_cache(maxsize=16)
def _vignette_gain(h: int, w: int, strength: float) -> np.ndarray:
    """The gain map (H, W, 3) float32 of :func:`vignette` (the same for every frame of an episode)."""
    cy, cx = (h - 1) / 2, (w - 1) / 2
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rho2 = ((yy - cy) ** 2 + (xx - cx) ** 2) / max(cy * cy + cx * cx, 1.0)
    gain = np.repeat((1.0 - strength * rho2)[..., None], 3, axis=2).astype(np.float32)
    gain.flags.writeable = False
    return gain


# -- kinematics corruptions ------------------------------------------------------------------------

def psm_blocks(columns: Sequence[str]) -> list[dict[str, np.ndarray]]:
    """Column indices of each PSM block: ``pos`` (3), ``rot`` (9, row-major), ``vel`` (3), ``angvel`` (3)."""
    index = {c: i for i, c in enumerate(columns)}
    blocks = []
    for arm in PSMS:
        names = manipulator_columns(arm)
        missing = [n for n in names if n not in index]
        if missing:
            raise ValueError(f"kinematics lack the PSM columns {missing[:3]}{'...' if len(missing) > 3 else ''}: "
                             f"pass the recorder's column names (sim.recorder.kinematics_columns())")
        idx = np.array([index[n] for n in names])
        blocks.append({"pos": idx[0:3], "rot": idx[3:12], "vel": idx[12:15], "angvel": idx[15:18]})
    return blocks


def _check_kin(kin: np.ndarray, columns: Sequence[str]) -> np.ndarray:
    kin = np.asarray(kin)
    if kin.ndim != 2 or kin.shape[1] != len(columns):
        raise ValueError(f"kinematics must be (T, {len(columns)}) to match the column names, got {kin.shape}")
    return kin.astype(np.float64)


def orthonormalise(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices (..., 3, 3) in the Frobenius sense (SVD), determinant +1."""
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, -1] *= d[..., None]
    return U @ Vt


def _rotate(out: np.ndarray, cols: np.ndarray, dR: np.ndarray) -> None:
    """Post-multiply the row-major rotation columns `cols` of `out` by `dR` ((3, 3) or (T, 3, 3))."""
    R = out[:, cols].reshape(-1, 3, 3)
    out[:, cols] = orthonormalise(R @ dR).reshape(-1, 9)


def kinematics_noise(kin: np.ndarray, columns: Sequence[str], std_mm: float,
                     rng: np.random.Generator) -> np.ndarray:
    """White sensor noise on the PSM blocks, independent per frame, component and arm.

    Parameters
    ----------
    kin : ndarray (T, K)
    columns : sequence of str
        The K column names.
    std_mm : float
        Position noise standard deviation, mm. The other channels scale with it: rotation by a
        random rotation whose rotation-vector components have std ``ROTATION_DEG_PER_MM * std_mm``
        degrees (then re-orthonormalised), linear velocity ``VELOCITY_PER_MM * std_mm`` mm/s and
        angular velocity ``VELOCITY_PER_MM * ROTATION_DEG_PER_MM * std_mm`` deg/s.
    rng : numpy.random.Generator
    """
    out = _check_kin(kin, columns)
    T = len(out)
    for b in psm_blocks(columns):
        out[:, b["pos"]] += rng.normal(0.0, std_mm * 1e-3, (T, 3))
        rotvec = rng.normal(0.0, np.deg2rad(ROTATION_DEG_PER_MM * std_mm), (T, 3))
        _rotate(out, b["rot"], Rotation.from_rotvec(rotvec).as_matrix())
        out[:, b["vel"]] += rng.normal(0.0, VELOCITY_PER_MM * std_mm * 1e-3, (T, 3))
        out[:, b["angvel"]] += rng.normal(0.0, np.deg2rad(VELOCITY_PER_MM * ROTATION_DEG_PER_MM * std_mm), (T, 3))
    return out.astype(np.float32)


def kinematics_bias(kin: np.ndarray, columns: Sequence[str], magnitude_mm: float,
                    rng: np.random.Generator) -> np.ndarray:
    """A constant calibration offset per PSM, the same at every frame.

    Each arm's tooltip positions move by `magnitude_mm` mm in a direction drawn from `rng`, and its
    rotations are post-multiplied by a fixed rotation of ``ROTATION_DEG_PER_MM * magnitude_mm``
    degrees about an axis drawn from `rng`. Velocities are unchanged (a constant offset has none).
    """
    out = _check_kin(kin, columns)
    for b in psm_blocks(columns):
        direction, axis = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
        out[:, b["pos"]] += magnitude_mm * 1e-3 * direction
        angle = np.deg2rad(ROTATION_DEG_PER_MM * magnitude_mm)
        _rotate(out, b["rot"], Rotation.from_rotvec(angle * axis).as_matrix())
    return out.astype(np.float32)
