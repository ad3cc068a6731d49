"""The ``Adapter`` role: what part of the reward ensemble trains.

An adapter is attached once to a :class:`~flora.rewards.nets.RewardEnsemble`; it wraps or unfreezes layers in
place and from then on answers which parameters train, how to fold its deltas into the base weights for fast
inference (``merge``/``unmerge``, explicit calls only, never a side effect of ``eval()``), and which tensors
must be shipped between processes (``adapter_state``: numpy arrays, adapter-only; tensors never leave the learner).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Mapping, Protocol, runtime_checkable

import numpy as np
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
