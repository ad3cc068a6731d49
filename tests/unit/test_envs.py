"""FloraEnv over the six paper tasks and EnvWorker (docs/reference-notes.md, 'Environments')."""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest

from flora.envs import registry
from flora.envs.listing import format_env_list
from flora.envs.worker import EnvWorker

ALL = registry.names()


@pytest.fixture(scope="module")
def env_of():
    made = {}

    def get(name):
        if name not in made:
            made[name] = registry.make(name, 0)
        return made[name]

    yield get
    for env in made.values():
        env.close()


def _actions(act_dim: int, n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, act_dim)).astype(np.float32)


def _rollout(env, actions, seed):
    obs, _ = env.reset(seed=seed)
    out_obs, out_rew, out_style = [obs], [], []
    for a in actions:
        obs, r, _, _, info = env.step(a)
        out_obs.append(obs)
        out_rew.append(r)
        out_style.append(list(info["styles"].values()))
    return np.array(out_obs), np.array(out_rew), np.array(out_style)


@pytest.mark.parametrize("name", ALL)
def test_spaces_dtypes_and_info(env_of, name):
    env = env_of(name)
    task = env.task
    assert env.observation_space.shape == (task.obs_dim,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (task.act_dim,) and env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=1)
    assert obs.shape == (task.obs_dim,) and obs.dtype == np.float32 and isinstance(info, dict)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs.shape == (task.obs_dim,) and obs.dtype == np.float32 and np.all(np.isfinite(obs))
    assert isinstance(reward, float) and info["original"] == reward
    assert list(info["styles"]) == list(task.styles)
    assert all(isinstance(v, float) for v in info["styles"].values())
    assert isinstance(info["success"], bool)
    assert terminated is False and truncated is False
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(task.act_dim + 1, np.float32))
    assert env.mj()[1].qpos.shape == (task.nq,)  # the table sizes qpos logs before a simulator loads


@pytest.mark.parametrize("name", ALL)
def test_same_seed_same_trajectory_different_seed_differs(name):
    n = 40
    a, b = registry.make(name, 7), registry.make(name, 7)
    acts = _actions(a.task.act_dim, n)
    first = _rollout(a, acts, None)  # constructor seed
    second = _rollout(b, acts, None)
    for x, y in zip(first, second):
        np.testing.assert_array_equal(x, y)
    # reset(seed=s) is the same as building the env with seed s
    np.testing.assert_array_equal(_rollout(a, acts, 7)[0], first[0])
    other = _rollout(b, acts, 8)
    assert not np.array_equal(other[0], first[0])
    a.close()
    b.close()


@pytest.mark.parametrize("name", ALL)
def test_episode_length_and_truncation(env_of, name):
    env = env_of(name)
    task = env.task
    env.reset(seed=2)
    zeros = np.zeros(task.act_dim, np.float32)
    flags = [env.step(zeros)[2:4] for _ in range(task.episode_len)]
    assert not any(term for term, _ in flags)
    assert [trunc for _, trunc in flags] == [False] * (task.episode_len - 1) + [True]
    assert env.t == task.episode_len
    with pytest.raises(RuntimeError, match="reset"):
        env.step(zeros)
    env.reset()
    assert env.t == 0
    env.step(zeros)


@pytest.mark.parametrize("name", ["cheetah-run", "button-press"])
def test_gymnasium_env_checker_passes(env_of, name):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # DMC observations are unbounded
        check_env(env_of(name), skip_render_check=True)


def test_step_before_reset_raises():
    env = registry.make("cheetah", 0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(6, np.float32))


def test_actions_map_affinely_onto_true_bounds(env_of):
    env = env_of("quadruped-walk")  # the one task whose bounds are not [-1, 1]
    spec = env.suite_env.action_spec()
    np.testing.assert_allclose(env.map_action(-np.ones(12)), spec.minimum)
    np.testing.assert_allclose(env.map_action(np.ones(12)), spec.maximum)
    np.testing.assert_allclose(env.map_action(np.zeros(12)), (spec.minimum + spec.maximum) / 2)
    env.reset(seed=0)
    env.step(np.ones(12, np.float32))
    np.testing.assert_allclose(env.mj()[1].ctrl, spec.maximum)


@pytest.mark.parametrize("name, sizes", [("walker-walk", {"orientations": 14, "height": 1, "velocity": 9}),
                                         ("cheetah-run", {"position": 8, "velocity": 9})])
def test_dmc_obs_is_the_observation_dict_in_order(env_of, name, sizes):
    env = env_of(name)
    obs, _ = env.reset(seed=4)
    ts_obs = env.suite_env.task.get_observation(env.suite_env.physics)
    assert {k: int(np.size(v)) for k, v in ts_obs.items()} == sizes
    expected = np.concatenate([np.atleast_1d(v) for v in ts_obs.values()]).astype(np.float32)
    np.testing.assert_array_equal(obs, expected)


