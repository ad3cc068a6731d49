"""Actor snapshots along one SAC run on a task's original reward: behaviour of every competence level.

The offline tier's banks need the whole range of original return (the paper's agents run from
random to expert), not only random and noisy motion. ``flora bank agents`` trains SAC on the task's
own reward (the online trial with ``online.reward: original``) and saves the deterministic actor at
chosen env steps; step 0 is the untrained actor. Each snapshot directory holds

  step_<NNNNNNN>.safetensors   the actor of :meth:`flora.agents.sac.SAC.actor_numpy` (fp32, no pickle)
  manifest.json                env, sizes, seed, the command that made it, and per snapshot: step,
                               file, sha256, mean eval return of the deterministic policy

Loading checks every file against the manifest's sha256, the layer shapes against the task's
observation and action sizes, and every weight for finiteness, so a truncated, swapped or corrupt
file is refused with a :class:`~flora.errors.DataError` naming it. The shipped sets live in
``flora/data/agents/<task>/`` (:func:`default_dir`); collection acts with
:class:`flora.agents.policy.NumpyActor`, so env workers never need torch.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence, cast

import numpy as np

from flora.cache import file_sha256
from flora.errors import ConfigError, DataError
from flora.files import write_bytes, write_text

FORMAT = 1
MANIFEST = "manifest.json"
DATA_DIR = Path(__file__).resolve().parent.parent / "data" / "agents"


@dataclass(frozen=True)
class Snapshot:
    """One loaded actor: its env step in the run, the mean eval return there, weights and file hash."""

    step: int
    eval_return: float
    weights: dict[str, np.ndarray]
    sha256: str
    file: str


def default_dir(env: str) -> Path:
    """The shipped snapshot set of ``env`` (a task name or alias): ``flora/data/agents/<task>``."""
    from flora.envs import registry

    try:
        name = registry.spec(env).name
    except KeyError as exc:
        raise ConfigError("env", str(exc.args[0])) from None
    return DATA_DIR / name


def save_actor(path: Path, weights: dict[str, np.ndarray]) -> str:
    """Write actor weights as safetensors (fp32, C-contiguous) atomically; returns the file's sha256."""
    from safetensors.numpy import save

    arrays = {k: np.ascontiguousarray(v, np.float32) for k, v in sorted(weights.items())}
    for k, v in arrays.items():
        if not np.isfinite(v).all():
            raise DataError(f"actor weight {k} for {path} is not finite; refusing to save it")
    data = save(arrays, metadata={"format": str(FORMAT), "kind": "flora-sac-actor"})
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def check_actor(weights: dict[str, np.ndarray], obs_dim: int, act_dim: int, where: str) -> None:
    """Raise DataError (naming ``where``) unless ``weights`` are a finite actor obs_dim -> 2*act_dim.

    The layout is :class:`flora.agents.sac.BatchedMLP` with n = 1: ``weights.i`` (1, in, out) and
    ``biases.i`` (1, 1, out), consecutive layers chained, the last giving mean and log-std.
    """
    n = len([k for k in weights if k.startswith("weights.")])
    want = {f"{p}.{i}" for p in ("weights", "biases") for i in range(n)}
    if n < 1 or set(weights) != want:
        raise DataError(f"{where}: not a SAC actor (arrays {sorted(weights)})")
    d_in = obs_dim
    for i in range(n):
        w, b = weights[f"weights.{i}"], weights[f"biases.{i}"]
        if w.dtype != np.float32 or b.dtype != np.float32:
            raise DataError(f"{where}: layer {i} is {w.dtype}/{b.dtype}, expected float32")
        if w.ndim != 3 or w.shape[:2] != (1, d_in) or b.shape != (1, 1, w.shape[2]):
            raise DataError(f"{where}: layer {i} has shapes {w.shape} / {b.shape}, expected (1, {d_in}, k) / (1, 1, k)")
        d_in = w.shape[2]
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise DataError(f"{where}: layer {i} holds non-finite weights")
    if d_in != 2 * act_dim:
        raise DataError(f"{where}: the actor outputs {d_in} values, expected {2 * act_dim} (mean and log-std of {act_dim} actions)")


def load_actor(path: Path, sha256: str, obs_dim: int, act_dim: int) -> dict[str, np.ndarray]:
    """Read one actor file, refusing it (DataError naming ``path``) on a hash, shape or finiteness failure."""
    from safetensors.numpy import load

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"agent snapshot {path} cannot be read ({exc.strerror})") from None
    got = hashlib.sha256(data).hexdigest()
    if got != sha256:
        raise DataError(f"agent snapshot {path} has sha256 {got[:16]}..., the manifest says {sha256[:16]}...")
    try:
        weights = load(data)
    except Exception as exc:  # safetensors raises its own SafetensorError on a malformed header
        raise DataError(f"agent snapshot {path} is not a valid safetensors file ({exc})") from None
    check_actor(weights, obs_dim, act_dim, f"agent snapshot {path}")
    return weights


