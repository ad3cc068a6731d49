"""Several styles on one ψ0: train one LoRA adapter per style, compose them by weight, evaluate every style.

The FLoRA paper's discussion names the next step: a robot adapted to several styles at once without retraining
ψ0. Low-rank adapters add, so each style keeps its own adapter (:mod:`flora.rewards.adapters.library`) and the
reward used is ψ0 + Σ_k w_k Δ_k, with w chosen at evaluation time. A composition trial
(``compose.styles: a,b``) has two arms, told apart by ``compose.train``:

* ``separate``: one adapter per style, each an ordinary offline trial of that style (its own budget of labels
  from a teacher of ``original + style_weight * style_k``), cached by what it computes, so a sweep over
  ``compose.weights`` trains each adapter once and only evaluates after that;
* ``summed``: the baseline, one adapter trained on the summed style ``a+b`` (target original + Σ_k style_k) with
  the same total number of labels as the separate arm (``query.budget`` × the number of styles): the same human
  effort spent on one adapter instead of several.

Both arms are evaluated the same way on the held-out pairs: the standard metrics (``pref_acc/target``,
``retention``, ``style_gain``, ...) against the summed target, and per style ``by_style/<style>/...`` against
``original + style_weight * style`` alone (docs/metrics.md), so a report can show what each weight buys on each
style and what it costs the original task.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from flora import cache
from flora.config import ComposeConfig, TrialConfig, apply_overrides, to_dict, trial_config
from flora.metrics import MetricSink, NullSink
from flora.progress import Progress
from flora.rewards.evaluation import evaluate_reward, relative_to_psi0
from flora.roles import RoleFactory
from flora.trial import BANK_LAYOUT, REWARD_STATE, TrialCoordinator, bank_streams

COMPOSE_LAYOUT = 1  # bump when what a cached style adapter holds changes


def style_config(cfg: TrialConfig, style: str, budget: int) -> TrialConfig:
    """The ordinary one-style trial that trains the adapter of ``style`` (``a+b`` for the summed arm)."""
    one = ComposeConfig()
    flat = {"env.style": style, "query.budget": budget, "compose.styles": one.styles, "compose.train": one.train,
            "compose.weights": list(one.weights)}
    return trial_config(apply_overrides(to_dict(cfg), flat))


def adapters_needed(cfg: TrialConfig) -> list[tuple[str, TrialConfig]]:
    """(adapter name, the trial that trains it) for the trial's arm."""
    styles = cfg.compose.style_list
    if cfg.compose.train == "summed":
        return [("+".join(styles), style_config(cfg, "+".join(styles), cfg.query.budget * len(styles)))]
    return [(s, style_config(cfg, s, cfg.query.budget)) for s in styles]


