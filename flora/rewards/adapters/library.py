"""Several named LoRA adapters on one frozen ψ0, composed by weight: ψ = ψ0 + Σ_k w_k · (α_k/r_k) · B_k A_k.

The FLoRA paper's discussion names the next step: one robot adapted to several styles without retraining ψ0.
Low-rank adapters add (ZipLoRA, which the paper cites, merges a style and a subject adapter; text-to-image users
stack LoRAs with weights), so each style keeps its own (A_k, B_k) per layer and the effective reward is chosen at
inference by a weight vector w, the alpha dial generalised from one adapter to several.

* :class:`ComposedLoRALinear` wraps a frozen ``nn.Linear`` like :class:`~flora.rewards.adapters.lora.LoRALinear`
  (the wrapper contract of :mod:`flora.rewards.nets`: ``base_layer``, ``merged``, ``as_linear``). A name added
  with weight 0 changes no output bitwise (its term is skipped, not multiplied by 0).
* :class:`AdapterLibrary` is an :class:`~flora.rewards.adapters.base.Adapter`: one *active* adapter trains
  (its A, B are the only trainable parameters), the others stay frozen. Its ``adapter_state`` is the active
  adapter's under LoRAAdapter's keys (``members.{m}.{j}.lora_A|lora_B``), so an adapter trained by an ordinary
  LoRA trial loads into a library by name and back.
* ``merge`` folds Σ_k w_k Δ_k into the base weights for fast inference at fixed weights; ``unmerge`` restores a
  copy of ψ0 taken at merge time (bitwise: :class:`~flora.rewards.adapters.base.MergeableLinear`, as LoRALinear).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Iterable, Mapping, cast

import numpy as np
import torch
from torch import nn

from flora.hardware import set_threads
from flora.rewards.adapters.base import MergeableLinear, WrappedLayers, adapted_state, check_state, require_attached
from flora.rewards.adapters.lora import resolve_targets

if TYPE_CHECKING:
    from flora.rewards.nets import RewardEnsemble


class ComposedLoRALinear(MergeableLinear):
    """``y = base(x) + Σ_k w_k · s_k · (x A_kᵀ) B_kᵀ`` around a frozen ``nn.Linear`` (in → out).

    Adapters are added by name (:meth:`add`) with their own rank and alpha (s_k = α_k / r_k); weights ``w_k``
    are plain floats set by the owning :class:`AdapterLibrary`. Shapes: A_k (r_k, in), B_k (out, r_k).
    """

    def __init__(self, base_layer: nn.Linear):
        super().__init__()
        self.base_layer = base_layer
        for p in base_layer.parameters():
            p.requires_grad_(False)
        self.lora_A = nn.ParameterDict()
        self.lora_B = nn.ParameterDict()
        self.scales: dict[str, float] = {}
        self.weights: dict[str, float] = {}
        self.merged = False
        self._psi0_weight: torch.Tensor | None = None

    def add(self, name: str, rank: int, alpha: float, generator: torch.Generator, weight: float = 0.0) -> None:
        """A new adapter: A kaiming-uniform(a=√5) from ``generator`` (as LoRALinear), B = 0, weight ``weight``."""
        if self.merged:
            raise RuntimeError("add on a merged layer; call unmerge() first")
        w = self.base_layer.weight
        a = torch.empty(int(rank), self.base_layer.in_features, dtype=w.dtype)
        nn.init.kaiming_uniform_(a, a=math.sqrt(5), generator=generator)
        self.lora_A[name] = nn.Parameter(a.to(w.device), requires_grad=False)
        self.lora_B[name] = nn.Parameter(torch.zeros(self.base_layer.out_features, int(rank), dtype=w.dtype,
                                                     device=w.device), requires_grad=False)
        self.scales[name], self.weights[name] = float(alpha) / int(rank), float(weight)

    def _terms(self) -> list[tuple[str, float]]:
        return [(k, self.weights[k] * self.scales[k]) for k in self.lora_A.keys() if self.weights[k] != 0.0]

    def delta_weight(self) -> torch.Tensor:
        """Σ_k w_k s_k B_k A_k, shape (out, in); zeros when every weight is 0."""
        w = self.base_layer.weight
        delta = torch.zeros_like(w)
        for k, c in self._terms():
            delta = delta + (self.lora_B[k] @ self.lora_A[k]) * c
        return delta

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        terms = [] if self.merged else self._terms()
        if not terms:
            if self.merged and torch.is_grad_enabled() and any(p.requires_grad for p in self.lora_A.values()):
                raise RuntimeError("forward with gradients through a merged layer; call unmerge() before training")
            return self.base_layer(x)
        x2 = x.reshape(-1, x.shape[-1])
        out = self.base_layer(x2)
        for k, c in terms:  # each low-rank term accumulated into the base GEMM's output (see LoRALinear.forward)
            low = nn.functional.linear(x2, self.lora_A[k]) * c
            out = torch.addmm(out, low.to(out.dtype), self.lora_B[k].t().to(out.dtype))
        return out.reshape(*x.shape[:-1], out.shape[-1])

    def as_linear(self) -> nn.Linear | None:
        return self.base_layer if (self.merged or not self._terms()) else None

    def extra_repr(self) -> str:
        return f"adapters={list(self.lora_A.keys())}, weights={self.weights}, merged={self.merged}"


class AdapterLibrary(WrappedLayers):
    """Named LoRA adapters on every member's target Linears; one of them (``active``) trains.

    Args:
      targets: which Linears carry adapters (:func:`~flora.rewards.adapters.lora.resolve_targets`), the same
        for every adapter of the library.

    :meth:`add` names a new adapter (rank, alpha, seed of its A init) and makes it active; :meth:`set_weights`
    sets the composition; :meth:`set_scale` is the alpha dial of the active adapter alone.
    """

    name = "lora-library"

    def __init__(self, targets: str = "hidden"):
        self.targets = targets
        self.active: str | None = None
        self.specs: dict[str, dict[str, float]] = {}
        self._ensemble: RewardEnsemble | None = None
        self._layers: dict[str, ComposedLoRALinear] = {}

    # ------------------------------------------------------------------------------------ building
    def attach(self, ensemble: RewardEnsemble) -> None:
        if self._ensemble is not None:
            raise RuntimeError("AdapterLibrary is already attached")
        for p in ensemble.parameters():
            p.requires_grad_(False)
        for i, member in enumerate(cast("Iterable[nn.Sequential]", ensemble.members)):
            slots = [j for j, mod in enumerate(member) if isinstance(mod, nn.Linear)]
            if len(slots) != sum(1 for mod in member if isinstance(mod, nn.Module) and _is_linear_slot(mod)):
                raise RuntimeError(f"member {i} already carries adapters")
            for k in resolve_targets(self.targets, len(slots)):
                j = slots[k]
                member[j] = ComposedLoRALinear(cast(nn.Linear, member[j]))
                self._layers[f"members.{i}.{j}"] = cast(ComposedLoRALinear, member[j])
        self._ensemble = ensemble

    def add(self, name: str, rank: int, alpha: float, seed: int = 0, weight: float = 1.0) -> None:
        """A new adapter ``name`` (B = 0: an exact no-op whatever its weight), made the active one."""
        require_attached(self._ensemble, self.name)
        if not name or name in self.specs:
            raise ValueError(f"adapter name {name!r} is empty or already in the library {list(self.specs)}")
        if rank < 1 or not (alpha > 0):
            raise ValueError(f"adapter {name!r}: bad LoRA rank/alpha {rank}/{alpha}")
        gen = torch.Generator().manual_seed(int(seed))  # walked member by member, layer by layer (LoRAAdapter)
        for layer in self._layers.values():
            layer.add(name, rank, alpha, gen, weight)
        self.specs[name] = {"rank": int(rank), "alpha": float(alpha)}
        self.activate(name)

    def activate(self, name: str) -> None:
        """Train ``name`` from now on; every other adapter is frozen."""
        if name not in self.specs:
            raise KeyError(f"no adapter {name!r} in the library {list(self.specs)}")
        if self.merged:
            raise RuntimeError("activate on a merged library; call unmerge() first")
        for layer in self._layers.values():
            for k in layer.lora_A.keys():
                layer.lora_A[k].requires_grad_(k == name)
                layer.lora_B[k].requires_grad_(k == name)
        self.active = name

    def names(self) -> list[str]:
        return list(self.specs)

    # ------------------------------------------------------------------------------------ composition
    def weights(self) -> dict[str, float]:
        first = next(iter(self._layers.values()), None)
        return dict(first.weights) if first is not None else {}

    def set_weights(self, weights: Mapping[str, float]) -> None:
        """Composition weights by name; names left out keep theirs. Non-finite weights are refused."""
        if self.merged:
            raise RuntimeError("set_weights on a merged library; call unmerge() first")
        for k, w in weights.items():
            if k not in self.specs:
                raise KeyError(f"no adapter {k!r} in the library {list(self.specs)}")
            if not math.isfinite(w):
                raise ValueError(f"weight of {k!r} must be finite, got {w}")
        for layer in self._layers.values():
            layer.weights.update({k: float(w) for k, w in weights.items()})

    def set_scale(self, multiplier: float) -> None:
        """The alpha dial of the active adapter (its composition weight); 0 evaluates the others alone."""
        if not (math.isfinite(multiplier) and multiplier >= 0):
            raise ValueError(f"scale multiplier must be finite and >= 0, got {multiplier}")
        if self.active is None:
            raise RuntimeError("no active adapter; add() one first")
        self.set_weights({self.active: multiplier})

    # ------------------------------------------------------------------------------------ Adapter role
    def layers(self) -> dict[str, ComposedLoRALinear]:
        return dict(self._layers)

    def trainable_parameters(self) -> list[nn.Parameter]:
        require_attached(self._ensemble, self.name)
        if self.active is None:
            return []
        return [p for layer in self._layers.values() for p in (layer.lora_A[self.active], layer.lora_B[self.active])]

    def num_trainable(self, per_member: bool = True) -> int:
        total = sum(p.numel() for p in self.trainable_parameters())
        assert self._ensemble is not None  # trainable_parameters() raised otherwise
        return total // len(self._ensemble.members) if per_member else total


    def adapter_state(self, name: str | None = None) -> dict[str, np.ndarray]:
        """Adapter ``name`` (default: the active one) under LoRAAdapter's keys, float32 CPU copies."""
        require_attached(self._ensemble, self.name)
        name = name or self.active
        if name not in self.specs:
            raise KeyError(f"no adapter {name!r} in the library {list(self.specs)}")
        out: dict[str, np.ndarray] = {}
        for key, layer in self._layers.items():
            out[f"{key}.lora_A"] = layer.lora_A[name].detach().cpu().numpy().copy()
            out[f"{key}.lora_B"] = layer.lora_B[name].detach().cpu().numpy().copy()
        return out

    def load_adapter_state(self, state: Mapping[str, np.ndarray], name: str | None = None) -> None:
        """Inverse of :meth:`adapter_state` into adapter ``name`` (default: the active one); strict keys/shapes."""
        require_attached(self._ensemble, self.name)
        if self.merged:
            raise RuntimeError("load_adapter_state on a merged library; call unmerge() first")
        name = name or self.active
        if name not in self.specs:
            raise KeyError(f"no adapter {name!r} in the library {list(self.specs)}")
        params = {f"{k}.lora_{ab}": getattr(layer, f"lora_{ab}")[name]
                  for k, layer in self._layers.items() for ab in "AB"}
        check_state({k: tuple(p.shape) for k, p in params.items()}, state, f"adapter {name!r}")
        with torch.no_grad():
            for k, p in params.items():
                p.copy_(torch.as_tensor(np.asarray(state[k]), dtype=p.dtype, device=p.device))


