"""Dataset generation: format, reader, determinism, kill-and-resume, Ray, bad input."""

import contextlib
import dataclasses
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from generators.dataset import write_dataset
from generators.executors import ExecutionPlan, generate_episode, generate_in_turn
from generators.format import SCHEMA
from generators.spec import load_spec, plan_episodes
from stisebench.cli import main
from stisenet.data import DatasetError, open_dataset

REPO = Path(__file__).resolve().parents[1]


def arrays_of(root: Path) -> dict[str, dict[str, np.ndarray]]:
    ds = open_dataset(root)
    return {eid: {k: ds.arrays(eid)[k][:] for k in ds.arrays(eid).array_keys()} for eid in ds.ids}


def assert_same_dataset(a: Path, b: Path) -> None:
    xa, xb = arrays_of(a), arrays_of(b)
    assert sorted(xa) == sorted(xb)
    for eid in xa:
        assert sorted(xa[eid]) == sorted(xb[eid])
        for key in xa[eid]:
            assert xa[eid][key].tobytes() == xb[eid][key].tobytes(), (eid, key)
    assert (a / "index.jsonl").read_text() == (b / "index.jsonl").read_text()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "tiny"
    write_dataset(load_spec(preset="tiny"), out, progress=False)
    return out


def test_layout_schema_and_reader(tiny):
    header = json.loads((tiny / "dataset.json").read_text())
    assert header["format_version"] == 1
    assert len(header["kinematics_columns"]) > 38 and header["event_names"] == ["camera_follow", "clutch"]
    assert len(header["state_names"]) == 11 and header["mask_classes"]["5"] == "thread"
    index = [json.loads(l) for l in (tiny / "index.jsonl").read_text().splitlines()]
    assert [r["id"] for r in index] == ["ep00000", "ep00001", "ep00002"]
    assert {r["technique"] for r in index} == {"left_to_right", "right_to_left", "vertical_back_and_forth"}
    assert all(k in index[0] for k in ("split", "surgeon", "seed", "n_frames"))
    ds = open_dataset(tiny)
    assert len(ds) == 3
    for rec, trial in zip(index, ds):
        g = ds.arrays(trial.id)
        T = rec["n_frames"]
        for key, s in SCHEMA.items():
            assert g[key].dtype == np.dtype(s["dtype"]), key
            assert g[key].shape[0] == T, key
        assert g["rgb"].shape == (T, 64, 64, 3)
        assert trial.kinematics.shape == (T, len(header["kinematics_columns"]))
        assert trial.rgb.shape == (T, 64, 64, 3) and trial.mask.shape == (T, 64, 64)
        assert trial.meta["technique"] == rec["technique"] and trial.meta["fps"] == 10.0
        meta = json.loads((tiny / "episodes" / trial.id / "meta.json").read_text())
        assert meta["seed"] == rec["seed"] and meta["segments"]


def test_filters(tiny):
    assert open_dataset(tiny, where={"technique": "right_to_left"}).ids == ["ep00001"]
    assert len(open_dataset(tiny, where={"technique": ["right_to_left", "left_to_right"]})) == 2
    assert len(open_dataset(tiny, split="train")) == 3 and len(open_dataset(tiny, split="test")) == 0
    with pytest.raises(DatasetError, match="unknown index field"):
        open_dataset(tiny, where={"colour": "red"})


def test_tooltips_project_onto_their_masks_in_stored_episodes(tiny):
    ds = open_dataset(tiny)
    cols = ds.header["kinematics_columns"]
    hits = checked = 0
    for eid in ds.ids:
        g = ds.arrays(eid)
        kin, K, T, mask = g["kinematics"][:], g["camera_K"][:], g["camera_T_world"][:], g["mask"][:]
        for arm, cls in (("psm_left", 2), ("psm_right", 3)):
            p = kin[:, [cols.index(f"{arm}.pos_{c}") for c in "xyz"]].astype(np.float64)
            pc = np.einsum("tij,tj->ti", T[:, :3, :3], p) + T[:, :3, 3]
            uv = np.einsum("tij,tj->ti", K, pc)[:, :2] / pc[:, 2:3]
            for t in range(0, len(p), 3):
                u, v = np.round(uv[t]).astype(int)
                if 3 <= u < 61 and 3 <= v < 61:
                    checked += 1
                    hits += bool(np.any(mask[t, v - 3:v + 4, u - 3:u + 4] == cls))
    assert checked > 20 and hits / checked > 0.9  # the rest are occluded (e.g. behind the other tool)


