"""The sections of an offline trial: task, bank, ψ0, reward model, adapter, scheme, queries, teacher, evaluation.

Each section is a frozen pydantic dataclass (:mod:`flora.validation`): a field's type, range, choices and help
string are declared together, and a section built from a dict or by hand is valid or raises. Checks that need
another section (``adapter.rank`` against ``reward.hidden``) run in :class:`flora.config.TrialConfig`.
"""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import Field, field_validator
from pydantic.dataclasses import dataclass

from flora.validation import SECTION, Float, FloatList, Int

AdapterKind = Literal["", "lora", "full"]
SchemeKind = Literal["", "supervised", "surf", "cotrain"]
Selector = Literal["uniform", "disagreement", "entropy"]
BankPolicy = Literal["random", "noisy", "agents"]
Device = Literal["auto", "cpu", "cuda"]  # flora.hardware.DEVICES
OracleKind = Literal["scripted", "human"]
ADAPTERS = tuple(a for a in get_args(AdapterKind) if a)
SCHEMES = tuple(s for s in get_args(SchemeKind) if s)
SELECTORS = get_args(Selector)


@dataclass(frozen=True, config=SECTION)
class EnvConfig:
    """Which task, and which style the user wants."""

    name: str = Field(default="walker-walk", description="a task name or alias from `flora env list`")
    style: str = Field(default="", description="a style of that task; '' = the task's default (the paper's table)")
    style_weight: Float = Field(default=1.0, description=(
        "the oracle's target per step is original + style_weight * style"))

    @field_validator("name")
    @classmethod
    def _known_task(cls, name: str) -> str:
        from flora.envs import registry  # local: envs import mujoco, and config must stay cheap to import

        try:
            registry.spec(name)
        except KeyError as exc:
            raise ValueError(str(exc.args[0])) from None
        return name


@dataclass(frozen=True, config=SECTION)
class BankConfig:
    """The frozen segment bank of the offline tier. Built on first use and cached by content hash."""

    path: str = Field(default="", description=(
        "an existing bank file; '' = collect (and cache) one as the other bank keys say"))
    steps: Int = Field(default=30_000, gt=0, description="env steps collected into the bank")
    policy: BankPolicy = Field(default="agents", description=(
        "who acts while the bank is collected: agents = SAC snapshots from random to competent (with action noise) "
        "mixed with noisy episodes, so the bank spans the task's return range as the paper's agents do "
        "(flora.preferences.policies); random; noisy"))
    agents: str = Field(default="", description=(
        "policy agents: a snapshot set directory; '' = the set shipped for the task"))
    seed: Int = Field(default=0, description="seed of the collection (its own stream: no trial seed ever shares it)")
    holdout: Float = Field(default=0.2, gt=0.0, lt=1.0, description=(
        "fraction of episodes kept for ground-truth evaluation"))


@dataclass(frozen=True, config=SECTION)
class Psi0Config:
    """The pretrained reward ψ0. ``path`` '' = pretrain one on the bank (cached by content hash)."""

    path: str = Field(default="", description=(
        "a flora checkpoint dir, a bundled name (authors/walker), an MLflow artifact URI (runs:/RUN_ID/reward/seed0: "
        "a sweep trial's adapted reward) or a folder of reference `*_reward_model_{i}.pt` files; '' = pretrain on "
        "the bank; online trials also take 'scratch' (a fresh ensemble: PEBBLE from scratch, full adapter only)"))
    queries: Int = Field(default=500, gt=0, description="original-reward preferences that pretrain ψ0 (kept as D_orig)")
    online_steps: Int = Field(default=100_000, gt=0, description=(
        "env steps of the PEBBLE run that pretrains ψ0 for online trials"))


