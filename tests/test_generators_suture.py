"""Scripted running suture: label grammar, durations, needle path, technique and style in the motion."""

import dataclasses

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from generators.states import MEAN_DURATIONS, STATE_CODES, grammar_errors, state_id, to_jigsaws
from generators.styles import SURGEONS, TECHNIQUES
from generators.suture import TaskSpec, run_trial
from stisenet.cluster import ClusterConfig, cluster_trials
from stisenet.trial import Trial

SCALE = 0.25   # state durations at a quarter of the paper's means keep the suite fast
N_THROWS = 2


def _tip_logger(log):
    def on_tick(script):
        tip = script.scene.data.site_xpos[script.scene.sites["needle_tip"]].copy()
        log.append((script.current_throw, script.current_state, tip))
    return on_tick


@pytest.fixture(scope="module")
def trials():
    """15 trials: every technique with every one of the five default surgeon styles."""
    out = []
    techniques, surgeons = list(TECHNIQUES), list(SURGEONS)
    for i in range(15):
        task = TaskSpec(technique=techniques[i % 3], surgeon=surgeons[i % 5], n_throws=N_THROWS,
                        duration_scale=SCALE)
        log = []
        res = run_trial(task, seed=100 + i, on_tick=_tip_logger(log))
        out.append((task, res, log))
    return out


def test_every_frame_is_labelled_and_the_order_is_legal(trials):
    for task, res, _ in trials:
        state = res.arrays["state"]
        assert np.all(state >= 0)
        assert grammar_errors(state, n_throws=task.n_throws) == []


def test_grammar_checker_rejects_illegal_orders():
    ids = [state_id(c) for c in "S1 S6 S2 S3 S9 S7 S5 S8 S10".split()]
    assert grammar_errors(ids, 1) == []
    assert grammar_errors(ids, 2) == ["1 throws, expected 2"]
    swapped = ids.copy()
    swapped[3], swapped[4] = swapped[4], swapped[3]
    assert grammar_errors(swapped) and "grammar" in grammar_errors(swapped)[0]
    assert "unlabelled" in grammar_errors(ids + [-1])[0]


def test_endoscope_state_coincides_with_camera_follow_and_camera_motion(trials):
    s11 = state_id("S11")
    seen = 0
    for _, res, _ in trials:
        a = res.arrays
        follow = a["events"][:, res.meta["event_names"].index("camera_follow")]
        np.testing.assert_array_equal(follow == 1, a["state"] == s11)
        seen += int(follow.sum())
        # the endoscope moves during S11 and nowhere else (beyond servo settling under 0.1 mm a frame)
        cols = res.meta["kinematics_columns"]
        ecm = a["kinematics"][:, [cols.index(f"ecm.pos_{c}") for c in "xyz"]]
        moved = np.r_[False, np.linalg.norm(np.diff(ecm, axis=0), axis=1) > 1e-4]
        assert not np.any(moved & (a["state"] != s11))
    assert seen > 0


def test_mean_state_durations_match_the_configured_means(trials):
    durations = {c: [] for c in STATE_CODES}
    for task, res, _ in trials:
        for seg in res.meta["segments"]:
            durations[seg["state"]].append((seg["end_frame"] - seg["start_frame"]) / task.fps)
    for code, d in durations.items():
        if not d:
            assert code in ("S4", "S11"), f"{code} never happened"
            continue
        expected = MEAN_DURATIONS[code] * SCALE
        assert abs(np.mean(d) / expected - 1) < 0.25, f"{code}: mean {np.mean(d):.2f} s vs {expected:.2f} s"


def test_needle_tip_passes_through_entry_and_exit(trials):
    for _, res, log in trials:
        for j, throw in enumerate(res.meta["throws"]):
            tips = np.array([tip for (t, state, tip) in log if t == j and state == "S3"])
            assert len(tips) > 10
            for key in ("entry", "exit"):
                d = np.linalg.norm(tips - np.asarray(throw[key]), axis=1).min()
                assert d < 2e-3, f"throw {j}: tip passes {d * 1000:.2f} mm from the {key}"
            # and in between it is under the tissue surface
            assert tips[:, 2].min() < -5e-4


def test_thread_is_drawn_by_the_pulling_states(trials):
    _, res, _ = trials[0]
    pose = res.arrays["needle_pose"]
    state = res.arrays["state"]
    for code in ("S7", "S8"):
        sel = state == state_id(code)
        assert np.linalg.norm(pose[sel][-1, :3] - pose[sel][0, :3]) > 0.005  # the needle travels, thread in tow


def _as_trial(res, i):
    a = res.arrays
    return Trial(id=f"t{i}", kinematics=a["kinematics"], state=a["state"].astype(np.int64), events=a["events"],
                 meta={"surgeon": res.meta["surgeon"], "technique": res.meta["technique"], "fps": res.meta["fps"]},
                 kinematics_columns=res.meta["kinematics_columns"], state_names=res.meta["state_names"],
                 event_names=res.meta["event_names"])