class ComposeTrial:
    """One composition trial against injected roles (the same roles an offline trial uses)."""

    def __init__(self, cfg: TrialConfig, roles: RoleFactory | None = None, sink: MetricSink | None = None,
                 progress: Progress = False):
        self.cfg, self.sink, self.progress = cfg, sink or NullSink(), progress
        self.base = TrialCoordinator(cfg, roles, sink=NullSink(), progress=progress)
        self.roles = self.base.roles

    def adapter_dir(self, cfg_s: TrialConfig, name: str, bank, train, psi0: Path, d_orig: Path) -> Path:
        """The trained adapter of one style, cached by the bank, ψ0 and everything its trial computes."""
        from flora.rewards.identity import psi0_digest
        from flora.rewards.style_adapters import save_style_adapter

        digest = psi0_digest(psi0)
        spec = {k: v for k, v in to_dict(cfg_s).items() if k != "resources"}  # CPUs do not change the adapter
        key = cache.key_of("style-adapter", BANK_LAYOUT, COMPOSE_LAYOUT, bank.content_hash(), digest, spec)

        def build(tmp: Path) -> None:
            # Its rounds are not the composition trial's: their history goes into the adapter's provenance.
            coord = TrialCoordinator(cfg_s, self.roles, sink=NullSink(), progress=self.progress)
            learner, oracle = coord.make_roles(bank, train, psi0, d_orig)
            try:
                history = coord.fit(learner, oracle, train)
                a = cfg_s.adapter
                save_style_adapter(tmp, learner.get_state(), name=name, style=cfg_s.style_name, rank=a.rank,
                                   alpha=a.alpha, targets=a.targets, env=coord.spec.name, psi0_sha256=digest,
                                   provenance={"labels_used": int(oracle.used), "rounds": history,
                                               "trainable_params": int(learner.trainable_params()),
                                               "config": to_dict(cfg_s)})
            finally:
                self.roles.release(learner)
                self.roles.release(oracle)

        return cache.cached_dir("style-adapters", key, build)

    def run(self) -> dict[str, Any]:
        from flora.rewards.adapters.library import ComposedReward
        from flora.rewards.checkpoint import load_psi0
        from flora.rewards.identity import check_psi0, psi0_digest
        from flora.rewards.style_adapters import STYLE_ADAPTERS, load_style_adapter

        t0 = time.perf_counter()
        c, base = self.cfg, self.base
        check_psi0(c)
        bank, train, held = base.load_bank()
        psi0 = base.psi0_dir(bank, train)
        d_orig = base.d_orig_path(psi0, bank, train)
        t_setup = time.perf_counter() - t0
        needed = adapters_needed(c)
        dirs = [self.adapter_dir(cfg_s, name, bank, train, psi0, d_orig) for name, cfg_s in needed]
        digest = psi0_digest(psi0)
        loaded = [load_style_adapter(d, digest) for d in dirs]
        t_train = time.perf_counter() - t0 - t_setup

        composed = ComposedReward(load_psi0(psi0, env=base.spec.name), c.adapter.targets,
                                  threads=c.resources.learner_threads)
        for a in loaded:
            composed.add(a)
        weights = dict(zip([a.name for a in loaded], c.compose.weights or [1.0] * len(loaded)))
        if c.compose.train == "summed":
            weights = {loaded[0].name: 1.0}
        styles = c.compose.style_list
        summed = "+".join(styles)
        before = self.evaluate(composed, held, {k: 0.0 for k in weights}, styles, summed)
        after = self.evaluate(composed, held, weights, styles, summed)
        metrics = {**after, **relative_to_psi0(after, before)}
        for s in styles:
            pre = f"by_style/{s}/"
            rel = relative_to_psi0({"pref_acc/original": after["pref_acc/original"],
                                    "pref_acc/target": after[pre + "pref_acc_target"]},
                                   {"pref_acc/original": before["pref_acc/original"],
                                    "pref_acc/target": before[pre + "pref_acc_target"]})
            metrics[pre + "style_gain"] = rel["style_gain"]
        probe = base.probe_inputs(held)
        composed.set_weights({k: 0.0 for k in weights})
        probe_psi0 = composed.reward(probe["inputs"])
        composed.set_weights(weights)
        probe_adapted = composed.reward(probe["inputs"])
        labels, history = self.label_history(loaded)
        result = {
            "config": to_dict(c), "method": c.method_name, "adapter": c.adapter_kind, "scheme": c.scheme_kind,
            "style": summed, "psi0": {"path": str(psi0), "metrics": {k: v for k, v in before.items()}},
            "metrics": metrics, "alpha_dial": [], "rounds": history,
            "probe": {"inputs": probe["inputs"].round(5).tolist(), "original": probe["original"].tolist(),
                      "style": probe["style"].tolist(), "psi0": probe_psi0.tolist(),
                      "adapted": probe_adapted.tolist()},
            "compose": {"train": c.compose.train, "weights": weights,
                        "adapters": [{"name": a.name, "style": a.style, "dir": str(d),
                                      "labels_used": a.manifest["provenance"].get("labels_used")}
                                     for a, d in zip(loaded, dirs)]},
            "trainable_params": int(sum(a.manifest["provenance"].get("trainable_params", 0) for a in loaded)),
            "labels_used": labels, "setup_s": t_setup, "train_s": t_train, "wall_s": time.perf_counter() - t0,
            REWARD_STATE: composed.reward_state(),
            # the trained adapters themselves, for whoever keeps results to store (a sweep: adapters/seed<k>/...)
            STYLE_ADAPTERS: [{"name": a.name, "style": a.style, "rank": a.rank, "alpha": a.alpha, "targets": a.targets,
                              "env": a.manifest.get("env"), "psi0_sha256": digest, "state": a.state,
                              "provenance": {k: a.manifest["provenance"].get(k) for k in
                                             ("labels_used", "trainable_params")}} for a in loaded],
        }
        self.sink.log({f"final/{k}": float(v) for k, v in metrics.items()}, step=labels)
        return result

    def label_history(self, loaded) -> tuple[int, list[dict[str, float]]]:
        """The labels behind the composition, adapter after adapter: each adapter's feedback rounds (from its
        provenance, so a cached adapter reports the labels it was trained on) logged with ``pref/labels_used``
        counting on from the previous adapter's, the x-axis every offline trial uses."""
        used, history = 0, []
        for a in loaded:
            rounds = a.manifest["provenance"].get("rounds") or []
            for r in rounds:
                record = {k: float(v) for k, v in r.items() if k != "pref/labels_used"}
                record["pref/labels_used"] = float(used + r.get("pref/labels_used", 0))
                history.append(record)
                self.sink.log(record, step=int(record["pref/labels_used"]))
            used += int(a.manifest["provenance"].get("labels_used", 0))
        return used, history

    def evaluate(self, composed, held, weights: dict[str, float], styles: tuple[str, ...],
                 summed: str) -> dict[str, float]:
        """Metrics of ψ0 + Σ w Δ: the standard keys on the summed target, ``by_style/<s>/...`` on each style's."""
        c = self.cfg
        composed.set_weights(weights)
        out: dict[str, float] = {}
        for style in (summed, *styles):
            rng = bank_streams(c.bank.seed).rng("eval")  # the same held-out segments for every style
            pairs = held.sample_pairs(c.eval.pairs, c.query.segment, rng, style)
            transitions = held.transitions(c.eval.epic_transitions, rng, style)
            m = evaluate_reward(composed.reward, pairs, transitions, c.env.style_weight, c.eval.epic_action_samples,
                                c.eval.discount, bank_streams(c.bank.seed).rng("epic"))
            if style == summed:
                out.update(m)
            else:
                out[f"by_style/{style}/pref_acc_target"] = m["pref_acc/target"]
                out[f"by_style/{style}/epic_target"] = m["epic/target"]
        return {k: float(v) for k, v in out.items()}


def run_compose_trial(cfg: TrialConfig, roles: RoleFactory | None = None, sink: MetricSink | None = None,
                      progress: Progress = False) -> dict[str, Any]:
    """One composition trial; see :class:`ComposeTrial`."""
    return ComposeTrial(cfg, roles, sink, progress).run()
