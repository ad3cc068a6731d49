"""The ``Adapter`` role: what part of the reward ensemble trains.

An adapter is attached once to a :class:`~flora.rewards.nets.RewardEnsemble`; it wraps or unfreezes layers in
place and from then on answers which parameters train, how to fold its deltas into the base weights for fast
inference (``merge``/``unmerge``, explicit calls only, never a side effect of ``eval()``), and which tensors
must be shipped between processes (``adapter_state``: numpy arrays, adapter-only; tensors never leave the learner).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Mapping, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from flora.errors import DataError

if TYPE_CHECKING:
    from flora.rewards.nets import RewardEnsemble


@runtime_checkable
class Adapter(Protocol):
    """Contract every adapter satisfies.

    Attributes:
      name: registry name ("lora", "full").
    """

    name: str

    def attach(self, ensemble: RewardEnsemble) -> None:
        """Wrap the target layers of every member in place and freeze everything else. Call once."""

    def trainable_parameters(self) -> list[nn.Parameter]:
        """The parameters an optimiser should update, in a fixed order."""

    def num_trainable(self, per_member: bool = True) -> int:
        """Number of trainable scalars, per member (default) or for the whole ensemble."""

    def merge(self) -> None:
        """Fold the adapter's delta into the base weights (inference only; idempotent)."""

    def unmerge(self) -> None:
        """Exact inverse of :meth:`merge` (idempotent)."""

    def adapter_state(self) -> dict[str, np.ndarray]:
        """Adapter-only tensors as float32 numpy copies on the CPU (whatever the device), keyed by stable names."""

    def load_adapter_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Inverse of :meth:`adapter_state` (strict: same keys and shapes), into an attached adapter; the values
        land on each parameter's device."""

    def set_scale(self, multiplier: float) -> None:
        """Scale the adapter's delta by ``multiplier`` (LoRA: α/r · multiplier; 0 gives ψ0 back)."""


def check_state(expected: Mapping[str, tuple[int, ...]], state: Mapping[str, np.ndarray], what: str) -> None:
    """Strict key/shape check shared by adapters. Raises DataError naming the key and both shapes."""
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise DataError(f"{what} state does not match: missing keys {missing}, unexpected keys {unexpected}")
    for key, shape in expected.items():
        got = tuple(np.shape(state[key]))
        if got != tuple(shape):
            raise DataError(f"{what} state key {key!r} has shape {got}, "
                            f"but the attached adapter expects {tuple(shape)}")


def require_attached(ensemble: object, name: str) -> None:
    if ensemble is None:
        raise RuntimeError(f"{name} adapter is not attached; call attach(ensemble) first")


class MergeableLinear(nn.Module):
    """The merge/unmerge of an adapter wrapper around a frozen ``base_layer: nn.Linear`` whose delta is
    ``delta_weight()`` (LoRA's scale · B A, a library's Σ w_k s_k B_k A_k).

    ``merge`` adds the delta to the base weight in place, after taking a copy of ψ0's weight; ``unmerge`` restores
    that copy, so it is a *bitwise* inverse: subtracting the delta back would leave rounding residue in ψ0 that
    accumulates over many merges in a long run. Both work on whatever device the weight is on.
    """

    base_layer: nn.Linear
    merged: bool
    _psi0_weight: torch.Tensor | None

    def delta_weight(self) -> torch.Tensor:
        raise NotImplementedError

    @torch.no_grad()
    def merge(self) -> None:
        if self.merged:
            return
        w = self.base_layer.weight
        self._psi0_weight = w.detach().clone()
        w.add_(self.delta_weight())
        self.merged = True

    @torch.no_grad()
    def unmerge(self) -> None:
        if not self.merged:
            return
        assert self._psi0_weight is not None  # set by merge(), and self.merged is True
        self.base_layer.weight.copy_(self._psi0_weight)
        self._psi0_weight = None
        self.merged = False


class WrappedLayers:
    """An adapter's merge state over its wrappers ``_layers`` (``members.{m}.{j}`` -> :class:`MergeableLinear`):
    merged when any is, and merge/unmerge applied to each (LoRAAdapter, AdapterLibrary)."""

    _layers: Mapping[str, MergeableLinear]

    @property
    def merged(self) -> bool:
        return any(layer.merged for layer in self._layers.values())

    def merge(self) -> None:
        for layer in self._layers.values():
            layer.merge()

    def unmerge(self) -> None:
        for layer in self._layers.values():
            layer.unmerge()


def adapted_state(ensemble: "RewardEnsemble") -> dict[str, np.ndarray]:
    """The adapted reward as plain ensemble weights (``members.{m}.{j}.weight|bias``), CPU numpy: each adapted
    Linear's ψ0 weight plus its wrapper's ``delta_weight()``, computed as :meth:`MergeableLinear.merge` adds it (so
    a model loaded from these weights scores exactly as the merged one); plain Linears as they are. Call it
    unmerged."""
    from flora.rewards.nets import unwrap_linear

    out: dict[str, np.ndarray] = {}
    with torch.no_grad():
        for key, mod in ensemble.linear_slots().items():
            lin = unwrap_linear(mod)
            delta = getattr(mod, "delta_weight", None)
            weight = lin.weight + delta() if callable(delta) else lin.weight
            out[f"{key}.weight"] = weight.detach().cpu().numpy().copy()
            out[f"{key}.bias"] = lin.bias.detach().cpu().numpy().copy()
    return out
