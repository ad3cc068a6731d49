"""Typed, validated trial configuration.

Every field is validated at construction; YAML files, ``--set key=value`` overrides and sweep
``parameters`` all name the same fields by dotted path (``adapter.rank``, ``query.budget``), so
each name exists once. Errors are :class:`~flora.errors.ConfigError` carrying that dotted path.

Validation is one pass, ``TrialConfig.__post_init__``: first :func:`flora.bounds.check_fields` (what
holds for every field: finite floats, non-negative integers under documented limits, strings without
NUL), then each section's own ``validate`` (ranges and choices), then cross-field checks ending with
:func:`flora.bounds.check_memory` (the trial's largest allocations against this machine's memory).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence, cast

from flora import bounds
from flora.errors import ConfigError

# ---------------------------------------------------------------------------------------------
# Methods = (adapter, scheme) pairs (docs/paper-to-code.md). Any other pair may be given explicitly.
METHODS: dict[str, tuple[str, str]] = {
    "flora": ("lora", "supervised"),
    "finetune": ("full", "supervised"),
    "surf": ("full", "surf"),
    "flora+surf": ("lora", "surf"),
    "cotrain": ("full", "cotrain"),
}
ADAPTERS = ("lora", "full")
SCHEMES = ("supervised", "surf", "cotrain")
SELECTORS = ("uniform", "disagreement", "entropy")


def _check(cond: bool, key: str, message: str) -> None:
    if not cond:
        raise ConfigError(key, message)


@dataclass(frozen=True)
class EnvConfig:
    """Which task, and which style the user wants."""

    name: str = "walker-walk"  # a task name or alias from `flora env list`
    style: str = ""  # a style name of that task; "" = the task's default (the paper's table)
    style_weight: float = 1.0  # oracle target per step = original + style_weight * style

    def validate(self, prefix: str) -> None:
        from flora.envs import registry  # local: envs import mujoco, config must stay cheap

        try:
            spec = registry.spec(self.name)
        except KeyError as exc:
            raise ConfigError(f"{prefix}name", str(exc.args[0])) from None
        if self.style and self.style not in spec.styles:
            raise ConfigError(f"{prefix}style", f"unknown style {self.style!r} for {spec.name}; choose from {list(spec.styles)}")


@dataclass(frozen=True)
class BankConfig:
    """The frozen segment bank of the offline tier. Built on first use and cached by content hash."""

    path: str = ""  # an existing bank file; "" = collect (and cache) one from the fields below
    steps: int = 30_000
    # agents: SAC snapshots from random to competent (+ action noise) mixed with noisy episodes, so banks
    # span the task's return range as the paper's agents do (flora.preferences.policies); random | noisy
    policy: str = "agents"
    agents: str = ""  # policy agents: a snapshot set directory; "" = the set shipped for the task
    seed: int = 0
    holdout: float = 0.2  # fraction of episodes kept for ground-truth evaluation only

    def validate(self, prefix: str) -> None:
        _check(self.steps > 0, f"{prefix}steps", f"must be > 0, got {self.steps}")
        _check(self.policy in ("random", "noisy", "agents"), f"{prefix}policy",
               f"must be random, noisy or agents, got {self.policy!r}")
        _check(not self.agents or self.policy == "agents", f"{prefix}agents",
               f"a snapshot set is only used by policy agents, not {self.policy!r}")
        _check(0.0 < self.holdout < 1.0, f"{prefix}holdout", f"must be in (0, 1), got {self.holdout}")


@dataclass(frozen=True)
class RewardConfig:
    """The reward ensemble (reference architecture, docs/reference-notes.md, 'Reward model') and its optimiser."""

    ensemble: int = 3
    hidden: int = 256
    layers: int = 3
    lr: float = 3e-4
    batch_pairs: int = 128
    epochs: int = 50  # passes over the labelled set per feedback round
    # epochs of a learner's first round (ψ0's and the trial's first fit); 0 = epochs. The FLoRA paper's
    # hyperparameter table: 200 initial, then 50 per update (DMC) / 10 (Meta-World).
    initial_epochs: int = 0
    early_stop_acc: float = 0.97  # stop a round once mean training accuracy > this; 0 disables (reference: 0.97)
    label_margin: float = 0.0  # soft labels: target = onehot * (1 - 2m) + m
    # Train under bfloat16 autocast: 2.3-3x faster steps on CPUs with AMX, gradient cosine 0.998 vs fp32
    # (bench/reward.py (c)). Evaluation always runs in fp32.
    bf16: bool = True

    def validate(self, prefix: str) -> None:
        _check(self.ensemble >= 1, f"{prefix}ensemble", f"must be >= 1, got {self.ensemble}")
        _check(self.hidden >= 1, f"{prefix}hidden", f"must be >= 1, got {self.hidden}")
        _check(self.layers >= 1, f"{prefix}layers", f"must be >= 1, got {self.layers}")
        _check(self.lr > 0, f"{prefix}lr", f"must be > 0, got {self.lr}")
        _check(self.batch_pairs >= 1, f"{prefix}batch_pairs", f"must be >= 1, got {self.batch_pairs}")
        _check(self.epochs >= 1, f"{prefix}epochs", f"must be >= 1, got {self.epochs}")
        _check(self.initial_epochs >= 0, f"{prefix}initial_epochs", f"must be >= 0 (0 = epochs), got {self.initial_epochs}")
        _check(0.0 <= self.early_stop_acc <= 1.0, f"{prefix}early_stop_acc", f"must be in [0, 1], got {self.early_stop_acc}")
        _check(0.0 <= self.label_margin < 0.5, f"{prefix}label_margin", f"must be in [0, 0.5), got {self.label_margin}")


@dataclass(frozen=True)
class AdapterConfig:
    """What trains. ``kind`` "" = taken from ``method``."""

    kind: str = ""
    rank: int = 16
    alpha: float = 16.0  # LoRA scale = alpha / rank
    targets: str = "hidden"  # hidden | all | comma-separated Linear indices ("0,2")

    def validate(self, prefix: str, width: int = 256) -> None:
        _check(self.kind in ("",) + ADAPTERS, f"{prefix}kind", f"unknown adapter {self.kind!r}; choose from {list(ADAPTERS)}")
        _check(self.rank > 0, f"{prefix}rank", f"must be > 0, got {self.rank}")
        _check(self.rank <= width, f"{prefix}rank", f"must be <= the layer width {width}, got {self.rank}")
        _check(self.alpha > 0, f"{prefix}alpha", f"must be > 0, got {self.alpha}")
        if self.targets not in ("hidden", "all"):
            try:
                [int(t) for t in self.targets.split(",")]
            except ValueError:
                raise ConfigError(f"{prefix}targets", f"must be hidden, all or Linear indices like '0,1', got {self.targets!r}") from None


@dataclass(frozen=True)
class SurfConfig:
    """SURF's options (Park et al., ICLR 2022, "SURF: Semi-supervised Reward learning with Data Augmentation").

    Defaults are the SURF authors' (alinlab/SURF README run commands and config/train_PEBBLE_semi_dataaug.yaml),
    the same on every suite on purpose: the authors' walker_walk run (100 labels, 10 per round) is their only
    setting at a budget of flora's size (50-400 labels). Their hammer-v2 run (reward_update=20,
    inv_label_ratio=10) was sized for 10,000 labels at 50 per round; at budget 50 in 5 rounds a factor of 20
    would give SURF 26 iterations in all, fewer than the supervised arms' steps. Set them per sweep to use it.
    They reach nothing but the SURF scheme: ψ0 pretraining and the other schemes never read them.
    """

    tau: float = 0.99  # pseudo-label confidence threshold (alinlab/SURF README: threshold_u=0.99)
    mu: float = 4.0  # unlabelled : labelled batch ratio (alinlab/SURF README: mu=4)
    lambda_u: float = 1.0  # weight of the pseudo-label loss (alinlab/SURF config: lambda_u=1)
    # stored segments are segment + 2 * crop long; crop length ~ U{L-crop .. L+crop}
    # (alinlab/SURF config: dataaug_window=5, crop_range=5, so 60 steps stored around a 50-step segment)
    crop: int = 5
    # Gradient iterations per round = ceil(iter_factor * labelled pairs so far / reward.batch_pairs): the role of
    # alinlab/SURF's reward_update (walker_walk README: reward_update=1000 over its fixed batch of 128). SURF's
    # own budget, apart from reward.epochs, which the supervised arms and ψ0 pretraining share.
    iter_factor: int = 1000
    # At most this many iterations per round; 0 = no cap (the authors' schedule). For cost studies only:
    # a cap changes the method, so results that use one must say so.
    max_iterations: int = 0
    # unlabelled pairs drawn per labelled query, never sent to the oracle (alinlab/SURF walker_walk README:
    # inv_label_ratio=100)
    unlabelled_ratio: int = 100

    def validate(self, prefix: str) -> None:
        _check(0.5 <= self.tau <= 1.0, f"{prefix}tau", f"must be in [0.5, 1], got {self.tau}")
        _check(self.mu > 0, f"{prefix}mu", f"must be > 0, got {self.mu}")
        _check(self.lambda_u >= 0, f"{prefix}lambda_u", f"must be >= 0, got {self.lambda_u}")
        _check(self.crop >= 0, f"{prefix}crop", f"must be >= 0, got {self.crop}")
        _check(self.iter_factor >= 1, f"{prefix}iter_factor", f"must be >= 1, got {self.iter_factor}")
        _check(self.max_iterations >= 0, f"{prefix}max_iterations",
               f"must be >= 0 (0 = no cap), got {self.max_iterations}")
        _check(self.unlabelled_ratio >= 1, f"{prefix}unlabelled_ratio", f"must be >= 1, got {self.unlabelled_ratio}")


@dataclass(frozen=True)
class CotrainConfig:
    """Co-training's option: the original-preference loss is added with this weight (FLoRA paper's baseline)."""

    weight: float = 1.0  # weight of the D_orig loss

    def validate(self, prefix: str) -> None:
        _check(self.weight >= 0, f"{prefix}weight", f"must be >= 0, got {self.weight}")


@dataclass(frozen=True)
class SchemeConfig:
    """How labels are used. ``kind`` "" = taken from ``method``; each scheme's options live in its own section
    (``scheme.surf.*``, ``scheme.cotrain.*``), read by that scheme only."""

    kind: str = ""
    surf: SurfConfig = field(default_factory=SurfConfig)
    cotrain: CotrainConfig = field(default_factory=CotrainConfig)

    def validate(self, prefix: str) -> None:
        _check(self.kind in ("",) + SCHEMES, f"{prefix}kind", f"unknown scheme {self.kind!r}; choose from {list(SCHEMES)}")
        self.surf.validate(f"{prefix}surf.")
        self.cotrain.validate(f"{prefix}cotrain.")


@dataclass(frozen=True)
class QueryConfig:
    """Which pairs are asked, and how many (the preference budget)."""

    budget: int = 100  # oracle labels for the new style; every asked pair counts
    rounds: int = 5  # feedback rounds; each asks ~budget/rounds pairs, then trains
    segment: int = 50
    selector: str = "disagreement"
    large_batch: int = 10  # candidates = large_batch * pairs asked

    def validate(self, prefix: str) -> None:
        _check(self.budget > 0, f"{prefix}budget", f"must be > 0, got {self.budget}")
        _check(self.rounds >= 1, f"{prefix}rounds", f"must be >= 1, got {self.rounds}")
        _check(self.rounds <= self.budget, f"{prefix}rounds", f"must be <= budget ({self.budget}), got {self.rounds}")
        _check(self.segment >= 2, f"{prefix}segment", f"must be >= 2, got {self.segment}")
        _check(self.selector in SELECTORS, f"{prefix}selector", f"unknown selector {self.selector!r}; choose from {list(SELECTORS)}")
        _check(self.large_batch >= 1, f"{prefix}large_batch", f"must be >= 1, got {self.large_batch}")


@dataclass(frozen=True)
class OracleConfig:
    """The B-Pref scripted teacher (docs/reference-notes.md, 'Scripted teacher'); defaults: FLoRA's "mistake"."""

    beta: float = -1.0  # <= 0: rational; > 0: Bradley-Terry sampling with this inverse temperature
    gamma: float = 1.0  # myopia; the most recent step has weight 1
    eps_mistake: float = 0.1
    eps_skip: float = 0.0
    eps_equal: float = 0.0

    def validate(self, prefix: str) -> None:
        _check(0.0 < self.gamma <= 1.0, f"{prefix}gamma", f"must be in (0, 1], got {self.gamma}")
        for name in ("eps_mistake", "eps_skip", "eps_equal"):
            v = getattr(self, name)
            _check(0.0 <= v <= 1.0, f"{prefix}{name}", f"must be in [0, 1], got {v}")


