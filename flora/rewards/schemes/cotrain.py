"""Co-training: the paper's baseline that keeps the original task's preferences in the loss.

Each minibatch step sees a minibatch of the new style labels *and* one of D_orig (the original-reward
preference dataset, stored next to ψ0 by ``checkpoint.save_ensemble(d_orig=...)``; the FLoRA paper's
co-training baseline): loss = CE_style + scheme.cotrain.weight · CE_orig. Epochs and early stop follow the supervised
scheme and look at the *style* set's accuracy only. D_orig batches come from a per-member stream that reshuffles
when exhausted, so D_orig may be larger or smaller than the style set, and its segment length may differ.
"""

from __future__ import annotations

import numpy as np
import torch

from flora.config import SchemeConfig
from flora.errors import ConfigError
from flora.rewards.bradley_terry import bt_loss, correct_counts, pair_logits
from flora.rewards.schemes.base import BatchStream, FitContext, mean_accuracy, pair_tensors
from flora.rewards.schemes.supervised import SupervisedScheme
from flora.types import Preferences


class CotrainScheme(SupervisedScheme):
    """Supervised training on D_style plus a weighted D_orig term. ``d_orig`` is required."""

    name = "cotrain"
    _correct: torch.Tensor | int  # D_orig counts: 0 at _begin, then per-member tensors (M,)
    _valid: torch.Tensor | int

    def __init__(self, cfg: SchemeConfig | None = None, d_orig: Preferences | None = None):
        super().__init__(cfg)
        if d_orig is None or len(d_orig) == 0:
            raise ConfigError("scheme.kind", "cotrain needs D_orig (the original-reward preferences): pretrain ψ0 "
                                             "with flora (which stores d_orig.npz) or pass d_orig explicitly")
        self.d_orig = d_orig
        self._orig: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._stream: BatchStream | None = None

    def _begin(self, ctx: FitContext, rng: np.random.Generator) -> None:
        if self._orig is None or self._orig[0].device != ctx.device:  # convert once per device; D_orig never changes
            first, second = pair_tensors(self.d_orig.pairs, ctx.device)
            self._orig = (first, second, ctx.tensor(np.array(self.d_orig.label, dtype=np.float32)))
        self._stream = BatchStream(len(self.d_orig), ctx.members, ctx.cfg.batch_pairs, rng)
        self._loss_sum, self._correct, self._valid, self._batches = 0.0, 0, 0, 0

    def _auxiliary(self, ctx: FitContext) -> torch.Tensor | None:
        assert self._orig is not None and self._stream is not None  # set by _begin, which fit calls first
        first, second, label = self._orig
        idx = ctx.tensor(self._stream.next())
        y = label[idx]
        logits = pair_logits(ctx.ensemble, first[idx], second[idx])
        loss = bt_loss(logits, y, ctx.cfg.label_margin)
        c, v = correct_counts(logits.detach(), y)
        self._loss_sum += float(loss.detach().mean())
        self._correct = self._correct + c
        self._valid = self._valid + v
        self._batches += 1
        return self.cfg.cotrain.weight * loss

    def _metrics(self) -> dict[str, float]:
        if not self._batches:
            return {}
        return {"cotrain/orig_loss": self._loss_sum / self._batches,
                "cotrain/orig_acc": mean_accuracy(torch.as_tensor(self._correct), torch.as_tensor(self._valid))}
