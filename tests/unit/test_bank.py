"""Segment banks, their collection and the behaviour policies."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Sequence

import numpy as np
import pytest

from flora.errors import ConfigError, DataError
from flora.preferences.bank import SegmentBank, cli_collect, collect_bank, plan_episodes
from flora.preferences.policies import POLICIES, NoisyPolicy, make_policy, register_policy
from flora.seeding import make_rng
from flora.types import Trajectory

STYLE = "toy/style"


def _toy_traj(episode: int, length: int) -> Trajectory:
    """obs[:, 0] = 1000 * episode + step, so a segment's rows reveal where they came from."""
    step = np.arange(length, dtype=np.float32)
    obs = np.stack([1000 * episode + step, -step], axis=1).astype(np.float32)
    return Trajectory(obs=obs, next_obs=obs + 0.5, act=np.ones((length, 1), np.float32) * episode,
                      original=step.copy(), styles={STYLE: -step, "toy/other": step * 2},
                      success=step >= length - 1)


@pytest.fixture
def toy():
    meta = {"env": "cheetah-run", "seed": 0, "policy": "toy", "steps": 10, "created": "2026-01-01T00:00:00Z"}
    return SegmentBank.from_trajectories([_toy_traj(0, 3), _toy_traj(1, 5), _toy_traj(2, 2)], meta)


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """A small real bank: 1200 cheetah steps = one whole and one cut episode."""
    return collect_bank("cheetah", 1200, "noisy", seed=3, progress=False)


# -- structure and sampling ------------------------------------------------------------------

def test_from_trajectories_layout(toy):
    assert len(toy) == 10 and toy.n_episodes == 3
    np.testing.assert_array_equal(toy.episode, [0, 0, 0, 1, 1, 1, 1, 1, 2, 2])
    np.testing.assert_array_equal(toy.step, [0, 1, 2, 0, 1, 2, 3, 4, 0, 1])
    assert toy.obs.dtype == np.float32 and toy.success.dtype == bool and toy.episode.dtype == np.int64
    assert not toy.obs.flags.writeable
    np.testing.assert_array_equal(toy.episode_returns(toy.original), [3, 10, 1])


def test_segments_stay_in_one_episode_and_reach_the_last_start(toy):
    rng = np.random.default_rng(0)
    batch = toy.sample_segments(4000, 3, rng, STYLE)
    assert batch.obs.shape == (4000, 3, 2) and batch.act.shape == (4000, 3, 1) and batch.style.shape == (4000, 3)
    # rows are consecutive steps of the named episode
    expected = 1000 * batch.episode[:, None] + batch.start[:, None] + np.arange(3)
    np.testing.assert_array_equal(batch.obs[:, :, 0], expected)
    np.testing.assert_array_equal(batch.style, -(batch.start[:, None] + np.arange(3)))
    # valid starts: episode 0 -> {0}; episode 1 (T=5) -> {0, 1, 2} (2 = T - L is the last one); episode 2 is too short
    counts = Counter(zip(batch.episode.tolist(), batch.start.tolist()))
    assert set(counts) == {(0, 0), (1, 0), (1, 1), (1, 2)}
    for c in counts.values():  # uniform over the 4 valid (episode, start) pairs: 1000 each, sd ~27
        assert 850 < c < 1150


def test_segment_of_full_episode_length_is_allowed(toy):
    batch = toy.sample_segments(50, 5, np.random.default_rng(1), STYLE)
    assert set(batch.episode.tolist()) == {1} and set(batch.start.tolist()) == {0}


def test_no_long_enough_episode_or_unknown_style_is_a_data_error(toy):
    with pytest.raises(DataError, match="no episode has 6 steps"):
        toy.sample_segments(2, 6, np.random.default_rng(0), STYLE)
    with pytest.raises(DataError, match="no/such"):
        toy.sample_segments(2, 2, np.random.default_rng(0), "no/such")