@dataclass(frozen=True)
class Psi0Config:
    """The pretrained reward ψ0. ``path`` "" = pretrain one on the bank (cached by content hash)."""

    # a flora checkpoint dir, or a folder of reference `*_reward_model_{i}.pt` files; online trials also
    # take "scratch" (a fresh ensemble: PEBBLE from scratch, full adapter only)
    path: str = ""
    queries: int = 500  # original-reward preferences used to pretrain ψ0 (and stored as D_orig)
    online_steps: int = 100_000  # env steps of the PEBBLE run that pretrains ψ0 for online trials

    def validate(self, prefix: str) -> None:
        _check(self.queries > 0, f"{prefix}queries", f"must be > 0, got {self.queries}")
        _check(self.online_steps > 0, f"{prefix}online_steps", f"must be > 0, got {self.online_steps}")


@dataclass(frozen=True)
class EvalConfig:
    """Ground-truth evaluation on held-out bank segments (docs/metrics.md)."""

    pairs: int = 1000  # held-out segment pairs for preference accuracy (s.e. of an accuracy <= 1.6 points)
    epic_transitions: int = 2048  # coverage samples for EPIC
    epic_action_samples: int = 16  # action samples per state for the canonicalisation means
    discount: float = 0.99
    alphas: tuple[float, ...] = ()  # extra LoRA scales (in units of alpha) evaluated without retraining

    def validate(self, prefix: str) -> None:
        _check(self.pairs >= 10, f"{prefix}pairs", f"must be >= 10, got {self.pairs}")
        _check(self.epic_transitions >= 10, f"{prefix}epic_transitions", f"must be >= 10, got {self.epic_transitions}")
        _check(self.epic_action_samples >= 1, f"{prefix}epic_action_samples", f"must be >= 1, got {self.epic_action_samples}")
        _check(0.0 <= self.discount <= 1.0, f"{prefix}discount", f"must be in [0, 1], got {self.discount}")
        for a in self.alphas:
            _check(a >= 0, f"{prefix}alphas", f"every scale must be >= 0, got {a}")


