"""The sections only online trials read: the SAC agent (with its presets) and the PEBBLE schedule."""

from __future__ import annotations

from typing import Any, Literal, get_args

from pydantic import Field
from pydantic.dataclasses import dataclass

from flora.validation import SECTION, Float, Int

Preset = Literal["cpu", "paper", "authors"]
TrainReward = Literal["learned", "fixed", "original", "target"]
PRESETS = get_args(Preset)
TRAIN_REWARDS = get_args(TrainReward)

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
# Steps between feedback rounds in the paper's schedule (FLoRA: every 20k env steps on DMC, 5k on Meta-World).
PAPER_FEEDBACK_EVERY = {"dm_control": 20_000, "metaworld": 5_000}


@dataclass(frozen=True, config=SECTION)
class AgentConfig:
    """The SAC agent of online trials (docs/reference-notes.md, 'SAC'). Size fields at 0 take the preset's value."""

    preset: Preset = Field(default="cpu", description="cpu | paper | authors, resolved per suite (AGENT_PRESETS)")
    hidden: Int = Field(default=0, ge=0, description=(
        "width of the actor's and critics' hidden layers; 0 = the preset's"))
    layers: Int = Field(default=0, ge=0, description="hidden layers of actor and critics; 0 = the preset's")
    batch: Int = Field(default=0, ge=0, description="transitions per SAC update; 0 = the preset's")
    lr: Float = Field(default=0.0, ge=0, description="actor and critic learning rate; 0 = the preset's")
    alpha_lr: Float = Field(default=1e-4, gt=0, description="learning rate of the entropy temperature")
    init_temperature: Float = Field(default=0.1, gt=0, description="initial entropy temperature")
    discount: Float = Field(default=0.99, ge=0.0, lt=1.0, description="discount of the critic's targets")
    tau: Float = Field(default=0.005, gt=0.0, le=1.0, description="soft target update rate")
    target_every: Int = Field(default=2, ge=1, description="env steps between soft target updates (the reference: 2)")
    bf16: bool = Field(default=True, description=(
        "bf16 autocast for the matmuls (AMX); losses, targets and Adam state stay fp32 (bench/agent.py)"))

    def resolved(self, suite: str) -> dict[str, Any]:
        """Concrete hyperparameters for ``suite``: the preset, overridden by every non-zero size field."""
        out = dict(AGENT_PRESETS[(self.preset, suite)])
        for name in ("hidden", "layers", "batch", "lr"):
            if getattr(self, name):
                out[name] = getattr(self, name)
        out.update(alpha_lr=self.alpha_lr, init_temperature=self.init_temperature, discount=self.discount,
                   tau=self.tau, target_every=self.target_every, bf16=self.bf16)
        return out


@dataclass(frozen=True, config=SECTION)
class OnlineConfig:
    """Online trials: PEBBLE + FLoRA's Algorithm 1 on a live env."""

    steps: Int = Field(default=100_000, ge=1, description="N, env steps of the run")
    reward: TrainReward = Field(default="learned", description=(
        "what SAC trains on: learned = the adapted reward model (Algorithm 1); fixed = the learned reward psi0.path "
        "as it is, never asked for feedback (e.g. a composition of style adapters saved by flora adapt "
        "--save-reward); original = the task's own reward (the SAC check); target = original + style_weight * "
        "style (the oracle's reward, an upper bound)"))
    seed_steps: Int = Field(default=1000, ge=1, description=(
        "uniform random actions first, no updates (the reference: 1000)"))
    unsup_steps: Int = Field(default=9000, ge=0, description=(
        "then PEBBLE state-entropy pretraining (the reference: 9000; learned reward only)"))
    feedback_every: Int = Field(default=0, ge=0, description=(
        "M, env steps between feedback rounds; 0 = the paper's (20k DMC / 5k Meta-World) with the paper preset, "
        "else evenly spaced so the last round leaves as many steps after it as between rounds"))
    query_episodes: Int = Field(default=100, ge=1, description=(
        "candidate segments come from this many most recent complete episodes, never the running one (B-Pref's FIFO"
        " of 100, rll-research/BPref reward_model.py); the running one serves only before any episode ended"))
    reset_updates: Int = Field(default=100, ge=0, description=(
        "SAC updates right after the critic reset (the reference's update_after_reset)"))
    label_every: Int = Field(default=250, ge=1, description=(
        "new rows get learned rewards in blocks of this many (one batched inference)"))
    knn_k: Int = Field(default=5, ge=1, description="k of the k-NN state entropy of the unsupervised phase")
    eval_every: Int = Field(default=10_000, ge=1, description="env steps between evaluations")
    eval_episodes: Int = Field(default=10, ge=1, description="episodes per evaluation")
    checkpoint_every: Int = Field(default=0, ge=0, description="env steps between checkpoints; 0 = at every evaluation")
    checkpoint_buffer: bool = Field(default=True, description=(
        "also store the replay buffer, so --resume continues exactly"))

    @property
    def start(self) -> int:
        """The step of the first feedback round (PEBBLE: right after the unsupervised phase)."""
        return self.seed_steps + self.unsup_steps
