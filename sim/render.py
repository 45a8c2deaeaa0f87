"""Off-screen rendering of the endoscope view: RGB, segmentation masks, metric depth.

A :class:`Renderer` holds one MuJoCo rendering context (the model's meshes, textures and an
off-screen framebuffer) for one scene; the OpenGL context under it is made once per thread and
process and shared by every Renderer made there, so a worker that renders episode after episode
sets up OpenGL once. The backend is chosen by ``MUJOCO_GL`` (default here: ``egl``; Mesa's
llvmpipe on a CPU-only machine).

Camera conventions (as written to datasets):

- ``camera_K`` (3, 3): pinhole intrinsics in pixels, OpenCV convention, pixel centres at
  integer coordinates, so the optical axis hits ``((W-1)/2, (H-1)/2)``.
- ``camera_T_world`` (4, 4): world -> camera, OpenCV axes (x right, y down, z forward).

A world point ``p`` lands at ``(u, v) = (K @ (T @ [p, 1])[:3]) / z``.
"""

from __future__ import annotations

import os
import threading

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


_GL = threading.local()  # .contexts {(width, height): GLContext} of this thread, .pid their process
_FORKED: list[dict] = []
_OFFSAMPLES_LOCK = threading.Lock()  # held while a model's offsamples is read for, or set for, a context


def _gl_context(width: int, height: int) -> mujoco.GLContext:
    """This thread's OpenGL context for off-screen buffers of `width` x `height`, made current.

    Made on first use and kept for the life of the thread: a fresh context costs llvmpipe about
    75 ms of set-up (shader compilation) before its first frame, once per episode otherwise. A
    context inherited through ``fork`` is never used (the child makes its own).
    """
    if getattr(_GL, "pid", None) != os.getpid():
        if hasattr(_GL, "contexts"):
            _FORKED.append(_GL.contexts)  # the parent's: keep them referenced, never free them here
        _GL.contexts, _GL.pid = {}, os.getpid()
    gl = _GL.contexts.get((width, height))
    if gl is None:
        gl = _GL.contexts[(width, height)] = mujoco.GLContext(width, height)
    gl.make_current()
    return gl


class CameraView:
    """What every renderer of a scene's endoscope camera shares: its camera model, and closing on
    leaving a ``with`` block. Subclasses set ``scene``, ``width``, ``height`` and define ``close``."""

    scene: SurgicalScene
    width: int
    height: int

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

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


