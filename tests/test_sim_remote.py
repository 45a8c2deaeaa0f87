"""Rendering in a server process: the same frames as in-process, errors and deaths surface, no orphans."""

import operator
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from sim.remote import RemoteRenderer, RenderServer, render_server
from sim.render import Renderer
from sim.scene import SurgicalScene

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _moves(scene, n):
    """n frame states: the physics runs on, and the camera and a light move as per-frame factors do."""
    m, cid = scene.model, scene.camera_id
    for i in range(n):
        scene.step(7)
        m.cam_pos[cid] += (0.0005, -0.0003, 0.0002)
        m.light_dir[0] = (0.1 * np.sin(i), 0.1 * np.cos(i), -1.0)
        scene.refresh()
        yield i


def test_remote_frames_are_bit_identical_to_in_process_ones_in_the_same_batches():
    """21 snapshots (a full batch of 16, then 5 on collect) of a moving scene, camera and light:
    the server's frames equal a Renderer's byte for byte, and its cameras are computed alike; the
    postprocess runs on each frame in the server, with the frame's index."""
    a, b = SurgicalScene(), SurgicalScene()
    with Renderer(a, 64, 48) as local, RemoteRenderer(b, 64, 48, postprocess=_tag_index) as remote:
        for _ in zip(_moves(a, 21), _moves(b, 21)):
            local.snapshot()
            remote.snapshot()
            np.testing.assert_array_equal(local.camera_T_world(), remote.camera_T_world())
        got = remote.collect(flush=False) + remote.collect()
        want = local.collect()
        np.testing.assert_array_equal(remote.camera_K(), local.camera_K())
        assert remote.collect() == []
        single = remote.render()
    assert len(got) == len(want) == 21
    for k, (g, w) in enumerate(zip(got, want)):
        assert g.pop("index") == k
        assert sorted(g) == sorted(w)
        for key in w:
            assert g[key].tobytes() == w[key].tobytes(), (k, key)
    assert single["index"] == 21 and single["rgb"].shape == (48, 64, 3)


def _tag_index(frame, index):  # a module-level postprocess (it must pickle into the server)
    return {**frame, "index": index}


def test_an_error_in_the_server_is_raised_here_and_the_server_goes_on():
    """The renderer that failed stays failed; the server serves the others, one made before the
    failure included."""
    scene = SurgicalScene()
    before = RemoteRenderer(scene, 32, 32)
    with RemoteRenderer(scene, 32, 32, postprocess=operator.truediv) as r:  # dict / int: TypeError there
        r.snapshot()
        with pytest.raises(RuntimeError, match="render server: TypeError: unsupported operand"):
            r.collect()
        with pytest.raises(RuntimeError, match="this renderer failed"):
            r.snapshot()
    with RemoteRenderer(scene, 32, 32) as after:  # the same server, still serving
        assert after.render()["mask"].shape == (32, 32)
    assert before.render()["mask"].shape == (32, 32)
    before.close()


def test_a_request_the_server_cannot_read_fails_its_renderer_only(monkeypatch):
    """A postprocess from this process's ``__main__`` pickles here but not in the server (whose
    ``__main__`` is another script): the server cannot read the request, so its reply names no
    renderer; it still reaches the renderer that sent it, in request order."""
    import __main__

    def tag(frame, index):
        return frame

    tag.__module__ = "__main__"
    tag.__qualname__ = tag.__name__ = "_stise_unreadable_in_the_server"
    monkeypatch.setattr(__main__, tag.__name__, tag, raising=False)
    scene = SurgicalScene()
    with RemoteRenderer(scene, 32, 32) as other:
        other.snapshot()
        with RemoteRenderer(scene, 32, 32, postprocess=tag) as bad:
            bad.snapshot()
            with pytest.raises(RuntimeError, match="render server: AttributeError: .*_stise_unreadable_in_the_server"):
                bad.collect()
        assert len(other.collect()) == 1 and other.render()["rgb"].shape == (32, 32, 3)


def test_renderers_sharing_a_server_interleave_and_each_gets_its_own_frames():
    """Two scenes moving apart, their snapshots interleaved on one server (the second renderer made
    while the first has work in flight): each renderer's frames are its own scene's, as a local
    Renderer renders them."""
    scenes = [SurgicalScene() for _ in range(4)]
    scenes[1].model.cam_pos[scenes[1].camera_id] += (0.004, 0.0, 0.0)  # the second pair looks elsewhere
    scenes[3].model.cam_pos[scenes[3].camera_id] += (0.004, 0.0, 0.0)
    local = [Renderer(scenes[0], 32, 32), Renderer(scenes[1], 32, 32)]
    first = RemoteRenderer(scenes[2], 32, 32)
    for _ in zip(_moves(scenes[0], 5), _moves(scenes[2], 5)):
        local[0].snapshot()
        first.snapshot()
    second = RemoteRenderer(scenes[3], 32, 32)
    assert first.server is second.server
    for _ in zip(_moves(scenes[0], 12), _moves(scenes[1], 12), _moves(scenes[2], 12), _moves(scenes[3], 12)):
        for r in (*local, first, second):
            r.snapshot()
    got = [first.collect(), second.collect()]
    for remote, loc, frames in zip((first, second), local, got):
        want = loc.collect()
        assert len(frames) == len(want) == (17 if loc is local[0] else 12)
        for g, w in zip(frames, want):
            assert all(g[key].tobytes() == w[key].tobytes() for key in w)
        remote.close()
        loc.close()
    assert got[0][-1]["rgb"].tobytes() != got[1][-1]["rgb"].tobytes()