@dataclass(frozen=True)
class ResourcesConfig:
    """Resources per role, used by the Ray executor; the inline executor honours ``learner_threads``."""

    env_workers: int = 1
    cpus_per_env_worker: float = 0.5
    learner_cpus: float = 1.0
    learner_gpus: float = 0.0
    oracle_cpus: float = 0.1
    coordinator_cpus: float = 0.1
    learner_threads: int = 1  # torch intra-op threads; fixed so inline and Ray runs agree bitwise
    max_restarts: int = 2  # env-worker restarts after a crash

    def validate(self, prefix: str) -> None:
        _check(self.env_workers >= 1, f"{prefix}env_workers", f"must be >= 1, got {self.env_workers}")
        for name in ("cpus_per_env_worker", "learner_cpus", "learner_gpus", "oracle_cpus", "coordinator_cpus"):
            v = getattr(self, name)
            _check(v >= 0, f"{prefix}{name}", f"must be >= 0, got {v}")
        _check(self.learner_threads >= 1, f"{prefix}learner_threads", f"must be >= 1, got {self.learner_threads}")
        _check(self.max_restarts >= 0, f"{prefix}max_restarts", f"must be >= 0, got {self.max_restarts}")


# SAC presets, resolved per suite. "authors": the FLoRA/B-Pref scripts' agent configs (pytorch_sac as used by
# B-Pref: DMC 1024x2 at batch 1024, lr 5e-4; Meta-World 256x3 at batch 512, lr 3e-4). "paper": the same nets with
# the batch sizes of the FLoRA paper's SAC hyperparameter table (256 DMC, 512 Meta-World). "cpu": sized for a
# 2-core machine: 256x2 nets at batch 256 run ~90 updates/s in bf16 on one core, against ~3-6 for 1024x2 at
# batch 1024 (bench/agent.py), and learn cheetah-run past 200 within 100k steps (README).
AGENT_PRESETS: dict[tuple[str, str], dict[str, Any]] = {
    ("authors", "dm_control"): {"hidden": 1024, "layers": 2, "batch": 1024, "lr": 5e-4},
    ("authors", "metaworld"): {"hidden": 256, "layers": 3, "batch": 512, "lr": 3e-4},
    ("paper", "dm_control"): {"hidden": 1024, "layers": 2, "batch": 256, "lr": 5e-4},
    ("paper", "metaworld"): {"hidden": 256, "layers": 3, "batch": 512, "lr": 3e-4},
    ("cpu", "dm_control"): {"hidden": 256, "layers": 2, "batch": 256, "lr": 5e-4},
    ("cpu", "metaworld"): {"hidden": 256, "layers": 2, "batch": 256, "lr": 3e-4},
}
PRESETS = ("cpu", "paper", "authors")
# Steps between feedback rounds in the paper's schedule (FLoRA: every 20k env steps on DMC, 5k on Meta-World).
PAPER_FEEDBACK_EVERY = {"dm_control": 20_000, "metaworld": 5_000}
TRAIN_REWARDS = ("learned", "original", "target")