def test_pairs_and_transitions(toy):
    rng = np.random.default_rng(2)
    pairs = toy.sample_pairs(64, 2, rng, "toy/other")
    assert len(pairs) == 64 and pairs.first.length == 2
    assert not np.array_equal(pairs.first.obs, pairs.second.obs)
    tr = toy.transitions(100, rng, STYLE)
    assert tr.obs.shape == (100, 2) and tr.act.shape == (100, 1) and tr.style.shape == (100,)
    np.testing.assert_array_equal(tr.next_obs, tr.obs + 0.5)
    np.testing.assert_array_equal(tr.style, -tr.original)


def test_sampling_is_deterministic_given_the_generator(real):
    a = real.sample_pairs(8, 50, np.random.default_rng(5), "cheetah/head_height")
    b = real.sample_pairs(8, 50, np.random.default_rng(5), "cheetah/head_height")
    np.testing.assert_array_equal(a.first.obs, b.first.obs)
    np.testing.assert_array_equal(a.second.style, b.second.style)


def test_split_by_whole_episodes(real, toy):
    train, held = toy.split(0.34, np.random.default_rng(0))
    assert train.n_episodes == 2 and held.n_episodes == 1
    assert set(np.unique(train.episode)).isdisjoint(np.unique(held.episode))
    assert len(train) + len(held) == len(toy)
    assert held.meta["split"]["part"] == "heldout" and train.meta["env"] == toy.meta["env"]
    one_train, one_held = real.split(0.5, np.random.default_rng(1))
    assert {one_train.n_episodes, one_held.n_episodes} == {1}
    with pytest.raises(ConfigError, match="holdout"):
        toy.split(1.0, np.random.default_rng(0))
    with pytest.raises(DataError, match="2"):
        held.split(0.5, np.random.default_rng(0))


def test_non_contiguous_episodes_are_rejected(toy):
    episode = toy.episode.copy()
    episode[-1] = 0  # episode 0 appears again at the end
    with pytest.raises(DataError, match="contiguous|step"):
        SegmentBank(toy.obs, toy.next_obs, toy.act, toy.original, toy.styles, toy.success, episode, toy.step, toy.meta)


# -- persistence -----------------------------------------------------------------------------

def test_save_load_round_trip_and_hash(toy, tmp_path):
    path = toy.save(tmp_path / "sub" / "bank.npz")
    assert os.listdir(path.parent) == ["bank.npz"]  # no temp file left behind
    loaded = SegmentBank.load(path, env="cheetah")
    for f in ("obs", "next_obs", "act", "original", "success", "episode", "step"):
        np.testing.assert_array_equal(getattr(loaded, f), getattr(toy, f))
        assert getattr(loaded, f).dtype == getattr(toy, f).dtype
    assert loaded.styles.keys() == toy.styles.keys() and loaded.meta == toy.meta
    assert loaded.content_hash() == toy.content_hash()
    later = SegmentBank(toy.obs, toy.next_obs, toy.act, toy.original, toy.styles, toy.success, toy.episode,
                        toy.step, toy.meta | {"created": "2030-01-01"})
    assert later.content_hash() == toy.content_hash()  # the time stamp is not content
    changed = toy.original.copy()
    changed[0] += 1
    other = SegmentBank(toy.obs, toy.next_obs, toy.act, changed, toy.styles, toy.success, toy.episode, toy.step, toy.meta)
    assert other.content_hash() != toy.content_hash()
    toy.save(path)  # overwriting is fine
    assert SegmentBank.load(path).content_hash() == toy.content_hash()


def test_missing_file_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="nope.npz"):
        SegmentBank.load(tmp_path / "nope.npz")


@pytest.mark.parametrize("keep", [0.5, 0.9, 20])
def test_truncated_file_is_a_data_error_naming_it(real, tmp_path, keep):
    path = real.save(tmp_path / "real.npz")
    data = path.read_bytes()
    cut = int(len(data) * keep) if keep < 1 else keep
    path.write_bytes(data[:cut])
    with pytest.raises(DataError, match="real.npz.*(truncated|corrupt)"):
        SegmentBank.load(path)


