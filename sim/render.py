"""Off-screen rendering of the endoscope view: RGB, segmentation masks, metric depth.

One :class:`Renderer` wraps one ``mujoco.Renderer`` (one OpenGL context); create it once per
process, after the process starts (worker processes must not inherit a context). The backend
is chosen by ``MUJOCO_GL`` (default here: ``egl``; Mesa's llvmpipe on a CPU-only machine).

Camera conventions (as written to datasets):

- ``camera_K`` (3, 3): pinhole intrinsics in pixels, OpenCV convention, pixel centres at
  integer coordinates, so the optical axis hits ``((W-1)/2, (H-1)/2)``.
- ``camera_T_world`` (4, 4): world -> camera, OpenCV axes (x right, y down, z forward).

A world point ``p`` lands at ``(u, v) = (K @ (T @ [p, 1])[:3]) / z``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from sim.scene import PSMS, SurgicalScene  # noqa: E402

#: Segmentation class ids (uint8) written in masks.
MASK_CLASSES = {0: "background", 1: "tissue", 2: "psm_left", 3: "psm_right", 4: "needle", 5: "thread"}
MODALITIES = ("rgb", "mask", "depth")

_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: comparing arrays with the enum is elementwise Python

# MuJoCo camera axes (x right, y up, looking along -z) -> OpenCV axes (x right, y down, z forward).
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def geom_classes(scene: SurgicalScene) -> np.ndarray:
    """Class id (uint8) of every geom of the scene's model, shape (ngeom,)."""
    m = scene.model
    out = np.zeros(m.ngeom, np.uint8)
    for g in range(m.ngeom):
        body = m.geom_bodyid[g]
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body) or ""
        root = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.body_rootid[body]) or ""
        if name.startswith("thread_"):
            out[g] = 5
        elif name == "needle":
            out[g] = 4
        elif name == "tissue":
            out[g] = 1
        elif root.startswith(PSMS[0] + "/"):
            out[g] = 2
        elif root.startswith(PSMS[1] + "/"):
            out[g] = 3
    return out


class Renderer:
    """Render the endoscope camera of a :class:`~sim.scene.SurgicalScene`.

    Parameters
    ----------
    scene : SurgicalScene
    width, height : int
        Image size in pixels (at most ``scene.config.max_render_size``).
    modalities : tuple of str
        Any of ``"rgb"``, ``"mask"``, ``"depth"``; the passes not asked for are not rendered.

    Examples
    --------
    >>> from sim.scene import SurgicalScene
    >>> r = Renderer(SurgicalScene(), 64, 64)
    >>> f = r.render()
    >>> f["rgb"].shape, f["mask"].dtype, f["depth"].dtype
    ((64, 64, 3), dtype('uint8'), dtype('float32'))
    """

    def __init__(self, scene: SurgicalScene, width: int, height: int,
                 modalities: tuple[str, ...] = MODALITIES):
        limit = scene.config.max_render_size
        if not (0 < width <= limit and 0 < height <= limit):
            raise ValueError(f"image size {width}x{height} outside 1..{limit}: "
                             f"raise SceneConfig.max_render_size or render smaller")
        unknown = set(modalities) - set(MODALITIES)
        if unknown:
            raise ValueError(f"unknown modalities {sorted(unknown)}; choose from {MODALITIES}")
        self.scene, self.width, self.height = scene, int(width), int(height)
        self.modalities = tuple(m for m in MODALITIES if m in modalities)
        self._gl = mujoco.Renderer(scene.model, self.height, self.width)
        lut = np.zeros(scene.model.ngeom + 1, np.uint8)
        lut[1:] = geom_classes(scene)
        self._lut = lut  # index: geom id + 1 (0 = no geom)

    def close(self) -> None:
        self._gl.close()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- camera ----------------------------------------------------------------------------------
    def camera_K(self) -> np.ndarray:
        """Pinhole intrinsics (3, 3), pixels; fx = fy (MuJoCo renders square pixels)."""
        fovy = np.deg2rad(self.scene.model.cam_fovy[self.scene.camera_id])
        f = 0.5 * self.height / np.tan(0.5 * fovy)
        return np.array([[f, 0.0, (self.width - 1) / 2], [0.0, f, (self.height - 1) / 2], [0.0, 0.0, 1.0]])

    def camera_T_world(self) -> np.ndarray:
        """World -> camera transform (4, 4), OpenCV axes, at the data's current state."""
        d, cid = self.scene.data, self.scene.camera_id
        R_wc = d.cam_xmat[cid].reshape(3, 3) @ _MJ_TO_CV   # camera axes in world (columns)
        T = np.eye(4)
        T[:3, :3] = R_wc.T
        T[:3, 3] = -R_wc.T @ d.cam_xpos[cid]
        return T

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) to pixels (N, 2); also returns camera-frame depth z (N,)."""
        T, K = self.camera_T_world(), self.camera_K()
        pc = np.asarray(points, float) @ T[:3, :3].T + T[:3, 3]
        uvw = pc @ K.T
        return uvw[:, :2] / uvw[:, 2:3], pc[:, 2]

    # -- rendering -------------------------------------------------------------------------------
    def render(self) -> dict[str, np.ndarray]:
        """Render the current state.

        Returns
        -------
        dict
            ``rgb`` (H, W, 3) uint8, ``mask`` (H, W) uint8 class ids (:data:`MASK_CLASSES`),
            ``depth`` (H, W) float32 metres along the optical axis (camera z); only the
            modalities this renderer was built for.
        """
        gl = self._gl
        gl.update_scene(self.scene.data, camera=self.scene.camera_id)
        out: dict[str, np.ndarray] = {}
        if "rgb" in self.modalities:
            out["rgb"] = gl.render()
        if "mask" in self.modalities:
            gl.enable_segmentation_rendering()
            seg = gl.render()
            gl.disable_segmentation_rendering()
            ids = seg[..., 0] + 1
            ids[seg[..., 1] != _GEOM] = 0
            out["mask"] = self._lut.take(ids)
        if "depth" in self.modalities:
            gl.enable_depth_rendering()
            out["depth"] = gl.render().astype(np.float32, copy=False)
            gl.disable_depth_rendering()
        return out