def test_metaworld_resets_randomise_the_object(env_of):
    env = env_of("button-press")
    env.reset(seed=0)
    first = env.mw_env._last_rand_vec.copy()
    env.reset()
    assert not np.array_equal(first, env.mw_env._last_rand_vec)


def test_metaworld_does_not_touch_global_numpy_random():
    state = np.random.get_state()[1].copy()
    env = registry.make("drawer-close", 0)
    env.reset()
    env.step(np.zeros(4, np.float32))
    assert np.array_equal(state, np.random.get_state()[1])
    env.close()


def test_env_list_has_every_task():
    text = format_env_list()
    for task in registry.TASKS:
        assert task.name in text and f"{task.default_style}*" in text


# -- EnvWorker -------------------------------------------------------------------------------

def test_worker_collect_is_deterministic_and_cuts_the_last_episode():
    w1, w2 = EnvWorker("cheetah", 5, 1), EnvWorker("cheetah-run", 5, 1)
    a = w1.collect(1300, "noisy", seed=9)
    b = w2.collect(1300, "noisy", seed=9)
    again = w1.collect(1300, "noisy", seed=9)  # a call depends only on its arguments
    assert [len(t) for t in a] == [1000, 300]
    for x, y, z in zip(a, b, again):
        for f in ("obs", "next_obs", "act", "original", "success"):
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f))
            np.testing.assert_array_equal(getattr(x, f), getattr(z, f))
        assert x.styles.keys() == {"cheetah/head_height", "cheetah/rootz"}
        for k in x.styles:
            np.testing.assert_array_equal(x.styles[k], y.styles[k])
    t = a[0]
    assert t.obs.dtype == np.float32 and t.act.dtype == np.float32 and t.success.dtype == bool
    np.testing.assert_array_equal(t.obs[1:], t.next_obs[:-1])
    assert not t.obs.flags.writeable
    other = w1.collect(300, "noisy", seed=10)
    assert not np.array_equal(other[0].act, a[0].act[:300])
    assert pickle.loads(pickle.dumps(a))[1].obs.shape == (300, 17)


def test_collect_depends_only_on_its_arguments_not_on_the_worker():
    a = EnvWorker("walker", 0, 0).collect(20, "random", 0)[0]
    b = EnvWorker("walker", 7, 1).collect(20, "random", 0)[0]
    c = EnvWorker("walker", 0, 0).collect(20, "random", 1)[0]
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.act, b.act)
    assert not np.array_equal(a.obs[0], c.obs[0]) and not np.array_equal(a.act, c.act)


def test_worker_info_and_zero_steps():
    w = EnvWorker("button-press-v3", 0, 2)
    info = w.info()
    assert info["env"] == "button-press" and info["obs_dim"] == 39 and info["episode_len"] == 500
    assert info["styles"] == ["metaworld/hand_x", "metaworld/slow_hand"] and info["worker_index"] == 2
    assert w.collect(0, "random", 0) == []
    traj = w.collect(30, "random", 0)[0]
    assert traj.success.dtype == bool and len(traj) == 30


_GYM_CHECK = """
import json, sys
import gymnasium, numpy as np
from gymnasium.utils.env_checker import check_env
import flora.envs.gym as g
out = {}
for env_id in g.IDS:
    env = gymnasium.make(env_id, render_mode="rgb_array", width=160, height=120)
    check_env(env.unwrapped, skip_render_check=False)  # gymnasium's checker, render included
    env.reset(seed=3)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    frame = env.render()
    again = gymnasium.make(env_id)  # no render mode: no frames, no GL context
    again.reset(seed=3)
    out[env_id] = {"shape": list(frame.shape), "dtype": str(frame.dtype), "std": float(frame.std()),
                   "fps": env.metadata["render_fps"], "styles": sorted(info["styles"]), "none": again.render() is None}
    env.close(); again.close()
print(json.dumps(out))
"""


@pytest.mark.e2e
def test_every_task_is_a_registered_gymnasium_env_that_renders():
    """gymnasium.make("flora/<task>") builds each task, gymnasium's env checker passes, and rgb_array frames come
    from offscreen MuJoCo (EGL, in a fresh process: the GL backend is chosen when MuJoCo is imported)."""
    import json
    import os
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", _GYM_CHECK], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "MUJOCO_GL": "egl"})
    assert p.returncode == 0, p.stderr[-3000:]
    assert "Traceback" not in p.stderr and "Exception ignored" not in p.stderr, p.stderr[-2000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert sorted(got) == sorted(f"flora/{n}" for n in registry.names())
    for env_id, g in got.items():
        assert g["shape"] == [120, 160, 3] and g["dtype"] == "uint8", env_id
        assert g["std"] > 5, f"{env_id}: the frame is blank"
        assert g["none"], f"{env_id}: render() without a render mode must return None"
        assert g["styles"] == sorted(registry.spec(env_id.split("/", 1)[1]).styles)
    assert got["flora/walker-walk"]["fps"] == 40 and got["flora/drawer-close"]["fps"] == 80  # the control rates