@dataclass(frozen=True)
class AgentConfig:
    """The SAC agent of online trials (docs/reference-notes.md, 'SAC'). Size fields at 0 take the preset's value."""

    preset: str = "cpu"  # cpu | paper | authors, resolved per suite (AGENT_PRESETS)
    hidden: int = 0
    layers: int = 0
    batch: int = 0
    lr: float = 0.0
    alpha_lr: float = 1e-4
    init_temperature: float = 0.1
    discount: float = 0.99
    tau: float = 0.005
    target_every: int = 2  # env steps between soft target updates (reference: 2)
    # bf16 autocast for the matmuls (AMX); losses, targets and Adam state stay fp32 (bench/agent.py)
    bf16: bool = True

    def validate(self, prefix: str) -> None:
        _check(self.preset in PRESETS, f"{prefix}preset", f"must be one of {list(PRESETS)}, got {self.preset!r}")
        for name in ("hidden", "layers", "batch"):
            v = getattr(self, name)
            _check(v >= 0, f"{prefix}{name}", f"must be >= 0 (0 = preset), got {v}")
        _check(self.lr >= 0, f"{prefix}lr", f"must be >= 0 (0 = preset), got {self.lr}")
        _check(self.alpha_lr > 0, f"{prefix}alpha_lr", f"must be > 0, got {self.alpha_lr}")
        _check(self.init_temperature > 0, f"{prefix}init_temperature", f"must be > 0, got {self.init_temperature}")
        _check(0.0 <= self.discount < 1.0, f"{prefix}discount", f"must be in [0, 1), got {self.discount}")
        _check(0.0 < self.tau <= 1.0, f"{prefix}tau", f"must be in (0, 1], got {self.tau}")
        _check(self.target_every >= 1, f"{prefix}target_every", f"must be >= 1, got {self.target_every}")

    def resolved(self, suite: str) -> dict[str, Any]:
        """Concrete hyperparameters for ``suite``: the preset, overridden by every non-zero size field."""
        out = dict(AGENT_PRESETS[(self.preset, suite)])
        for name in ("hidden", "layers", "batch", "lr"):
            if getattr(self, name):
                out[name] = getattr(self, name)
        out.update(alpha_lr=self.alpha_lr, init_temperature=self.init_temperature, discount=self.discount,
                   tau=self.tau, target_every=self.target_every, bf16=self.bf16)
        return out