def _is_linear_slot(module: nn.Module) -> bool:
    return isinstance(module, nn.Linear) or isinstance(getattr(module, "base_layer", None), nn.Linear)


class ComposedReward:
    """ψ0 with a library of trained style adapters, evaluated at one weight vector: numpy in, numpy out.

    What :mod:`flora.compose` scores: nothing trains here, so it needs no optimiser or labelled set, only ψ0 (a
    private copy: the caller's stays un-adapted) and the adapters (:class:`flora.rewards.style_adapters.StyleAdapter`),
    merged into the weights while the weights stay fixed.
    """

    def __init__(self, psi0: "RewardEnsemble", targets: str = "hidden", threads: int = 0):
        import copy

        set_threads(threads)  # 0 = auto
        self.ensemble = copy.deepcopy(psi0)
        self.library = AdapterLibrary(targets)
        self.library.attach(self.ensemble)

    def add(self, adapter) -> None:
        """One loaded style adapter, under its name, with weight 0 until :meth:`set_weights`."""
        if adapter.targets != self.library.targets:
            raise ValueError(f"adapter {adapter.name!r} adapts {adapter.targets!r} layers, the library "
                             f"{self.library.targets!r}")
        self.library.unmerge()
        self.library.add(adapter.name, adapter.rank, adapter.alpha, weight=0.0)
        self.library.load_adapter_state(adapter.state, adapter.name)

    def set_weights(self, weights: Mapping[str, float]) -> None:
        self.library.unmerge()
        self.library.set_weights(weights)

    def reward(self, inputs: np.ndarray) -> np.ndarray:
        """Ensemble-mean reward (N, D) -> (N,) float32 at the current weights (merged: the fast path)."""
        self.library.merge()
        return self.ensemble.predict(inputs)

    def reward_state(self) -> dict[str, np.ndarray]:
        """ψ0 + Σ_k w_k Δ_k as plain ensemble weights (``members.{m}.{j}.weight|bias``), as
        ``RewardLearner.reward_state`` writes an adapted reward: a flora checkpoint of the composition."""
        self.library.unmerge()
        return adapted_state(self.ensemble)
