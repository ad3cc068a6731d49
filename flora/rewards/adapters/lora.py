"""LoRA on the reward ensemble's Linear layers: ψ = ψ0 + (α/r)·B A (FLoRA).

Our own small implementation rather than peft at runtime: importing peft pulls in transformers (+2.5-3 s per
process, measured) against a <= 10 s trial target. peft stays a test oracle (tests/unit/test_lora.py) and a
benchmark baseline (bench/reward.py).

Differences from the reference (loralib; docs/reference-notes.md, 'LoRA in FLoRA'):
  * ``LoRALinear`` *wraps* the ψ0 ``nn.Linear`` (composition) instead of subclassing it, so ψ0 weights need no
    reloading and ``RewardEnsemble.psi0_state_dict`` can look through the wrapper.
  * α is honoured (the reference fixed it at 16) and can be dialled at evaluation time (``set_scale``).
  * ``merge``/``unmerge`` are explicit (never a side effect of ``eval()``). ``unmerge`` restores a copy of
    the ψ0 weight taken at ``merge`` time, so it is a *bitwise* inverse: subtracting the delta back would leave
    rounding residue in ψ0 that accumulates over many reward() calls in a long run.
  * Trainable parameters are found by module type, never by a ``"lora_"`` name substring (a name match can catch
    or miss parameters by accident).

State-dict keys after attach: ``members.{m}.{j}.base_layer.weight|bias`` (ψ0, frozen) and
``members.{m}.{j}.lora_A|lora_B``. ψ0 stays savable/loadable under its plain keys through
``RewardEnsemble.psi0_state_dict`` / ``checkpoint.load_state_strict``; ``adapter_state`` keys are
``members.{m}.{j}.lora_A|lora_B``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Iterable, Mapping, cast

import numpy as np
import torch
from torch import nn

from flora.errors import ConfigError
from flora.rewards.adapters.base import MergeableLinear, WrappedLayers, check_state, require_attached

if TYPE_CHECKING:
    from flora.rewards.nets import RewardEnsemble


class LoRALinear(MergeableLinear):
    """``y = base(x) + scale · (x Aᵀ) Bᵀ`` around a frozen ``nn.Linear`` (in → out).

    Args:
      base_layer: the ψ0 layer; its weight and bias are frozen (requires_grad=False).
      rank: r. alpha: α; scale = α / r · multiplier (multiplier = 1 unless dialled).
      generator: seeds A's kaiming-uniform(a=√5) init (the loralib/peft default); B starts at zero, so a fresh
        wrapper's output equals the base layer's exactly.

    Shapes: A (r, in), B (out, r); x (*, in) -> (*, out).
    """

    def __init__(self, base_layer: nn.Linear, rank: int, alpha: float, generator: torch.Generator | None = None):
        super().__init__()
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.base_layer = base_layer
        for p in base_layer.parameters():
            p.requires_grad_(False)
        self.rank, self.alpha, self.multiplier = int(rank), float(alpha), 1.0
        w = base_layer.weight
        # A is drawn on the CPU (the generator is a CPU one) and then joins the base layer's device, so its values
        # are the same wherever ψ0 lives.
        a = torch.empty(self.rank, base_layer.in_features, dtype=w.dtype)
        nn.init.kaiming_uniform_(a, a=math.sqrt(5), generator=generator)
        self.lora_A = nn.Parameter(a.to(w.device))
        self.lora_B = nn.Parameter(torch.zeros(base_layer.out_features, self.rank, dtype=w.dtype, device=w.device))
        self.merged = False
        self._psi0_weight: torch.Tensor | None = None  # copy taken by merge(); not part of the state dict

    @property
    def scale(self) -> float:
        return self.alpha / self.rank * self.multiplier

    def delta_weight(self) -> torch.Tensor:
        """scale · B A, shape (out, in)."""
        return (self.lora_B @ self.lora_A) * self.scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.merged:
            if torch.is_grad_enabled() and self.lora_A.requires_grad:
                # A merged layer gives A and B no gradient; training it would silently do nothing.
                raise RuntimeError("forward with gradients through a merged LoRA layer; call unmerge() before training")
            return self.base_layer(x)
        if self.multiplier == 0.0:
            return self.base_layer(x)
        # Flatten to 2-D so the low-rank term is *accumulated into* the base GEMM's output by addmm (beta=1)
        # instead of a separate (N, out) add: measured ~15% of a LoRA training step otherwise. The (N, r)
        # intermediate carries the scale because r << out.
        x2 = x.reshape(-1, x.shape[-1])
        out = self.base_layer(x2)
        low = nn.functional.linear(x2, self.lora_A) * self.scale
        out = torch.addmm(out, low.to(out.dtype), self.lora_B.t().to(out.dtype))
        return out.reshape(*x.shape[:-1], out.shape[-1])

    def as_linear(self) -> nn.Linear | None:
        """A plain Linear computing the same function, when one exists without extra work (used by predict)."""
        return self.base_layer if (self.merged or self.multiplier == 0.0) else None

    def extra_repr(self) -> str:
        return f"rank={self.rank}, alpha={self.alpha}, multiplier={self.multiplier}, merged={self.merged}"


def resolve_targets(targets: str, num_linear: int) -> list[int]:
    """Which Linear layers of a member get LoRA, as 0-based positions among its Linears (not Sequential indices).

    "hidden" = every Linear but the output head (the reference); "all" = every Linear;
    "0,2" = the first and third Linear. Raises ConfigError("adapter.targets") for positions out of range.
    """
    if targets == "hidden":
        return list(range(num_linear - 1))
    if targets == "all":
        return list(range(num_linear))
    try:
        chosen = sorted({int(t) for t in targets.split(",") if t.strip()})
    except ValueError:
        raise ConfigError("adapter.targets",
                          f"must be hidden, all or Linear positions like '0,2', got {targets!r}") from None
    bad = [t for t in chosen if not 0 <= t < num_linear]
    if bad or not chosen:
        raise ConfigError("adapter.targets", f"Linear positions {bad or targets!r} out of range: a member has "
                                             f"{num_linear} Linear layers (positions 0..{num_linear - 1})")
    return chosen


class LoRAAdapter(WrappedLayers):
    """FLoRA's adapter: LoRA wrappers on the target Linears of every member; everything else frozen.

    Args:
      rank: r. alpha: α (scale α/r). targets: see :func:`resolve_targets`.
      seed: seeds the A matrices (one generator walked member by member, layer by layer).
    """

    name = "lora"

    def __init__(self, rank: int = 16, alpha: float = 16.0, targets: str = "hidden", seed: int = 0):
        if rank < 1 or alpha <= 0:
            raise ConfigError("adapter.rank" if rank < 1 else "adapter.alpha", f"bad LoRA rank/alpha {rank}/{alpha}")
        self.rank, self.alpha, self.targets, self.seed = int(rank), float(alpha), targets, int(seed)
        self._ensemble: RewardEnsemble | None = None
        self._layers: dict[str, LoRALinear] = {}

    def attach(self, ensemble: RewardEnsemble) -> None:
        if self._ensemble is not None:
            raise RuntimeError("LoRAAdapter is already attached")
        for p in ensemble.parameters():
            p.requires_grad_(False)
        gen = torch.Generator().manual_seed(self.seed)
        for i, member in enumerate(cast("Iterable[nn.Sequential]", ensemble.members)):  # build_member nets
            slots = [j for j, mod in enumerate(member) if isinstance(mod, nn.Linear)]
            if len(slots) != sum(1 for mod in member if isinstance(mod, (nn.Linear, LoRALinear))):
                raise RuntimeError(f"member {i} already carries LoRA layers")
            for k in resolve_targets(self.targets, len(slots)):
                j = slots[k]
                member[j] = LoRALinear(cast(nn.Linear, member[j]), self.rank, self.alpha, gen)
                self._layers[f"members.{i}.{j}"] = cast(LoRALinear, member[j])
        self._ensemble = ensemble

    def layers(self) -> dict[str, LoRALinear]:
        """``members.{m}.{j}`` -> wrapper, in attach order."""
        return dict(self._layers)

    def trainable_parameters(self) -> list[nn.Parameter]:
        require_attached(self._ensemble, self.name)
        assert self._ensemble is not None  # for mypy: require_attached raised otherwise
        # Structural selection: every LoRALinear in the module tree, whatever its attribute names.
        return [p for mod in self._ensemble.modules() if isinstance(mod, LoRALinear) for p in (mod.lora_A, mod.lora_B)]

    def num_trainable(self, per_member: bool = True) -> int:
        total = sum(p.numel() for p in self.trainable_parameters())
        assert self._ensemble is not None  # for mypy: trainable_parameters() raised otherwise
        return total // len(self._ensemble.members) if per_member else total


    def adapter_state(self) -> dict[str, np.ndarray]:
        require_attached(self._ensemble, self.name)
        out: dict[str, np.ndarray] = {}
        for key, layer in self._layers.items():
            out[f"{key}.lora_A"] = layer.lora_A.detach().cpu().numpy().copy()
            out[f"{key}.lora_B"] = layer.lora_B.detach().cpu().numpy().copy()
        return out

    def _named_tensors(self) -> dict[str, nn.Parameter]:
        return {f"{k}.lora_{ab}": getattr(layer, f"lora_{ab}") for k, layer in self._layers.items() for ab in "AB"}

    def load_adapter_state(self, state: Mapping[str, np.ndarray]) -> None:
        require_attached(self._ensemble, self.name)
        if self.merged:
            raise RuntimeError("load_adapter_state on a merged LoRA adapter; call unmerge() first")
        params = self._named_tensors()
        check_state({k: tuple(p.shape) for k, p in params.items()}, state, "LoRA adapter")
        with torch.no_grad():
            for k, p in params.items():
                p.copy_(torch.as_tensor(np.asarray(state[k]), dtype=p.dtype, device=p.device))

    def set_scale(self, multiplier: float) -> None:
        """The "alpha dial": effective scale = α/r · multiplier; 0 evaluates ψ0, 1 the trained adapter."""
        if not (math.isfinite(multiplier) and multiplier >= 0):
            raise ValueError(f"LoRA scale multiplier must be finite and >= 0, got {multiplier}")
        if self.merged:
            raise RuntimeError("set_scale on a merged LoRA adapter; call unmerge() first")
        for layer in self._layers.values():
            layer.multiplier = float(multiplier)
