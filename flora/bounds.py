"""Bounds on every value flora accepts: the fields of a config, and the arrays of the files it reads.

Config fields (of a :class:`~flora.config.TrialConfig`): ``TrialConfig.__post_init__`` calls :func:`check_fields` before any section's own ``validate`` and
:func:`check_memory` after them, so every config - YAML, ``--set``, flags, sweep parameters - passes the
same checks before anything is built, cached or written:

* every float is finite and within ±:data:`FLOAT_LIMIT` (NaN compares false with everything, so a
  ``> 0`` check alone lets it through; inf passes ``> 0``);
* every integer is >= 0 (no field is a signed quantity) and at most its entry in :data:`INT_LIMITS`,
  each with the reason it was chosen;
* every string is shorter than :data:`STR_LIMIT` and holds no NUL (which no file path may contain);
* the trial's largest allocations together fit in this machine's memory (:func:`check_memory`).

Errors are :class:`~flora.errors.ConfigError` naming the dotted key, the limit and why.

Data (banks, D_orig preferences, ψ0 weights, cached metrics; :func:`check_array` and its callers): a NaN
or inf in a bank trains a NaN ψ0 that then fails far away (in EPIC, naming nothing); a reward scaled by
1e30 is finite but overflows float32 once segment returns are squared, and silently yields results equal
to ψ0. Both are a :class:`~flora.errors.DataError` naming the file when it is read, so no such data is
trained on or cached.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Mapping

from flora.errors import ConfigError, DataError

# float32 is what every model, loss and reward runs in (max 3.4e38): a weight, rate or scale within ±1e6
# times values of order one keeps products, sums over a bank and their squares (EPIC) finite.
FLOAT_LIMIT = 1e6
STR_LIMIT = 4096  # PATH_MAX on Linux; no name or path flora reads is longer

_SEED = (2**32 - 1, "seeds are 32-bit: every stream is derived into [0, 2**32) (flora.seeding), so larger "
                    "seeds add nothing")
_EPOCHS = (100_000, "passes over the labelled set; the paper uses 200 at most, and 100,000 runs for days")
_SAC_WIDTH = (4096, "4x the widest published SAC (1024, the DMC authors' preset); 4096-wide nets with Adam "
                    "state take about 1 GB per layer for actor, critics and targets")
_ENV_STEPS = (10_000_000, "env steps held as a replay buffer or bank in memory: 10M steps of the widest task "
                          "(quadruped-walk, ~170 float32 a step) are ~7 GB; the paper runs at most 1M")
_SCHEDULE = (10_000_000, "a step count of the schedule; it can never exceed online.steps' limit")

# Every integer field, by dotted path: (largest accepted value, why). A field missing here fails
# tests/unit/test_hostile_inputs.py, so new fields must choose a limit.
INT_LIMITS: dict[str, tuple[int, str]] = {
    "seed": _SEED,
    "bank.seed": _SEED,
    "bank.steps": _ENV_STEPS,
    "reward.ensemble": (64, "members train one after another; the paper uses 3, 64 is 20x the compute"),
    "reward.hidden": (4096, "16x the reference width 256: 3 members x 2 hidden layers of 4096^2 float32 with "
                            "gradients and Adam state are ~1.6 GB, and one epoch runs minutes per member"),
    "reward.layers": (16, "the reference has 3 hidden layers; deeper tanh-output MLPs do not train on "
                          "preferences"),
    "reward.batch_pairs": (65_536, "pairs per gradient step; 65,536 pairs of 50-step segments are ~0.5 GB of "
                                   "activations per hidden layer"),
    "reward.epochs": _EPOCHS,
    "reward.initial_epochs": _EPOCHS,
    "adapter.rank": (4096, "at most the layer width, itself at most reward.hidden's limit"),
    "scheme.surf.crop": (1000, "crop steps each side of a segment; no episode is longer than 1000 steps"),
    "scheme.surf.iter_factor": (1_000_000, "1000x the SURF authors' factor (1000); more is days per round"),
    "scheme.surf.max_iterations": (100_000_000, "a cap on iterations per round; 1e8 is already days"),
    "scheme.surf.unlabelled_ratio": (10_000, "100x the SURF authors' 100 unlabelled pairs per label"),
    "query.budget": (100_000, "oracle labels; the paper's largest budget is 10,000 (Meta-World) and every "
                              "label is a stored pair of segments"),
    "query.rounds": (100_000, "at most one round per label, so at most query.budget's limit"),
    "query.segment": (1000, "steps per segment; no episode is longer than 1000 steps"),
    "query.large_batch": (1000, "candidates per asked pair; the paper uses 10, and 1000x a round's pairs are "
                                "held in memory at once"),
    "oracle.gold": (100, "gold pairs per round, each one more clip pair a person watches; 20 candidate pairs "
                         "per gold pair of all rounds are held in memory at once"),
    "psi0.queries": (200_000, "10x the paper's largest ψ0 set (20,000 Meta-World labels), stored as D_orig"),
    "psi0.online_steps": _ENV_STEPS,
    "eval.pairs": (1_000_000, "held-out pairs scored at every evaluation; 1000 give an accuracy to 1.6 points"),
    "eval.epic_transitions": (1_000_000, "EPIC coverage samples; the reference uses 2048"),
    "eval.epic_action_samples": (1024, "action samples per state; the reference uses 16, and memory grows with "
                                       "epic_transitions x epic_action_samples"),
    "resources.env_workers": (1024, "parallel simulator processes; more than any cluster flora has met"),
    "resources.learner_threads": (1024, "torch intra-op threads; more than any machine's cores"),
    "resources.max_restarts": (1000, "env-worker restarts after crashes; 1000 crashes is a broken env"),
    "agent.hidden": _SAC_WIDTH,
    "agent.layers": (16, "hidden layers of the SAC nets; published presets use 2 or 3"),
    "agent.batch": (65_536, "64x the largest published SAC batch (1024)"),
    "agent.target_every": (1_000_000, "env steps between target updates; more means the target never moves"),
    "online.steps": _ENV_STEPS,
    "online.seed_steps": _SCHEDULE,
    "online.unsup_steps": _SCHEDULE,
    "online.feedback_every": _SCHEDULE,
    "online.query_episodes": (100_000, "recent episodes kept as query candidates; B-Pref keeps 100"),
    "online.reset_updates": (10_000_000, "SAC updates after a critic reset; the reference makes 100"),
    "online.label_every": _SCHEDULE,
    "online.knn_k": (1000, "neighbours of the state-entropy bonus; the reference uses 5"),
    "online.eval_every": _SCHEDULE,
    "online.eval_episodes": (10_000, "episodes per evaluation; the paper uses 10"),
    "online.checkpoint_every": _SCHEDULE,
}
TUPLE_LIMIT = 64  # eval.alphas: each entry is one more full evaluation of the trial


def _fields(cfg: Any, prefix: str = ""):
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            yield from _fields(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", value


def _check_float(key: str, v: float) -> None:
    if not math.isfinite(v):
        raise ConfigError(key, f"must be a finite number, got {v}")
    if abs(v) > FLOAT_LIMIT:
        raise ConfigError(key, f"must be within ±{FLOAT_LIMIT:g}, got {v:g} (models and losses run in float32, "
                               "where larger factors overflow)")


def check_fields(cfg: Any) -> None:
    """Type-independent bounds of every field of ``cfg`` (a TrialConfig); see the module docstring."""
    for key, v in _fields(cfg):
        if isinstance(v, bool):
            continue
        if isinstance(v, float):
            _check_float(key, v)
        elif isinstance(v, int):
            if v < 0:
                raise ConfigError(key, f"must be >= 0, got {v}")
            limit, why = INT_LIMITS.get(key, (2**31 - 1, "larger counts overflow 32-bit sizes in numpy and torch"))
            if v > limit:
                raise ConfigError(key, f"must be <= {limit:,}, got {v:,}: {why}")
        elif isinstance(v, str):
            if "\x00" in v:
                raise ConfigError(key, "must not contain a NUL character")
            if len(v) > STR_LIMIT:
                raise ConfigError(key, f"must be at most {STR_LIMIT} characters (PATH_MAX), got {len(v)}")
        elif isinstance(v, tuple):
            if len(v) > TUPLE_LIMIT:
                raise ConfigError(key, f"at most {TUPLE_LIMIT} entries (each is one more full evaluation), "
                                       f"got {len(v)}")
            for x in v:
                _check_float(key, float(x))


# ------------------------------------------------------------------------------------------- memory

def machine_memory() -> int | None:
    """Bytes a trial may use: ``$FLORA_MEMORY_GIB`` when set (a driver that validates configs for bigger cluster
    workers says how big they are), else this process's physical memory or a smaller cgroup (container) limit;
    None if unknown."""
    override = os.environ.get("FLORA_MEMORY_GIB", "").strip()
    if override:
        try:
            gib = float(override)
        except ValueError:
            gib = float("nan")
        if not (0 < gib < 1e6):
            raise ConfigError("FLORA_MEMORY_GIB", f"must be a positive number of GiB, got {override!r}")
        return int(gib * 1024**3)
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path, encoding="ascii") as f:
                text = f.read().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return total


def memory_parts(cfg: Any) -> list[tuple[str, int, str]]:
    """(key, bytes, what) of the trial's largest allocations, float32 throughout; estimates, not bills."""
    from flora.envs import registry

    s = registry.spec(cfg.env.name)
    width = s.obs_dim + s.act_dim + 2  # a segment step: obs, action, original and style reward
    q, r, seg = cfg.query, cfg.reward, cfg.query.segment
    per_round = -(-q.budget // q.rounds)
    step_bytes = 4 * (2 * s.obs_dim + s.act_dim + 2 + len(s.styles)) + 17  # + success, episode, step
    params = r.ensemble * (s.obs_dim + s.act_dim + 1 + (r.layers - 1) * (r.hidden + 1) + 1) * r.hidden
    parts = [
        ("query.budget", (q.budget + cfg.psi0.queries) * 2 * seg * width * 4,
         "labelled pairs (query.budget + psi0.queries) x 2 segments x query.segment steps"),
        ("query.large_batch", q.large_batch * per_round * 2 * seg * width * 4,
         "candidate pairs of one round (query.large_batch x pairs per round)"),
        ("eval.pairs", cfg.eval.pairs * 2 * seg * width * 4, "held-out evaluation pairs"),
        ("eval.epic_transitions", cfg.eval.epic_transitions * cfg.eval.epic_action_samples * width * 4 * 4,
         "EPIC canonicalisation samples (epic_transitions x epic_action_samples)"),
        ("reward.hidden", params * 4 * 4 + r.batch_pairs * 2 * seg * r.hidden * r.layers * 4 * 2,
         "reward ensemble weights, gradients, Adam state and one batch's activations"),
        ("bank.steps", cfg.bank.steps * step_bytes, "the segment bank"),
    ]
    if cfg.oracle.kind == "human" and cfg.oracle.gold:
        parts.append(("oracle.gold", 20 * cfg.oracle.gold * q.rounds * 2 * seg * width * 4,
                      "gold candidates (20 pairs per gold pair of every round)"))
    if cfg.scheme_kind == "surf":
        parts.append(("scheme.surf.unlabelled_ratio",
                      cfg.scheme.surf.unlabelled_ratio * per_round * 2 * (seg + 2 * cfg.scheme.surf.crop) * width * 4,
                      "SURF's unlabelled pairs of one round"))
    if cfg.mode == "online":
        if cfg.online.reward == "learned" and cfg.oracle.kind == "human":  # flora.online.human.qpos_log
            parts.append(("online.steps", cfg.online.steps * s.nq * 8,
                          "the qpos log a person's clips are rendered from (online.steps x nq float64)"))
        a = cfg.agent.resolved(s.suite)
        sac = 5 * (a["layers"] * a["hidden"] ** 2 + (2 * s.obs_dim + s.act_dim) * a["hidden"])
        parts += [("online.steps", cfg.online.steps * step_bytes, "the replay buffer (online.steps rows)"),
                  ("agent.hidden", sac * 4 * 3 + a["batch"] * a["hidden"] * a["layers"] * 4 * 10,
                   "SAC actor, critics and targets with Adam state")]
        if not cfg.psi0.path:
            parts.append(("psi0.online_steps", cfg.psi0.online_steps * step_bytes, "ψ0's PEBBLE replay buffer"))
    return parts


def check_memory(cfg: Any, available: int | None = None) -> None:
    """Refuse a trial whose largest allocations together exceed this machine's memory, naming the key of the
    largest one: a size that passes every per-field limit can still multiply with others past any machine."""
    available = machine_memory() if available is None else available
    if not available:
        return
    parts = memory_parts(cfg)
    total = sum(b for _, b, _ in parts)
    if total <= available:
        return
    key, biggest, what = max(parts, key=lambda p: p[1])
    gib = 1024**3
    raise ConfigError(key, f"this trial needs about {total / gib:.1f} GiB of memory, more than this machine's "
                           f"{available / gib:.1f} GiB; the largest part is {what}: {biggest / gib:.1f} GiB")


# ------------------------------------------------------------------------------------------- data

# Per-step rewards and styles of every task lie within ±10 (dm_control rewards in [0, 1], Meta-World in
# [0, 10], styles are heights, angles and positions of order one). 1e4 leaves 1000x headroom, and keeps a
# 1000-step episode return (1e7) and its square (1e14, EPIC's variances) far inside float32's 3.4e38.
REWARD_BOUND = 1e4
# Observations and actions are reward-network inputs: observations are positions, angles and velocities and
# actions lie in [-1, 1], all far below 1e6 in a running simulation; the bound only refuses a simulation that
# blew up, or a corrupt file.
INPUT_BOUND = 1e6


def check_array(source: str, name: str, values: Any, bound: float) -> None:
    """Raise DataError naming ``source`` and ``name`` unless every value is finite and within ±``bound``."""
    import numpy as np  # local: configs import this module and must stay cheap

    a = np.asarray(values)
    if a.size == 0 or not np.issubdtype(a.dtype, np.floating):
        return
    finite = np.isfinite(a)
    if not finite.all():
        bad = a[~finite].ravel()[0]
        raise DataError(f"{source}: {name} holds {int((~finite).sum())} non-finite value(s) (first: {bad}); "
                        "the file is corrupt or was made by a diverged run")
    peak = float(np.abs(a).max())
    if peak > bound:
        raise DataError(f"{source}: {name} reaches {peak:.3g}, beyond ±{bound:g} (no task's values come near it; "
                        "float32 sums and squares of such values overflow)")


def check_segments(source: str, arrays: Mapping[str, Any]) -> None:
    """Bounds of bank or segment arrays by name: rewards and styles within ±REWARD_BOUND, inputs ±INPUT_BOUND."""
    for name, values in arrays.items():
        reward_like = name.split("_")[-1] in ("original", "style") or name.startswith("style")
        check_array(source, name, values, REWARD_BOUND if reward_like else INPUT_BOUND)


def check_metrics(source: str, metrics: Any) -> dict[str, float]:
    """A cached metrics mapping: str -> float, each finite or NaN (the evaluation's "undefined", e.g. an
    accuracy over pairs that are all ties); inf, strings and nesting mean the file is not what flora wrote."""
    if not isinstance(metrics, dict) or not metrics:
        raise DataError(f"{source}: expected a mapping of metric names to numbers")
    for k, v in metrics.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isinf(v):
            raise DataError(f"{source}: metric {k!r} is {v!r}, not a finite number (or NaN)")
    return {str(k): float(v) for k, v in metrics.items()}
