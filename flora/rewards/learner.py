"""``RewardLearner``: the one role that owns reward tensors.

It composes a ψ0 ensemble, an :class:`~flora.rewards.adapters.Adapter` (what trains) and a
:class:`~flora.rewards.schemes.TrainingScheme` (how labels are used), and keeps the labelled buffer, the
unlabelled pool (SURF), ONE Adam over the adapter's parameters (it persists across rounds, as in the reference:
docs/reference-notes.md, 'Reward model') and its own seeded generators. Everything in and out is numpy; tensors
never leave.

Device: every reward tensor (ψ0, adapter, Adam state, batches) lives on :attr:`RewardLearner.device`; numpy
goes in with ``torch.from_numpy(x).to(device)`` and comes back with ``.cpu().numpy()``, both no-ops on the CPU,
so CPU results are bitwise what they were before devices existed. Random draws stay on the learner's numpy
generator, so a GPU run consumes the same stream (only float rounding differs).

Merge state is explicit: :meth:`reward` / :meth:`member_probs` merge the adapter (fast inference) and
leave it merged while no training happens; :meth:`update`, :meth:`set_state` and :meth:`set_scale` unmerge
first. LoRA's unmerge restores the ψ0 weight bitwise, so this never drifts ψ0.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, Mapping

import numpy as np
import torch

from flora.config import AdapterConfig, RewardConfig, SchemeConfig, TrialConfig
from flora.hardware import bf16_on, resolve_device, set_threads
from flora.rewards.adam import Adam
from flora.rewards.adapters import Adapter, make_adapter
from flora.rewards.adapters.base import adapted_state
from flora.rewards.bradley_terry import pair_logits
from flora.rewards.nets import RewardEnsemble
from flora.rewards.schemes import FitContext, TrainingScheme, make_scheme
from flora.rewards.schemes.base import pairs_per_chunk
from flora.seeding import child_seed, make_rng
from flora.types import PairBatch, Preferences


class RewardLearner:
    """Owns ψ = ψ0 + adapter, its optimiser and the preference data of one trial.

    Args:
      ensemble: ψ0; the adapter is attached to it *in place* (see :func:`build_learner` for a copying factory).
      adapter: an unattached adapter. scheme: a training scheme. cfg: optimiser and schedule.
      seed: seeds the learner's ``numpy.random.Generator`` (permutations, SURF crops).
      threads: torch intra-op threads, process-wide (:func:`flora.hardware.set_threads`: 0 = auto). The count
        changes no number of the learner's (tests/unit/test_threads.py), only its speed.
      bf16: train under bfloat16 autocast where ``device`` multiplies bf16 (:func:`flora.hardware.bf16_on`; see
        bench/reward.py (c) for the speed/accuracy trade).
      max_unlabelled: the unlabelled pool keeps the newest this many pairs (SURF's ring buffer).
      device: where the ensemble and everything trained on it live (already resolved: see
        :func:`flora.hardware.resolve_device`); the ensemble is moved there.

    Attributes:
      device: the ``torch.device`` every reward tensor of this learner lives on.
    """

    def __init__(self, ensemble: RewardEnsemble, adapter: Adapter, scheme: TrainingScheme, cfg: RewardConfig,
                 seed: int, threads: int = 1, *, bf16: bool = False, max_unlabelled: int = 100_000,
                 device: torch.device | str = "cpu"):
        set_threads(threads)
        self.device = torch.device(device)
        self.ensemble, self.adapter, self.scheme, self.cfg = ensemble, adapter, scheme, cfg
        self.bf16, self.max_unlabelled = bf16_on(self.device, bf16), int(max_unlabelled)
        adapter.attach(ensemble)
        # After attach (the adapter's own parameters move too) and before Adam, which must hold the moved
        # parameters; on the CPU ``.to`` keeps every tensor as it is.
        ensemble.to(self.device)
        self.device = ensemble.device  # with its index ("cuda" -> "cuda:0"), so it compares equal to a tensor's
        self._params = adapter.trainable_parameters()
        self.optimizer = Adam(self._params, lr=cfg.lr)  # torch.optim.Adam's update, without importing dynamo
        self.rng = make_rng(int(seed), "learner", "train")  # a key of its own: never the adapter's init stream
        self.labelled: Preferences | None = None
        self.unlabelled: PairBatch | None = None
        self.rounds = 0
        self._merged = False

    # ------------------------------------------------------------------ merge state (explicit)

    def _merge(self) -> None:
        if not self._merged:
            self.adapter.merge()
            self._merged = True

    def _unmerge(self) -> None:
        if self._merged:
            self.adapter.unmerge()
            self._merged = False

    # ------------------------------------------------------------------ training

    def update(self, new: Preferences | None, unlabelled: PairBatch | None = None) -> dict[str, float]:
        """Append ``new`` labels (and ``unlabelled`` pairs to the pool), then run one round of the scheme.

        Returns the scheme's metrics plus ``reward/labels`` (buffer size) and ``reward/new_labels``. With an
        empty buffer (e.g. every query skipped) no step is taken and ``reward/steps`` is 0 (where the reference
        crashes).
        """
        self._unmerge()
        if new is not None and len(new):
            self.labelled = new if self.labelled is None else _concat_prefs(self.labelled, new)
        if unlabelled is not None and len(unlabelled):
            pool = unlabelled if self.unlabelled is None else _concat_pairs(self.unlabelled, unlabelled)
            if len(pool) > self.max_unlabelled:
                pool = pool.take(np.arange(len(pool) - self.max_unlabelled, len(pool)))
            self.unlabelled = pool
        metrics = {"reward/labels": float(len(self.labelled) if self.labelled is not None else 0),
                   "reward/new_labels": float(len(new) if new is not None else 0)}
        if self.labelled is None:
            return {**metrics, "reward/steps": 0.0}
        cfg = self.cfg
        if self.rounds == 0 and cfg.initial_epochs:
            cfg = dataclasses.replace(cfg, epochs=cfg.initial_epochs)
        ctx = FitContext(self.ensemble, self.optimizer, self._params, cfg, self.bf16, self.device)
        self.ensemble.train()
        metrics.update(self.scheme.fit(ctx, self.labelled, self.unlabelled, self.rng))
        self.rounds += 1
        return metrics

    # ------------------------------------------------------------------ inference (numpy in, numpy out)

    def reward(self, inputs: np.ndarray, *, bf16: bool = False) -> np.ndarray:
        """Ensemble-mean reward r̂(s, a): inputs (N, D) obs ‖ action -> (N,) float32 (merged weights), computed on
        :attr:`device`."""
        self._merge()
        return self.ensemble.predict(inputs, bf16=bf16_on(self.device, bf16))

    def member_probs(self, pairs: PairBatch, *, chunk: int | None = None) -> np.ndarray:
        """P_m(second preferred) per member, (M, B) float32, for query selectors (disagreement, entropy).

        ``chunk`` pairs per pass; default: as many as fit a cache-sized pass (``pairs_per_chunk``).
        """
        self._merge()
        first, second = pairs.first.inputs(), pairs.second.inputs()
        chunk = chunk or pairs_per_chunk(pairs.first.length)
        out = np.empty((self.ensemble.num_members, len(pairs)), dtype=np.float32)
        with torch.inference_mode():
            for s in range(0, len(pairs), chunk):
                logits = pair_logits(self.ensemble, torch.from_numpy(first[s:s + chunk]).to(self.device),
                                     torch.from_numpy(second[s:s + chunk]).to(self.device))
                out[:, s:s + chunk] = torch.softmax(logits, dim=-1)[..., 1].cpu().numpy()
        return out

    # ------------------------------------------------------------------ state

    def get_state(self) -> dict[str, np.ndarray]:
        """Adapter-only weights (LoRA: A/B; full: every weight) as numpy copies on the CPU, whatever the device."""
        return self.adapter.adapter_state()

    def reward_state(self) -> dict[str, np.ndarray]:
        """The adapted reward ψ as plain ensemble weights, CPU numpy: each adapted Linear's ψ0 weight plus its
        delta, computed as :meth:`LoRALinear.merge` adds it (so a model loaded from these weights scores exactly
        as this learner's merged one); a full adapter's weights as they are."""
        self._unmerge()
        return adapted_state(self.ensemble)

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:
        self._unmerge()
        self.adapter.load_adapter_state(state)

    def resume(self, state: Mapping[str, np.ndarray], labelled: Preferences | None) -> None:
        """Restore a checkpoint: adapter weights plus the labelled set later rounds train on (no training here)."""
        self.set_state(state)
        self.labelled = labelled if labelled is not None and len(labelled) else None
        if self.labelled is not None:
            self.rounds = max(self.rounds, 1)  # trained before: no second "initial" fit

    def labelled_set(self) -> Preferences | None:
        """Every preference trained on so far (what a checkpoint persists)."""
        return self.labelled

    def trainable_params(self) -> int:
        """Trainable scalars per member (LoRA r=16 on walker: 20,960)."""
        return self.adapter.num_trainable(per_member=True)

    def set_scale(self, multiplier: float) -> None:
        """The alpha dial: scale the adapter's delta (0 = ψ0). Raises for adapters without a scale."""
        self._unmerge()
        self.adapter.set_scale(multiplier)


def _concat_prefs(a: Preferences, b: Preferences) -> Preferences:
    if a.pairs.first.length != b.pairs.first.length:
        raise ValueError(f"new labels have segments of {b.pairs.first.length} steps, the buffer {a.pairs.first.length}")
    return Preferences.concat([a, b])


def _concat_pairs(a: PairBatch, b: PairBatch) -> PairBatch:
    if a.first.length != b.first.length:
        raise ValueError(f"new unlabelled pairs have {b.first.length} steps, the pool {a.first.length}")
    return PairBatch.concat([a, b])


def build_learner(psi0: RewardEnsemble, adapter_cfg: AdapterConfig, scheme_cfg: SchemeConfig,
                  reward_cfg: RewardConfig, *, d_orig: Preferences | None = None, seed: int = 0, threads: int = 1,
                  adapter_kind: str | None = None, scheme_kind: str | None = None, bf16: bool | None = None,
                  copy_psi0: bool = True, device: torch.device | str = "cpu") -> RewardLearner:
    """A learner on a copy of ``psi0`` (the caller's ψ0 stays un-adapted unless ``copy_psi0=False``).

    ``adapter_kind`` / ``scheme_kind`` override the configs' kinds (one of each must be resolved, e.g.
    ``TrialConfig.adapter_kind``). The adapter's A init uses ``seed`` too. ``bf16`` None = ``reward_cfg.bf16``.
    ``device`` is a resolved device (the copy is taken before the move, so the caller's ψ0 stays where it is).
    """
    if bf16 is None:
        bf16 = reward_cfg.bf16
    ensemble = copy.deepcopy(psi0) if copy_psi0 else psi0
    adapter = make_adapter(adapter_cfg, seed=child_seed(int(seed), "learner", "adapter-init"), kind=adapter_kind)
    scheme = make_scheme(scheme_kind or scheme_cfg.kind, scheme_cfg, d_orig=d_orig)
    return RewardLearner(ensemble, adapter, scheme, reward_cfg, seed=seed, threads=threads, bf16=bf16, device=device)


def learner_from_trial(cfg: TrialConfig, psi0: RewardEnsemble, d_orig: Preferences | None = None) -> RewardLearner:
    """:func:`build_learner` with the trial's resolved kinds, seed, ``resources.learner_threads`` and
    ``resources.device`` (resolved here, in the process that computes)."""
    return build_learner(psi0, cfg.adapter, cfg.scheme, cfg.reward, d_orig=d_orig, seed=cfg.seed,
                         threads=cfg.resources.learner_threads, adapter_kind=cfg.adapter_kind,
                         scheme_kind=cfg.scheme_kind, device=resolve_device(cfg.resources.device))


def build_learner_from_spec(spec: Any) -> RewardLearner:
    """The learner described by a ``flora.roles.LearnerSpec`` (read by attribute, so this module does not
    import the roles layer): ``psi0_dir`` "" = a fresh ensemble of ``in_dim`` inputs sized by ``spec.reward``
    and seeded by ``spec.seed`` (ψ0 pretraining); otherwise ψ0 from that directory (flora checkpoint or the
    authors' folder). ``d_orig_path`` "" = no D_orig (only co-training needs one). ``spec.device`` is resolved
    here (:func:`flora.hardware.resolve_device`): this is the process that sees (or does not see) the GPUs. ψ0 is
    read on the CPU and moved by the learner.
    """
    from pathlib import Path

    from flora.rewards.checkpoint import D_ORIG, MANIFEST, load_d_orig, load_preferences, load_psi0
    from flora.rewards.identity import check_loaded

    r = spec.reward
    device = resolve_device(spec.device)  # before any loading: a bad request fails fast
    if spec.psi0_dir:
        psi0 = load_psi0(spec.psi0_dir)
        check_loaded(spec.psi0_dir, psi0, spec.in_dim, r)  # never a model other than the one the config logs
    else:
        psi0 = RewardEnsemble(spec.in_dim, members=r.ensemble, hidden=r.hidden, layers=r.layers,
                              seed=child_seed(int(spec.seed), "learner", "ensemble-init"))
    d_orig = None
    if spec.d_orig_path:
        path = Path(spec.d_orig_path)
        # a checkpoint's own D_orig is checked against the sha256 its manifest records
        own = path.name == D_ORIG and (path.parent / MANIFEST).is_file()
        d_orig = load_d_orig(path.parent) if own else load_preferences(path)
    return build_learner(psi0, spec.adapter, spec.scheme, r, d_orig=d_orig, seed=spec.seed, threads=spec.threads,
                         adapter_kind=spec.adapter_kind, scheme_kind=spec.scheme_kind, copy_psi0=False, device=device)