def test_wrong_env_names_both(toy, tmp_path):
    path = toy.save(tmp_path / "b.npz")
    with pytest.raises(DataError, match=r"b\.npz.*'cheetah-run'.*'walker-walk'"):
        SegmentBank.load(path, env="walker")


def test_missing_arrays_are_named(toy, tmp_path):
    path = tmp_path / "partial.npz"
    np.savez(path, obs=toy.obs, act=toy.act)
    with pytest.raises(DataError, match="partial.npz.*lacks arrays.*next_obs"):
        SegmentBank.load(path)


# -- collection ------------------------------------------------------------------------------

def test_plan_episodes():
    assert [n for n, _ in plan_episodes(2500, 1000)] == [1000, 1000, 500]
    assert [n for n, _ in plan_episodes(3000, 1000)] == [1000, 1000, 1000]
    assert plan_episodes(0, 500) == []
    assert sum(n for n, _ in plan_episodes(12345, 1000)) == 12345
    seeds = [s for _, s in plan_episodes(5000, 1000, seed=1)]
    assert len(set(seeds)) == 5 and seeds == [s for _, s in plan_episodes(5000, 1000, seed=1)]
    assert seeds != [s for _, s in plan_episodes(5000, 1000, seed=2)]


def test_a_bank_is_the_same_however_many_workers_collect_it():
    """The cache keys a bank by (env, steps, policy, seed): its content must not depend on the worker pool, or a
    bank built by a 2-worker trial would be served to a 1-worker trial as if it were its own."""
    from flora.envs.worker import EnvWorker

    one = collect_bank("cheetah", 2300, "noisy", seed=5, progress=False)
    for n in (2, 3):
        pool = [EnvWorker("cheetah", 11 * n, i) for i in range(n)]  # any worker seeds, any indices
        assert collect_bank("cheetah", 2300, "noisy", seed=5, workers=pool, progress=False).content_hash() == \
            one.content_hash()
    np.testing.assert_array_equal(one.episode_lengths, [1000, 1000, 300])


def test_collect_bank_layout_and_determinism(real):
    assert real.env == "cheetah-run" and len(real) == 1200
    np.testing.assert_array_equal(real.episode_lengths, [1000, 200])
    assert set(real.styles) == {"cheetah/head_height", "cheetah/rootz"}
    assert real.meta["policy"] == "noisy" and real.meta["versions"]["mujoco"] == "3.3.0"
    again = collect_bank("cheetah-run", 1200, "noisy", seed=3, progress=False)
    assert again.content_hash() == real.content_hash()
    assert collect_bank("cheetah-run", 1200, "noisy", seed=4, progress=False).content_hash() != real.content_hash()
    text = real.summary()
    assert "cheetah-run" in text and "1200 steps" in text and "2 episodes" in text and "cheetah/rootz" in text


def test_collect_bank_with_duck_typed_workers():
    """Any object with collect(steps, policy, seed) works (the Ray layer passes proxies)."""
    from flora.envs.worker import EnvWorker

    events = []

    class Lazy(Sequence):  # like a Ray proxy's pending result: computed on first use
        def __init__(self, index, fn):
            self.index, self.fn, self.value = index, fn, None

        def _get(self):
            if self.value is None:
                events.append(("resolve", self.index))
                self.value = self.fn()
            return self.value

        def __len__(self):
            return len(self._get())

        def __getitem__(self, i):
            return self._get()[i]

    class Proxy:
        def __init__(self, index):
            self.index, self.worker, self.calls = index, EnvWorker("cheetah", 1, index), []

        def collect(self, steps, policy, seed):
            self.calls.append((steps, seed))
            events.append(("submit", self.index))
            return Lazy(self.index, lambda: self.worker.collect(steps, policy, seed))

    proxies = [Proxy(0), Proxy(1)]
    bank = collect_bank("cheetah", 1500, "random", seed=1, workers=proxies, progress=False)
    assert [[n for n, _ in p.calls] for p in proxies] == [[1000], [500]]  # episode j on worker j % 2
    assert events == [("submit", 0), ("submit", 1), ("resolve", 0), ("resolve", 1)]  # episodes can run in parallel
    np.testing.assert_array_equal(bank.episode_lengths, [1000, 500])
    np.testing.assert_array_equal(np.unique(bank.episode), [0, 1])
    local = collect_bank("cheetah", 1500, "random", seed=1, workers=[EnvWorker("cheetah", 1, i) for i in range(2)],
                         progress=False)
    assert local.content_hash() == bank.content_hash()


