"""Rendering in a process beside the simulation: :class:`RemoteRenderer`, a drop-in :class:`Renderer`.

A :class:`RemoteRenderer` sends a :class:`RenderServer` (a child process) the compiled model once,
and then each snapshot's frame state, a few hundred numbers, batch by batch. The server keeps a
replica of the scene's visual state, sets each frame's state on it, recomputes the poses, renders
with a :class:`~sim.render.Renderer` of the same arguments (so in the same batches and tiles) and
sends the frames back. The frames are bit-identical to the ones the renderer would have made in
the caller's process (the tests check it), while the caller goes on simulating: on a machine
with a core to spare, simulation and rendering overlap instead of taking turns.

Why a process: the simulating thread holds the GIL most of the time, and a render thread beside
it waited for every hand-off (a bare render thread fell from 179 to 67 frames/s).

A frame's state is what its image depends on that changes during an episode (:data:`FRAME_STATE`):
the joint positions (and mocap poses), and the camera and light placements that per-frame
factors move (:func:`generators.nuisance.on_frame`). Everything else is in the compiled model, sent
when the renderer is made; anything else changed on the model after that is not seen.

The server is a fresh interpreter (``python -c``), not a ``multiprocessing`` process, which would
import the caller's main script again (and break scripts without an
``if __name__ == "__main__"`` guard). It ignores SIGINT (its parent decides what a Ctrl-C means)
and exits when its parent's end of the socket closes, so a parent killed outright leaves no
process behind (unless the parent had forked a child that still holds the socket). It writes
nothing to disk.

Examples
--------
>>> from sim.scene import SurgicalScene
>>> scene = SurgicalScene()
>>> with RemoteRenderer(scene, 64, 64) as r:
...     r.snapshot(); r.snapshot()
...     frames = r.collect()
>>> len(frames), frames[0]["rgb"].shape
(2, (64, 64, 3))
"""

from __future__ import annotations

import os
import pickle
import socket
import subprocess
import sys
import threading
import traceback
from multiprocessing import util
from collections.abc import Callable
from multiprocessing.connection import Connection
from types import SimpleNamespace

import mujoco
import numpy as np

from sim.render import MODALITIES, CameraView, Renderer
from sim.scene import SurgicalScene, refresh

#: What a frame's image depends on that may change during an episode: (``"data"`` or ``"model"``,
#: field). The server sets these on its replica, then recomputes the poses from them.
FRAME_STATE = (("data", "qpos"), ("data", "mocap_pos"), ("data", "mocap_quat"),
               ("model", "cam_pos"), ("model", "cam_quat"), ("model", "light_pos"), ("model", "light_dir"))


class ServerDied(RuntimeError):
    """The render server process exited (or was killed) with work outstanding."""


class RemoteRenderer(CameraView):
    """A :class:`~sim.render.Renderer` whose rendering runs in a :class:`RenderServer`.

    Same arguments as :class:`~sim.render.Renderer`, the same methods (:meth:`snapshot`,
    :meth:`collect`, :meth:`render`, :meth:`close`, and the camera model of
    :class:`~sim.render.CameraView`), and the same frames. A snapshot
    records the frame's :data:`FRAME_STATE`; ``collect(flush=False)`` returns the frames rendered
    so far without waiting, ``collect()`` waits for all of them.

    Parameters
    ----------
    scene, width, height, modalities, batch
        As for :class:`~sim.render.Renderer` (its arguments are checked here, at once).
    postprocess : callable, optional
        ``postprocess(frame, index) -> frame``, applied in the server to each frame (its index
        counted from this renderer's first) before it is sent back: per-frame work that can then
        overlap the caller's too. Must pickle by reference to a module the server can import (a
        module-level function or a partial of one; not one defined in a ``__main__`` script).
    server : RenderServer, optional
        Default: this process's (:func:`render_server`).
    """

    SEND = 8  # snapshots a request carries

    def __init__(self, scene: SurgicalScene, width: int, height: int,
                 modalities: tuple[str, ...] = MODALITIES, batch: int = 16,
                 postprocess: Callable[[dict[str, np.ndarray], int], dict[str, np.ndarray]] | None = None,
                 server: RenderServer | None = None):
        Renderer.check_args(scene, width, height, modalities, batch)
        self.scene, self.width, self.height = scene, int(width), int(height)
        self.modalities = tuple(mod for mod in MODALITIES if mod in modalities)
        self.server = server if server is not None else render_server()
        self._fields = [(getattr(scene, where), name) for where, name in FRAME_STATE]
        self._states: list[np.ndarray] = []
        self._done: list[dict[str, np.ndarray]] = []
        self._uncollected = 0  # snapshots whose frames collect() has not returned yet
        self._closed = False
        self._failed: str | None = None
        self.server.start(self, (scene.model, scene.camera_id, scene.config.max_render_size,
                                 self.width, self.height, self.modalities, int(batch), postprocess))

    def render(self) -> dict[str, np.ndarray]:
        """Render the current state now (and wait for it)."""
        if self._uncollected:
            raise RuntimeError("collect() the snapshotted frames before rendering a single one")
        self.snapshot()
        return self.collect()[0]

    def snapshot(self) -> None:
        """Keep the current frame state for the server (sent SEND snapshots at a time)."""
        self._check()
        self._states.append(np.concatenate([getattr(obj, name).ravel() for obj, name in self._fields]))
        self._uncollected += 1
        if len(self._states) >= self.SEND:
            self._send()

    def collect(self, flush: bool = True) -> list[dict[str, np.ndarray]]:
        """The frames rendered and not yet collected, in order; with `flush` (the default) every
        snapshot's, waiting for them (as :meth:`sim.render.Renderer.collect`)."""
        self._check()
        try:
            if flush:
                self._send()
                self.server.request(("flush",))
                self.server.wait()
            else:
                self.server.poll()
        except RuntimeError as e:  # the server failed this renderer's work: it stays failed
            self._failed = str(e)
            raise
        out, self._done = self._done, []
        self._uncollected -= len(out)
        return out

    def close(self) -> None:
        """Tell the server this renderer is done (it frees its GL resources); frames not collected are dropped."""
        if not self._closed:
            self._closed = True
            self._states.clear()
            self.server.stop(self)

    def _check(self) -> None:
        if self._closed:
            raise RuntimeError("the renderer is closed")
        if self._failed is not None:
            raise RuntimeError(f"{self._failed} (this renderer failed: make a new one)")
        if self.server.client is not self:
            raise RuntimeError("the render server now renders for another RemoteRenderer: make a new one")

    def _send(self) -> None:
        if self._states:
            states, self._states = np.stack(self._states), []
            try:
                self.server.request(("states", states))
            except RuntimeError as e:
                self._failed = str(e)
                raise

    def _receive(self, frames: list[dict[str, np.ndarray]]) -> None:
        if not self._closed:
            self._done.extend(frames)