#: The tiny preset's arrays that do not depend on the GL driver, pinned (rendered pixels are left
#: out). Integer arrays by sha256; float arrays by a fingerprint compared to within PINNED_TOLERANCE:
#: per episode and column, the sum, the sum of squares and the frame-weighted sum. Not their bytes:
#: the matrix products of the motion go through OpenBLAS, whose kernel (chosen per CPU: Haswell,
#: SkylakeX, ...) moves the last bits (at most 2e-15 here), so a byte digest differs between
#: machines. A change means the same spec gives other arrays: bump
#: generators.format.GENERATOR_VERSION, then rewrite the file with ``STISE_REPIN=1 pytest -k pinned``.
PINNED = REPO / "tests" / "data" / "tiny_pinned.json"
PINNED_KEYS = ("kinematics", "state", "events", "time", "camera_K", "camera_T_world", "needle_pose")
PINNED_TOLERANCE = {"rtol": 1e-10, "atol": 1e-10}


def pinned_fingerprint(root: Path) -> dict:
    """Per episode and key: dtype, shape and the sha256 (integers) or the column statistics (floats)."""
    ds = open_dataset(root)
    out: dict = {}
    for eid in ds.ids:
        for key in PINNED_KEYS:
            a = ds.arrays(eid)[key][:]
            entry: dict = {"dtype": str(a.dtype), "shape": list(a.shape)}
            if a.dtype.kind in "iub":
                entry["sha256"] = hashlib.sha256(a.tobytes()).hexdigest()
            else:
                x = a.reshape(len(a), -1).astype(np.float64)  # (T, columns)
                w = np.arange(1, len(a) + 1)[:, None] / len(a)  # (T, 1) frame weights
                entry["stats"] = [x.sum(0).tolist(), (x * x).sum(0).tolist(), (w * x).sum(0).tolist()]
            out[f"{eid}/{key}"] = entry
    return out


def test_the_tiny_presets_non_image_arrays_are_pinned(tiny):
    got = pinned_fingerprint(tiny)
    if os.environ.get("STISE_REPIN") == "1":
        PINNED.parent.mkdir(exist_ok=True)
        PINNED.write_text(json.dumps(got, indent=0) + "\n")
        pytest.skip(f"STISE_REPIN=1: wrote {PINNED.relative_to(REPO)}")
    want = json.loads(PINNED.read_text())
    assert sorted(got) == sorted(want), "other episodes or keys than the pinned ones"
    for name, entry in want.items():
        assert got[name].keys() == entry.keys() and got[name]["dtype"] == entry["dtype"], name
        assert got[name]["shape"] == entry["shape"], name
        if "sha256" in entry:
            assert got[name]["sha256"] == entry["sha256"], name
        else:
            np.testing.assert_allclose(got[name]["stats"], entry["stats"], **PINNED_TOLERANCE, err_msg=name)


def test_same_spec_same_arrays(tiny, tmp_path):
    again = tmp_path / "again"
    write_dataset(load_spec(preset="tiny"), again, progress=False)
    assert_same_dataset(tiny, again)


def test_rerun_skips_finished_episodes(tiny):
    before = (tiny / "episodes" / "ep00000" / "meta.json").stat().st_mtime_ns
    write_dataset(load_spec(preset="tiny"), tiny, progress=False)
    assert (tiny / "episodes" / "ep00000" / "meta.json").stat().st_mtime_ns == before


def _generate_cmd(out: Path, workers: int) -> list[str]:
    return [sys.executable, "-m", "stisebench.cli", "generate", "--preset", "tiny", "--out", str(out),
            "--workers", str(workers), "--no-progress"]