def test_dtw_kmeans_recovers_the_technique(trials):
    """3 techniques x 5 surgeons, DTW k-means with k = 3 on the PSM kinematics: ARI >= 0.8."""
    items = [_as_trial(res, i) for i, (_, res, _) in enumerate(trials)]
    result = cluster_trials(items, ClusterConfig(k_range=(3,), target_hz=2.0, n_init=3, seed=0))
    truth = [t.meta["technique"] for t in items]
    ari = adjusted_rand_score(truth, [result.labels[t.id] for t in items])
    assert ari >= 0.8, f"ARI {ari:.2f}"


def test_surgeon_style_changes_durations_and_paths_but_not_the_grammar():
    runs = {s: run_trial(TaskSpec(technique="left_to_right", surgeon=s, n_throws=1, duration_scale=SCALE), seed=5)
            for s in ("surgeon_a", "surgeon_b")}
    a, b = runs["surgeon_a"].arrays, runs["surgeon_b"].arrays
    for r in runs.values():
        assert grammar_errors(r.arrays["state"], n_throws=1) == []
    assert len(b["time"]) > 1.15 * len(a["time"])            # surgeon_b is slower
    cols = runs["surgeon_a"].meta["kinematics_columns"]
    z = cols.index("psm_right.pos_z")
    assert b["kinematics"][:, z].mean() > a["kinematics"][:, z].mean() + 5e-4   # and works higher up


def test_same_seed_same_trial_and_seed_matters():
    task = TaskSpec(technique="vertical_back_and_forth", surgeon="surgeon_d", n_throws=1, duration_scale=0.2)
    r1, r2, r3 = run_trial(task, seed=9), run_trial(task, seed=9), run_trial(task, seed=10)
    for key in r1.arrays:
        assert r1.arrays[key].tobytes() == r2.arrays[key].tobytes(), key
    assert r1.meta["segments"] == r2.meta["segments"]
    assert r1.arrays["kinematics"].shape != r3.arrays["kinematics"].shape or \
        r1.arrays["kinematics"].tobytes() != r3.arrays["kinematics"].tobytes()


def test_jigsaws_map_covers_the_suturing_gestures():
    g = to_jigsaws(np.arange(len(STATE_CODES)))
    assert set(g[g > 0]) <= {1, 2, 3, 4, 5, 6, 8, 9, 10, 11}
    assert g[state_id("S11")] == -1 and to_jigsaws([-1])[0] == -1


def test_bad_task_specs_are_clear_errors():
    with pytest.raises(ValueError, match="unknown technique"):
        TaskSpec(technique="zigzag")
    with pytest.raises(ValueError, match="unknown surgeon"):
        TaskSpec(surgeon="nobody")
    with pytest.raises(ValueError, match="whole multiple"):
        TaskSpec(fps=30, control_hz=100)
    with pytest.raises(ValueError, match="unknown state"):
        TaskSpec(durations={"S99": 1.0})


def test_frame_sink_gets_the_frames_batch_by_batch_while_the_trial_runs():
    """With a frame sink, images leave the trial as each render batch completes (so a long trial
    never holds them all) and equal the frames run_trial returns without one; the cameras and
    the rest stay in the result."""
    task = TaskSpec(technique="left_to_right", surgeon="surgeon_b", n_throws=1, duration_scale=0.15)
    recorded, deliveries, streamed = [], [], []

    def sink(frames):
        deliveries.append((len(frames), len(recorded)))
        streamed.extend(frames)

    res = run_trial(task, seed=2, image_size=(32, 24), frame_sink=sink, on_frame=recorded.append)
    ref = run_trial(task, seed=2, image_size=(32, 24))
    n = len(ref.arrays["time"])
    assert "rgb" not in res.arrays and len(streamed) == n and "camera_K" not in streamed[0]
    assert len(deliveries) >= 3, n  # the trial is long enough for several batches
    assert [k for k, _ in deliveries[:-1]] == [16] * (len(deliveries) - 1)  # full batches during the run
    assert all(seen < n for _, seen in deliveries[:-2])
    for key in ("rgb", "mask", "depth"):
        np.testing.assert_array_equal(np.stack([f[key] for f in streamed]), ref.arrays[key], err_msg=key)
    for key in ("camera_K", "camera_T_world", "kinematics"):  # the cameras stay in the result
        np.testing.assert_array_equal(res.arrays[key], ref.arrays[key], err_msg=key)
    np.testing.assert_array_equal(res.arrays["kinematics"], ref.arrays["kinematics"])


def _arm_series(res, arm, field):
    cols = res.meta["kinematics_columns"]
    return res.arrays["kinematics"][:, cols.index(f"{arm}.{field}")].astype(np.float64)


def _speed(res, arm):
    return np.linalg.norm([_arm_series(res, arm, f"vel_{a}") for a in "xyz"], axis=0)