@dataclass(frozen=True, config=SECTION)
class RewardConfig:
    """The reward ensemble (docs/reference-notes.md, 'Reward model') and its optimiser."""

    ensemble: Int = Field(default=3, ge=1, description="ensemble members (the reference: 3)")
    hidden: Int = Field(default=256, ge=1, description="width of each hidden layer")
    layers: Int = Field(default=3, ge=1, description="hidden layers")
    lr: Float = Field(default=3e-4, gt=0, description="Adam learning rate")
    batch_pairs: Int = Field(default=128, ge=1, description="labelled pairs per gradient step")
    epochs: Int = Field(default=50, ge=1, description="passes over the labelled set per feedback round")
    initial_epochs: Int = Field(default=0, ge=0, description=(
        "epochs of a learner's first round (ψ0's and the trial's first fit); 0 = epochs. The FLoRA paper's "
        "hyperparameter table: 200 initial, then 50 per update (DMC) / 10 (Meta-World)"))
    early_stop_acc: Float = Field(default=0.97, ge=0.0, le=1.0, description=(
        "stop a round once mean training accuracy exceeds this; 0 disables (the reference: 0.97)"))
    label_margin: Float = Field(default=0.0, ge=0.0, lt=0.5, description="soft labels: target = onehot * (1 - 2m) + m")
    bf16: bool = Field(default=True, description=(
        "train under bfloat16 autocast where the CPU has AMX (2.3-3x faster steps, gradient cosine 0.998 vs fp32, "
        "bench/reward.py (c)); evaluation always runs in fp32"))


@dataclass(frozen=True, config=SECTION)
class AdapterConfig:
    """What trains on the frozen ψ0."""

    kind: AdapterKind = Field(default="", description="lora | full; '' = the method's")
    rank: Int = Field(default=16, gt=0, description="LoRA rank r (at most reward.hidden)")
    alpha: Float = Field(default=16.0, gt=0, description="LoRA scale = alpha / rank")
    targets: str = Field(default="hidden", description="Linear layers adapted: hidden | all | indices like '0,2'")

    @field_validator("targets")
    @classmethod
    def _targets(cls, targets: str) -> str:
        if targets not in ("hidden", "all"):
            try:
                [int(t) for t in targets.split(",")]
            except ValueError:
                raise ValueError(f"must be hidden, all or Linear indices like '0,1', got {targets!r}") from None
        return targets


@dataclass(frozen=True, config=SECTION)
class SurfConfig:
    """SURF's options (Park et al., ICLR 2022, "SURF: Semi-supervised Reward learning with Data Augmentation").

    Defaults are the SURF authors' (alinlab/SURF README run commands and config/train_PEBBLE_semi_dataaug.yaml),
    the same on every suite on purpose: the authors' walker_walk run (100 labels, 10 per round) is their only
    setting at a budget of flora's size (50-400 labels). Their hammer-v2 run (reward_update=20,
    inv_label_ratio=10) was sized for 10,000 labels at 50 per round; at budget 50 in 5 rounds a factor of 20
    would give SURF 26 iterations in all, fewer than the supervised arms' steps. Set them per sweep to use it.
    They reach nothing but the SURF scheme: ψ0 pretraining and the other schemes never read them.
    """

    tau: Float = Field(default=0.99, ge=0.5, le=1.0, description=(
        "pseudo-label confidence threshold (alinlab/SURF: threshold_u=0.99)"))
    mu: Float = Field(default=4.0, gt=0, description="unlabelled : labelled batch ratio (alinlab/SURF: mu=4)")
    lambda_u: Float = Field(default=1.0, ge=0, description="weight of the pseudo-label loss (alinlab/SURF: lambda_u=1)")
    crop: Int = Field(default=5, ge=0, description=(
        "stored segments are segment + 2 * crop long, cropped to U{L-crop .. L+crop} (alinlab/SURF: "
        "dataaug_window=5, crop_range=5: 60 steps stored around a 50-step segment)"))
    iter_factor: Int = Field(default=1000, ge=1, description=(
        "gradient iterations per round = ceil(iter_factor * labelled pairs so far / reward.batch_pairs), the role "
        "of alinlab/SURF's reward_update (walker_walk: 1000 over its batch of 128); apart from reward.epochs, which"
        " the supervised arms and ψ0 share"))
    max_iterations: Int = Field(default=0, ge=0, description=(
        "at most this many iterations per round; 0 = no cap (the authors' schedule). For cost studies only: a cap "
        "changes the method, so results that use one must say so"))
    unlabelled_ratio: Int = Field(default=100, ge=1, description=(
        "unlabelled pairs drawn per labelled query, never sent to the oracle (alinlab/SURF walker_walk: "
        "inv_label_ratio=100)"))