@dataclass(frozen=True)
class OnlineConfig:
    """Online trials: PEBBLE + FLoRA's Algorithm 1 on a live env."""

    steps: int = 100_000  # N env steps
    # What SAC trains on: learned = the adapted reward model (Algorithm 1); original = the task's own
    # reward (the SAC check); target = original + style_weight * style (the oracle's reward, an upper bound).
    reward: str = "learned"
    seed_steps: int = 1000  # uniform random actions first, no updates (reference 1000)
    unsup_steps: int = 9000  # then PEBBLE state-entropy pretraining (reference 9000; learned reward only)
    feedback_every: int = 0  # M steps between rounds; 0 = paper (20k DMC / 5k Meta-World) for the paper
    # preset, else evenly spaced so the last round leaves as many steps after it as between rounds
    # candidate segments come from this many most recent complete episodes, never the running one (B-Pref's
    # FIFO of 100, rll-research/BPref reward_model.py); the running one serves only before any episode ended
    query_episodes: int = 100
    reset_updates: int = 100  # SAC updates right after the critic reset (reference update_after_reset)
    label_every: int = 250  # new rows get learned rewards in blocks of this many (one batched inference)
    knn_k: int = 5
    eval_every: int = 10_000
    eval_episodes: int = 10
    checkpoint_every: int = 0  # 0 = at every evaluation
    checkpoint_buffer: bool = True  # also store the replay buffer, so --resume continues exactly

    def validate(self, prefix: str) -> None:
        _check(self.steps >= 1, f"{prefix}steps", f"must be >= 1, got {self.steps}")
        _check(self.reward in TRAIN_REWARDS, f"{prefix}reward", f"must be one of {list(TRAIN_REWARDS)}, got {self.reward!r}")
        _check(self.seed_steps >= 1, f"{prefix}seed_steps", f"must be >= 1, got {self.seed_steps}")
        _check(self.unsup_steps >= 0, f"{prefix}unsup_steps", f"must be >= 0, got {self.unsup_steps}")
        if self.reward == "learned":
            _check(self.start < self.steps, f"{prefix}steps",
                   f"must exceed seed_steps + unsup_steps ({self.start}), got {self.steps}")
        else:
            _check(self.seed_steps < self.steps, f"{prefix}steps", f"must exceed seed_steps ({self.seed_steps}), got {self.steps}")
        _check(self.feedback_every >= 0, f"{prefix}feedback_every", f"must be >= 0, got {self.feedback_every}")
        _check(self.query_episodes >= 1, f"{prefix}query_episodes", f"must be >= 1, got {self.query_episodes}")
        _check(self.reset_updates >= 0, f"{prefix}reset_updates", f"must be >= 0, got {self.reset_updates}")
        _check(self.label_every >= 1, f"{prefix}label_every", f"must be >= 1, got {self.label_every}")
        _check(self.knn_k >= 1, f"{prefix}knn_k", f"must be >= 1, got {self.knn_k}")
        _check(self.eval_every >= 1, f"{prefix}eval_every", f"must be >= 1, got {self.eval_every}")
        _check(self.eval_episodes >= 1, f"{prefix}eval_episodes", f"must be >= 1, got {self.eval_episodes}")
        _check(self.checkpoint_every >= 0, f"{prefix}checkpoint_every", f"must be >= 0, got {self.checkpoint_every}")

    @property
    def start(self) -> int:
        """The step of the first feedback round (PEBBLE: right after the unsupervised phase)."""
        return self.seed_steps + self.unsup_steps