class Renderer(CameraView):
    """Render the endoscope camera of a :class:`~sim.scene.SurgicalScene`.

    Frames can be rendered one at a time (:meth:`render`) or in batches (:meth:`snapshot` the
    current state, :meth:`collect` the frames): a batch renders up to `batch` snapshots side by
    side in the off-screen framebuffer and reads each pass back once. On llvmpipe most of a small
    frame's cost is fixed per pass (the read-back waits for the rasteriser), so a batch of 16 takes
    about a third off a 64 px frame and little at 256 px (see ``benchmarks/``). A tile differs from
    a lone render only at a few anti-aliased edge pixels. A snapshot keeps the whole visual state
    (geoms, camera, lights), so the scene may move on before the batch renders. RGB is drawn with
    the model's multisampling (``offsamples``); mask and depth come from one segmentation pass into
    a framebuffer without it, bit-identical to ``mujoco.Renderer``'s segmentation and depth.

    Parameters
    ----------
    scene : SurgicalScene
        Or anything with its ``model``, ``data``, ``camera_id`` and ``config.max_render_size`` (a
        replica of a scene's visual state, as :mod:`sim.remote` renders in another process).
    width, height : int
        Image size in pixels (at most ``scene.config.max_render_size``).
    modalities : tuple of str
        Any of ``"rgb"``, ``"mask"``, ``"depth"``; the passes not asked for are not rendered.
    batch : int
        Most snapshots rendered together (fewer where the framebuffer holds fewer tiles).

    Examples
    --------
    >>> r = Renderer(SurgicalScene(), 64, 64)
    >>> f = r.render()
    >>> f["rgb"].shape, f["mask"].dtype, f["depth"].dtype
    ((64, 64, 3), dtype('uint8'), dtype('float32'))
    >>> r.snapshot(); r.snapshot()
    >>> frames = r.collect()
    >>> len(frames), frames[1]["mask"].shape
    (2, (64, 64))
    """

    def __init__(self, scene: SurgicalScene, width: int, height: int,
                 modalities: tuple[str, ...] = MODALITIES, batch: int = 16):
        self.check_args(scene, width, height, modalities, batch)
        m = scene.model
        self.scene, self.width, self.height = scene, int(width), int(height)
        self.modalities = tuple(mod for mod in MODALITIES if mod in modalities)
        buf_w, buf_h = int(m.vis.global_.offwidth), int(m.vis.global_.offheight)
        self._cols = buf_w // self.width
        self.batch = int(min(batch, self._cols * (buf_h // self.height)))
        self._gl = _gl_context(buf_w, buf_h)
        # Two MuJoCo contexts: RGB into the model's multisampled framebuffer; the segmentation pass
        # (ids drawn with multisampling off, so every sample of a pixel is the same) into a plain
        # one, which spares it the 4x-sample fill and the resolve before the read-back.
        self._ctx = self._seg_ctx = None
        if "rgb" in self.modalities:
            with _OFFSAMPLES_LOCK:
                self._ctx = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        if "mask" in self.modalities or "depth" in self.modalities:
            with _OFFSAMPLES_LOCK:  # the model may be shared with renderers being made on other threads
                samples = m.vis.quality.offsamples
                m.vis.quality.offsamples = 0
                try:
                    self._seg_ctx = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
                finally:
                    m.vis.quality.offsamples = samples
            self._seg_ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = scene.camera_id
        self._slots = [mujoco.MjvScene(m, maxgeom=max(1000, 4 * m.ngeom)) for _ in range(self.batch)]
        self._pending = 0
        self._done: list[dict[str, np.ndarray]] = []
        self._classes = geom_classes(scene)
        near, far = np.float32(m.vis.map.znear * m.stat.extent), np.float32(m.vis.map.zfar * m.stat.extent)
        # Reverse-Z depth buffer -> metres along the optical axis, as mujoco.Renderer converts it.
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        self._depth_cd = (np.float32(-0.5) * c - np.float32(0.5), np.float32(-0.5) * d)

    @staticmethod
    def check_args(scene: SurgicalScene, width: int, height: int, modalities: tuple[str, ...], batch: int) -> None:
        """Raise ValueError, naming the fix, unless a Renderer of these arguments can be made."""
        limit = scene.config.max_render_size
        if not (0 < width <= limit and 0 < height <= limit):
            raise ValueError(f"image size {width}x{height} outside 1..{limit}: "
                             f"raise SceneConfig.max_render_size or render smaller")
        unknown = set(modalities) - set(MODALITIES)
        if unknown:
            raise ValueError(f"unknown modalities {sorted(unknown)}; choose from {MODALITIES}")
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")

    _ctx: mujoco.MjrContext | None = None  # so that close() is safe if __init__ failed early
    _seg_ctx: mujoco.MjrContext | None = None
    _closed = False

    def close(self) -> None:
        """Free this renderer's GL resources (the thread's OpenGL context stays, for the next one)."""
        contexts = [c for c in (self._ctx, self._seg_ctx) if c is not None]
        self._ctx = self._seg_ctx = None
        self._closed = True
        if contexts:
            self._gl.make_current()
            for c in contexts:
                c.free()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # at interpreter exit EGL may already be gone; the OS frees it all then
            pass

    # -- rendering -------------------------------------------------------------------------------
    def render(self) -> dict[str, np.ndarray]:
        """Render the current state now.

        Returns
        -------
        dict
            ``rgb`` (H, W, 3) uint8, ``mask`` (H, W) uint8 class ids (:data:`MASK_CLASSES`),
            ``depth`` (H, W) float32 metres along the optical axis (camera z); only the
            modalities this renderer was built for.
        """
        if self._pending or self._done:
            raise RuntimeError("collect() the snapshotted frames before rendering a single one")
        self.snapshot()
        return self.collect()[0]

    def snapshot(self) -> None:
        """Keep the current visual state for the next batch (rendered when the batch is full)."""
        if self._closed:
            raise RuntimeError("the renderer is closed")
        mujoco.mjv_updateScene(self.scene.model, self.scene.data, self._option, None, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self._slots[self._pending])
        self._pending += 1
        if self._pending == self.batch:
            self._render_pending()

    def collect(self, flush: bool = True) -> list[dict[str, np.ndarray]]:
        """The frames snapshotted and not yet collected, in order (as :meth:`render` returns them).

        With ``flush=False`` only those of full batches already rendered; the rest stay pending.
        """
        if flush and self._pending:
            self._render_pending()
        out, self._done = self._done, []
        return out

    def _render_pending(self) -> None:
        n, w, h, cols = self._pending, self.width, self.height, self._cols
        rows = -(-n // cols)
        W, H = min(n, cols) * w, rows * h
        tiles = [mujoco.MjrRect((k % cols) * w, (rows - 1 - k // cols) * h, w, h) for k in range(n)]
        whole = mujoco.MjrRect(0, 0, W, H)
        frames: list[dict[str, np.ndarray]] = [{} for _ in range(n)]

        def draw(segment: bool, ctx: mujoco.MjrContext) -> None:
            for k in range(n):
                flags = self._slots[k].flags
                flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segment
                flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segment
                mujoco.mjr_render(tiles[k], self._slots[k], ctx)

        def tile(img: np.ndarray, k: int) -> np.ndarray:  # img already flipped to top-down rows
            r, c = divmod(k, cols)
            return img[r * h:(r + 1) * h, c * w:(c + 1) * w]

        self._gl.make_current()
        if "rgb" in self.modalities:
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
            draw(segment=False, ctx=self._ctx)
            buf = np.empty((H, W, 3), np.uint8)
            mujoco.mjr_readPixels(buf, None, whole, self._ctx)
            buf = np.flipud(buf)
            for k in range(n):
                frames[k]["rgb"] = np.ascontiguousarray(tile(buf, k))
        if "mask" in self.modalities or "depth" in self.modalities:
            # One segmentation pass gives both: its colours are geom ids, and its depth buffer is
            # the one mujoco.Renderer reads depth from (ids, not shading, so more precise far away).
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._seg_ctx)
            draw(segment=True, ctx=self._seg_ctx)
            seg = np.empty((H, W, 3), np.uint8) if "mask" in self.modalities else None
            zbuf = np.empty((H, W), np.float32) if "depth" in self.modalities else None
            mujoco.mjr_readPixels(seg, zbuf, whole, self._seg_ctx)
            if seg is not None:
                seg = np.flipud(seg)
                for k in range(n):
                    frames[k]["mask"] = self._classify(tile(seg, k), self._slots[k])
            if zbuf is not None:
                c, d = self._depth_cd
                depth = (d / (np.flipud(zbuf).astype(np.float64) + c)).astype(np.float32)
                for k in range(n):
                    frames[k]["depth"] = np.ascontiguousarray(tile(depth, k))
        self._done.extend(frames)
        self._pending = 0

    def _classify(self, seg_rgb: np.ndarray, scn: mujoco.MjvScene) -> np.ndarray:
        """Class ids (H, W) uint8 from a segmentation tile: colour -> scene geom -> model geom -> class."""
        segid = seg_rgb[..., 0].astype(np.int32) | (seg_rgb[..., 1].astype(np.int32) << 8) \
            | (seg_rgb[..., 2].astype(np.int32) << 16)  # 0 = background, else scene geom segid + 1
        lut = np.zeros(scn.ngeom + 1, np.uint8)
        for g in scn.geoms[:scn.ngeom]:
            if g.segid >= 0 and g.objtype == _GEOM:
                lut[g.segid + 1] = self._classes[g.objid]
        return lut.take(np.minimum(segid, scn.ngeom))