def _alive_in_group(pgid: int) -> list[int]:
    """The live (not zombie) processes of process group `pgid`, from /proc."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after "pid (comm)": state, ppid, pgrp
            if int(fields[2]) == pgid and fields[0] != "Z":
                alive.append(int(stat.parent.name))
    return alive


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from Linux's /proc")
def test_sigkill_then_rerun_equals_an_uninterrupted_run(tiny, tmp_path):
    """`stise generate` on two workers, its parent killed once the first of the three episodes is
    committed, then run again: the same dataset as the uninterrupted in-process one (`tiny`)."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    broken = tmp_path / "broken"
    proc = subprocess.Popen(_generate_cmd(broken, 2), env=env, cwd=REPO, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline:  # kill as soon as the first episode is finished
        eps = broken / "episodes"
        if eps.exists() and any(not d.name.startswith(".") for d in eps.iterdir()):
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # the parent alone: no clean-up runs in it
    proc.wait()
    try:  # its pool's workers (and their render servers) end on their own, soon after
        deadline = time.time() + 20
        while _alive_in_group(proc.pid) and time.time() < deadline:
            time.sleep(0.1)
        assert not _alive_in_group(proc.pid), "workers outlived their killed parent"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    listed = [json.loads(l)["id"] for l in (broken / "index.jsonl").read_text().splitlines()]
    for eid in listed:  # nothing half-written is ever listed
        assert (broken / "episodes" / eid / "meta.json").exists()
    n_done = len([d for d in (broken / "episodes").iterdir() if not d.name.startswith(".")])
    assert n_done < 3, "the kill came too late to interrupt anything"
    subprocess.run(_generate_cmd(broken, 2), check=True, env=env, cwd=REPO)
    assert not [d for d in (broken / "episodes").iterdir() if d.name.startswith(".tmp-")]
    assert_same_dataset(tiny, broken)


def test_ray_executor_gives_the_same_dataset(tiny, tmp_path):
    pytest.importorskip("ray")  # the ray extra (installed by the dev extra)
    out = tmp_path / "ray"
    write_dataset(load_spec(preset="tiny"), out, workers=2, executor="ray", progress=False)
    assert_same_dataset(tiny, out)


@pytest.mark.parametrize("spec, message", [
    ({"nuisance": {"light.flicker": "random"}}, "light.flicker"),
    ({"nuisance": {"light.intensity": {"severity": 6}}}, "severity"),
    ({"image": {"width": -64}}, "positive"),
    ({"trials": {"n_throws": 0}}, "n_throws"),
    ({"trails": {}}, "unknown key"),
])
def test_bad_specs_are_one_line_errors_and_write_nothing(tmp_path, capsys, spec, message):
    cfg = tmp_path / "spec.json"
    cfg.write_text(json.dumps(spec))
    out = tmp_path / "out"
    assert main(["generate", "--preset", "tiny", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err
    assert not out.exists()


def test_resuming_a_dataset_of_another_generator_version_is_refused(tiny, tmp_path, capsys):
    old = tmp_path / "old"
    (old / "episodes").mkdir(parents=True)
    header = json.loads((tiny / "dataset.json").read_text())
    header["generator_version"] = "0.0.1"
    (old / "dataset.json").write_text(json.dumps(header))
    before = sorted(p.name for p in old.rglob("*"))
    assert main(["generate", "--preset", "tiny", "--out", str(old), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "generator 0.0.1" in err and "--out" in err
    assert sorted(p.name for p in old.rglob("*")) == before


def test_unwritable_output_is_refused(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["generate", "--preset", "tiny", "--out", str(blocker / "sub"), "--no-progress"]) == 2
    assert "not writable" in capsys.readouterr().err
    assert not (blocker / "sub").exists() and blocker.read_text() == "x"


def test_reader_errors_are_clear(tiny, tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        open_dataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no dataset.json"):
        open_dataset(tmp_path / "empty")
    bad = tmp_path / "v2"
    bad.mkdir()
    (bad / "dataset.json").write_text(json.dumps({"format_version": 2}))
    with pytest.raises(DatasetError, match="format version 2"):
        open_dataset(bad)
    (bad / "dataset.json").write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt"):
        open_dataset(bad)
    broken = tmp_path / "broken"
    import shutil
    shutil.copytree(tiny, broken)
    shutil.rmtree(broken / "episodes" / "ep00001")
    with pytest.raises(DatasetError, match="ep00001"):
        open_dataset(broken)


def test_splits_by_surgeon_hold_out_whole_surgeons():
    spec = load_spec(preset="demo")
    plans = plan_episodes(spec)
    for p in plans:
        assert p.split == {"surgeon_d": "val", "surgeon_e": "test"}.get(p.surgeon, "train")


def test_rendering_in_a_server_beside_the_trial_writes_what_inline_rendering_writes(tmp_path, monkeypatch):
    """With a thread budget of 2 an episode's frames render (and are corrupted) in a render server
    process while the trial simulates: the same arrays as inline. The server dying mid-episode has
    the episode generated again with a new server (the same arrays); dying on that try too fails
    the episode, which leaves no files behind."""
    from generators import nuisance as nz
    from sim.remote import render_server

    spec = load_spec(preset="tiny", overrides={"nuisance": {"*": "random"}})  # every factor, per-frame ones too
    plan = plan_episodes(spec)[0]
    assert plan.nuisance["camera.motion"] != [0, 0]
    for budget in (1, 2):
        generate_episode(spec.to_dict(), dataclasses.asdict(plan), str(tmp_path / f"b{budget}"), ExecutionPlan(budget))
    a, b = (zarr.open_group(str(tmp_path / f"b{k}" / "episodes" / plan.id / "data.zarr"), mode="r") for k in (1, 2))
    assert sorted(a.array_keys()) == sorted(b.array_keys())
    for key in a.array_keys():
        assert a[key][:].tobytes() == b[key][:].tobytes(), key

    on_frame, kills = nz.on_frame, []

    def killing(times):
        def on(scene, values, seed, index):
            if index == 20 and len(kills) < times:
                kills.append(render_server()._proc.pid)
                os.kill(kills[-1], signal.SIGKILL)
            return on_frame(scene, values, seed, index)
        return on

    monkeypatch.setattr(nz, "on_frame", killing(1))
    generate_episode(spec.to_dict(), dataclasses.asdict(plan), str(tmp_path / "again"), ExecutionPlan(2))
    c = zarr.open_group(str(tmp_path / "again" / "episodes" / plan.id / "data.zarr"), mode="r")
    assert len(kills) == 1 and c["rgb"][:].tobytes() == a["rgb"][:].tobytes()
    kills.clear()
    monkeypatch.setattr(nz, "on_frame", killing(2))
    with pytest.raises(RuntimeError, match="render server process exited"):
        generate_episode(spec.to_dict(), dataclasses.asdict(plan), str(tmp_path / "failed"), ExecutionPlan(2))
    assert len(kills) == 2 and list((tmp_path / "failed" / "episodes").iterdir()) == []


def test_one_worker_commits_each_episode_after_the_next_trial_and_redoes_both_if_the_server_dies(tmp_path, monkeypatch):
    """With a render server, a one-worker run starts episode k+1's trial before it commits episode
    k (whose last frames render meanwhile), and writes what episode-by-episode in-process
    generation writes. A server killed during a trial costs the episodes it still owed frames
    (that one, and the one before if its last frames had not all come): they are generated again
    (the same arrays); killed on that try too, the run fails and leaves no partial episode."""
    from generators import nuisance as nz
    from generators import suture
    from sim.remote import render_server

    spec = load_spec(preset="tiny", overrides={"nuisance": {"*": "random"}})
    plans = plan_episodes(spec)[:3]

    def jobs(out):
        return [(spec.to_dict(), dataclasses.asdict(p), str(out)) for p in plans]

    def committed(out):
        eps = out / "episodes"
        return sorted(d.name for d in eps.iterdir() if not d.name.startswith(".")) if eps.exists() else []

    def assert_same_episodes(a, b):
        assert committed(a) == committed(b) == [p.id for p in plans]
        assert_same_episodes_of(a, b, committed(a))

    def assert_same_episodes_of(a, b, ids):
        for eid in ids:
            za, zb = (zarr.open_group(str(out / "episodes" / eid / "data.zarr"), mode="r") for out in (a, b))
            assert sorted(za.array_keys()) == sorted(zb.array_keys())
            for key in za.array_keys():
                assert za[key][:].tobytes() == zb[key][:].tobytes(), (eid, key)

    # the reference: in-process, one episode at a time
    reference = [generate_episode(*job, ExecutionPlan(1)) for job in jobs(tmp_path / "ref")]

    run_trial, seen = suture.run_trial, []

    def watched(task, seed, **kw):  # at each trial's start: the episodes committed by then
        seen.append(committed(tmp_path / "overlap"))
        return run_trial(task, seed, **kw)

    monkeypatch.setattr(suture, "run_trial", watched)
    lines = list(generate_in_turn(jobs(tmp_path / "overlap"), ExecutionPlan(2)))
    monkeypatch.setattr(suture, "run_trial", run_trial)
    assert seen == [[], [], [plans[0].id]]
    assert sorted(l["id"] for l in lines) == [p.id for p in plans] and lines == reference
    assert_same_episodes(tmp_path / "ref", tmp_path / "overlap")

    on_frame, kills = nz.on_frame, []

    def killing(seeds):  # kill the server at frame 20 of the trials of these seeds, in turn
        def on(scene, values, seed, index):
            if index == 20 and len(kills) < len(seeds) and seed == seeds[len(kills)]:
                kills.append(render_server()._proc.pid)
                os.kill(kills[-1], signal.SIGKILL)
            return on_frame(scene, values, seed, index)
        return on

    monkeypatch.setattr(nz, "on_frame", killing([plans[1].seed]))  # episode 0 is waiting then (or done)
    lines = list(generate_in_turn(jobs(tmp_path / "again"), ExecutionPlan(2)))
    assert len(kills) == 1 and sorted(lines, key=lambda l: l["id"]) == reference
    assert_same_episodes(tmp_path / "ref", tmp_path / "again")
    kills.clear()
    monkeypatch.setattr(nz, "on_frame", killing([plans[1].seed, plans[1].seed]))  # and episode 1's second try
    with pytest.raises(RuntimeError, match="render server process exited"):
        list(generate_in_turn(jobs(tmp_path / "failed"), ExecutionPlan(2)))
    left = sorted(d.name for d in (tmp_path / "failed" / "episodes").iterdir())
    assert len(kills) == 2 and left in ([], [plans[0].id])  # episode 0, where done, is whole
    assert_same_episodes_of(tmp_path / "ref", tmp_path / "failed", left)


@pytest.mark.parametrize("deaths, redone", [
    ((), []),
    ((("start", "b", 1),), ["b"]),  # b's trial died; a's frames were all in: a is committed
    ((("start", "b", 1), ("finish", "a", 1)), ["a", "b"]),  # ... and a still owed frames
    ((("finish", "a", 1),), ["a", "b"]),  # a's last frames died after b's trial ran: b's did too
])
def test_the_one_worker_loop_redoes_exactly_the_episodes_a_dead_server_owed(monkeypatch, deaths, redone):
    """generate_in_turn's bookkeeping, with scripted server deaths: each episode is yielded once,
    the episodes that lost frames are generated once more (oldest first), and every episode begun
    is committed or discarded."""
    from generators import executors
    from generators.episode import State
    from sim.remote import ServerDied

    log, tries = [], {}

    class ScriptedEpisode:  # an Episode whose frames render on, whose server dies where `deaths` says
        renders_on = True

        def __init__(self, job, remote):
            self.job, self.id, self.state, self.line = job, job[1]["id"], State.NEW, None

        def start(self):
            n = self.n = tries[self.id] = tries.get(self.id, 0) + 1
            log.append(("start", self.id, n))
            if ("start", self.id, n) in deaths:
                self.state = State.DISCARDED
                raise ServerDied("died")
            self.state = State.RENDERED

        def commit(self):
            log.append(("finish", self.id, self.n))
            if ("finish", self.id, self.n) in deaths:
                self.state = State.DISCARDED
                raise ServerDied("died")
            self.state, self.line = State.DONE, {"id": self.id}
            return self.line

        def discard(self):
            if self.state is State.RENDERED:
                log.append(("closed", self.id, self.n))
            if self.state is not State.DONE:
                self.state = State.DISCARDED

    monkeypatch.setattr(executors, "Episode", ScriptedEpisode)
    jobs = [({"image": {"modalities": []}}, {"id": eid}, "out") for eid in "abc"]
    lines = [line["id"] for line in generate_in_turn(jobs, ExecutionPlan(2))]
    assert sorted(lines) == ["a", "b", "c"]
    assert [eid for eid, n in tries.items() for _ in range(n - 1)] == redone
    begun = {(eid, n) for kind, eid, n in log if kind == "start" and (kind, eid, n) not in deaths}
    assert begun == {(eid, n) for kind, eid, n in log if kind in ("finish", "closed")}
    if not deaths:  # the overlap itself: each episode finishes after the next one's trial
        assert log == [("start", "a", 1), ("start", "b", 1), ("finish", "a", 1), ("start", "c", 1),
                       ("finish", "b", 1), ("finish", "c", 1)]


def test_worker_thread_caps_leave_user_settings_alone():
    code = ("import os, cv2; from generators.executors import limit_threads; limit_threads(1); "
            "print(os.environ['LP_NUM_THREADS'], cv2.getNumThreads())")
    env = {k: v for k, v in os.environ.items() if k not in ("LP_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")}
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "1"]
    out = subprocess.run([sys.executable, "-c", code], env={**env, "LP_NUM_THREADS": "3"}, cwd=REPO,
                         capture_output=True, text=True, check=True)
    assert out.stdout.split()[0] == "3"
