"""SURF (Park et al. 2022) as in alinlab's reference, not FLoRA's leaky variant (algorithms.md §6.1, §9.1).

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
    where max p ≥ τ; pseudo loss = mean over the whole unlabelled batch of CE·mask, times λ.
The members' losses are summed and one Adam step is taken. Iterations per round =
ceil(epochs · n_labelled / batch_pairs) (the reference's ``reward_update`` factor); no accuracy early stop.

Random draws per iteration, in order: labelled batch, labelled crops, unlabelled batch, unlabelled crops.
The unlabelled loss is back-propagated in chunks of pairs (gradient accumulation, same maths) so that each
pass stays cache-sized; the labelled batch (128 pairs) is one pass.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from flora.config import SchemeConfig
from flora.rewards.bradley_terry import bt_loss, correct_counts, pair_logits
from flora.rewards.schemes.base import BatchStream, FitContext, mean_accuracy, pair_tensors, pairs_per_chunk
from flora.types import PairBatch, Preferences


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
    pos = (start.unsqueeze(-1) + torch.arange(width)).clamp_(max=x.shape[1] - 1)  # (M, B, width)
    return x[idx.unsqueeze(-1), pos]


def crop_mask(length: torch.Tensor, width: int) -> torch.Tensor:
    """(M, B, width) float32: 1 for the first ``length`` steps of each crop."""
    return (torch.arange(width) < length.unsqueeze(-1)).to(torch.float32)


def pseudo_labels(logits: torch.Tensor, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Hard pseudo-labels and confidence mask from logits (M, B, 2): (label (M, B) float32 in {0, 1},
    keep (M, B) float32 = 1 where max softmax p >= tau)."""
    conf, label = torch.softmax(logits, dim=-1).max(-1)
    return label.to(torch.float32), (conf >= tau).to(torch.float32)


class SurfScheme:
    """Semi-supervised reward learning with confident pseudo-labels and temporal cropping."""

    name = "surf"

    def __init__(self, cfg: SchemeConfig | None = None):
        self.cfg = cfg or SchemeConfig()

    def _crops(self, rng: np.random.Generator, shape: tuple[int, ...], stored: int,
               segment: int) -> tuple[torch.Tensor, ...]:
        return tuple(torch.from_numpy(a) for a in draw_crops(rng, shape, stored, segment, self.cfg.surf_crop))

    def _cropped_logits(self, ctx: FitContext, first: torch.Tensor, second: torch.Tensor, idx: torch.Tensor,
                        crops: tuple[torch.Tensor, ...], width: int) -> torch.Tensor:
        """Logits (M, b, 2) of pairs ``idx`` (M, b) cropped by (length, start_first, start_second), each (M, b)."""
        length, s1, s2 = crops
        f, s = gather_crops(first, idx, s1, width), gather_crops(second, idx, s2, width)
        return pair_logits(ctx.ensemble, f, s, crop_mask(length, width))

    def fit(self, ctx: FitContext, labelled: Preferences, unlabelled: PairBatch | None,
            rng: np.random.Generator) -> dict[str, float]:
        cfg, rcfg, members = self.cfg, ctx.cfg, ctx.members
        n = len(labelled)
        if n == 0:
            raise ValueError("SURF fit needs at least one labelled pair")
        stored = labelled.pairs.first.length
        segment = stored - 2 * cfg.surf_crop
        if segment - cfg.surf_crop < 1:
            raise ValueError(f"SURF needs stored segments of segment + 2*crop steps with segment > crop; got {stored} "
                             f"steps with crop {cfg.surf_crop}")
        use_unlabelled = unlabelled is not None and len(unlabelled) > 0
        if use_unlabelled and unlabelled.first.length != stored:
            raise ValueError(f"unlabelled pairs are {unlabelled.first.length} steps, labelled ones {stored}")

        width = segment + cfg.surf_crop  # the longest crop; shorter ones are masked
        first, second = pair_tensors(labelled.pairs)
        label = torch.from_numpy(np.ascontiguousarray(labelled.label, dtype=np.float32))
        lab_stream = BatchStream(n, members, rcfg.batch_pairs, rng)
        if use_unlabelled:
            u_first, u_second = pair_tensors(unlabelled)
            unl_stream = BatchStream(len(unlabelled), members, max(1, round(rcfg.batch_pairs * cfg.surf_mu)), rng)
        central = torch.arange(cfg.surf_crop, cfg.surf_crop + segment)
        chunk = pairs_per_chunk(width)

        iterations = math.ceil(rcfg.epochs * n / rcfg.batch_pairs)
        sup_sum = pseudo_sum = frac_sum = 0.0
        correct = torch.zeros(members, dtype=torch.int64)
        valid = torch.zeros(members, dtype=torch.int64)
        for _ in range(iterations):
            ctx.zero_grad()
            idx = torch.from_numpy(lab_stream.next())  # (M, b)
            y = label[idx]
            crops = self._crops(rng, tuple(idx.shape), stored, segment)
            with ctx.autocast():
                logits = self._cropped_logits(ctx, first, second, idx, crops, width)
                sup = bt_loss(logits, y, rcfg.label_margin)  # (M,)
            ctx.backward(sup)
            c, v = correct_counts(logits.detach(), y)
            correct += c
            valid += v
            sup_sum += float(sup.detach().mean())
            if use_unlabelled:
                uidx = torch.from_numpy(unl_stream.next())  # (M, bu)
                u_crops = self._crops(rng, tuple(uidx.shape), stored, segment)
                bu = uidx.shape[1]
                # The pseudo loss is a mean over the bu pairs, so it splits into chunks whose gradients add up;
                # 512 pairs x 2 x 55 steps in one pass measured 2.6x slower (activations leave the cache).
                for a in range(0, bu, chunk):
                    part = slice(a, a + chunk)
                    cidx = uidx[:, part]
                    with ctx.autocast():
                        with torch.no_grad():  # pseudo-labels: the member's own softmax on un-cropped central steps
                            pseudo, keep = pseudo_labels(pair_logits(ctx.ensemble, u_first[cidx[..., None], central],
                                                                     u_second[cidx[..., None], central]), cfg.surf_tau)
                        u_logits = self._cropped_logits(ctx, u_first, u_second, cidx,
                                                        tuple(t[:, part] for t in u_crops), width)
                        share = cidx.shape[1] / bu  # this chunk's part of the mean over the unlabelled batch
                        pseudo_loss = bt_loss(u_logits, pseudo, 0.0, weight=keep) * (cfg.surf_lambda * share)
                    ctx.backward(pseudo_loss)
                    pseudo_sum += float(pseudo_loss.detach().mean())
                    frac_sum += float(keep.sum()) / (members * bu)
            ctx.optimizer.step()
        return {"reward/loss": sup_sum / iterations, "reward/train_acc": mean_accuracy(correct, valid),
                "reward/steps": float(iterations), "surf/iterations": float(iterations),
                "surf/unlabelled": float(len(unlabelled)) if use_unlabelled else 0.0,
                "surf/pseudo_frac": frac_sum / iterations if use_unlabelled else 0.0,
                "surf/pseudo_loss": pseudo_sum / iterations if use_unlabelled else 0.0}