MODES = ("offline", "online")


@dataclass(frozen=True)
class TrialConfig:
    """One trial. ``mode`` offline (`flora adapt`): bank x ψ0 x (adapter, scheme) x budget x seed;
    online (`flora train`): SAC + PEBBLE + Algorithm 1 on a live env (``agent``, ``online``)."""

    method: str = "flora"  # a short name from METHODS, or "custom" with adapter.kind and scheme.kind set
    seed: int = 0
    mode: str = "offline"
    env: EnvConfig = field(default_factory=EnvConfig)
    bank: BankConfig = field(default_factory=BankConfig)
    psi0: Psi0Config = field(default_factory=Psi0Config)
    reward: RewardConfig = field(default_factory=RewardConfig)
    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    scheme: SchemeConfig = field(default_factory=SchemeConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    oracle: OracleConfig = field(default_factory=OracleConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    resources: ResourcesConfig = field(default_factory=ResourcesConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)

    def __post_init__(self) -> None:
        bounds.check_fields(self)  # first: NaN, inf, negative and oversized values never reach a comparison below
        _check(self.mode in MODES, "mode", f"must be one of {list(MODES)}, got {self.mode!r}")
        if self.method != "custom" and self.method not in METHODS:
            raise ConfigError("method", f"unknown method {self.method!r}; choose from {list(METHODS) + ['custom']}")
        if self.method == "custom":
            _check(bool(self.adapter.kind), "adapter.kind", "must be set when method is 'custom'")
            _check(bool(self.scheme.kind), "scheme.kind", "must be set when method is 'custom'")
        if self.eval.alphas and self.adapter_kind != "lora":
            raise ConfigError("eval.alphas", f"the alpha dial scales a LoRA adapter; method {self.method!r} "
                                             f"uses the {self.adapter_kind!r} adapter")
        self.env.validate("env.")
        self.bank.validate("bank.")
        self.psi0.validate("psi0.")
        self.reward.validate("reward.")
        self.adapter.validate("adapter.", width=self.reward.hidden)
        self.scheme.validate("scheme.")
        self.query.validate("query.")
        self.oracle.validate("oracle.")
        self.eval.validate("eval.")
        self.resources.validate("resources.")
        self.agent.validate("agent.")
        self.online.validate("online.")
        from flora.envs import registry

        longest = registry.spec(self.env.name).episode_len
        _check(self.query.segment <= longest, "query.segment",
               f"must be <= the episode length of {self.env.name} ({longest}), got {self.query.segment}")
        if self.psi0.path == "scratch":
            _check(self.mode == "online", "psi0.path", "'scratch' (PEBBLE from scratch) is for online trials")
            _check(self.adapter_kind == "full", "psi0.path", f"'scratch' trains a fresh ensemble, which needs the full "
                                                             f"adapter; method {self.method!r} uses {self.adapter_kind!r}")
        bounds.check_memory(self)  # last: it reads resolved sizes (agent presets, scheme kind)

    @property
    def adapter_kind(self) -> str:
        """The resolved adapter: an explicit ``adapter.kind`` wins over the method's."""
        return self.adapter.kind or METHODS[self.method][0]

    @property
    def scheme_kind(self) -> str:
        return self.scheme.kind or METHODS[self.method][1]

    @property
    def method_name(self) -> str:
        """Short name of the resolved (adapter, scheme) pair, or 'adapter/scheme' for other pairs."""
        pair = (self.adapter_kind, self.scheme_kind)
        for name, p in METHODS.items():
            if p == pair:
                return name
        return f"{pair[0]}/{pair[1]}"

    @property
    def style_name(self) -> str:
        from flora.envs import registry

        return self.env.style or registry.spec(self.env.name).default_style

    def unread_fields(self) -> frozenset[str]:
        """Dotted fields the resolved method never reads: a full fine-tune ignores the LoRA shape
        (``adapter.rank/alpha/targets``), ``scheme.surf.*`` reach only SURF and ``scheme.cotrain.*`` only
        co-training. The one statement of that rule: sweeps collapse grid points that differ only here into one
        computation, and tracking tags and reports leave these fields out."""
        out: set[str] = set()
        if self.adapter_kind != "lora":
            out |= {"adapter.rank", "adapter.alpha", "adapter.targets"}
        for section in ("surf", "cotrain"):
            if self.scheme_kind != section:
                out |= {f"scheme.{section}.{f.name}" for f in dataclasses.fields(getattr(self.scheme, section))}
        return frozenset(out)


# ---------------------------------------------------------------------------------------------
# Dict <-> dataclass, with dotted-path errors.

def to_dict(cfg: Any) -> dict[str, Any]:
    """Nested plain dict (tuples become lists) - the YAML form."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"adapter": {"rank": 8}} -> {"adapter.rank": 8}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(key, f"expected a boolean, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        raise ConfigError(key, f"expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(key, f"expected a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(key, f"expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(key, f"expected a string, got {value!r}")
    if origin is tuple:
        (inner, _ellipsis) = typing.get_args(tp)
        if isinstance(value, str):
            value = [v for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {value!r}")
        return tuple(_coerce(v, inner, key) for v in value)
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(key, "union-typed fields are not supported")
    return value


# Keys of earlier releases, so that an old spec or config names its new key instead of failing as unknown.
RENAMED = {**{f"scheme.surf_{k}": f"scheme.surf.{k}" for k in ("tau", "mu", "crop", "iter_factor", "max_iterations",
                                                              "unlabelled_ratio")},
           "scheme.surf_lambda": "scheme.surf.lambda_u", "scheme.cotrain_weight": "scheme.cotrain.weight"}


def from_dict(cls: type, data: Mapping[str, Any] | None, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a nested dict; unknown keys and bad types name their dotted path."""
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            if f"{prefix}{k}" in RENAMED:
                raise ConfigError(f"{prefix}{k}", f"renamed to {RENAMED[prefix + k]}")
            raise ConfigError(f"{prefix}{k}", f"unknown key; valid keys here are {sorted(names)}")
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        tp = hints[f.name]
        v = data[f.name]
        if dataclasses.is_dataclass(tp):
            if not isinstance(v, Mapping):
                raise ConfigError(f"{prefix}{f.name}", f"expected a mapping, got {v!r}")
            kwargs[f.name] = from_dict(cast(type, tp), v, f"{prefix}{f.name}.")  # a field's type hint: a class
        else:
            kwargs[f.name] = _coerce(v, tp, f"{prefix}{f.name}")
    return cls(**kwargs)  # sub-configs are validated by the top-level __post_init__ with their prefix


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Set dotted keys in a nested dict copy: {"adapter.rank": 8} -> data["adapter"]["rank"] = 8."""
    out = _deep_copy(data)
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(dotted, f"{p!r} is not a section")
            node = nxt
        node[parts[-1]] = value
    return out


def parse_sets(items: Sequence[str] | None) -> dict[str, Any]:
    """``--set key=value`` items as dotted overrides for :func:`apply_overrides`; each value is parsed as YAML by
    flora's bounded loader (``3`` an int, ``[4, 8]`` a list, ``abc`` a string), and any failure is one ConfigError
    naming the key."""
    from flora.safe_yaml import load_text

    out: dict[str, Any] = {}
    for item in items or ():
        if "=" not in item:
            raise ConfigError(item, "--set takes key=value")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = load_text(v, f"--set value {v[:80]!r}")
        except ConfigError as exc:
            raise ConfigError(k.strip(), str(exc)) from None
    return out


def _deep_copy(d: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in d.items()}


def trial_config(data: Mapping[str, Any] | None = None, **overrides: Any) -> TrialConfig:
    """Validated TrialConfig from a nested dict plus dotted overrides (``**{"adapter.rank": 8}``)."""
    return from_dict(TrialConfig, apply_overrides(data or {}, overrides))