class RenderServer:
    """A child process that renders for one :class:`RemoteRenderer` at a time (see the module notes).

    Requests go down a socket and each gets one reply, ``(error, frames)``; at most
    :attr:`IN_FLIGHT` are unanswered, so a caller that outruns the rendering waits for it. An
    error in the server is raised in the caller at its next request or collect, and the server
    drops that renderer's work. If the server dies, or an exception (a Ctrl-C) interrupts a
    request or a reply half way, the server is killed and marked broken; :func:`render_server`
    then starts a new one. One thread at a time may use a server (:func:`render_server` gives
    each thread its own).
    """

    IN_FLIGHT = 6  # requests unanswered: up to 48 snapshots (3 render batches) ahead of the rendering

    def __init__(self):
        parent, child = socket.socketpair()
        fd = child.fileno()
        code = (f"import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); import sys; "
                f"from multiprocessing.connection import Connection; c = Connection({fd}); "
                f"sys.path[:] = c.recv(); from sim.remote import _serve; _serve(c)")
        # -X faulthandler: a crash in native code prints the Python stack it happened under.
        self._proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-c", code], pass_fds=(fd,),
                                      stdin=subprocess.DEVNULL)
        child.close()
        self._conn = Connection(parent.detach())
        self.pid = os.getpid()  # the parent's
        self.client: RemoteRenderer | None = None
        self.broken = False
        self._outstanding = 0
        self._error: str | None = None
        # At exit, before multiprocessing's own clean-up (atexit does not run in pool workers); a
        # static callback, so that a server given up on can be freed before then.
        self._finalizer = util.Finalize(self, RenderServer._stop_process, args=(self._proc, self._conn, self.pid),
                                        exitpriority=10)
        self._send(list(sys.path))

    @property
    def alive(self) -> bool:
        return not self.broken and self._proc.poll() is None

    def start(self, client: RemoteRenderer, args: tuple) -> None:
        """Make `client`'s renderer in the server (the one before it is stopped first)."""
        if self.client is not None:
            self.stop(self.client)
        self.client, self._error = client, None
        self.request(("renderer", *args))

    def stop(self, client: RemoteRenderer) -> None:
        """Free `client`'s renderer in the server; its frames not yet received are dropped."""
        if client is not self.client:
            return
        self.client = None
        if self.broken:
            return
        try:
            self.request(("close",), check=False)
            self.wait(check=False)
        except RuntimeError:  # the server is gone: nothing is left to free
            pass
        self._error = None

    def request(self, msg: tuple, check: bool = True) -> None:
        """Send a request once fewer than :attr:`IN_FLIGHT` are unanswered."""
        while self._outstanding >= self.IN_FLIGHT:
            self._reply()
        if check:
            self._raise()
        self._send(msg)
        self._outstanding += 1

    def poll(self) -> None:
        """Take the replies that have arrived, without waiting."""
        while self._outstanding and not self.broken and self._conn.poll():
            self._reply()
        self._raise()

    def wait(self, check: bool = True) -> None:
        """Take every reply (waiting for them)."""
        while self._outstanding:
            self._reply()
        if check:
            self._raise()

    def shutdown(self) -> None:
        """Stop the server process (now, rather than at exit)."""
        self.broken = True
        self._finalizer()

    @staticmethod
    def _stop_process(proc: subprocess.Popen, conn: Connection, pid: int) -> None:
        if os.getpid() != pid:  # a fork of the parent: the server is not ours
            return
        try:
            if proc.poll() is None:
                conn.send(("exit",))
                proc.wait(5)
        except (OSError, ValueError, subprocess.TimeoutExpired):
            pass
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        conn.close()

    def _send(self, msg) -> None:
        if self.broken:
            self._died()
        try:
            self._conn.send(msg)
        except OSError:
            self._died()
        except BaseException:  # interrupted half way: the stream is unusable
            self.shutdown()
            raise

    def _reply(self) -> None:
        if self.broken:
            self._died()
        try:
            error, frames = self._conn.recv()
        except (EOFError, OSError):
            self._died()
        except BaseException:
            self.shutdown()
            raise
        self._outstanding -= 1
        if error is not None and self._error is None:
            self._error = error
        if frames and self.client is not None:
            self.client._receive(frames)

    def _died(self):
        code = self._proc.poll()
        self._outstanding = 0
        self.shutdown()
        raise ServerDied(f"the render server process exited (code {code if code is not None else self._proc.returncode}); "
                         f"the next RemoteRenderer starts a new one") from None

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise RuntimeError(f"render server: {error}")


