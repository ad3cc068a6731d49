"""PEBBLE's reward fit (rll-research/BPref ``reward_model.py`` ``train_reward``).

Per round: up to ``cfg.epochs`` passes over the labelled buffer in minibatches of ``cfg.batch_pairs`` pairs;
each member walks its own permutation of the same data; per minibatch the members' cross-entropies are summed
and one Adam step is taken. After each epoch, stop if the mean member training accuracy (measured on each
minibatch *before* its update) is strictly above ``cfg.early_stop_acc`` (0 disables). At least one step runs.
"""

from __future__ import annotations

import numpy as np
import torch

from flora.config import SchemeConfig
from flora.rewards.bradley_terry import bt_loss, correct_counts, pair_logits
from flora.rewards.schemes.base import FitContext, QueryNeeds, mean_accuracy, member_permutations, pair_tensors
from flora.types import PairBatch, Preferences


class SupervisedScheme:
    """Plain Bradley-Terry training on the labelled buffer (FLoRA and fine-tune use this).

    Subclasses add a per-minibatch auxiliary loss through :meth:`_begin` / :meth:`_auxiliary` (co-training).
    """

    name = "supervised"

    def __init__(self, cfg: SchemeConfig | None = None):
        self.cfg = cfg or SchemeConfig()

    @classmethod
    def query_needs(cls, cfg: SchemeConfig, segment: int) -> QueryNeeds:
        """``segment``-step pairs, labelled whole; no unlabelled pairs."""
        return QueryNeeds.labelled(segment)

    # Hooks for subclasses ------------------------------------------------------------------------
    def _begin(self, ctx: FitContext, rng: np.random.Generator) -> None:
        """Called once per fit, after the labelled data is prepared."""

    def _auxiliary(self, ctx: FitContext) -> torch.Tensor | None:
        """Extra per-member loss (M,) added to each minibatch's loss, or None."""
        return None

    def _metrics(self) -> dict[str, float]:
        return {}

    # ----------------------------------------------------------------------------------------------
    def fit(self, ctx: FitContext, labelled: Preferences, unlabelled: PairBatch | None,
            rng: np.random.Generator) -> dict[str, float]:
        n = len(labelled)
        if n == 0:
            raise ValueError("supervised fit needs at least one labelled pair")  # the learner guards this
        first, second = pair_tensors(labelled.pairs, ctx.device)
        label = ctx.tensor(np.array(labelled.label, dtype=np.float32))  # a copy: Ray hands read-only arrays
        self._begin(ctx, rng)
        cfg, members, device = ctx.cfg, ctx.members, ctx.device
        steps, epochs, acc, loss_mean = 0, 0, 0.0, 0.0
        for _ in range(cfg.epochs):
            perms = member_permutations(rng, n, members)  # (M, n): own shuffle per member
            correct = torch.zeros(members, dtype=torch.int64, device=device)
            valid = torch.zeros(members, dtype=torch.int64, device=device)
            loss_sum = 0.0
            for s in range(0, n, cfg.batch_pairs):
                idx = ctx.tensor(perms[:, s:s + cfg.batch_pairs])  # (M, b)
                y = label[idx]
                with ctx.autocast():
                    logits = pair_logits(ctx.ensemble, first[idx], second[idx])  # (M, b, 2) float32
                    loss = bt_loss(logits, y, cfg.label_margin)
                    aux = self._auxiliary(ctx)
                c, v = correct_counts(logits.detach(), y)  # before the update, as the reference
                correct += c
                valid += v
                loss_sum += float(loss.detach().sum()) * idx.shape[1]
                ctx.step(loss if aux is None else loss + aux)
                steps += 1
            epochs += 1
            acc = mean_accuracy(correct, valid)
            loss_mean = loss_sum / (n * members)
            if cfg.early_stop_acc > 0 and acc > cfg.early_stop_acc:
                break
        return {"reward/loss": loss_mean, "reward/train_acc": acc, "reward/steps": float(steps),
                "reward/epochs": float(epochs), **self._metrics()}
