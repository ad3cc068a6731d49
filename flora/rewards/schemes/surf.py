"""SURF (Park et al., ICLR 2022, "SURF: Semi-supervised Reward learning with Data Augmentation"), as in the
authors' alinlab/SURF ``reward_model_semi_dataaug.py``. Not FLoRA's "SURF" variant, which labels its
"unlabelled" pairs from the oracle's ground truth outside the label budget and has no pseudo-label loss.

Data (prepared by the caller): labelled pairs are stored ``segment + 2·crop`` steps long (60 = 50 + 2·5) and
were labelled by the oracle on their central ``segment`` steps; unlabelled pairs have the same length and never
reach the oracle. This scheme reads only their obs/act: no ground-truth reward field is ever used.

Per iteration, for every member separately (own permutations, own crops):
  * a labelled batch of ``batch_pairs`` and an unlabelled batch of ``round(batch_pairs·μ)``, each walking its
    own permutation and reshuffling when exhausted;
  * a temporal crop re-drawn every iteration: per pair a length L ~ U{segment−crop .. segment+crop} shared by
    both halves, and independent starts in [0, stored − L] for each half; returns are masked sums;
  * supervised CE on the cropped labelled pairs;
  * pseudo-labels from the member's own softmax on the *un-cropped central* ``segment`` steps (no grad), kept
    where max p ≥ τ; pseudo loss = mean over the whole unlabelled batch of CE·mask (on the cropped pairs), × λ.
The members' losses are summed and one Adam step is taken. Iterations per round =
ceil(``scheme.surf.iter_factor`` · n_labelled / batch_pairs), the authors' ``reward_update`` schedule
(``train_PEBBLE_semi_dataaug.py``: n_labelled counts every label so far); no accuracy early stop (the authors
comment theirs out). ``scheme.surf.max_iterations`` caps it for cost studies only.

Random draws per iteration, in order: labelled batch, labelled crops, unlabelled batch, unlabelled crops.

Cost (the unlabelled batch is ~90 % of it): pseudo-labels are computed first, without gradient, for the whole
batch; the cropped forward/backward then runs on each member's *confident* pairs only. A pair below τ has
weight 0, so its CE·0 adds exactly nothing to the loss or its gradient: skipping it changes no maths, only
rounding order. Members keep different numbers of pairs; the shorter lists are padded with weight-0 pairs.
Both passes run in chunks of pairs (gradient accumulation) so that each stays cache-sized.
"""

from __future__ import annotations

from typing import cast

import numpy as np
import torch

from flora.config import SchemeConfig
from flora.rewards.bradley_terry import bt_loss, correct_counts, pair_logits
from flora.rewards.schemes.base import BatchStream, FitContext, QueryNeeds, mean_accuracy, pair_tensors, pairs_per_chunk
from flora.types import PairBatch, Preferences


