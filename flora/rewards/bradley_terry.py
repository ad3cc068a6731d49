"""Bradley-Terry preference model on segment returns (docs/reference-notes.md, 'Reward model').

R̂_m(σ) = Σ_t r̂_m(s_t, a_t); logits are ``[R̂(first), R̂(second)]`` (no temperature), so
P_m(second ≻ first) = softmax(logits)[1]. Labels follow flora.types: y = P(second preferred), 0.5 = equal.

Shapes: M members, B pairs, L steps, D inputs. Segment inputs may be shared by all members, (B, L, D), or
per member, (M, B, L, D) (each member trains on its own permutation of the data). L may change from call to
call (SURF crops), and a mask (B, L) or (M, B, L) selects the valid steps of variable-length crops.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from flora.rewards.nets import RewardEnsemble


def pair_logits(ensemble: RewardEnsemble, first_inputs: torch.Tensor, second_inputs: torch.Tensor,
                mask: torch.Tensor | None = None) -> torch.Tensor:
    """Segment-return logits (M, B, 2) of B pairs.

    Args:
      ensemble: a RewardEnsemble (``forward``: (*, D) -> (M, *); ``forward_members``: (M, *, D) -> (M, *)).
      first_inputs, second_inputs: (B, L, D) shared or (M, B, L, D) per member; both halves the same shape.
      mask: optional (B, L) or (M, B, L) step weights (1 = inside the crop), applied to both halves: SURF crops
        share one length per pair, and each half is gathered from its own start before this call.
    """
    if first_inputs.shape != second_inputs.shape:
        raise ValueError(f"pair halves differ: {tuple(first_inputs.shape)} vs {tuple(second_inputs.shape)}")
    per_member = first_inputs.dim() == 4
    # One forward over both halves: (…, 2B, L, D) -> (M, 2B, L).
    both = torch.cat([first_inputs, second_inputs], dim=-3)
    r = ensemble.forward_members(both) if per_member else ensemble(both)
    b = first_inputs.shape[-3]
    # Sum returns in float32 even under bf16 autocast: 50 bf16 steps would lose ~1e-1 of the return.
    r = r.float().reshape(r.shape[0], 2, b, r.shape[-1])  # (M, 2, B, L)
    if mask is not None:
        m = mask.to(r.dtype)
        r = r * (m.unsqueeze(1) if m.dim() == 3 else m)
    return r.sum(-1).permute(0, 2, 1)  # (M, B, 2)


def soft_targets(target: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """P(second) with label smoothing: onehot·(1−2m)+m for y ∈ {0, 1}; y = 0.5 stays 0.5. Same shape as target."""
    return target * (1.0 - 2.0 * margin) + margin


def bt_loss(logits: torch.Tensor, target: torch.Tensor, margin: float = 0.0,
            weight: torch.Tensor | None = None) -> torch.Tensor:
    """Per-member cross-entropy (M,) of logits (M, B, 2) against soft targets.

    Args:
      target: (B,) or (M, B) P(second preferred) in [0, 1] (0.5 = equal: target (0.5, 0.5), as the reference's
        soft loss). With ``margin`` = 0 and hard labels this equals ``nn.CrossEntropyLoss`` on the label index.
      weight: optional (B,) or (M, B) per-pair weights (SURF's confidence mask); the mean is still over all B
        pairs, masked ones included, as alinlab/SURF (docs/reference-notes.md, 'SURF').
    """
    logp = torch.log_softmax(logits, dim=-1)
    p2 = soft_targets(target.to(logp.dtype), margin).expand(logp.shape[:-1])
    ce = -((1.0 - p2) * logp[..., 0] + p2 * logp[..., 1])  # (M, B)
    if weight is not None:
        ce = ce * weight.to(ce.dtype)
    return ce.mean(-1)


def correct_counts(logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(correct (M,), non-tie pairs (M,)) per member. A prediction is "second" iff R̂(second) > R̂(first)
    (the reference's argmax picks index 0 on exact ties); labels of 0.5 are ignored."""
    t = target.expand(logits.shape[:-1])
    valid = t != 0.5
    pred_second = logits[..., 1] > logits[..., 0]
    correct = ((pred_second == (t > 0.5)) & valid).sum(-1)
    return correct, valid.sum(-1)


def accuracy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-member preference accuracy (M,) on non-tie labels; 0 where a batch has only ties."""
    correct, n = correct_counts(logits, target)
    return correct.to(torch.float32) / n.clamp(min=1).to(torch.float32)