def test_collect_bank_bad_input():
    with pytest.raises(ConfigError, match="env"):
        collect_bank("nope", 10, "random", 0, progress=False)
    with pytest.raises(ConfigError, match="policy"):
        collect_bank("cheetah", 10, "greedy", 0, progress=False)
    with pytest.raises(ConfigError, match="steps"):
        collect_bank("cheetah", 0, "random", 0, progress=False)


def test_cli_collect(tmp_path, capsys):
    out = tmp_path / "bank.npz"
    assert cli_collect("button-press", 120, "noisy", 0, str(out)) == 0
    bank = SegmentBank.load(out, env="button-press-v3")
    assert len(bank) == 120 and bank.obs.shape == (120, 39) and set(bank.styles) == {"metaworld/hand_x", "metaworld/slow_hand"}
    assert "button-press" in capsys.readouterr().out


# -- behaviour policies ----------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["random", "noisy"])
def test_policy_determinism_and_bounds(kind):
    def run(seed):
        pi = make_policy(kind, 5, np.random.default_rng(seed))
        acts = []
        for _ in range(4):
            pi.reset()
            acts += [pi.act(np.zeros(3)) for _ in range(30)]
        return np.array(acts)

    a, b, c = run(0), run(0), run(1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.dtype == np.float32 and a.shape == (120, 5) and np.all(np.abs(a) <= 1)


def test_noisy_policy_spans_modes_and_time_scales():
    pi = NoisyPolicy(2, np.random.default_rng(0))
    seen = Counter()
    lag1 = {}
    for _ in range(200):
        pi.reset()
        seen[pi.mode] += 1
        if pi.mode == "correlated":
            x = np.array([pi.act(None) for _ in range(300)])[:, 0]
            lag1.setdefault(pi.params["tau"], []).append(np.corrcoef(x[:-1], x[1:])[0, 1])
    assert set(seen) == set(NoisyPolicy.MODES)
    assert set(lag1) == set(NoisyPolicy.TAUS)
    # longer time scales are smoother: lag-1 autocorrelation grows with tau
    means = [np.nanmean(lag1[t]) for t in sorted(lag1)]
    assert means == sorted(means) and means[0] > 0.3 and means[-1] > 0.9


def test_policy_registry():
    with pytest.raises(ConfigError, match="policy"):
        make_policy("agent", 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="already"):
        register_policy("random", POLICIES["random"])


# -- agent snapshots and agent banks ---------------------------------------------------------

def _actor(env: str, seed: int, hidden: int = 32) -> dict[str, np.ndarray]:
    """A real (untrained) SAC actor for ``env``; different seeds act differently."""
    from flora.agents.sac import SAC, SACParams
    from flora.envs import registry
    from flora.seeding import child_seed

    t = registry.spec(env)
    return SAC(SACParams(obs_dim=t.obs_dim, act_dim=t.act_dim, hidden=hidden, bf16=False),
               child_seed(seed, "test-actor"), threads=1).actor_numpy()


@pytest.fixture
def cheetah_set(tmp_path):
    """A snapshot set of two cheetah actors in its own directory."""
    from flora.agents.snapshots import save_set

    d = tmp_path / "agents"
    save_set(d, "cheetah", [(0, _actor("cheetah", 0), 1.0), (100, _actor("cheetah", 1), 2.0)])
    return d


def test_snapshot_round_trip(cheetah_set):
    from flora.agents.policy import NumpyActor
    from flora.agents.snapshots import file_sha256, load_snapshots, read_manifest

    snaps = load_snapshots(cheetah_set, "cheetah-run")
    m = read_manifest(cheetah_set)
    assert [s.step for s in snaps] == [0, 100] and [s.eval_return for s in snaps] == [1.0, 2.0]
    assert all(file_sha256(cheetah_set / r["file"]) == r["sha256"] for r in m["snapshots"])
    want = _actor("cheetah", 1)
    assert set(snaps[1].weights) == set(want)
    for k in want:
        np.testing.assert_array_equal(snaps[1].weights[k], want[k])
    obs = np.random.default_rng(0).normal(size=(4, 17)).astype(np.float32)
    np.testing.assert_array_equal(NumpyActor(snaps[1].weights, 6).act(obs), NumpyActor(want, 6).act(obs))


def test_snapshot_with_another_sha256_is_refused(cheetah_set):
    from flora.agents.snapshots import load_snapshots, save_actor

    save_actor(cheetah_set / "step_0000100.safetensors", _actor("cheetah", 7))  # swapped behind the manifest's back
    with pytest.raises(DataError, match=r"step_0000100\.safetensors has sha256"):
        load_snapshots(cheetah_set, "cheetah")


def test_snapshot_with_non_finite_weights_is_refused(cheetah_set):
    import json

    from safetensors.numpy import save_file

    from flora.agents.snapshots import file_sha256, load_snapshots, save_actor

    w = _actor("cheetah", 1)
    w["weights.1"][0, 3, 5] = np.nan
    with pytest.raises(DataError, match="not finite"):
        save_actor(cheetah_set / "bad.safetensors", w)
    path = cheetah_set / "step_0000100.safetensors"
    save_file(w, str(path))  # written without the check, with a manifest that matches it
    m = json.loads((cheetah_set / "manifest.json").read_text())
    m["snapshots"][1]["sha256"] = file_sha256(path)
    (cheetah_set / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match=r"step_0000100\.safetensors: layer 1 holds non-finite"):
        load_snapshots(cheetah_set, "cheetah")


def test_snapshot_set_for_another_task_or_shape_is_refused(cheetah_set, tmp_path):
    import json

    from flora.agents.snapshots import load_snapshots

    with pytest.raises(DataError, match="is for 'cheetah-run', not 'walker-walk'"):
        load_snapshots(cheetah_set, "walker")
    m = json.loads((cheetah_set / "manifest.json").read_text())
    (cheetah_set / "manifest.json").write_text(json.dumps({**m, "env": "walker-walk"}))
    with pytest.raises(DataError, match=r"step_0000000\.safetensors: layer 0 has shapes \(1, 17, 32\)"):
        load_snapshots(cheetah_set, "walker")
    m["snapshots"][0]["file"] = "../step_0000000.safetensors"
    (cheetah_set / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match="plain file name"):
        load_snapshots(cheetah_set, "cheetah")
    with pytest.raises(DataError, match="no manifest.json"):
        load_snapshots(tmp_path / "nowhere", "cheetah")


def test_agent_mixture_draws_every_behaviour_from_its_generator():
    from flora.agents.policy import NumpyActor
    from flora.preferences.policies import AgentMixturePolicy

    actors = [NumpyActor(_actor("cheetah", i), 6) for i in range(3)]
    pi = make_policy("agents", 6, make_rng(0, "test-mixture"), actors)
    seen = Counter()
    for _ in range(2000):
        pi.reset()
        seen[(pi.mode, pi.params.get("snapshot"), pi.params["sigma"]) if pi.mode == "agent" else "noisy"] += 1
    share = seen.pop("noisy") / 2000
    assert abs(share - AgentMixturePolicy.NOISY_SHARE) < 0.03
    assert set(seen) == {("agent", float(i), s) for i in range(3) for s in AgentMixturePolicy.SIGMAS}
    # sigma 0 is the snapshot itself; sigma > 0 perturbs it
    obs = np.random.default_rng(1).normal(size=17).astype(np.float32)
    while not (pi.mode == "agent" and pi.params["sigma"] == 0.0):
        pi.reset()
    np.testing.assert_array_equal(pi.act(obs), actors[int(pi.params["snapshot"])].act(obs))
    with pytest.raises(ValueError, match="snapshot actors"):
        make_policy("agents", 6, np.random.default_rng(0))


def test_agent_bank_is_deterministic_per_seed(cheetah_set):
    a = collect_bank("cheetah", 3000, "agents", 0, progress=False, agents=str(cheetah_set))
    b = collect_bank("cheetah", 3000, "agents", 0, progress=False, agents=str(cheetah_set))
    c = collect_bank("cheetah", 3000, "agents", 1, progress=False, agents=str(cheetah_set))
    assert a.content_hash() == b.content_hash()
    np.testing.assert_array_equal(a.act, b.act)
    assert not np.array_equal(a.act, c.act)
    assert a.meta["policy"] == "agents" and a.meta["agents"]["dir"] == str(cheetah_set)
    assert [s["step"] for s in a.meta["agents"]["snapshots"]] == [0, 100]


def test_agent_bank_cache_key_follows_the_snapshot_files(cheetah_set, flora_cache):
    from flora.agents.snapshots import save_actor, save_set
    from flora.config import trial_config
    from flora.preferences.bank import policy_key
    from flora.trial import TrialCoordinator

    assert policy_key("cheetah", "noisy") == "noisy"  # keys of non-agent banks are unchanged
    before = policy_key("cheetah", "agents", str(cheetah_set))
    bank_before = collect_bank("cheetah", 1000, "agents", 0, progress=False, agents=str(cheetah_set))
    cfg = trial_config({"env": {"name": "cheetah"}, "bank": {"steps": 1000, "agents": str(cheetah_set)}})
    path_before = TrialCoordinator(cfg).bank_path()

    # the same step, new weights: only the files' sha256 can tell the sets apart
    save_set(cheetah_set, "cheetah", [(0, _actor("cheetah", 0), 1.0), (100, _actor("cheetah", 5), 2.0)])
    assert policy_key("cheetah", "agents", str(cheetah_set)) != before
    bank_after = collect_bank("cheetah", 1000, "agents", 0, progress=False, agents=str(cheetah_set))
    assert bank_after.content_hash() != bank_before.content_hash()
    path_after = TrialCoordinator(cfg).bank_path()
    assert path_after != path_before and path_before.exists()
    assert SegmentBank.load(path_after).meta["agents"] == bank_after.meta["agents"]
    # a file swapped without its manifest is refused, not silently collected under the old key
    save_actor(cheetah_set / "step_0000100.safetensors", _actor("cheetah", 6))
    with pytest.raises(DataError, match="sha256"):
        collect_bank("cheetah", 1000, "agents", 0, progress=False, agents=str(cheetah_set))


def test_bank_config_agents():
    from flora.config import BankConfig, trial_config

    assert BankConfig().policy == "agents"
    with pytest.raises(ConfigError, match=r"^bank\.agents: "):
        trial_config({"bank": {"policy": "noisy", "agents": "/some/set"}})
    with pytest.raises(ConfigError, match=r"^bank\.policy: "):
        trial_config({"bank": {"policy": "agent"}})
    with pytest.raises(ConfigError, match="agents"):
        collect_bank("cheetah", 10, "noisy", 0, progress=False, agents="/some/set")


def test_every_task_ships_a_valid_snapshot_set():
    from flora.agents.snapshots import default_dir, load_snapshots, read_manifest
    from flora.envs import registry

    for t in registry.TASKS:
        snaps = load_snapshots(default_dir(t.name), t.name)
        m = read_manifest(default_dir(t.name))
        assert snaps[0].step == 0 and len(snaps) >= 4, t.name
        assert [s.step for s in snaps] == sorted(s.step for s in snaps) and snaps[-1].step == m["steps"], t.name
        assert m["command"].startswith("flora bank agents") and "sha256" not in m["command"], t.name


def test_workers_act_with_snapshots_without_torch(cheetah_set):
    """Env workers collect agent banks in numpy only (NumpyActor): no torch import, so no torch threads."""
    import subprocess
    import sys

    code = ("import sys\nfrom flora.envs.worker import EnvWorker\n"
            f"t = EnvWorker('cheetah', 0).collect(1200, 'agents:{cheetah_set}', 0)\n"
            "assert [len(x) for x in t] == [1000, 200]\n"
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"


def test_agent_bank_spans_more_of_walkers_return_range_than_noisy():
    """The shipped walker snapshots (untrained ... trained SAC) reach far past what noisy motion does."""
    agents = collect_bank("walker", 12_000, "agents", 0, progress=False)
    noisy = collect_bank("walker", 12_000, "noisy", 0, progress=False)
    ra, rn = agents.episode_returns(agents.original), noisy.episode_returns(noisy.original)
    assert ra.max() - ra.min() > 3 * (rn.max() - rn.min())
    assert ra.max() > rn.max() + 100


def test_bank_agents_trains_and_saves_snapshots(tmp_path, capsys):
    """`flora bank agents`, tiny: the step-0 actor is untrained, later ones differ, the set loads back."""
    from flora.agents.snapshots import load_snapshots, read_manifest
    from flora_cli.main import main

    out = tmp_path / "set"
    argv = ["bank", "agents", "--env", "cheetah", "--steps", "200", "--snapshots", "0,100,200", "--eval-episodes", "1",
            "--set", "agent.hidden=16", "--set", "agent.batch=16", "--set", "online.seed_steps=50",
            "--set", "agent.bf16=false", "--out", str(out)]
    assert main(argv) == 0
    m = read_manifest(out)
    snaps = load_snapshots(out, "cheetah")
    assert [s.step for s in snaps] == [0, 100, 200] and m["steps"] == 200
    assert m["config"]["online"]["reward"] == "original" and m["config"]["agent"]["hidden"] == 16
    assert all(np.isfinite(s.eval_return) for s in snaps)
    w = [s.weights["weights.0"] for s in snaps]
    assert not np.array_equal(w[0], w[1]) and not np.array_equal(w[1], w[2])  # SAC updates ran in between
    assert "step     100: eval return" in capsys.readouterr().out
    assert main(argv) == 2  # an existing set is never overwritten
    assert main([*argv[:-1], str(tmp_path / "other"), "--set", "online.reward=target"]) == 2
    assert "online.reward: is set by `flora bank agents`" in capsys.readouterr().err


def test_a_worker_reloads_a_snapshot_set_rewritten_in_place(cheetah_set):
    from flora.agents.snapshots import save_set
    from flora.envs.worker import EnvWorker

    w = EnvWorker("cheetah", 0)
    def acts(worker):  # three episodes: at least one acts with an agent (each is noisy with p = 0.25)
        return np.concatenate([t.act for t in worker.collect(2100, f"agents:{cheetah_set}", 3)])

    before = acts(w)
    save_set(cheetah_set, "cheetah", [(0, _actor("cheetah", 8), 1.0), (100, _actor("cheetah", 9), 2.0)])
    after, fresh = acts(w), acts(EnvWorker("cheetah", 0))
    np.testing.assert_array_equal(after, fresh)  # the same call on a fresh worker: the set now on disk
    assert not np.array_equal(before, after)
