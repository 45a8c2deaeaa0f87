"""The Gymnasium environment: API conformance, determinism, the scripted policy, unreachable targets."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from generators.env import (ACTION_NAMES, ENV_ID, ENTRY_BONUS, THROW_BONUS, ScriptedPolicy, SuturingEnv,
                            register_envs, throw_targets)
from generators.suture import TaskSpec
from sim.scene import PSMS

SHORT = TaskSpec(n_throws=1, duration_scale=0.2)


@pytest.fixture
def env():
    e = SuturingEnv(SHORT, width=64, height=64, render_mode="rgb_array")
    yield e
    e.close()


def _zero():
    return np.zeros(len(ACTION_NAMES), np.float32)


def test_check_env_passes(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    # Only the advisory warnings that follow from documented choices: physical-unit actions
    # (not normalised to [-1, 1]), unbounded kinematics (velocities), no spec on a bare instance.
    allowed = ("normalized space", "infinity", "not having a spec")
    unexpected = [str(w.message) for w in caught if not any(a in str(w.message) for a in allowed)]
    assert unexpected == []


def test_registered_id_makes_the_env():
    register_envs()
    register_envs()  # idempotent
    e = gym.make(ENV_ID, n_throws=1, width=32, height=32)
    try:
        assert isinstance(e.unwrapped, SuturingEnv)
        assert e.spec.max_episode_steps > 0
        obs, _ = e.reset(seed=3)
        assert obs["rgb"].shape == (32, 32, 3) and obs["mask"].shape == (32, 32)
        assert obs in e.observation_space
    finally:
        e.close()


def test_spaces_and_render(env):
    assert env.action_space.shape == (17,) and len(ACTION_NAMES) == 17
    assert env.observation_space["kinematics"].shape == (len(env.kinematics_columns),)
    obs, info = env.reset(seed=0)
    assert obs["events"].dtype == np.int8 and obs["kinematics"].dtype == np.float32
    assert np.array_equal(env.render(), obs["rgb"])
    assert set(np.unique(obs["mask"])) <= set(range(6)) and 1 in obs["mask"]  # tissue in view
    assert info["holder"] is None and info["throw"] == 0 and not info["success"]


def test_reset_is_deterministic_per_seed(env):
    obs1, info1 = env.reset(seed=7)
    actions = [env.action_space.sample() for _ in range(3)]
    steps1 = [env.step(a) for a in actions]
    obs2, info2 = env.reset(seed=7)
    for key in obs1:
        assert np.array_equal(obs1[key], obs2[key]), key
    assert np.array_equal(info1["needle_tip"], info2["needle_tip"])
    for (o1, r1, *_), a in zip(steps1, actions):
        o2, r2, *_ = env.step(a)
        assert r1 == r2
        for key in o1:
            assert np.array_equal(o1[key], o2[key]), key
    offset7 = env.needle_offset.copy()
    env.reset(seed=8)
    assert not np.array_equal(env.needle_offset, offset7)


def test_reset_option_sets_the_needle_offset(env):
    _, a = env.reset(seed=0, options={"needle_offset": (0.0, 0.0)})
    _, b = env.reset(seed=1, options={"needle_offset": (0.002, 0.0)})
    assert b["needle_tip"][0] - a["needle_tip"][0] == pytest.approx(0.002, abs=3e-4)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"needle_jitter": 0.0})


def test_scripted_policy_completes_one_throw(env):
    obs, info = env.reset(seed=0)
    policy = ScriptedPolicy(env, seed=0)
    events, total = [], 0.0
    terminated = False
    for _ in range(200):
        obs, reward, terminated, truncated, info = env.step(policy(obs, info))
        total += reward
        assert not info["unreachable"] and not info["needle_lost"]
        events += [f"grasp:{a}" for a in info["grasped"]]
        events += ["entry"] * info["entry_passed"] + ["throw"] * info["throw_completed"]
        if terminated or truncated or policy.done:
            break
    assert terminated and info["success"] and info["throws_completed"] == 1
    assert events[:3] == ["grasp:psm_right", "entry", "throw"]
    assert total > ENTRY_BONUS + THROW_BONUS
    # the policy's script sews the throws the environment rewards, in the same order
    script_throws = np.array([[t.entry, t.exit] for t in policy.script.throws])
    np.testing.assert_allclose(script_throws, throw_targets(env.scene.config, env.task.technique))
    assert policy.plan.state[0] >= 0 and len(policy.plan) > 20


def test_unreachable_targets_are_reported_not_raised(env):
    obs, info = env.reset(seed=0)
    up = _zero()
    up[ACTION_NAMES.index("psm_right.dpos_z")] = env.action_space.high[ACTION_NAMES.index("psm_right.dpos_z")]
    for _ in range(30):
        before = info["setpoint"]["psm_right"]["pos"]
        obs, reward, terminated, truncated, info = env.step(up)
        if info["unreachable"]:
            break
    assert info["unreachable"] == ("psm_right",)
    np.testing.assert_array_equal(info["setpoint"]["psm_right"]["pos"], before)  # kept in place
    held = obs["kinematics"][env.kinematics_columns.index("psm_right.pos_z")]
    obs, *_ , info = env.step(up)
    assert info["unreachable"] == ("psm_right",)
    assert obs["kinematics"][env.kinematics_columns.index("psm_right.pos_z")] == pytest.approx(held, abs=5e-4)


def test_actions_are_clipped_and_validated(env):
    env.reset(seed=0)
    big = _zero()
    big[ACTION_NAMES.index("psm_left.dpos_x")] = 1.0  # a metre: far beyond one step's limit
    *_, info = env.step(big)
    assert info["action_clipped"]
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(17, np.nan, np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(5, np.float32))


def test_jaws_closing_away_from_the_needle_grasp_nothing(env):
    env.reset(seed=0)
    a = _zero()
    for arm in PSMS:
        a[ACTION_NAMES.index(f"{arm}.jaw")] = 0.8
    *_, info = env.step(a)
    *_, info = env.step(_zero())
    assert info["grasped"] == () and info["holder"] is None


# -- registration and vector environments ----------------------------------------------------------

def test_import_generators_registers_the_id_without_loading_mujoco():
    import subprocess
    import sys

    code = ("import sys, gymnasium as gym, generators; gym.register_envs(generators); "
            "assert 'StiseBench/Suturing-v0' in gym.registry, 'not registered'; "
            "assert 'mujoco' not in sys.modules and 'generators.env' not in sys.modules, 'heavy import'")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_registered_step_limit_follows_the_default_task():
    from generators.registration import MAX_EPISODE_STEPS, max_episode_steps

    task = TaskSpec()
    assert gym.spec(ENV_ID).max_episode_steps == MAX_EPISODE_STEPS
    assert MAX_EPISODE_STEPS == max_episode_steps(task.n_throws, task.duration_scale, task.fps)


def _rollout(env, seeds, steps=3):
    """Observations of `steps` zero-action steps after reset(seed=seeds) of a (vector) env."""
    obs, _ = env.reset(seed=seeds)
    out = [obs]
    for _ in range(steps):
        zero = np.zeros(env.action_space.shape, np.float32)
        obs, *_ = env.step(zero)
        out.append(obs)
    return out


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_two_envs_side_by_side_match_single_envs(mode):
    kwargs = dict(n_throws=1, duration_scale=0.2, width=32, height=32)
    # async: spawned workers (a forked one would inherit this process's EGL state and hang)
    extra = {"vector_kwargs": {"context": "spawn"}} if mode == "async" else {}
    vec = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode=mode, **extra, **kwargs)
    try:
        assert vec.num_envs == 2 and vec.single_action_space.shape == (17,)
        batched = _rollout(vec, [3, 4])
    finally:
        vec.close()
    for i, seed in enumerate((3, 4)):
        single = gym.make(ENV_ID, **kwargs)
        try:
            alone = _rollout(single, seed)
        finally:
            single.close()
        for b, a in zip(batched, alone):
            assert b["rgb"].shape == (2, 32, 32, 3)
            for key in ("rgb", "mask", "kinematics", "events"):
                np.testing.assert_array_equal(b[key][i], a[key])
    assert not np.array_equal(batched[0]["rgb"][0], batched[0]["rgb"][1])  # the seeds place the needle apart
