"""Rendering in a process beside the simulation: :class:`RemoteRenderer`, a drop-in :class:`Renderer`.

A :class:`RemoteRenderer` sends a :class:`RenderServer` (a child process) the compiled model once,
and then each snapshot's frame state, a few hundred numbers, batch by batch. The server keeps a
replica of the scene's visual state, sets each frame's state on it, recomputes the poses, renders
with a :class:`~sim.render.Renderer` of the same arguments (so in the same batches and tiles) and
sends the frames back. The frames are bit-identical to the ones the renderer would have made in
the caller's process (the tests check it), while the caller goes on simulating: on a machine
with a core to spare, simulation and rendering overlap instead of taking turns. Several renderers
may share a server, which answers their requests in order; with a `sink`, a renderer's frames
reach the caller as they arrive, so its last ones can render while the caller, done with its
snapshots, goes on (dataset generation starts the next episode's trial then, with the next
renderer).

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

import collections
import itertools
import os
import pickle
import queue
import socket
import subprocess
import sys
import threading
import traceback
from collections.abc import Callable
from multiprocessing import util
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
    :class:`~sim.render.CameraView`), and the same frames. A snapshot records the frame's
    :data:`FRAME_STATE`; ``collect(flush=False)`` returns the frames rendered so far without
    waiting, ``collect()`` waits for all of them. Several renderers may share a server, their
    work interleaved: each gets its own frames.

    With a `sink`, frames go there instead, in order, as they arrive (during any call that talks
    to the server, this renderer's or another's): :meth:`collect` returns nothing and never waits
    (``collect()`` sends the last snapshots on), :meth:`close` ends the snapshots but not the
    delivery, and :meth:`join` waits for the last frame. The caller may so start on other work,
    a next episode with a next renderer, while this one's last frames render.

    Parameters
    ----------
    scene, width, height, modalities, batch
        As for :class:`~sim.render.Renderer` (its arguments are checked here, at once).
    postprocess : callable, optional
        ``postprocess(frame, index) -> frame``, applied in the server to each frame (its index
        counted from this renderer's first) before it is sent back: per-frame work that can then
        overlap the caller's too. Must pickle by reference to a module the server can import (a
        module-level function or a partial of one; not one defined in a ``__main__`` script).
    sink : callable, optional
        ``sink(frames)`` takes the frames as they arrive (see above). An exception it raises
        fails this renderer (raised by its next call or :meth:`join`), not the call it came in.
    server : RenderServer, optional
        Default: this thread's (:func:`render_server`).

    Examples
    --------
    >>> from sim.scene import SurgicalScene
    >>> got = []
    >>> r = RemoteRenderer(SurgicalScene(), 32, 32, sink=got.extend)
    >>> r.snapshot(); r.collect(); r.close()   # nothing waits
    []
    >>> r.join(); len(got)
    1
    """

    SEND = 8  # snapshots a request carries
    _ids = itertools.count()

    def __init__(self, scene: SurgicalScene, width: int, height: int,
                 modalities: tuple[str, ...] = MODALITIES, batch: int = 16,
                 postprocess: Callable[[dict[str, np.ndarray], int], dict[str, np.ndarray]] | None = None,
                 sink: Callable[[list[dict[str, np.ndarray]]], None] | None = None,
                 server: RenderServer | None = None):
        Renderer.check_args(scene, width, height, modalities, batch)
        self.scene, self.width, self.height = scene, int(width), int(height)
        self.modalities = tuple(mod for mod in MODALITIES if mod in modalities)
        self.server = server if server is not None else render_server()
        self.id = next(self._ids)
        self.sink = sink
        self._fields = [(getattr(scene, where), name) for where, name in FRAME_STATE]
        self._states: list[np.ndarray] = []
        self._done: list[dict[str, np.ndarray]] = []
        self._uncollected = 0  # snapshots whose frames collect() has not returned yet
        self.outstanding = 0  # this renderer's requests the server has not answered yet
        self._closed = False
        self._failed: RuntimeError | None = None  # why this renderer failed (a ServerDied if its server did)
        self._request(("renderer", scene.model, scene.camera_id, scene.config.max_render_size,
                       self.width, self.height, self.modalities, int(batch), postprocess))

    def render(self) -> dict[str, np.ndarray]:
        """Render the current state now (and wait for it)."""
        if self.sink is not None:
            raise RuntimeError("this renderer sends its frames to its sink: render() needs one without a sink")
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
        snapshot's, waiting for them (as :meth:`sim.render.Renderer.collect`). With a sink: sends
        the last snapshots on (with `flush`) and returns ``[]`` at once."""
        self._check()
        if flush:
            self._send()
            self._request(("flush",))
            if self.sink is None:
                self.join()
        else:
            self.server.poll()
            self._check()
        out, self._done = self._done, []
        self._uncollected -= len(out)
        return out

    def join(self) -> None:
        """Wait until the server has answered every request of this renderer (with a sink: until
        the frames of every snapshot sent have reached it); raise its failure if it failed."""
        if self._failed is None:
            self.server.wait(self)
        self._check(closed_ok=True)

    def close(self) -> None:
        """No more snapshots; the server frees this renderer's GL resources after the work sent.
        Snapshots not yet sent (since the last :meth:`collect`) are dropped, and so are frames not yet
        received, unless there is a sink: those go on to it (:meth:`join` waits for them)."""
        if not self._closed:
            self._closed = True
            self._states.clear()
            if not self.server.broken:
                self._request(("close",), check=False)

    def _check(self, closed_ok: bool = False) -> None:
        if self._closed and not closed_ok:
            raise RuntimeError("the renderer is closed")
        if self._failed is not None:
            raise type(self._failed)(f"{self._failed} (this renderer failed: make a new one)")

    def _request(self, msg: tuple, check: bool = True) -> None:
        if check:
            self._check()
        try:
            self.server.request(self, msg)
        except ServerDied as e:
            self._failed = e
            raise

    def _send(self) -> None:
        if self._states:
            states, self._states = np.stack(self._states), []
            self._request(("states", states))

    def _receive(self, error: str | None, frames: list[dict[str, np.ndarray]]) -> None:
        """A reply from the server: its error fails this renderer; its frames are kept, or sunk."""
        if error is not None and self._failed is None:
            self._failed = RuntimeError(f"render server: {error}")
        if not frames or self._failed is not None:
            return
        if self.sink is not None:
            try:
                self.sink(frames)
            except Exception as exc:  # raised by this renderer's next call, not the one it came in
                self._failed = RuntimeError(f"the frame sink raised {type(exc).__name__}: {exc}")
        elif not self._closed:
            self._done.extend(frames)


class RenderServer:
    """A child process that renders for :class:`RemoteRenderer` s (see the module notes).

    Requests go down a socket and each gets one reply, ``(renderer id, error, frames)``, in order;
    at most :attr:`IN_FLIGHT` are unanswered, so a caller that outruns the rendering waits for it.
    Each reply goes to the renderer that made the request. An error in the server fails that
    renderer only (the server drops its work and goes on). If the server dies, or an exception (a
    Ctrl-C) interrupts a request or a reply half way, the server is killed and marked broken: every
    renderer it served raises :class:`ServerDied`, and :func:`render_server` starts a new one. One
    thread at a time may use a server (:func:`render_server` gives each thread its own).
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
        self.broken = False
        # The renderer of each unanswered request, oldest first: replies come in request order (a
        # reply's id is None when the server could not read the request, so the order routes it).
        self._waiting: collections.deque[RemoteRenderer] = collections.deque()
        # At exit, before multiprocessing's own clean-up (atexit does not run in pool workers); a
        # static callback, so that a server given up on can be freed before then.
        self._finalizer = util.Finalize(self, RenderServer._stop_process, args=(self._proc, self._conn, self.pid),
                                        exitpriority=10)
        self._send(list(sys.path))

    @property
    def alive(self) -> bool:
        return not self.broken and self._proc.poll() is None

    def request(self, client: RemoteRenderer, msg: tuple) -> None:
        """Send `client`'s request (``(kind, ...)``) once fewer than :attr:`IN_FLIGHT` are unanswered."""
        while len(self._waiting) >= self.IN_FLIGHT:
            self._reply()
        self._send((msg[0], client.id, *msg[1:]))
        client.outstanding += 1
        self._waiting.append(client)

    def poll(self) -> None:
        """Take the replies that have arrived, without waiting."""
        while self._waiting and not self.broken and self._conn.poll():
            self._reply()

    def wait(self, client: RemoteRenderer | None = None) -> None:
        """Take replies until `client`'s requests (default: every request) are answered."""
        while client.outstanding if client is not None else self._waiting:
            self._reply()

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
            rid, error, frames = self._conn.recv()
        except (EOFError, OSError):
            self._died()
        except BaseException:
            self.shutdown()
            raise
        client = self._waiting.popleft()
        client.outstanding -= 1
        if rid is not None and rid != client.id:  # cannot happen unless the stream is corrupt
            self.shutdown()
            raise RuntimeError(f"render server replied for renderer {rid}, expected {client.id}: stopped")
        client._receive(error, frames)

    def _died(self):
        code = self._proc.poll()
        died = ServerDied(f"the render server process exited (code {code if code is not None else self._proc.returncode}); "
                          f"the next RemoteRenderer starts a new one")
        for client in self._waiting:  # their frames will not come
            client.outstanding = 0
            client._failed = client._failed or died
        self._waiting.clear()
        self.shutdown()
        raise died from None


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
    """The server process: frame states in, frames out, for each renderer by its id."""
    renderers: dict[int, list] = {}  # id -> [replica, Renderer, postprocess, frames sent so far]
    # Requests are read on a thread of their own: a caller sending a large one (a new renderer's
    # model) while this process sends it frames must not wait for it to read them (both would wait).
    requests: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=_read_requests, args=(conn, requests), daemon=True).start()
    while True:
        raw = requests.get()
        if raw is None:  # the parent is gone
            break
        error, frames, rid = None, [], None
        try:
            msg = pickle.loads(raw)
            kind = msg[0]
            if kind == "exit":
                break
            rid = msg[1]
            if kind == "renderer":
                model, cid, max_size, w, h, modalities, batch, postprocess = msg[2:]
                replica = _Replica(model, cid, max_size)
                renderers[rid] = [replica, Renderer(replica, w, h, modalities=modalities, batch=batch), postprocess, 0]
            elif kind == "close" and rid in renderers:
                renderers.pop(rid)[1].close()
            elif rid in renderers:  # "states" or "flush"; after an error the renderer's work is dropped
                entry = renderers[rid]
                replica, renderer, postprocess, index = entry
                if kind == "states":
                    for state in msg[2]:
                        replica.set(state)
                        renderer.snapshot()
                frames = renderer.collect(flush=kind == "flush")
                if postprocess is not None:
                    frames = [postprocess(f, index + k) for k, f in enumerate(frames)]
                entry[3] += len(frames)
        except Exception as exc:
            if rid in renderers:
                renderers.pop(rid)[1].close()
            frames = []
            error = "".join(traceback.format_exception_only(exc)).strip().splitlines()[-1]
        try:
            conn.send((rid, error, frames))
        except OSError:  # the parent is gone
            break
    for entry in renderers.values():
        entry[1].close()


def _read_requests(conn: Connection, requests: queue.SimpleQueue) -> None:
    while True:
        try:
            requests.put(conn.recv_bytes())
        except (EOFError, OSError):
            requests.put(None)
            return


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