@dataclass(frozen=True, config=SECTION)
class CotrainConfig:
    """Co-training's option: the original-preference loss is added with this weight (the FLoRA paper's baseline)."""

    weight: Float = Field(default=1.0, ge=0, description="weight of the D_orig loss")


@dataclass(frozen=True, config=SECTION)
class SchemeConfig:
    """How labels are used. Each scheme's options live in its own section, read by that scheme only."""

    kind: SchemeKind = Field(default="", description="supervised | surf | cotrain; '' = the method's")
    surf: SurfConfig = Field(default_factory=SurfConfig, description="SURF's options (read by the surf scheme only)")
    cotrain: CotrainConfig = Field(default_factory=CotrainConfig, description=(
        "co-training's option (read by the cotrain scheme only)"))


@dataclass(frozen=True, config=SECTION)
class QueryConfig:
    """Which pairs are asked, and how many (the preference budget)."""

    budget: Int = Field(default=100, gt=0, description="oracle labels for the new style; every asked pair counts")
    rounds: Int = Field(default=5, ge=1, description=(
        "feedback rounds; each asks about budget/rounds pairs, then trains"))
    segment: Int = Field(default=50, ge=2, description="steps per segment (at most the task's episode length)")
    selector: Selector = Field(default="disagreement", description=(
        "how the asked pairs are chosen among the candidates"))
    large_batch: Int = Field(default=10, ge=1, description="candidates = large_batch * pairs asked")


@dataclass(frozen=True, config=SECTION)
class OracleConfig:
    """Who labels the trial's pairs: the B-Pref scripted teacher (docs/reference-notes.md, 'Scripted teacher';
    defaults: FLoRA's "mistake") or a person through the label queue (flora.preferences.human, `flora label
    serve`). ψ0's original-reward labels always come from the scripted teacher, whatever ``kind`` says."""

    kind: OracleKind = Field(default="scripted", description=(
        "scripted (the B-Pref teacher below) | human (pairs wait in the label queue for `flora label serve`)"))
    queue: str = Field(default="", description=(
        "human: the label queue, a sqlite file or a postgresql:// URL; '' = .flora/labels.sqlite under the working "
        "directory (the run's or sweep's folder)"))
    study: str = Field(default="", description=(
        "human: the trial's name in the label queue; '' = a hash of the trial's config, so a restarted trial "
        "finds its answers again"))
    timeout_s: Float = Field(default=3600.0, gt=0.0, description=(
        "human: seconds a round waits for its answers; pairs unanswered by then count as skipped (and as asked)"))
    poll_s: Float = Field(default=0.5, gt=0.0, le=60.0, description=(
        "human: seconds between two looks at the label queue while a round waits"))
    gold: Int = Field(default=0, ge=0, description=(
        "human: gold pairs mixed into each round (held-out pairs the target reward orders by a wide margin) to "
        "measure the annotators; never trained on, not counted in query.budget"))

    beta: Float = Field(default=-1.0, description=(
        "<= 0: rational; > 0: Bradley-Terry sampling with this inverse temperature"))
    gamma: Float = Field(default=1.0, gt=0.0, le=1.0, description="myopia; the most recent step has weight 1")
    eps_mistake: Float = Field(default=0.1, ge=0.0, le=1.0, description=(
        "probability that a label is flipped (B-Pref's mistake teacher)"))
    eps_skip: Float = Field(default=0.0, ge=0.0, le=1.0, description=(
        "skip a pair when both segment returns are at most eps_skip x the expected return of a segment (B-Pref)"))
    eps_equal: Float = Field(default=0.0, ge=0.0, le=1.0, description=(
        "label 'equal' when segment returns differ by less than eps_equal x the expected return of a segment "
        "(B-Pref)"))


# The human oracle's own fields. A scripted trial never reads them (nor ``kind``, whose default it is), so they
# stay out of every cache key and sweep key of scripted trials: those keys are what they were before the human
# oracle existed (flora.config.TrialConfig.unread_fields, :func:`teacher_dict`).
HUMAN_ORACLE_FIELDS = ("kind", "queue", "study", "timeout_s", "poll_s", "gold")