class _Replica:
    """The visual state of a scene, as a :class:`~sim.render.Renderer` reads it."""

    def __init__(self, model: mujoco.MjModel, camera_id: int, max_render_size: int):
        self.model, self.data, self.camera_id = model, mujoco.MjData(model), camera_id
        self.config = SimpleNamespace(max_render_size=max_render_size)
        self.setters, start = [], 0
        for where, name in FRAME_STATE:
            arr = getattr(getattr(self, where), name)
            self.setters.append((arr, start, start + arr.size))
            start += arr.size

    def set(self, state: np.ndarray) -> None:
        """Take a frame's state and recompute the poses rendering reads, as the trial's
        ``SurgicalScene.refresh`` and ``nuisance.on_frame`` (``mj_camlight``) did for it."""
        for arr, a, b in self.setters:
            arr.flat[:] = state[a:b]
        refresh(self.model, self.data)


def _serve(conn: Connection) -> None:
    """The server process: for each renderer in turn, frame states in, frames out."""
    renderer: Renderer | None = None
    replica: _Replica | None = None
    postprocess, index = None, 0
    while True:
        try:
            raw = conn.recv_bytes()
        except (EOFError, OSError):  # the parent is gone
            break
        error, frames, kind = None, [], None
        try:
            msg = pickle.loads(raw)
            kind = msg[0]
            if kind == "exit":
                break
            if kind in ("renderer", "close") and renderer is not None:
                renderer.close()
                renderer = None
            if kind == "renderer":
                model, cid, max_size, w, h, modalities, batch, postprocess = msg[1:]
                replica = _Replica(model, cid, max_size)
                renderer = Renderer(replica, w, h, modalities=modalities, batch=batch)
                index = 0
            elif kind == "states" and renderer is not None:  # after an error the rest is dropped
                for state in msg[1]:
                    replica.set(state)
                    renderer.snapshot()
                frames = renderer.collect(flush=False)
            elif kind == "flush" and renderer is not None:
                frames = renderer.collect(flush=True)
            if postprocess is not None:
                frames = [postprocess(f, index + k) for k, f in enumerate(frames)]
            index += len(frames)
        except Exception as exc:
            if renderer is not None:
                renderer.close()
            renderer, frames = None, []
            error = "".join(traceback.format_exception_only(exc)).strip().splitlines()[-1]
        try:
            conn.send((error, frames))
        except OSError:  # the parent is gone
            break
    if renderer is not None:
        renderer.close()


_SERVERS = threading.local()  # .server: this thread's RenderServer


def render_server() -> RenderServer:
    """This thread's render server: started on first use, and again if it has died or broken."""
    server = getattr(_SERVERS, "server", None)
    if server is None or server.pid != os.getpid() or not server.alive:
        server = _SERVERS.server = RenderServer()
    return server


def shutdown() -> None:
    """Stop this thread's render server now, if it has one (else it stops at exit)."""
    server = getattr(_SERVERS, "server", None)
    if server is not None and server.pid == os.getpid():
        server.shutdown()
        _SERVERS.server = None
