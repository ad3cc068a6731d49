"""Frozen segment banks: the offline tier's data.

A :class:`SegmentBank` holds N env steps as flat per-step arrays, episodes stored contiguously
and in step order:

  obs, next_obs (N, D_o) float32 | act (N, D_a) float32 | original (N,) float32
  styles: name -> (N,) float32 (every style of the task, from physics after the step)
  success (N,) bool | episode (N,) int64 id | step (N,) int64 index within its episode
  physics (N, nq) float64, optional: MuJoCo qpos after each step (what the labelling page renders clips from)
  meta: provenance (env, seed, policy, steps, package versions, created time, ...)

It is saved as one ``.npz`` (no pickles) written atomically, sampled into segments, pairs and
EPIC transitions with injected Generators, split into train / held-out by whole episodes, and
identified by :meth:`SegmentBank.content_hash` for caching. :func:`collect_bank` fills one from
env workers; :func:`plan_episodes` and :func:`assemble_bank` are its pure halves for parallel callers.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Sequence, cast

import numpy as np

from flora.bounds import check_segments
from flora.errors import ConfigError, DataError
from flora.files import atomic_write
from flora.types import PairBatch, SegmentBatch, Trajectory

if TYPE_CHECKING:
    from flora.progress import Progress
    from flora.roles import EnvWorker as EnvWorkerRole, WorkerGroup

_STEP_ARRAYS = ("obs", "next_obs", "act", "original", "success", "episode", "step")
_DTYPES = {"obs": np.float32, "next_obs": np.float32, "act": np.float32, "original": np.float32,
           "success": np.bool_, "episode": np.int64, "step": np.int64}
_VOLATILE_META = ("created",)  # left out of the content hash


class Transitions(NamedTuple):
    """n single steps (s, a, s', r_orig, r_style) drawn uniformly from a bank (EPIC's coverage distribution)."""

    obs: np.ndarray  # (n, D_o)
    act: np.ndarray  # (n, D_a)
    next_obs: np.ndarray  # (n, D_o)
    original: np.ndarray  # (n,)
    style: np.ndarray  # (n,)


class SegmentBank:
    """Per-step arrays of whole episodes (see the module docstring for names and shapes).

    Raises:
      DataError: arrays of the wrong rank, dtype or length, or episodes that are not contiguous
        runs with ``step`` = 0, 1, ..., T-1.
    """

    def __init__(self, obs: np.ndarray, next_obs: np.ndarray, act: np.ndarray, original: np.ndarray,
                 styles: dict[str, np.ndarray], success: np.ndarray, episode: np.ndarray, step: np.ndarray,
                 meta: dict[str, Any], physics: np.ndarray | None = None):
        arrays = dict(obs=obs, next_obs=next_obs, act=act, original=original, success=success, episode=episode, step=step)
        for name, a in arrays.items():
            arrays[name] = _frozen(a, _DTYPES[name])
        self.obs, self.next_obs, self.act = arrays["obs"], arrays["next_obs"], arrays["act"]
        self.original, self.success = arrays["original"], arrays["success"]
        self.episode, self.step = arrays["episode"], arrays["step"]
        self.styles = {k: _frozen(v, np.float32) for k, v in styles.items()}
        self.meta = dict(meta)
        # optional (N, nq) float64 qpos after each step: only clips of the labelling page read it; banks collected
        # before it existed load without it (no clips) and keep their content hash
        self.physics = None if physics is None else _frozen(physics, np.float64)
        self._validate()

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_trajectories(cls, trajs: Sequence[Trajectory], meta: dict[str, Any]) -> "SegmentBank":
        """Concatenate trajectories in order; episode ids are 0, 1, ... in that order."""
        trajs = [t for t in trajs if len(t)]
        if not trajs:
            raise DataError("cannot build a segment bank from zero steps")
        names = sorted(trajs[0].styles)
        for t in trajs:
            if sorted(t.styles) != names:
                raise DataError(f"trajectories disagree on style names: {names} vs {sorted(t.styles)}")
        lengths = np.array([len(t) for t in trajs])
        cat = lambda f: _ro(np.concatenate([f(t) for t in trajs]))  # noqa: E731
        return cls(cat(lambda t: t.obs), cat(lambda t: t.next_obs), cat(lambda t: t.act), cat(lambda t: t.original),
                   {n: cat(lambda t, n=n: t.styles[n]) for n in names},
                   cat(lambda t: t.success if t.success is not None else np.zeros(len(t), bool)),
                   _ro(np.repeat(np.arange(len(trajs), dtype=np.int64), lengths)),
                   _ro(np.concatenate([np.arange(n, dtype=np.int64) for n in lengths])), meta,
                   physics=cat(lambda t: t.physics) if all(t.physics is not None for t in trajs) else None)

    def _validate(self) -> None:
        n = len(self.original)
        if n == 0:
            raise DataError("segment bank has no steps")
        if self.obs.ndim != 2 or self.act.ndim != 2 or self.next_obs.shape != self.obs.shape:
            raise DataError(f"obs/next_obs/act must be (N, D): got {self.obs.shape}, {self.next_obs.shape}, {self.act.shape}")
        for name in ("obs", "act", "original", "success", "episode", "step"):
            if len(getattr(self, name)) != n or (name not in ("obs", "act") and getattr(self, name).ndim != 1):
                raise DataError(f"array {name!r} has shape {getattr(self, name).shape}, expected {n} rows")
        for name, v in self.styles.items():
            if v.shape != (n,):
                raise DataError(f"style array {name!r} has shape {v.shape}, expected ({n},)")
        if self.physics is not None and (self.physics.ndim != 2 or len(self.physics) != n
                                         or not np.isfinite(self.physics).all()):
            raise DataError(f"array 'physics' must be ({n}, nq) and finite, got shape {self.physics.shape}")
        # NaN/inf or absurd values would train a NaN ψ0 and get cached; refused wherever a bank is built or read
        check_segments(f"bank of {self.env}", {"obs": self.obs, "next_obs": self.next_obs, "act": self.act,
                                               "original": self.original,
                                               **{f"style {k}": v for k, v in self.styles.items()}})
        # Episodes must be contiguous runs of distinct ids with step 0..T-1 (the sampler relies on it).
        cut = np.flatnonzero(self.episode[1:] != self.episode[:-1]) + 1
        starts = np.concatenate([[0], cut]).astype(np.int64)
        lengths = np.diff(np.concatenate([starts, [n]])).astype(np.int64)
        ids = self.episode[starts]
        if len(np.unique(ids)) != len(ids):
            raise DataError("episode ids are not contiguous: an id appears in more than one run")
        if not np.array_equal(self.step, np.arange(n) - np.repeat(starts, lengths)):
            raise DataError("step indices are not 0, 1, ..., T-1 within every episode")
        self._ep_start, self._ep_len, self._ep_id = starts, lengths, ids

    # -- properties -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(len(self.original))

    @property
    def env(self) -> str:
        return str(self.meta.get("env", "?"))

    @property
    def n_episodes(self) -> int:
        return int(len(self._ep_id))

    @property
    def episode_lengths(self) -> np.ndarray:
        """(E,) int64 steps per episode, in storage order."""
        return self._ep_len.copy()

    def episode_returns(self, values: np.ndarray) -> np.ndarray:
        """(E,) per-episode sums of a per-step array (original or a style), float64."""
        return np.add.reduceat(values.astype(np.float64), self._ep_start)

    def _style(self, style: str) -> np.ndarray:
        """A style's per-step values; ``"a+b"`` is the sum of styles a and b (the summed style a single adapter is
        trained on when compared with a composition of one adapter per style, flora.compose)."""
        parts = style.split("+")
        for part in parts:
            if part not in self.styles:
                raise DataError(f"bank of {self.env} has no style {part!r}; it has {sorted(self.styles)}")
        if len(parts) == 1:
            return self.styles[style]
        return np.asarray(np.sum([self.styles[p] for p in parts], axis=0), dtype=np.float32)

    # -- persistence ----------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write one ``.npz`` atomically (temp file in the same folder, fsync, ``os.replace``)."""
        path = Path(path)
        names = sorted(self.styles)
        arrays = {k: getattr(self, k) for k in _STEP_ARRAYS}
        arrays |= {f"style_{i}": self.styles[n] for i, n in enumerate(names)}
        arrays |= {"style_names": np.array(names, dtype=str), "meta": np.array(json.dumps(self.meta, sort_keys=True))}
        if self.physics is not None:
            arrays["physics"] = self.physics
        return atomic_write(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike, env: str | None = None, task_widths: bool = False) -> "SegmentBank":
        """Read a bank written by :meth:`save`; ``env`` (a task name or alias) must match its env. ``task_widths``:
        its obs and action widths must be its env's too (trials set it: the bank feeds that task's reward model).
        Values must be finite and within :mod:`flora.bounds`'s bounds.

        Raises:
          DataError: naming ``path``, when the file is missing, truncated or corrupt, lacks arrays,
            holds inconsistent or non-finite arrays, another env than ``env`` or, with ``task_widths``, other
            widths than its env's (both given).
        """
        path = Path(path)
        if not path.is_file():
            raise DataError(f"bank file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as z:
                files = set(z.files)
                missing = [k for k in _STEP_ARRAYS + ("style_names", "meta") if k not in files]
                if missing:
                    raise DataError(f"bank file {path} lacks arrays {missing}")
                names = [str(s) for s in z["style_names"]]
                missing = [f"style_{i} ({n})" for i, n in enumerate(names) if f"style_{i}" not in files]
                if missing:
                    raise DataError(f"bank file {path} lacks style arrays {missing}")
                arrays = {k: _ro(z[k]) for k in _STEP_ARRAYS}
                styles = {n: _ro(z[f"style_{i}"]) for i, n in enumerate(names)}
                meta = json.loads(str(z["meta"]))
                physics = _ro(z["physics"]) if "physics" in files else None
        except DataError:
            raise
        except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError, OSError, JSONDecodeError...
            raise DataError(f"bank file {path} is truncated or corrupt ({type(exc).__name__}: {exc})") from None
        if not isinstance(meta, dict):
            raise DataError(f"bank file {path}: its meta is not a JSON object")
        have = str(meta.get("env", "?"))
        if env is not None:
            want = _canonical_env(env)
            if have != want:
                raise DataError(f"bank file {path} holds env {have!r}, but env {want!r} was asked for")
        if task_widths:
            _check_widths(path, have, arrays["obs"], arrays["act"])
        try:
            return cls(**arrays, styles=styles, meta=meta, physics=physics)
        except DataError as exc:
            raise DataError(f"bank file {path}: {exc}") from None

    def content_hash(self) -> str:
        """sha256 hex of every array (name, dtype, shape, bytes) and the meta without its time stamp."""
        h = hashlib.sha256()
        items = [(k, getattr(self, k)) for k in _STEP_ARRAYS] + [(f"style:{k}", self.styles[k]) for k in sorted(self.styles)]
        if self.physics is not None:  # only when present: a bank without it hashes exactly as before it existed
            items.append(("physics", self.physics))
        for name, a in items:
            h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
            h.update(np.ascontiguousarray(a).tobytes())
        stable = {k: v for k, v in self.meta.items() if k not in _VOLATILE_META}
        h.update(json.dumps(stable, sort_keys=True, default=str).encode())
        return h.hexdigest()

    def episode_rows(self, episode: int) -> np.ndarray:
        """Row indices of episode id ``episode`` (ids survive :meth:`split`), in step order.

        Raises:
          DataError: no such episode.
        """
        pos = np.flatnonzero(self._ep_id == episode)
        if len(pos) == 0:
            raise DataError(f"bank of {self.env} has no episode {episode}")
        start = int(self._ep_start[pos[0]])
        return np.arange(start, start + int(self._ep_len[pos[0]]))

    # -- subsets and sampling -------------------------------------------------------------------
    def _take_episodes(self, positions: np.ndarray, meta: dict[str, Any]) -> "SegmentBank":
        rows = np.concatenate([np.arange(s, s + n) for s, n in zip(self._ep_start[positions], self._ep_len[positions])])
        take = lambda a: _ro(a[rows])  # noqa: E731  (fresh arrays: no defensive copy needed)
        return SegmentBank(take(self.obs), take(self.next_obs), take(self.act), take(self.original),
                           {k: take(v) for k, v in self.styles.items()}, take(self.success), take(self.episode),
                           take(self.step), meta, physics=None if self.physics is None else take(self.physics))

    def split(self, holdout: float, rng: np.random.Generator) -> tuple["SegmentBank", "SegmentBank"]:
        """(train, held-out) banks by whole episodes; round(holdout * E) episodes (>= 1) are held out.

        Both keep the original episode ids and storage order. Raises DataError with fewer than 2
        episodes, ConfigError when ``holdout`` is not in (0, 1).
        """
        if not 0.0 < holdout < 1.0:
            raise ConfigError("bank.holdout", f"must be in (0, 1), got {holdout}")
        e = self.n_episodes
        if e < 2:
            raise DataError(f"bank of {self.env} has {e} episode(s); a train/held-out split needs >= 2")
        n_held = min(e - 1, max(1, int(round(holdout * e))))
        held = np.zeros(e, bool)
        held[rng.permutation(e)[:n_held]] = True
        part = lambda name: self.meta | {"split": {"part": name, "holdout": holdout, "of_episodes": e}}  # noqa: E731
        return (self._take_episodes(np.flatnonzero(~held), part("train")),
                self._take_episodes(np.flatnonzero(held), part("heldout")))

    def sample_segments(self, n: int, length: int, rng: np.random.Generator, style: str) -> SegmentBatch:
        """n segments of ``length`` consecutive steps, uniform over all valid (episode, start) pairs.

        A start s is valid when s + length <= T of its episode, so s in [0, T - length] inclusive
        (B-Pref's reward_model.py draws starts below T - length, never the last one; we do). Episodes shorter
        than ``length`` are never used. ``style`` picks the array that fills ``SegmentBatch.style``.

        Raises:
          DataError: unknown style, or no episode has ``length`` steps.
        """
        if length < 1:
            raise ValueError(f"segment length must be >= 1, got {length}")
        style_values = self._style(style)
        counts = np.where(self._ep_len >= length, self._ep_len - length + 1, 0)
        if counts.sum() == 0:
            raise DataError(f"bank of {self.env}: no episode has {length} steps (longest has {self._ep_len.max()})")
        cum = np.cumsum(counts)
        k = rng.integers(0, cum[-1], size=n)
        ep = np.searchsorted(cum, k, side="right")  # zero-count episodes are never the first cum > k
        start = k - (cum[ep] - counts[ep])
        rows = self._ep_start[ep] + start
        idx = rows[:, None] + np.arange(length)
        return SegmentBatch(self.obs[idx], self.act[idx], self.original[idx], style_values[idx],
                            self.episode[rows].copy(), start.astype(np.int64))

    def sample_pairs(self, n: int, length: int, rng: np.random.Generator, style: str) -> PairBatch:
        """n pairs of two independent :meth:`sample_segments` draws (first, second)."""
        return PairBatch(self.sample_segments(n, length, rng, style), self.sample_segments(n, length, rng, style))

    def transitions(self, n: int, rng: np.random.Generator, style: str) -> Transitions:
        """n steps drawn uniformly (with replacement) for EPIC's coverage distribution (Gleave et al., 2021)."""
        style_values = self._style(style)
        rows = rng.integers(0, len(self), size=n)
        return Transitions(self.obs[rows], self.act[rows], self.next_obs[rows], self.original[rows], style_values[rows])

    # -- reporting ------------------------------------------------------------------------------
    def summary(self) -> str:
        """Human-readable facts for ``flora bank collect``: sizes, return spread, style ranges, provenance."""
        def spread(x: np.ndarray) -> str:
            return f"min {x.min():.4g} / median {np.median(x):.4g} / max {x.max():.4g}"

        m = self.meta
        lines = [f"bank {self.env}: {len(self)} steps, {self.n_episodes} episodes (length {spread(self._ep_len)})",
                 f"  original return per episode: {spread(self.episode_returns(self.original))}"]
        for name in sorted(self.styles):
            v = self.styles[name]
            lines.append(f"  style {name}: per step [{v.min():.3g}, {v.max():.3g}] mean {v.mean():.3g}; "
                         f"per-episode return {spread(self.episode_returns(v))}")
        if self.success.any() or self.env in _METAWORLD_ENVS():
            ever = np.maximum.reduceat(self.success, self._ep_start)
            lines.append(f"  success: {ever.mean():.1%} of episodes reach it")
        agents = m.get("agents")
        if agents:
            snaps = ", ".join(f"{s['step']}: {s['eval_return']:.0f}" for s in agents["snapshots"])
            lines.append(f"  agents: {agents.get('dir') or 'shipped set'} (sha256 {agents['set_sha256'][:16]}), "
                         f"snapshot step: eval return {snaps}; noisy share {agents['noisy_share']:.0%}, "
                         f"action noise {agents['sigmas']}")
        lines.append(f"  provenance: policy {m.get('policy')}, seed {m.get('seed')}, workers {m.get('workers')}, "
                     f"created {m.get('created')}")
        versions = m.get("versions", {})
        lines.append("  versions: " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items())))
        lines.append(f"  content hash: {self.content_hash()[:16]}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return f"SegmentBank({self.env!r}, steps={len(self)}, episodes={self.n_episodes})"


def _ro(a: np.ndarray) -> np.ndarray:
    """Mark an array this module just created read-only, so :func:`_frozen` keeps it without a copy."""
    a.flags.writeable = False
    return a


def _frozen(a: Any, dtype: type) -> np.ndarray:
    """A C-contiguous read-only array of ``dtype``; copies only when someone else could still write it."""
    out: np.ndarray = np.ascontiguousarray(a, dtype=dtype)
    if not out.flags.writeable:  # already frozen by its producer (EnvWorker, a parent bank)
        return out
    if out is a or out.base is not None:
        out = out.copy()
    out.flags.writeable = False
    return out


def _METAWORLD_ENVS() -> set[str]:  # noqa: N802 (a lazily built constant)
    from flora.envs import registry

    return {t.name for t in registry.TASKS if t.suite == "metaworld"}


def _check_widths(path: Path, env: str, obs: np.ndarray, act: np.ndarray) -> None:
    """A bank's rows must be its env's (obs, action) widths: a bank of another task under a renamed meta, or a
    hand-built one, would otherwise feed the reward model columns it was never trained on."""
    from flora.envs import registry

    try:
        spec = registry.spec(env)
    except KeyError:
        raise DataError(f"bank file {path} names env {env!r}, which is not a flora task") from None
    have = (obs.shape[-1] if obs.ndim == 2 else None, act.shape[-1] if act.ndim == 2 else None)
    if have != (spec.obs_dim, spec.act_dim):
        raise DataError(f"bank file {path} has (obs, action) widths {have}, but {spec.name} has "
                        f"({spec.obs_dim}, {spec.act_dim})")


def _canonical_env(name: str) -> str:
    from flora.envs import registry

    try:
        return registry.spec(name).name
    except KeyError as exc:
        raise ConfigError("env", str(exc.args[0])) from None


# ---------------------------------------------------------------------------------------------
# Collection

def plan_episodes(steps: int, episode_len: int, seed: int = 0) -> list[tuple[int, int]]:
    """A bank's episodes: ``[(steps_j, seed_j), ...]``, whole episodes then, if ``steps`` is not a multiple of
    ``episode_len``, one cut last episode; ``seed_j = child_seed(seed, "episode", j)``.

    Independent of how many workers roll them out: episode j is a pure function of (task, policy, seed_j)
    (:meth:`flora.envs.worker.EnvWorker.collect`), so a bank, its cache key and every ψ0 trained on it are the
    same on a laptop and on a cluster.
    """
    from flora.seeding import child_seed

    if steps < 0 or episode_len < 1:
        raise ValueError(f"need steps >= 0 and episode_len >= 1, got {steps}, {episode_len}")
    full, rest = divmod(int(steps), int(episode_len))
    lengths = [int(episode_len)] * full + ([rest] if rest else [])
    return [(n, child_seed(int(seed), "episode", j)) for j, n in enumerate(lengths)]


def provenance(env: str, steps: int, policy: str, seed: int, **extra: Any) -> dict[str, Any]:
    """Bank meta: env, steps, policy, seed, package versions and a UTC creation time, plus ``extra``."""
    import importlib.metadata

    import flora

    versions = {"flora": flora.__version__}
    for pkg in ("mujoco", "dm-control", "metaworld", "numpy", "gymnasium"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = "not installed"
    return {"env": env, "steps": int(steps), "policy": policy, "seed": int(seed), "versions": versions,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **extra}


def assemble_bank(results: Sequence[Sequence[Trajectory]], meta: dict[str, Any]) -> SegmentBank:
    """One bank from per-worker results in worker order (episode ids follow that order)."""
    return SegmentBank.from_trajectories([t for part in results for t in part], meta)


def agent_set(env: str, agents: str = "") -> dict[str, Any]:
    """Provenance of the snapshot set a bank of policy ``agents`` acts with: its directory ("" = the set
    shipped for ``env``), the sha256 of its file list and, per snapshot, file, sha256, step and eval return.

    Part of the bank's meta, so :meth:`SegmentBank.content_hash` changes with any snapshot file. Raises
    DataError when the set's manifest is missing or malformed.
    """
    from flora.agents.snapshots import default_dir, read_manifest, set_digest
    from flora.preferences.policies import AgentMixturePolicy

    directory = Path(agents) if agents else default_dir(env)
    m = read_manifest(directory)
    return {"dir": agents, "set_sha256": set_digest(directory),
            "snapshots": [{k: s[k] for k in ("file", "sha256", "step", "eval_return")} for s in m["snapshots"]],
            "noisy_share": AgentMixturePolicy.NOISY_SHARE, "sigmas": list(AgentMixturePolicy.SIGMAS)}


def policy_key(env: str, policy: str, agents: str = "") -> str:
    """What names a bank's behaviour in cache keys: ``policy`` itself for ``random`` / ``noisy`` (keys made
    before agent banks stay valid), ``agents@<set sha256>`` for snapshot mixtures, so a new or changed
    snapshot set never reuses a bank collected with the old one."""
    from flora.preferences.policies import AGENTS

    if policy != AGENTS:
        return policy
    return f"{AGENTS}@{agent_set(_canonical_env(env), agents)['set_sha256']}"


def collect_bank(env_name: str, steps: int, policy: str, seed: int,
                 workers: WorkerGroup | Sequence[EnvWorkerRole] | None = None,
                 progress: Progress = True, agents: str = "") -> SegmentBank:
    """Collect a bank of ``steps`` env steps of behaviour policy ``policy``.

    Args:
      env_name: task name or alias. steps: total steps (> 0). policy: ``random`` | ``noisy`` |
        ``agents`` (:class:`flora.preferences.policies.AgentMixturePolicy`).
      seed: base seed of the chunk plan. workers: a :class:`flora.roles.WorkerGroup` (a trial's env workers,
        local or on Ray) or a list of objects with ``collect(steps, policy, seed)`` (default: one local
        ``EnvWorker(env_name, seed, 0)``). progress: where the env steps done are reported
        (:data:`flora.progress.Progress`: True is a tqdm bar on stderr). agents: policy ``agents`` only: a
        snapshot set directory, visible to every worker
        ("" = the set shipped for the task, which each worker finds in its own install).

    The result depends only on the arguments: never on the number of workers, their seeds or timing
    (:func:`plan_episodes`); episode j goes to worker ``j % len(workers)``.

    Raises:
      ConfigError: unknown env (key ``env``) or policy (key ``policy``), steps <= 0 (key ``steps``), or
        ``agents`` with another policy (key ``agents``). DataError: a bad snapshot set.
    """
    from flora.envs.worker import EnvWorker
    from flora.preferences.policies import AGENTS, policy_kinds
    from flora.progress import work
    from flora.roles import LocalWorkers

    env = _canonical_env(env_name)
    if steps <= 0:
        raise ConfigError("steps", f"must be > 0, got {steps}")
    if policy not in policy_kinds():
        raise ConfigError("policy", f"unknown behaviour policy {policy!r}; choose from {policy_kinds()}")
    if agents and policy != AGENTS:
        raise ConfigError("agents", f"a snapshot set is only used by policy {AGENTS!r}, not {policy!r}")
    extra: dict[str, Any] = {}
    wire = policy  # what crosses to the workers: the directory rides in the policy string
    if policy == AGENTS:
        extra["agents"] = agent_set(env, agents)
        if agents:  # absolute: a Ray worker's working directory need not be the driver's
            wire = f"{AGENTS}:{Path(agents).resolve()}"
    own = workers is None
    group: WorkerGroup = LocalWorkers([EnvWorker(env, seed, 0)]) if workers is None else \
        cast("WorkerGroup", workers) if hasattr(workers, "foreach") else LocalWorkers(list(workers))
    if not len(group):
        raise ConfigError("workers", "need at least one env worker")
    for w in getattr(group, "workers", ()):
        if isinstance(w, EnvWorker) and w.task.name != env:
            raise ConfigError("workers", f"worker runs {w.task.name!r}, bank is for {env!r}")
    from flora.envs import registry

    plan = plan_episodes(steps, registry.spec(env).episode_len, seed)
    try:
        with work(progress, f"collect {env}", steps, unit="step") as meter:
            # one call per episode, episode j on worker j % n; remote workers run them all at once
            results = group.foreach("collect", [(j % len(group), (n, wire, s)) for j, (n, s) in enumerate(plan)],
                                    on_result=lambda k, _: meter.update(plan[k][0]))
    finally:
        if own:
            group.release()
    meta = provenance(env, steps, policy, seed, **extra)
    return assemble_bank(results, meta)


def cli_collect(env: str, steps: int, policy: str, seed: int, out: str, agents: str = "") -> int:
    """``flora bank collect``: collect, save to ``out`` atomically, print the summary; returns 0.

    Errors are raised as :class:`~flora.errors.FloraError` (the CLI maps them to exit code 2).
    """
    bank = collect_bank(env, steps, policy, seed, progress=True, agents=agents)
    path = bank.save(out)
    print(bank.summary())
    print(f"saved {path}")
    return 0