def teacher_dict(oracle: OracleConfig) -> dict[str, float]:
    """The scripted teacher's noise model alone, as ``to_dict(oracle)`` gave it before ``kind`` and the human
    fields existed: what keys ψ0 and D_orig (always labelled by the scripted teacher) in the cache."""
    import dataclasses

    return {f.name: getattr(oracle, f.name) for f in dataclasses.fields(oracle) if f.name not in HUMAN_ORACLE_FIELDS}


@dataclass(frozen=True, config=SECTION)
class EvalConfig:
    """Ground-truth evaluation on held-out bank segments (docs/metrics.md)."""

    pairs: Int = Field(default=1000, ge=10, description=(
        "held-out segment pairs for preference accuracy (s.e. of an accuracy <= 1.6 points)"))
    epic_transitions: Int = Field(default=2048, ge=10, description="coverage samples for EPIC")
    epic_action_samples: Int = Field(default=16, ge=1, description=(
        "action samples per state for the canonicalisation means"))
    discount: Float = Field(default=0.99, ge=0.0, le=1.0, description="discount of the EPIC canonicalisation")
    alphas: FloatList = Field(default=(), description=(
        "extra LoRA scales (in units of alpha) evaluated without retraining"))

    @field_validator("alphas")
    @classmethod
    def _non_negative(cls, alphas: tuple[float, ...]) -> tuple[float, ...]:
        for a in alphas:
            if a < 0:
                raise ValueError(f"every scale must be >= 0, got {a}")
        return alphas


ComposeTraining = Literal["separate", "summed"]


@dataclass(frozen=True, config=SECTION)
class ComposeConfig:
    """Several styles on one ψ0 (flora.compose): one LoRA adapter per style, composed by weight at inference."""

    styles: str = Field(default="", description=(
        "comma-separated styles of the task, e.g. walker/height,walker/upright ('' = one style: env.style)"))
    train: ComposeTraining = Field(default="separate", description=(
        "separate: one adapter per style, composed with compose.weights | summed: one adapter trained on the "
        "summed style (the baseline a composition is compared with)"))
    weights: FloatList = Field(default=(), description=(
        "composition weights, one per style (a separate-trained composition; () = 1 each); set at evaluation, "
        "so a weight sweep reuses the trained adapters"))

    @property
    def style_list(self) -> tuple[str, ...]:
        return tuple(s.strip() for s in self.styles.split(",") if s.strip())


@dataclass(frozen=True, config=SECTION)
class ResourcesConfig:
    """Resources per role. The Ray executor reserves them per role in one placement group; the inline executor
    honours ``learner_threads`` and ``device``."""

    env_workers: Int = Field(default=1, ge=1, description="env-worker actors (bank collection and evaluation)")
    cpus_per_env_worker: Float = Field(default=0.5, ge=0, description="Ray CPUs reserved per env worker")
    learner_cpus: Float = Field(default=1.0, ge=0, description="Ray CPUs reserved for the reward learner")
    learner_gpus: Float = Field(default=0.0, ge=0, description=(
        "Ray GPUs reserved for the reward learner (fractions share a card)"))
    oracle_cpus: Float = Field(default=0.1, ge=0, description="Ray CPUs reserved for the oracle")
    coordinator_cpus: Float = Field(default=0.1, ge=0, description="Ray CPUs reserved for the trial's coordinator")
    learner_threads: Int = Field(default=0, ge=0, description=(
        "torch intra-op threads of the reward learner and, online, the SAC agent: 0 = auto, offline "
        "$OMP_NUM_THREADS (which Ray sets to the CPUs a role reserved) or else every CPU of the process, since an "
        "offline trial gives bitwise the same numbers on any count; online 1, since SAC's numbers depend on it"))
    max_restarts: Int = Field(default=2, ge=0, description="env-worker restarts after a crash")
    device: Device = Field(default="auto", description=(
        "where the reward learner (training, relabelling, evaluation) and, online, the SAC agent and its replay "
        "buffer compute: auto = a GPU when the role sees one (under Ray: when it reserved GPUs), else the CPU; "
        "cpu; cuda (an error where none is visible)"))
    coordinator_gpus: Float = Field(default=0.0, ge=0, description=(
        "Ray GPUs reserved for the trial's coordinator, which owns the SAC agent and replay buffer of online "
        "trials (fractions share a card)"))