def read_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a snapshot set; DataError when it is missing or malformed."""
    path = Path(directory) / MANIFEST
    try:
        m = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"agent snapshot set {directory} has no {MANIFEST}") from None
    except (OSError, ValueError) as exc:
        raise DataError(f"{path} is unreadable or not JSON ({exc})") from None
    ok = (isinstance(m, dict) and m.get("format") == FORMAT and isinstance(m.get("snapshots"), list)
          and all(isinstance(s, dict) and {"step", "file", "sha256", "eval_return"} <= set(s) for s in m["snapshots"]))
    if not ok:
        raise DataError(f"{path} is not a format-{FORMAT} agent manifest (needs format and snapshots with "
                        f"step, file, sha256, eval_return)")
    return m


def load_snapshots(directory: str | os.PathLike, env: str) -> list[Snapshot]:
    """Every snapshot of the set in ``directory``, in manifest order, checked for task ``env``.

    Raises:
      DataError: no or bad manifest, a manifest for another task, no snapshots, a file that is
        missing, differs from its sha256, is malformed, has wrong shapes or non-finite weights.
    """
    from flora.envs import registry

    directory = Path(directory)
    m = read_manifest(directory)
    task = registry.spec(env)
    if m.get("env") != task.name:
        raise DataError(f"agent snapshot set {directory} is for {m.get('env')!r}, not {task.name!r}")
    if not m["snapshots"]:
        raise DataError(f"agent snapshot set {directory} lists no snapshots")
    out = []
    for s in m["snapshots"]:
        name = str(s["file"])
        if Path(name).name != name:  # a manifest may only name files beside it
            raise DataError(f"{directory / MANIFEST}: snapshot file {name!r} must be a plain file name")
        w = load_actor(directory / name, str(s["sha256"]), task.obs_dim, task.act_dim)
        out.append(Snapshot(int(s["step"]), float(s["eval_return"]), w, str(s["sha256"]), name))
    return out


def write_manifest(directory: str | os.PathLike, manifest: dict[str, Any]) -> Path:
    """Write ``manifest`` as ``directory/manifest.json`` atomically; returns its path."""
    path = Path(directory) / MANIFEST
    write_text(path, json.dumps(manifest, indent=1) + "\n")
    return path


def save_set(directory: str | os.PathLike, env: str, actors: Sequence[tuple[int, dict[str, np.ndarray], float]],
             **extra: Any) -> dict[str, Any]:
    """Save ``(step, actor weights, eval return)`` triples as a snapshot set for ``env``; returns the manifest.

    For sets made outside :func:`train_snapshots` (e.g. converted checkpoints); ``extra`` joins the manifest.
    """
    from flora.envs import registry

    task = registry.spec(env)
    directory = Path(directory)
    records = []
    for step, weights, ret in actors:
        check_actor({k: np.asarray(v, np.float32) for k, v in weights.items()}, task.obs_dim, task.act_dim,
                    f"actor for step {step}")
        name = f"step_{int(step):07d}.safetensors"
        records.append({"step": int(step), "file": name, "sha256": save_actor(directory / name, weights),
                        "eval_return": float(ret)})
    manifest = {"format": FORMAT, "env": task.name, "obs_dim": task.obs_dim, "act_dim": task.act_dim, **extra,
                "snapshots": records}
    write_manifest(directory, manifest)
    return manifest


def set_digest(directory: str | os.PathLike) -> str:
    """sha256 over the manifest's (file, sha256) list: names a snapshot set's content in cache keys.

    Cheap (reads only the manifest); :func:`load_snapshots` checks the files against these hashes,
    so a bank built from the set can never pair a digest with other weights.
    """
    m = read_manifest(directory)
    items = sorted((str(s["file"]), str(s["sha256"])) for s in m["snapshots"])
    return hashlib.sha256(json.dumps(items).encode()).hexdigest()


# ---------------------------------------------------------------------------------------------
# Training

def parse_steps(text: str) -> list[int]:
    """``"0,5000,10000"`` -> sorted unique non-negative ints (key ``--snapshots``)."""
    try:
        steps = sorted({int(t) for t in text.split(",") if t.strip()})
    except ValueError:
        raise ConfigError("--snapshots", f"must be comma-separated env steps, got {text!r}") from None
    if not steps or steps[0] < 0:
        raise ConfigError("--snapshots", f"need at least one step, all >= 0, got {text!r}")
    return steps


def train_snapshots(env: str, steps: int, snapshot_steps: Sequence[int], out: str | os.PathLike, seed: int = 0,
                    eval_episodes: int = 10, sets: Sequence[str] = (), command: str = "",
                    progress: bool = True) -> dict[str, Any]:
    """Train SAC (CPU preset) on ``env``'s original reward for ``steps`` env steps, saving the actor
    at each of ``snapshot_steps`` (0 = before any update) into ``out`` with a manifest; returns it.

    ``sets`` are extra ``key=value`` TrialConfig overrides (as ``flora train --set``). Evaluations run
    every gcd of the positive snapshot steps (the trial evaluates on a fixed period); each snapshot
    records the mean ``eval/original_return`` of ``eval_episodes`` deterministic episodes.
    """
    from flora.config import parse_sets
    from flora.config import to_dict, trial_config
    from flora.envs import registry
    from flora.online.trial import OnlineTrial

    task = registry.spec(env)
    snaps = sorted({int(s) for s in snapshot_steps})
    if not snaps or snaps[0] < 0 or snaps[-1] > steps:
        raise ConfigError("--snapshots", f"every snapshot step must be in [0, {steps}], got {snaps}")
    positive = [s for s in snaps if s > 0] or [steps]
    period = math.gcd(*positive)
    cfg = trial_config({"mode": "online", "env": {"name": task.name}, "seed": int(seed), "agent": {"preset": "cpu"},
                        "online": {"reward": "original", "steps": int(steps), "eval_every": period,
                                   "eval_episodes": int(eval_episodes)}}, **parse_sets(list(sets)))
    fixed = {"mode": (cfg.mode, "online"), "env.name": (cfg.env.name, task.name), "online.reward": (cfg.online.reward, "original"),
             "online.steps": (cfg.online.steps, int(steps)), "online.eval_every": (cfg.online.eval_every, period)}
    for key, (got, want) in fixed.items():  # the snapshot schedule and the reward are this command's to set
        if got != want:
            raise ConfigError(key, f"is set by `flora bank agents` ({want!r}); --set cannot change it")
    out = Path(out)
    if (out / MANIFEST).exists():
        raise ConfigError("--out", f"{out} already holds a snapshot set; choose another directory")
    out.mkdir(parents=True, exist_ok=True)
    manifest: dict[str, Any] = {
        "format": FORMAT, "env": task.name, "obs_dim": task.obs_dim, "act_dim": task.act_dim, "seed": int(seed),
        "steps": int(steps), "snapshot_steps": snaps, "eval_episodes": int(eval_episodes),
        "command": command or shlex.join([os.path.basename(sys.argv[0]), *sys.argv[1:]]),
        "config": to_dict(cfg), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "snapshots": []}

    class SnapshotTrial(OnlineTrial):
        """The online trial, saving the actor whenever an evaluation lands on a snapshot step."""

        def _build(self) -> None:
            super()._build()
            if 0 in snaps:
                self._evaluate()  # step 0: the untrained actor; eval workers never touch training RNG

        def _evaluate(self) -> dict[str, float]:
            ev = super()._evaluate()
            if self.step in snaps:
                name = f"step_{self.step:07d}.safetensors"
                digest = save_actor(cast(Path, out) / name, self.agent.actor_numpy())  # out = Path(out) above
                rec = {"step": self.step, "file": name, "sha256": digest,
                       "eval_return": ev["eval/original_return"], "eval_style_return": ev["eval/style_return"]}
                if "eval/success_rate" in ev:
                    rec["eval_success_rate"] = ev["eval/success_rate"]
                manifest["snapshots"].append(rec)
                write_manifest(out, manifest)  # after every snapshot: an interrupted run still leaves a usable set
                if self.progress:
                    print(f"\nsnapshot step {self.step}: eval return {rec['eval_return']:.1f}", file=sys.stderr)
            return ev

    t0 = time.perf_counter()
    result = SnapshotTrial(cfg, progress=progress).run()
    manifest["wall_s"] = round(time.perf_counter() - t0, 1)
    manifest["steps_per_s"] = round(float(result["steps_per_s"]), 1)
    write_manifest(out, manifest)
    return manifest


def cli_agents(env: str, steps: int, snapshots: str, out: str, seed: int, eval_episodes: int,
               sets: Sequence[str]) -> int:
    """``flora bank agents``: train, save the snapshot set, print each snapshot's eval return."""
    m = train_snapshots(env, steps, parse_steps(snapshots), out, seed, eval_episodes, sets)
    print(f"{m['env']}: {m['steps']} SAC steps on the original reward, {m['wall_s']:.0f} s ({m['steps_per_s']:.0f} steps/s)")
    for s in m["snapshots"]:
        print(f"  step {s['step']:>7d}: eval return {s['eval_return']:8.1f}  {s['file']}  sha256 {s['sha256'][:16]}")
    print(f"saved {Path(out) / MANIFEST}")
    return 0
