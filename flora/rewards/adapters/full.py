"""Full fine-tuning: every ψ0 parameter trains (the FT baseline; docs/reference-notes.md, 'Baselines').

There is no separate delta, so merge/unmerge are no-ops and the "adapter state" is the whole set of weights
(139,777 per walker member; still small enough to ship between processes).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Mapping

import numpy as np
import torch
from torch import nn

from flora.rewards.adapters.base import check_state, require_attached

if TYPE_CHECKING:
    from flora.rewards.nets import RewardEnsemble


class FullAdapter:
    """Unfreezes the whole ensemble. ``adapter_state`` keys are ψ0's ``members.{m}.{j}.weight|bias``."""

    name = "full"

    def __init__(self) -> None:
        self._ensemble: RewardEnsemble | None = None

    def attach(self, ensemble: RewardEnsemble) -> None:
        if self._ensemble is not None:
            raise RuntimeError("FullAdapter is already attached")
        for p in ensemble.parameters():
            p.requires_grad_(True)
        self._ensemble = ensemble

    def trainable_parameters(self) -> list[nn.Parameter]:
        require_attached(self._ensemble, self.name)
        assert self._ensemble is not None  # for mypy: require_attached raised otherwise
        return list(self._ensemble.parameters())

    def num_trainable(self, per_member: bool = True) -> int:
        total = sum(p.numel() for p in self.trainable_parameters())
        assert self._ensemble is not None  # for mypy: trainable_parameters() raised otherwise
        return total // len(self._ensemble.members) if per_member else total

    def merge(self) -> None:  # nothing to fold in
        return None

    def unmerge(self) -> None:
        return None

    def adapter_state(self) -> dict[str, np.ndarray]:
        require_attached(self._ensemble, self.name)
        assert self._ensemble is not None  # for mypy: require_attached raised otherwise
        return {k: v.cpu().numpy() for k, v in self._ensemble.psi0_state_dict().items()}

    def load_adapter_state(self, state: Mapping[str, np.ndarray]) -> None:
        require_attached(self._ensemble, self.name)
        assert self._ensemble is not None  # for mypy: require_attached raised otherwise
        params = self._ensemble.psi0_parameters()
        check_state({k: tuple(p.shape) for k, p in params.items()}, state, "full fine-tune")
        with torch.no_grad():
            for k, p in params.items():
                p.copy_(torch.as_tensor(np.asarray(state[k]), dtype=p.dtype, device=p.device))

    def set_scale(self, multiplier: float) -> None:
        if multiplier != 1.0:
            raise ValueError(f"the full fine-tune adapter has no scale to dial (got multiplier {multiplier}); "
                             "the alpha dial (eval.alphas) needs a LoRA adapter")
