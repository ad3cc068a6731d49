"""An online trial's final actor as a policy artifact (flora/envs/video.py): what a sweep logs as policy/seed<k>
and ``flora report`` renders. The round trip is bitwise, and a folder from elsewhere is data: a tampered,
non-finite, mismatched or pickled file is refused with a DataError naming it, and nothing in it ever runs."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from flora.agents.policy import NumpyActor
from flora.config import to_dict, trial_config
from flora.envs import registry
from flora.envs.video import POLICY_FILE, POLICY_MANIFEST, POLICY_STATE, load_policy, save_policy
from flora.errors import DataError
from tests.conftest import TINY_ONLINE

WALKER = registry.spec("walker-walk")


class _Payload:
    """Unpickling this writes a marker file: proof that code from the file ran."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def trial():
    """A short SAC run on the true reward (no learner, no ψ0): its result and the agent that made it."""
    from flora.online.trial import OnlineTrial

    cfg = trial_config(copy.deepcopy(TINY_ONLINE), **{"online.reward": "original", "online.steps": 300,
                                                      "online.seed_steps": 100, "online.eval_every": 300})
    t = OnlineTrial(cfg)
    return t, t.run()


def _saved(tmp_path, trial):
    t, result = trial
    return save_policy(tmp_path / "policy", result)


def test_the_result_carries_the_final_actor_and_the_round_trip_is_bitwise(tmp_path, trial):
    t, result = trial
    weights = result[POLICY_STATE]
    assert all(isinstance(v, np.ndarray) for v in weights.values())  # numpy only crosses processes
    live = t.agent.actor_numpy()
    assert sorted(weights) == sorted(live) and all(np.array_equal(weights[k], live[k]) for k in live)
    folder = save_policy(tmp_path / "policy", result)
    assert sorted(p.name for p in folder.iterdir()) == [POLICY_FILE, POLICY_MANIFEST]
    policy, env, label = load_policy(folder)
    assert env == "walker-walk" and "sac/original" in label and "300 env steps" in label
    mine = NumpyActor(weights, WALKER.act_dim)
    obs = np.random.default_rng(0).normal(size=(64, WALKER.obs_dim)).astype(np.float32)
    for o in obs:
        assert policy.act(o).tobytes() == mine.act(o).tobytes()
    # and the policy is the agent's deterministic one (float32 rounding apart, as the eval workers)
    assert np.allclose(policy.act(obs[0]), t.agent.act(obs[0], deterministic=True), atol=1e-5)


def test_a_run_with_a_run_directory_keeps_its_actor_in_the_checkpoint_only(tmp_path):
    from flora.online.trial import run_online_trial

    cfg = trial_config(copy.deepcopy(TINY_ONLINE), **{"online.reward": "original", "online.steps": 150,
                                                      "online.seed_steps": 100, "online.eval_every": 150})
    result = run_online_trial(cfg, run_dir=tmp_path / "run")
    assert POLICY_STATE not in result  # flora train writes its result as JSON; the agent is in its checkpoint
    json.dumps(result, default=float)


def _rewrite(folder, weights, manifest_changes=None):
    """Replace the actor file and keep the manifest's hash in step, so the check under test is the one that bites."""
    from safetensors.numpy import save

    data = save({k: np.ascontiguousarray(v) for k, v in weights.items()})
    (folder / POLICY_FILE).write_bytes(data)
    m = json.loads((folder / POLICY_MANIFEST).read_text())
    m.update({"sha256": hashlib.sha256(data).hexdigest(), **(manifest_changes or {})})
    (folder / POLICY_MANIFEST).write_text(json.dumps(m))


def test_non_finite_weights_are_refused(tmp_path, trial):
    folder = _saved(tmp_path, trial)
    weights = {k: v.copy() for k, v in trial[1][POLICY_STATE].items()}
    weights["weights.1"][0, 3, 2] = np.nan
    _rewrite(folder, weights)
    with pytest.raises(DataError, match="non-finite") as err:
        load_policy(folder)
    assert str(folder) in str(err.value)
    with pytest.raises(DataError, match="non-finite"):  # and never saved in the first place
        save_policy(tmp_path / "again", {**trial[1], POLICY_STATE: weights})