def test_a_sink_takes_the_frames_as_they_arrive_and_join_waits_for_the_last():
    """With a sink nothing waits: collect() and close() return at once, the frames reach the sink
    in order while another renderer is served (or on join), equal to a local Renderer's. A sink
    that raises fails its own renderer (at join), not the renderer whose call its frames came in."""
    a, b = SurgicalScene(), SurgicalScene()
    got: list = []
    with Renderer(a, 48, 32) as local:
        remote = RemoteRenderer(b, 48, 32, postprocess=_tag_index, sink=got.extend)
        for _ in zip(_moves(a, 21), _moves(b, 21)):
            local.snapshot()
            remote.snapshot()
        assert remote.collect() == [] and remote.outstanding > 0
        remote.close()
        with pytest.raises(RuntimeError, match=r"render\(\) needs one without a sink"):
            RemoteRenderer(b, 16, 16, sink=got.extend).render()
        with RemoteRenderer(b, 16, 16) as other:  # its reply comes after all of the first's
            other.render()
        assert remote.outstanding == 0 and len(got) == 21
        remote.join()
        want = local.collect()
    assert [g.pop("index") for g in got] == list(range(21))
    for g, w in zip(got, want):
        assert all(g[key].tobytes() == w[key].tobytes() for key in w)

    def full(frames):
        raise OSError("no space left on device")

    failing = RemoteRenderer(b, 16, 16, sink=full)
    failing.snapshot()
    failing.collect()
    with RemoteRenderer(b, 16, 16) as other:
        other.render()  # the failing sink's frames came in here; this call is not the one to fail
    with pytest.raises(RuntimeError, match="the frame sink raised OSError: no space left"):
        failing.join()
    failing.close()


def test_bad_arguments_fail_before_anything_is_sent():
    scene = SurgicalScene()
    with pytest.raises(ValueError, match="unknown modalities"):
        RemoteRenderer(scene, 32, 32, modalities=("rgb", "normals"))
    with pytest.raises(ValueError, match="outside 1.."):
        RemoteRenderer(scene, 0, 32)


def test_a_dead_server_is_reported_and_the_next_renderer_gets_a_new_one():
    scene = SurgicalScene()
    server = render_server()
    r = RemoteRenderer(scene, 32, 32)
    r.render()
    os.kill(server._proc.pid, signal.SIGKILL)
    server._proc.wait()
    with pytest.raises(RuntimeError, match="render server process exited"):
        for _ in range(3 * RemoteRenderer.SEND * RenderServer.IN_FLIGHT):
            r.snapshot()
        r.collect()
    r.close()
    assert render_server() is not server
    with RemoteRenderer(scene, 32, 32) as again:
        assert again.render()["rgb"].shape == (32, 32, 3)


def _script(body: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(body)]


def test_a_script_without_a_main_guard_can_render_remotely(tmp_path):
    """The server is a fresh interpreter, not a multiprocessing child: the caller's main script is
    not imported again (a multiprocessing spawn would run this one's top level a second time)."""
    script = tmp_path / "no_guard.py"
    script.write_text(textwrap.dedent("""
        from sim.remote import RemoteRenderer
        from sim.scene import SurgicalScene
        print("top level ran")
        with RemoteRenderer(SurgicalScene(), 16, 16) as r:
            print(r.render()["rgb"].shape)
    """))
    out = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["top level ran", "(16, 16, 3)"]


def test_a_parent_killed_outright_leaves_no_server_behind():
    proc = subprocess.Popen(_script("""
        import sys, time
        from sim.remote import RemoteRenderer, render_server
        from sim.scene import SurgicalScene
        r = RemoteRenderer(SurgicalScene(), 16, 16)
        r.render()
        print(render_server()._proc.pid, flush=True)
        time.sleep(60)
    """), cwd=REPO, stdout=subprocess.PIPE, text=True)
    pid = int(proc.stdout.readline())
    proc.kill()
    proc.wait()
    deadline = time.time() + 20
    while time.time() < deadline and _running(pid):
        time.sleep(0.1)
    assert not _running(pid)


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False


def test_doctests():
    import doctest

    import sim.remote

    assert doctest.testmod(sim.remote, raise_on_error=False).failed == 0