def surf_iterations(cfg: SchemeConfig, labelled: int, batch_pairs: int) -> int:
    """Iterations of one round with ``labelled`` pairs in the buffer: ceil(factor · labelled / batch), >= 1,
    capped by ``scheme.surf.max_iterations`` when that is set. Integer arithmetic, so no float rounding at exact
    multiples."""
    n = max(1, -(-cfg.surf.iter_factor * labelled // batch_pairs))
    return min(n, cfg.surf.max_iterations) if cfg.surf.max_iterations else n


def draw_crops(rng: np.random.Generator, shape: tuple[int, ...], stored: int, segment: int,
               crop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(length, start_first, start_second), each int64 of ``shape``.

    length ~ U{segment−crop .. segment+crop} (inclusive, shared by both halves of a pair); each start ~
    U{0 .. stored − length} independently, so every crop lies inside the stored segment.
    """
    length = rng.integers(segment - crop, segment + crop + 1, size=shape)
    start_first = rng.integers(0, stored - length + 1)
    start_second = rng.integers(0, stored - length + 1)
    return length, start_first, start_second


def gather_crops(x: torch.Tensor, idx: torch.Tensor, start: torch.Tensor, width: int) -> torch.Tensor:
    """Windows of ``width`` steps: x (n, S, D), idx/start (M, B) -> (M, B, width, D).

    Steps past the end are clamped to the last step; the caller's mask zeroes everything beyond each crop's
    length, so those rows never contribute.
    """
    steps = torch.arange(width, device=start.device)
    pos = (start.unsqueeze(-1) + steps).clamp_(max=x.shape[1] - 1)  # (M, B, width)
    return x[idx.unsqueeze(-1), pos]


def crop_mask(length: torch.Tensor, width: int) -> torch.Tensor:
    """(M, B, width) float32: 1 for the first ``length`` steps of each crop."""
    return (torch.arange(width, device=length.device) < length.unsqueeze(-1)).to(torch.float32)


def pseudo_labels(logits: torch.Tensor, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Hard pseudo-labels and confidence mask from logits (M, B, 2): (label (M, B) float32 in {0, 1},
    keep (M, B) float32 = 1 where max softmax p >= tau)."""
    conf, label = torch.softmax(logits, dim=-1).max(-1)
    return label.to(torch.float32), (conf >= tau).to(torch.float32)


def confident_first(keep: torch.Tensor) -> tuple[torch.Tensor, int]:
    """(order (M, B) int64, K): per member, the batch positions of its kept pairs first (in batch order), then
    the rest; K = the most pairs any member keeps, so ``order[:, :K]`` holds every kept pair."""
    order = torch.argsort(keep, dim=1, descending=True, stable=True)
    return order, int(keep.sum(1).max()) if keep.numel() else 0


class SurfScheme:
    """Semi-supervised reward learning with confident pseudo-labels and temporal cropping."""

    name = "surf"

    def __init__(self, cfg: SchemeConfig | None = None):
        self.cfg = cfg or SchemeConfig()

    @classmethod
    def query_needs(cls, cfg: SchemeConfig, segment: int) -> QueryNeeds:
        """Pairs stored ``segment + 2·crop`` steps long so that every crop fits, labelled (and scored by the query
        selector) on their central ``segment`` steps, and ``scheme.surf.unlabelled_ratio`` unlabelled pairs of the same
        length per asked pair: the data this module's docstring describes."""
        crop = cfg.surf.crop
        return QueryNeeds(segment + 2 * crop, crop, segment, cfg.surf.unlabelled_ratio)

    def _crops(self, ctx: FitContext, rng: np.random.Generator, shape: tuple[int, ...], stored: int,
               segment: int) -> tuple[torch.Tensor, ...]:
        # Drawn in numpy and then moved: the device never draws, so every device consumes the same stream.
        return tuple(ctx.tensor(a) for a in draw_crops(rng, shape, stored, segment, self.cfg.surf.crop))

    def _cropped_logits(self, ctx: FitContext, first: torch.Tensor, second: torch.Tensor, idx: torch.Tensor,
                        crops: tuple[torch.Tensor, ...], width: int) -> torch.Tensor:
        """Logits (M, b, 2) of pairs ``idx`` (M, b) cropped by (length, start_first, start_second), each (M, b)."""
        length, s1, s2 = crops
        f, s = gather_crops(first, idx, s1, width), gather_crops(second, idx, s2, width)
        return pair_logits(ctx.ensemble, f, s, crop_mask(length, width))

    def _pseudo(self, ctx: FitContext, first: torch.Tensor, second: torch.Tensor, uidx: torch.Tensor,
                central: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(pseudo-label, keep) (M, bu) of the unlabelled batch: each member's own softmax on the un-cropped
        central steps, without gradient."""
        labels, keeps = [], []
        chunk = pairs_per_chunk(len(central))
        with torch.no_grad(), ctx.autocast():
            for a in range(0, uidx.shape[1], chunk):
                cidx = uidx[:, a:a + chunk, None]
                label, keep = pseudo_labels(pair_logits(ctx.ensemble, first[cidx, central], second[cidx, central]),
                                            self.cfg.surf.tau)
                labels.append(label)
                keeps.append(keep)
        return torch.cat(labels, 1), torch.cat(keeps, 1)

    def _pseudo_backward(self, ctx: FitContext, first: torch.Tensor, second: torch.Tensor, uidx: torch.Tensor,
                         crops: tuple[torch.Tensor, ...], pseudo: torch.Tensor, keep: torch.Tensor,
                         width: int) -> float:
        """Back-propagate λ · mean over the bu pairs of CE·keep on the cropped pairs; returns its member mean.

        Only the kept pairs are run (see the module docstring); each chunk's loss is its weighted CE mean times
        (chunk size / bu), so the chunks' gradients add up to the full batch mean.
        """
        bu = uidx.shape[1]
        order, kept = confident_first(keep)
        total = 0.0
        chunk = pairs_per_chunk(width)
        for a in range(0, kept, chunk):
            sel = order[:, a:min(a + chunk, kept)]  # (M, c) batch positions
            part = tuple(t.gather(1, sel) for t in crops)
            with ctx.autocast():
                logits = self._cropped_logits(ctx, first, second, uidx.gather(1, sel), part, width)
                loss = bt_loss(logits, pseudo.gather(1, sel), 0.0, weight=keep.gather(1, sel))
                loss = loss * (self.cfg.surf.lambda_u * sel.shape[1] / bu)
            ctx.backward(loss)
            total += float(loss.detach().mean())
        return total

    def fit(self, ctx: FitContext, labelled: Preferences, unlabelled: PairBatch | None,
            rng: np.random.Generator) -> dict[str, float]:
        cfg, rcfg, members = self.cfg, ctx.cfg, ctx.members
        n = len(labelled)
        if n == 0:
            raise ValueError("SURF fit needs at least one labelled pair")
        stored = labelled.pairs.first.length
        segment = stored - 2 * cfg.surf.crop
        if segment - cfg.surf.crop < 1:
            raise ValueError(f"SURF needs stored segments of segment + 2*crop steps with segment > crop; got {stored} "
                             f"steps with crop {cfg.surf.crop}")
        use_unlabelled = unlabelled is not None and len(unlabelled) > 0
        pool = cast(PairBatch, unlabelled)  # read only where use_unlabelled, i.e. not None
        if use_unlabelled and pool.first.length != stored:
            raise ValueError(f"unlabelled pairs are {pool.first.length} steps, labelled ones {stored}")

        width = segment + cfg.surf.crop  # the longest crop; shorter ones are masked
        first, second = pair_tensors(labelled.pairs, ctx.device)
        label = ctx.tensor(np.array(labelled.label, dtype=np.float32))  # a copy: Ray hands read-only arrays
        lab_stream = BatchStream(n, members, rcfg.batch_pairs, rng)
        if use_unlabelled:
            u_first, u_second = pair_tensors(pool, ctx.device)
            unl_stream = BatchStream(len(pool), members, max(1, round(rcfg.batch_pairs * cfg.surf.mu)), rng)
        central = torch.arange(cfg.surf.crop, cfg.surf.crop + segment, device=ctx.device)

        iterations = surf_iterations(cfg, n, rcfg.batch_pairs)
        sup_sum = pseudo_sum = frac_sum = 0.0
        correct = torch.zeros(members, dtype=torch.int64, device=ctx.device)
        valid = torch.zeros(members, dtype=torch.int64, device=ctx.device)
        for _ in range(iterations):
            ctx.zero_grad()
            idx = ctx.tensor(lab_stream.next())  # (M, b)
            y = label[idx]
            crops = self._crops(ctx, rng, tuple(idx.shape), stored, segment)
            with ctx.autocast():
                logits = self._cropped_logits(ctx, first, second, idx, crops, width)
                sup = bt_loss(logits, y, rcfg.label_margin)  # (M,)
            ctx.backward(sup)
            c, v = correct_counts(logits.detach(), y)
            correct += c
            valid += v
            sup_sum += float(sup.detach().mean())
            if use_unlabelled:
                uidx = ctx.tensor(unl_stream.next())  # (M, bu)
                u_crops = self._crops(ctx, rng, tuple(uidx.shape), stored, segment)
                pseudo, keep = self._pseudo(ctx, u_first, u_second, uidx, central)
                pseudo_sum += self._pseudo_backward(ctx, u_first, u_second, uidx, u_crops, pseudo, keep, width)
                frac_sum += float(keep.mean())
            ctx.optimizer.step()
        return {"reward/loss": sup_sum / iterations, "reward/train_acc": mean_accuracy(correct, valid),
                "reward/steps": float(iterations), "surf/iterations": float(iterations),
                "surf/unlabelled": float(len(pool)) if use_unlabelled else 0.0,
                "surf/pseudo_frac": frac_sum / iterations if use_unlabelled else 0.0,
                "surf/pseudo_loss": pseudo_sum / iterations if use_unlabelled else 0.0}
