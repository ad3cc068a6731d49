"""The offline adaptation trial: bank -> ψ0 -> style preferences -> adapted reward.

``TrialCoordinator(cfg, roles, sink).run()`` returns the JSON-able result of one trial. It talks to
its env workers, reward learner and oracle only through a :class:`flora.roles.RoleFactory`, so the
same code runs in one process (InlineRoles) and on Ray (orchestration.RayRoles). Its feedback rounds are
:class:`flora.loop.PreferenceLoop` rounds over pairs of the bank's training episodes; ψ0, when the config names
none, comes from :func:`flora.pretrain.pretrain_psi0` (cached).

What is shared across trials, and why: the bank, its train/held-out split, ψ0 and the evaluation
sets depend on the bank and ψ0 configs only (never on ``cfg.seed``), so every method, rank, alpha
and seed of a sweep is measured against the same pretrained reward on the same held-out segments.
``cfg.seed`` drives everything that belongs to the trial: oracle noise, candidate sampling, the
adapter's init and the training order.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from flora import cache, pretrain
from flora.config import TrialConfig, teacher_dict, to_dict, trial_config
from flora.envs import registry
from flora.loop import BankPairs, PreferenceLoop, round_sizes
from flora.metrics import MetricSink, NullSink
from flora.progress import Progress
from flora.rewards.evaluation import relative_to_psi0
from flora.roles import InlineRoles, LearnerSpec, OracleSpec, RoleFactory, WorkerSpec
from flora.seeding import Streams
from flora.types import Preferences


# Bumped whenever the streams that build a bank, its split, ψ0 or the evaluation sets change, or the layout of
# their cache entries (4: every entry checksummed, D_orig in ψ0's manifest; 5: Meta-World banks carry
# metaworld/slow_hand), so a cache made by an older flora is never mistaken for the current one.
BANK_LAYOUT = 5


def bank_streams(seed: int) -> Streams:
    """The streams of everything shared by a bank's trials: collection, split, evaluation sets, probe."""
    return Streams(seed, "bank")


