"""One trial's configuration: the methods table, the sections, and the checks that span sections."""

from __future__ import annotations

import dataclasses
from typing import Literal

from pydantic import Field, field_validator
from pydantic.dataclasses import dataclass

from flora import bounds
from flora.config.online import AgentConfig, OnlineConfig
from flora.config.sections import (HUMAN_ORACLE_FIELDS, AdapterConfig, BankConfig, ComposeConfig, EnvConfig,
                                   EvalConfig,
                                   OracleConfig, Psi0Config, QueryConfig, ResourcesConfig, RewardConfig, SchemeConfig)
from flora.errors import ConfigError
from flora.validation import SECTION, Int

# Methods = (adapter, scheme) pairs (docs/paper-to-code.md). Any other pair may be given as method "custom".
METHODS: dict[str, tuple[str, str]] = {
    "flora": ("lora", "supervised"),
    "finetune": ("full", "supervised"),
    "surf": ("full", "surf"),
    "flora+surf": ("lora", "surf"),
    "cotrain": ("full", "cotrain"),
}
Mode = Literal["offline", "online"]
MODES = ("offline", "online")


def _check(cond: bool, key: str, message: str) -> None:
    if not cond:
        raise ConfigError(key, message)


@dataclass(frozen=True, config=SECTION)
class TrialConfig:
    """One trial. ``mode`` offline (`flora adapt`): bank x ψ0 x (adapter, scheme) x budget x seed;
    online (`flora train`): SAC + PEBBLE + Algorithm 1 on a live env (``agent``, ``online``).

    The schema validates each field; ``__post_init__`` then checks what holds for every field
    (:func:`flora.bounds.check_fields`: finite, documented limits, no NUL), what spans sections, and last
    whether the trial's largest allocations fit this machine (:func:`flora.bounds.check_memory`).
    """

    method: str = Field(default="flora", description=(
        "a method of METHODS (flora, finetune, surf, flora+surf, cotrain), or custom with adapter.kind and "
        "scheme.kind set"))
    seed: Int = Field(default=0, description=(
        "the trial's seed; every role derives its own stream from it (flora.seeding)"))
    mode: Mode = Field(default="offline", description=(
        "offline (flora adapt, on a bank) | online (flora train, SAC on a live env)"))
    env: EnvConfig = Field(default_factory=EnvConfig, description="the task and the style")
    bank: BankConfig = Field(default_factory=BankConfig, description="the offline segment bank")
    psi0: Psi0Config = Field(default_factory=Psi0Config, description="the pretrained reward ψ0")
    reward: RewardConfig = Field(default_factory=RewardConfig, description="the reward ensemble and its optimiser")
    adapter: AdapterConfig = Field(default_factory=AdapterConfig, description="what trains on ψ0")
    scheme: SchemeConfig = Field(default_factory=SchemeConfig, description="how labels are used")
    query: QueryConfig = Field(default_factory=QueryConfig, description="which pairs are asked, and how many")
    oracle: OracleConfig = Field(default_factory=OracleConfig, description=(
        "who labels: the scripted B-Pref teacher or a person (the label queue)"))
    eval: EvalConfig = Field(default_factory=EvalConfig, description="ground-truth evaluation on held-out segments")
    compose: ComposeConfig = Field(default_factory=ComposeConfig, description=(
        "several styles on one ψ0: one adapter per style, composed by weight"))
    resources: ResourcesConfig = Field(default_factory=ResourcesConfig, description="resources per role (Ray)")
    agent: AgentConfig = Field(default_factory=AgentConfig, description="the SAC agent (online trials)")
    online: OnlineConfig = Field(default_factory=OnlineConfig, description="the PEBBLE schedule (online trials)")

    @field_validator("method")
    @classmethod
    def _known_method(cls, method: str) -> str:
        if method != "custom" and method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose from {list(METHODS) + ['custom']}")
        return method

    def __post_init__(self) -> None:
        bounds.check_fields(self)  # first: NaN, inf, negative and oversized values never reach a comparison below
        if self.method == "custom":
            _check(bool(self.adapter.kind), "adapter.kind", "must be set when method is 'custom'")
            _check(bool(self.scheme.kind), "scheme.kind", "must be set when method is 'custom'")
        if self.eval.alphas and self.adapter_kind != "lora":
            raise ConfigError("eval.alphas", f"the alpha dial scales a LoRA adapter; method {self.method!r} "
                                             f"uses the {self.adapter_kind!r} adapter")
        from flora.envs import registry

        spec = registry.spec(self.env.name)
        for part in self.env.style.split("+") if self.env.style else ():  # "a+b": the summed style
            _check(part in spec.styles, "env.style",
                   f"unknown style {part!r} for {spec.name}; choose from {list(spec.styles)} (or several joined "
                   "by +, their sum)")
        self._check_compose(spec)
        _check(not self.bank.agents or self.bank.policy == "agents", "bank.agents",
               f"a snapshot set is only used by policy agents, not {self.bank.policy!r}")
        _check(self.adapter.rank <= self.reward.hidden, "adapter.rank",
               f"must be <= the layer width {self.reward.hidden}, got {self.adapter.rank}")
        q = self.query
        _check(q.rounds <= q.budget, "query.rounds", f"must be <= budget ({q.budget}), got {q.rounds}")
        _check(q.segment <= spec.episode_len, "query.segment",
               f"must be <= the episode length of {self.env.name} ({spec.episode_len}), got {q.segment}")
        # gold pairs come from a bank's held-out episodes and render from the bank; an online trial's pairs render
        # from inline qpos, and mixing both in one round is not built
        _check(not (self.oracle.gold and self.oracle.kind == "human" and self.mode == "online"), "oracle.gold",
               "gold pairs are for offline trials (a human oracle's online pairs come from the replay buffer)")
        o = self.online
        if o.reward == "fixed":
            _check(bool(self.psi0.path) and self.psi0.path != "scratch", "online.reward",
                   "fixed trains SAC on the reward psi0.path names; set psi0.path (a flora checkpoint, runs:/...)")
        if o.reward in ("learned", "fixed"):
            _check(o.start < o.steps, "online.steps",
                   f"must exceed seed_steps + unsup_steps ({o.start}), got {o.steps}")
        else:
            _check(o.seed_steps < o.steps, "online.steps", f"must exceed seed_steps ({o.seed_steps}), got {o.steps}")
        if self.psi0.path == "scratch":
            _check(self.mode == "online", "psi0.path", "'scratch' (PEBBLE from scratch) is for online trials")
            _check(self.adapter_kind == "full", "psi0.path",
                   f"'scratch' trains a fresh ensemble, which needs the full adapter; method {self.method!r} uses "
                   f"{self.adapter_kind!r}")
        bounds.check_memory(self)  # last: it reads resolved sizes (agent presets, scheme kind)

    def _check_compose(self, spec) -> None:
        k = self.compose
        styles = k.style_list
        if not styles:
            _check(not k.weights, "compose.weights", "needs compose.styles")
            return
        for s in styles:
            _check(s in spec.styles and "+" not in s, "compose.styles",
                   f"unknown style {s!r} for {spec.name}; choose from {list(spec.styles)}")
        _check(len(set(styles)) == len(styles) >= 2, "compose.styles",
               f"needs at least two different styles, got {k.styles!r}")
        _check(not k.weights or len(k.weights) == len(styles), "compose.weights",
               f"needs one weight per style ({len(styles)}), got {len(k.weights)}")
        _check(self.mode == "offline", "compose.styles", "composition is an offline study (flora adapt, sweeps)")
        _check(self.adapter_kind == "lora", "compose.styles",
               f"composes LoRA adapters; method {self.method!r} uses the {self.adapter_kind!r} adapter")
        _check(not self.env.style, "env.style", "is set by compose.styles in a composition trial; leave it empty")
        _check(not self.eval.alphas, "eval.alphas", "a composition dials compose.weights instead")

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
        """Dotted fields the resolved method and mode never read: a full fine-tune ignores the LoRA shape
        (``adapter.rank/alpha/targets``), ``scheme.surf.*`` reach only SURF and ``scheme.cotrain.*`` only
        co-training, and an offline trial has no SAC agent and no PEBBLE schedule (``agent.*``, ``online.*``,
        ``psi0.online_steps``), and a scripted teacher ignores the human oracle's fields (``oracle.kind`` included, its
        default). The one statement of that rule: sweeps collapse grid points that differ only here
        into one computation, and MLflow params, tracking tags and reports leave these fields out."""
        out: set[str] = set()
        if self.mode == "offline":
            out |= {"psi0.online_steps", *(f"{section}.{f.name}" for section in ("agent", "online")
                                           for f in dataclasses.fields(getattr(self, section)))}
        if self.adapter_kind != "lora":
            out |= {"adapter.rank", "adapter.alpha", "adapter.targets"}
        for section in ("surf", "cotrain"):
            if self.scheme_kind != section:
                out |= {f"scheme.{section}.{f.name}" for f in dataclasses.fields(getattr(self.scheme, section))}
        if self.mode == "online" and self.online.reward == "fixed":  # no feedback: no queries, no oracle
            out |= {f"query.{f.name}" for f in dataclasses.fields(self.query) if f.name != "segment"}
            out |= {f"oracle.{f.name}" for f in dataclasses.fields(self.oracle)}
        if not self.compose.style_list:  # one style, as before composition existed: the same keys as then
            out |= {f"compose.{f.name}" for f in dataclasses.fields(self.compose)}
        elif self.compose.train == "summed":
            out.add("compose.weights")
        if self.oracle.kind == "scripted":  # the default: scripted trials keep the keys they had before humans
            out |= {f"oracle.{name}" for name in HUMAN_ORACLE_FIELDS}
        return frozenset(out)