def test_kinematic_style_shapes_the_motion_but_not_the_durations():
    """Brisker motions move faster and hold longer; a longer reach moves further; the labels keep
    their lengths (durations come from the task stream alone)."""
    def trial(**style):
        task = TaskSpec(technique="left_to_right", surgeon="surgeon_c", n_throws=1, duration_scale=SCALE,
                        style=style)
        return run_trial(task, seed=4)
    calm, brisk, far = trial(motion_speed=1.0, reach=1.0, tremor=0.0), trial(motion_speed=2.5, reach=1.0, tremor=0.0), \
        trial(motion_speed=1.0, reach=2.0, tremor=0.0)
    for r in (brisk, far):
        assert r.meta["segments"] == calm.meta["segments"]
    assert np.percentile(_speed(brisk, "psm_right"), 95) > 1.25 * np.percentile(_speed(calm, "psm_right"), 95)
    assert np.percentile(_speed(brisk, "psm_right"), 25) < np.percentile(_speed(calm, "psm_right"), 25)

    def extent(r, arm):
        return np.mean([np.ptp(_arm_series(r, arm, f"pos_{a}")) for a in "xyz"])
    for arm in ("psm_left", "psm_right"):
        assert extent(far, arm) > 1.2 * extent(calm, arm), arm


def test_grip_habits_squeeze_held_needles_and_move_idle_jaws():
    task = TaskSpec(technique="left_to_right", surgeon="surgeon_c", n_throws=1, duration_scale=SCALE,
                    style={"grip_open": 0.5, "grip_squeeze": 0.8, "idle_open_prob": 0.5, "fidget_rate": 1.0})
    res = run_trial(task, seed=6)
    right, left = _arm_series(res, "psm_right", "gripper_angle"), _arm_series(res, "psm_left", "gripper_angle")
    s3 = res.arrays["state"] == state_id("S3")  # the right drives the needle, squeezing it
    assert np.all(right[s3] < -0.5)
    assert right.max() < 0.55 and left.max() < 0.55  # jaws open to grip_open, not wider
    idle = np.isin(res.arrays["state"], [state_id(c) for c in ("S1", "S6", "S2", "S3")])  # the left idles
    changes = np.count_nonzero(np.abs(np.diff(left[idle])) > 0.2)
    assert changes >= 2, changes  # fidgets: its jaws open and shut at about 1 / s
    plain = run_trial(TaskSpec(technique="left_to_right", surgeon="surgeon_c", n_throws=1, duration_scale=SCALE,
                               style={"grip_open": 0.8, "grip_squeeze": 0.0, "idle_open_prob": 0.0,
                                      "fidget_rate": 0.0}), seed=6)
    assert _arm_series(plain, "psm_right", "gripper_angle").min() > -0.05  # no squeeze: closed, give or take
    assert plain.meta["segments"] == res.meta["segments"]  # grip habits draw from their own stream


def test_style_overrides_and_variation_are_checked_and_deterministic():
    from generators.styles import SURGEONS

    base = SURGEONS["surgeon_b"]
    assert base.varied(np.random.default_rng(1), 0.0) == base
    a, b = base.varied(np.random.default_rng(1), 1.0), base.varied(np.random.default_rng(1), 1.0)
    assert a == b and a != base and a.name == base.name
    wide = base.varied(np.random.default_rng(1), 2.0)
    assert 0.25 <= wide.motion_speed <= 4 and 0.35 <= wide.grip_open and max(map(abs, wide.offset)) <= 0.01
    assert TaskSpec(surgeon="surgeon_b", style={"reach": 2.5}).surgeon_style().reach == 2.5
    with pytest.raises(ValueError, match="unknown style field"):
        TaskSpec(style={"swagger": 1.0})
    with pytest.raises(ValueError, match="grip_open"):
        TaskSpec(style={"grip_open": 0.1})


def test_a_plan_is_made_once_per_scene_kinematics_and_is_what_the_search_gives():
    """plan_throws reuses a plan for a scene that agrees on everything the search reads (here:
    another surgeon, and recoloured geoms), hands out copies that equal a fresh search, and plans
    afresh when the stitches or an instrument's pose change."""
    from generators import suture
    from generators.styles import get_technique
    from sim.scene import SurgicalScene

    technique = get_technique("right_to_left")

    def scene(**task):
        task = {"technique": "right_to_left", "n_throws": 2} | task
        return SurgicalScene(suture.scene_config_for(TaskSpec(**task)))

    def fields(throws):
        return [[np.asarray(v) for v in dataclasses.astuple(t)] for t in throws]

    suture._PLANS.clear()
    first = suture.plan_throws(scene(), technique)
    first[0].entry[:] = 0.0  # the caller's copy, not the kept plan
    base = scene()
    again, fresh = suture.plan_throws(base, technique), suture._search_throws(base, technique)
    assert len(suture._PLANS) == 1 and len(again) == len(fresh) == 2
    for got, want in zip(fields(again), fields(fresh)):
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b)
    tinted = scene(surgeon="surgeon_e")
    tinted.model.geom_rgba[:] = 0.5
    suture.plan_throws(tinted, technique)
    assert len(suture._PLANS) == 1
    suture.plan_throws(scene(n_throws=1), technique)
    moved = scene()
    moved.data.qpos[moved.arms["psm_left"].qpos_adr[0]] += 0.01
    suture.plan_throws(moved, technique)
    assert len(suture._PLANS) == 3