@pytest.mark.parametrize("case", ["other task", "sizes", "shapes", "swapped file", "layout", "path", "format"])
def test_a_mismatched_policy_is_refused(tmp_path, trial, case):
    folder = _saved(tmp_path, trial)
    weights = {k: v.copy() for k, v in trial[1][POLICY_STATE].items()}
    cheetah = registry.spec("cheetah-run")
    if case == "other task":  # a walker actor labelled as cheetah's: the sizes no longer match the task
        _rewrite(folder, weights, {"env": "cheetah-run"})
        match = "not cheetah-run's"
    elif case == "sizes":
        _rewrite(folder, weights, {"obs_dim": WALKER.obs_dim + 1})
        match = "are not walker-walk's"
    elif case == "shapes":  # consistent manifest, actor of the wrong width
        _rewrite(folder, weights, {"env": "cheetah-run", "obs_dim": cheetah.obs_dim, "act_dim": cheetah.act_dim})
        match = "layer 0 has shapes"
    elif case == "swapped file":  # the manifest's hash no longer matches
        weights["biases.0"] += 1.0
        from safetensors.numpy import save

        (folder / POLICY_FILE).write_bytes(save(weights))
        match = "sha256"
    elif case == "layout":
        del weights["biases.1"]
        _rewrite(folder, weights)
        match = "not a SAC actor"
    elif case == "path":  # a manifest may not point outside the folder
        m = json.loads((folder / POLICY_MANIFEST).read_text())
        (folder / POLICY_MANIFEST).write_text(json.dumps({**m, "file": "../../etc/passwd"}))
        match = "must be actor.safetensors"
    else:
        m = json.loads((folder / POLICY_MANIFEST).read_text())
        (folder / POLICY_MANIFEST).write_text(json.dumps({**m, "format": 99}))
        match = "format 99"
    with pytest.raises(DataError, match=match):
        load_policy(folder)


def test_a_pickle_or_garbage_is_refused_and_never_runs(tmp_path, trial):
    marker = tmp_path / "pwned"
    folder = _saved(tmp_path, trial)
    data = pickle.dumps(_Payload(str(marker)))
    (folder / POLICY_FILE).write_bytes(data)
    m = json.loads((folder / POLICY_MANIFEST).read_text())
    (folder / POLICY_MANIFEST).write_text(json.dumps({**m, "sha256": hashlib.sha256(data).hexdigest()}))
    with pytest.raises(DataError, match="not a valid safetensors"):
        load_policy(folder)
    assert not marker.exists()
    (folder / POLICY_MANIFEST).write_text("{not json")
    with pytest.raises(DataError, match="not a flora policy artifact"):
        load_policy(folder)
    (folder / POLICY_MANIFEST).write_text(json.dumps(["a list"]))
    with pytest.raises(DataError, match="not a flora policy manifest"):
        load_policy(folder)
    with pytest.raises(DataError, match="not a policy folder"):
        load_policy(tmp_path / "nowhere")


@pytest.mark.e2e
def test_flora_render_plays_a_policy_artifact(tmp_path, trial):
    folder = _saved(tmp_path, trial)
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    p = subprocess.run([sys.executable, "-m", "flora_cli", "render", "--policy", str(folder), "--steps", "4",
                        "--width", "160", "--height", "120", "--out", "clip.mp4", "--json", "clip.json"],
                       capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    stats = json.loads((tmp_path / "clip.json").read_text())
    assert stats["env"] == "walker-walk" and stats["steps"] == 4 and set(stats["returns"]) >= {"original",
                                                                                           "walker/upright"}
    assert (tmp_path / "clip.mp4").stat().st_size > 0
    for args, key in ((["--policy", str(folder), "--env", "cheetah"], "--env"),
                      (["--policy", str(folder), "--run", "x"], "--policy"),
                      (["--policy", str(tmp_path / "missing")], "--policy")):
        p = subprocess.run([sys.executable, "-m", "flora_cli", "render", *args, "--out", "bad.mp4"],
                           capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
        assert p.returncode == 2 and key in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
        assert not (tmp_path / "bad.mp4").exists()