class TrialCoordinator:
    """Runs one offline trial against injected roles. Not thread-safe; one trial per instance."""

    def __init__(self, cfg: TrialConfig, roles: RoleFactory | None = None, sink: MetricSink | None = None,
                 progress: Progress = False):
        self.cfg = cfg
        self.roles = roles or InlineRoles()
        self.sink = sink or NullSink()
        self.progress = progress
        self.spec = registry.spec(cfg.env.name)
        self.style = cfg.style_name

    # ------------------------------------------------------------------ shared inputs (cached)
    def bank_path(self) -> Path:
        from flora.preferences.bank import collect_bank, policy_key

        if self.cfg.bank.path:
            return Path(self.cfg.bank.path)
        b = self.cfg.bank
        # policy_key holds an agent bank's snapshot-set sha256: new snapshots never reuse a stale bank
        key = cache.key_of("bank", BANK_LAYOUT, self.spec.name, b.steps, policy_key(self.spec.name, b.policy, b.agents),
                           b.seed)

        def build(tmp: Path) -> None:
            n = max(1, self.cfg.resources.env_workers)
            # b.seed itself, as `flora bank collect --seed` uses it: the same bank either way. Its streams are
            # keyed "env" / "chunk" / "policy" (flora.envs.worker), which no trial or ψ0 stream uses.
            workers = self.roles.env_workers([WorkerSpec(self.spec.name, b.seed, i) for i in range(n)])
            try:
                bank = collect_bank(self.spec.name, b.steps, b.policy, b.seed, workers=workers, progress=self.progress,
                                    agents=b.agents)
            finally:
                self.roles.release(workers)
            bank.save(tmp)

        return cache.cached_file("banks", key, ".npz", build)

    def load_bank(self):
        from flora.preferences.bank import SegmentBank

        bank = SegmentBank.load(self.bank_path(), env=self.spec.name, task_widths=True)
        train, held = bank.split(self.cfg.bank.holdout, bank_streams(self.cfg.bank.seed).rng("split"))
        return bank, train, held

    def psi0_dir(self, bank, train) -> Path:
        if self.cfg.psi0.path:
            from flora.rewards.checkpoint import resolve_psi0

            return resolve_psi0(self.cfg.psi0.path, env=self.spec.name)
        c = self.cfg
        key = cache.key_of("psi0", BANK_LAYOUT, bank.content_hash(), c.bank.holdout, c.psi0.queries, to_dict(c.reward),
                           teacher_dict(c.oracle), c.query.segment)
        return cache.cached_dir("psi0", key, lambda tmp: pretrain.pretrain_psi0(c, train, tmp, self.roles,
                                                                                  self.progress))

    def d_orig_path(self, psi0: Path, bank, train) -> Path:
        """ψ0's original-reward preferences (co-training's D_orig). A ψ0 flora pretrained stores the labels it was
        trained on; one that came without them (the authors' checkpoint) gets ``psi0.queries`` pairs of the
        training episodes labelled by a teacher of the original reward, built once per (bank, ψ0) and cached. Those
        labels are ψ0's, like the ones it was trained on: they never count against a trial's budget."""
        from flora.rewards.checkpoint import save_preferences

        own = psi0 / "d_orig.npz"
        if own.exists():
            return own
        c = self.cfg
        key = cache.key_of("d-orig", BANK_LAYOUT, bank.content_hash(), c.bank.holdout, str(psi0), c.psi0.queries,
                           teacher_dict(c.oracle), c.query.segment)

        def build(tmp: Path) -> None:
            streams = Streams(c.bank.seed, "d-orig")
            oracle = self.roles.oracle(pretrain.psi0_teacher_spec(c.oracle, c.psi0.queries, streams.seed("teacher")))
            oracle.set_thresholds(self.mean_episode_return(train), c.query.segment, self.spec.episode_len)
            pairs = train.sample_pairs(c.psi0.queries, c.query.segment, streams.rng("queries"), self.style)
            save_preferences(tmp, Preferences.from_labels(pairs, oracle.label(pairs)))
            self.roles.release(oracle)

        return cache.cached_file("d-orig", key, ".npz", build)

    def oracle_spec(self, bank, held=None) -> OracleSpec:
        """The trial's oracle. A human one also gets the bank's path and content hash (the labelling page renders
        segments from them; episode ids survive the train split), a study name that a restarted trial with this
        config finds again (``oracle.study``, else a hash of the config without the resources: how many CPUs ran it
        does not change which pairs are asked) and, with ``oracle.gold``, its gold pairs: of 20 candidate pairs per
        gold pair drawn from the held-out split (never trained on, by any trial), those the target orders by the
        widest margin."""
        c = self.cfg
        spec = OracleSpec(c.oracle, c.query.budget, Streams(c.seed, "trial").seed("teacher"),
                          style_weight=c.env.style_weight)
        if c.oracle.kind != "human":
            return spec
        from flora.preferences.label_queue import resolve_url

        study = c.oracle.study or cache.key_of("study", {k: v for k, v in to_dict(c).items() if k != "resources"})
        # '' resolved in this process (inline: the driver); on Ray, the driver's resolution reaches the trial as
        # $FLORA_LABEL_QUEUE (orchestration.ray_roles.driver_label_queue), which resolve_url reads first
        oracle = dataclasses.replace(c.oracle, queue=resolve_url(c.oracle.queue))
        gold = None
        if c.oracle.gold and held is not None:
            from flora.preferences.agreement import widest_margin

            n = c.oracle.gold * c.query.rounds
            candidates = held.sample_pairs(20 * n, c.query.segment, Streams(c.seed, "trial").rng("gold"), self.style)
            gold = widest_margin(candidates, n, c.env.style_weight)
        return dataclasses.replace(spec, oracle=oracle, study=study, bank_path=str(self.bank_path().resolve()),
                                   bank_hash=bank.content_hash(), env=self.spec.name, style=self.style, gold=gold)

    def mean_episode_return(self, bank) -> float:
        """Mean original return of a full episode of ``bank`` (what the teacher's thresholds scale with)."""
        return pretrain.bank_episode_return(bank, self.spec.episode_len)

    @property
    def in_dim(self) -> int:
        return self.spec.obs_dim + self.spec.act_dim

    # ------------------------------------------------------------------ evaluation
    def eval_data(self, held):
        c = self.cfg
        rng = bank_streams(c.bank.seed).rng("eval")
        pairs = held.sample_pairs(c.eval.pairs, c.query.segment, rng, self.style)
        transitions = held.transitions(c.eval.epic_transitions, rng, self.style)
        return pairs, transitions

    def probe_inputs(self, held, n: int = 256) -> dict[str, np.ndarray]:
        """``n`` held-out steps shared by every trial of this bank (seeded by the bank seed)."""
        t = held.transitions(n, bank_streams(self.cfg.bank.seed).rng("probe"), self.style)
        return {"inputs": np.concatenate([t.obs, t.act], axis=1).astype(np.float32), "original": t.original,
                "style": t.style}

    def evaluate(self, learner, data, psi0_canon: np.ndarray | None = None) -> dict[str, float]:
        from flora.rewards.evaluation import evaluate_reward

        pairs, transitions = data
        c = self.cfg
        # The same rng seed every call: ψ0 and the adapted model see identical canonicalisation samples.
        return evaluate_reward(learner.reward, pairs, transitions, c.env.style_weight, c.eval.epic_action_samples,
                               c.eval.discount, bank_streams(c.bank.seed).rng("epic"), psi0_canon=psi0_canon)

    def canon(self, learner, data) -> np.ndarray:
        """The learner's EPIC-canonical reward on the coverage set, with :meth:`evaluate`'s action draws."""
        from flora.rewards.evaluation import epic_canon

        c = self.cfg
        return epic_canon(learner.reward, data[1], c.eval.epic_action_samples, c.eval.discount,
                          bank_streams(c.bank.seed).rng("epic"))

    def _psi0_eval_key(self, kind: str, psi0: Path) -> str:
        c = self.cfg
        files = sorted((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in psi0.iterdir() if f.is_file())
        return cache.key_of(kind, BANK_LAYOUT, str(psi0), files, to_dict(c.eval), c.query.segment, self.style,
                            c.env.style_weight, c.bank.seed, c.bank.holdout)

    def psi0_metrics(self, psi0: Path, learner, data) -> dict[str, float]:
        """ψ0's metrics on the evaluation sets. A fresh adapter is an exact no-op (B = 0), so the learner
        scores as ψ0; the result depends only on ψ0 and the eval config, so it is cached beside ψ0 (checksummed,
        and its values checked on every read: a tampered file would silently change every trial's retention)."""
        from flora.bounds import check_metrics

        key = self._psi0_eval_key("psi0-eval", psi0)
        return cache.cached_json("psi0-eval", key, lambda: self.evaluate(learner, data), check_metrics)

    def psi0_canon(self, psi0: Path, learner, data) -> np.ndarray:
        """ψ0's EPIC-canonical reward on the coverage set (:meth:`canon` of the fresh learner, which scores as
        ψ0), cached under the same key as :meth:`psi0_metrics`: it is every trial's reference for ``epic/psi0``
        and costs one reward pass of (1 + 2·``eval.epic_action_samples``) rows per coverage transition. Its shape
        and finiteness are checked before it is written and after every read."""
        from flora.errors import DataError

        n = len(data[1][0])

        def check(source: str, canon: np.ndarray) -> np.ndarray:
            if canon.shape != (n,) or canon.dtype != np.float64 or not np.all(np.isfinite(canon)):
                raise DataError(f"{source}: expected {n} finite float64 values, got {canon.dtype} {canon.shape}")
            return canon

        return cache.cached_array("psi0-canon", self._psi0_eval_key("psi0-canon", psi0),
                                  lambda: self.canon(learner, data), check)

    # ------------------------------------------------------------------ the trial
    def make_roles(self, bank, train, psi0: Path, d_orig: Path, held=None) -> tuple[Any, Any]:
        """The trial's reward learner (ψ0 under a fresh adapter) and its oracle, thresholds set (a human oracle's
        gold pairs come from ``held``, the held-out split)."""
        c = self.cfg
        streams = Streams(c.seed, "trial")
        learner = self.roles.learner(LearnerSpec(
            str(psi0), self.in_dim, c.adapter_kind, c.scheme_kind, c.reward, c.adapter, c.scheme, c.query.segment,
            seed=streams.seed("learner"), threads=c.resources.learner_threads, d_orig_path=str(d_orig),
            device=c.resources.device))
        oracle = self.roles.oracle(self.oracle_spec(bank, held))
        oracle.set_thresholds(self.mean_episode_return(train), c.query.segment, self.spec.episode_len)
        return learner, oracle

    def fit(self, learner, oracle, train) -> list[dict[str, float]]:
        """Algorithm 1's feedback rounds on the bank's training split: the whole budget, each round logged."""
        c = self.cfg
        loop = PreferenceLoop.from_config(c, learner, oracle, BankPairs(train, self.style),
                                          Streams(c.seed, "trial").rng("queries"))
        history: list[dict[str, float]] = []
        for r in loop.run(round_sizes(c.query.budget, c.query.rounds)):
            metrics = {**r.metrics, "pref/labels_used": float(oracle.used)}
            history.append(metrics)
            self.sink.log(metrics, step=int(oracle.used))
        return history

    def run(self) -> dict[str, Any]:
        from flora.rewards.identity import check_psi0

        t0 = time.perf_counter()
        c = self.cfg
        check_psi0(c)  # a named ψ0 of another task or architecture is refused before a bank is built or cached
        bank, train, held = self.load_bank()
        psi0 = self.psi0_dir(bank, train)
        d_orig = self.d_orig_path(psi0, bank, train)
        t_setup = time.perf_counter() - t0

        learner, oracle = self.make_roles(bank, train, psi0, d_orig, held)
        data = self.eval_data(held)
        before = self.psi0_metrics(psi0, learner, data)
        psi0_canon = self.psi0_canon(psi0, learner, data)  # the adapter starts as an exact no-op: this is ψ0's
        probe = self.probe_inputs(held)
        probe_psi0 = learner.reward(probe["inputs"])
        history = self.fit(learner, oracle, train)

        after = self.evaluate(learner, data, psi0_canon)
        dial = []
        for a in c.eval.alphas:
            learner.set_scale(a)
            m = self.evaluate(learner, data, psi0_canon)
            dial.append({"scale": a, **m, **relative_to_psi0(m, before)})
        if c.eval.alphas:
            learner.set_scale(1.0)
        probe_adapted = learner.reward(probe["inputs"])
        metrics = {**after, **relative_to_psi0(after, before), **oracle.summary()}
        result = {
            "config": to_dict(c),
            "method": c.method_name,
            "adapter": c.adapter_kind,
            "scheme": c.scheme_kind,
            "style": self.style,
            "psi0": {"path": str(psi0), "metrics": before},
            "metrics": metrics,
            "alpha_dial": dial,
            "rounds": history,
            # A fixed held-out probe of state-action pairs with both models' rewards: reports draw the
            # t-SNE map of rewards (paper Fig. 2) from it without reloading any model.
            "probe": {"inputs": probe["inputs"].round(5).tolist(), "original": probe["original"].tolist(),
                      "style": probe["style"].tolist(), "psi0": probe_psi0.tolist(), "adapted": probe_adapted.tolist()},
            "trainable_params": int(learner.trainable_params()),
            "labels_used": int(oracle.used),
            "setup_s": t_setup,
            "wall_s": time.perf_counter() - t0,
            # the adapted reward itself (numpy, not JSON): whoever keeps results stores it as a checkpoint
            # (sweeps: an MLflow artifact; flora adapt --save-reward) and drops it from the JSON record
            REWARD_STATE: learner.reward_state(),
        }
        self.sink.log({f"final/{k}": float(v) for k, v in metrics.items()}, step=int(oracle.used))
        self.roles.release(learner)
        self.roles.release(oracle)
        return result


REWARD_STATE = "reward_state"  # the result key of the adapted reward's weights (flora.roles.RewardLearner)


def split_reward_state(result: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """(the JSON-able record, the adapted reward's weights or None) of a trial result. The record leaves out
    every numpy payload: the adapted reward, an online trial's final actor (``flora.envs.video.POLICY_STATE``) and a
    composition's style adapters (``flora.rewards.style_adapters.STYLE_ADAPTERS``), which whoever keeps results
    stores as files."""
    from flora.envs.video import POLICY_STATE  # constants: neither module imports a simulator or torch
    from flora.rewards.style_adapters import STYLE_ADAPTERS

    record = {k: v for k, v in result.items() if k not in (REWARD_STATE, POLICY_STATE, STYLE_ADAPTERS)}
    return record, result.get(REWARD_STATE)


def save_adapted_reward(directory: str | Path, result: dict[str, Any]) -> Path:
    """A trial result's adapted reward as a flora checkpoint in ``directory`` (loads as ``psi0.path`` or with
    ``flora reward score --psi0``), its provenance naming the method, the config and ψ0 by path and content hash."""
    from flora.rewards.checkpoint import save_ensemble_state
    from flora.rewards.identity import psi0_digest, resolve_psi0

    state = result[REWARD_STATE]
    cfg = trial_config(result["config"])
    spec = registry.spec(cfg.env.name)
    psi0 = str(result.get("psi0", {}).get("path") or "")
    provenance = {"source": "flora trial (adapted reward)", "method": result.get("method"), "seed": cfg.seed,
                  "style": result.get("style"), "psi0": psi0,
                  "psi0_sha256": psi0_digest(resolve_psi0(psi0)) if psi0 else "", "config": result["config"]}
    return save_ensemble_state(directory, state, env=spec.name, obs_dim=spec.obs_dim, act_dim=spec.act_dim,
                               reward_cfg=cfg.reward, provenance=provenance)


def run_offline_trial(cfg: TrialConfig, roles: RoleFactory | None = None, sink: MetricSink | None = None,
                      progress: Progress = False) -> dict[str, Any]:
    """One offline trial; see :class:`TrialCoordinator`."""
    return TrialCoordinator(cfg, roles, sink, progress).run()


def final_metrics(result: dict[str, Any]) -> dict[str, float]:
    """The scalar metrics a sweep optimises, from a trial result."""
    out = {k: float(v) for k, v in result["metrics"].items()}
    out["trainable_params"] = float(result["trainable_params"])
    out["labels_used"] = float(result["labels_used"])
    out["wall_s"] = float(result["wall_s"])
    return out



def run_trial(cfg: TrialConfig, roles: RoleFactory | None = None, sink: MetricSink | None = None,
              progress: Progress = False) -> dict[str, Any]:
    """One trial of either mode: offline (:class:`TrialCoordinator`; a composition of style adapters,
    :mod:`flora.compose`, when ``compose.styles`` names several) or online (:class:`flora.online.trial.OnlineTrial`).
    ``progress`` (:data:`flora.progress.Progress`): where the long builds (bank, ψ0) report how far they are."""
    if cfg.mode == "online":
        from flora.online.trial import run_online_trial

        return run_online_trial(cfg, roles, sink, progress)
    if cfg.compose.style_list:
        from flora.compose import run_compose_trial

        return run_compose_trial(cfg, roles, sink, progress)
    return run_offline_trial(cfg, roles, sink, progress)
