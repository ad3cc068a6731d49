"""The reward ensemble ψ: M independent per-step reward MLPs (docs/reference-notes.md, 'Reward model').

Each member is the reference ``nn.Sequential``
``Linear(D,H), LeakyReLU, Linear(H,H), LeakyReLU, Linear(H,H), LeakyReLU, Linear(H,1), Tanh``
(for ``layers=3``), so Sequential indices 0/2/4/6 are the Linears, 1/3/5 the LeakyReLU(0.01) and 7 the Tanh,
and the paper authors' state dicts (keys ``0.weight … 6.bias``) load with ``strict=True``.

Adapters replace a member's Linear slots with *wrappers* (composition, as peft's LoraLayer). A wrapper exposes
``base_layer: nn.Linear`` (the frozen ψ0 layer), ``merged: bool`` and ``as_linear() -> nn.Linear | None``
(an equivalent plain Linear when one exists, e.g. after ``merge()``). This module only relies on that
duck-typed contract, so it never imports an adapter.

Shapes: D = input size (obs ‖ action), M = members, N = rows.
"""

from __future__ import annotations

from typing import Protocol, cast

import numpy as np
import torch
from torch import nn

from flora.hardware import autocast

LEAKY_SLOPE = 0.01  # nn.LeakyReLU() default; the reference never changes it


def build_member(in_dim: int, hidden: int = 256, layers: int = 3) -> nn.Sequential:
    """One reference reward net: ``layers`` hidden Linear+LeakyReLU blocks, then Linear(hidden, 1) and Tanh."""
    mods: list[nn.Module] = []
    width = in_dim
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.LeakyReLU(LEAKY_SLOPE)]
        width = hidden
    mods += [nn.Linear(width, 1), nn.Tanh()]
    return nn.Sequential(*mods)


def unwrap_linear(module: nn.Module) -> nn.Linear:
    """The ψ0 ``nn.Linear`` behind a Linear slot: the module itself, or an adapter wrapper's ``base_layer``."""
    if isinstance(module, nn.Linear):
        return module
    base = getattr(module, "base_layer", None)
    if isinstance(base, nn.Linear):
        return base
    raise TypeError(f"{type(module).__name__} is neither nn.Linear nor a wrapper with a base_layer")


class _LinearWrapper(Protocol):
    """The duck-typed adapter-wrapper contract above, as far as :meth:`RewardEnsemble._fast_plan` uses it."""

    def as_linear(self) -> nn.Linear | None: ...


def _is_linear_slot(module: nn.Module) -> bool:
    return isinstance(module, nn.Linear) or isinstance(getattr(module, "base_layer", None), nn.Linear)


class RewardEnsemble(nn.Module):
    """M independent reward MLPs r̂_m(s, a) ∈ (−1, 1); the ensemble reward is their mean.

    Args:
      in_dim: D = obs_dim + act_dim (obs first, then action: the reference layout).
      members: M (reference: 3). hidden: width H (256). layers: hidden Linear layers (3).
      seed: seeds PyTorch's default ``nn.Linear`` init. The global torch RNG is forked for the duration of
        construction, so building an ensemble leaves the caller's RNG state untouched (no hidden global randomness).

    Attributes:
      members: ``nn.ModuleList`` of ``nn.Sequential``; state-dict keys are ``members.{m}.{j}.weight``, where
        ``{j}.weight`` is exactly the reference key.
    """

    def __init__(self, in_dim: int, members: int = 3, hidden: int = 256, layers: int = 3, seed: int = 0):
        super().__init__()
        if in_dim < 1 or members < 1 or hidden < 1 or layers < 1:
            raise ValueError(f"bad ensemble size: in_dim={in_dim} members={members} hidden={hidden} layers={layers}")
        self.in_dim, self.num_members, self.hidden, self.layers = int(in_dim), int(members), int(hidden), int(layers)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            self.members: nn.ModuleList = nn.ModuleList(build_member(in_dim, hidden, layers) for _ in range(members))

    @property
    def device(self) -> torch.device:
        """Where the weights live (all of them: the learner moves the whole ensemble, adapter included)."""
        return next(self.parameters()).device

    # ------------------------------------------------------------------ forward passes (tensors)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Per-member rewards of shared inputs: x (*, D) -> (M, *)."""
        return torch.stack([m(x).squeeze(-1) for m in self.members])

    def forward_members(self, x: torch.Tensor) -> torch.Tensor:
        """Per-member rewards of per-member inputs: x (M, *, D) -> (M, *); member m sees x[m] only.

        Members get their own permutations of the labelled data (as in B-Pref's ``train_reward``), so training
        batches differ.
        """
        if x.shape[0] != self.num_members:
            raise ValueError(f"forward_members expects {self.num_members} leading rows, got shape {tuple(x.shape)}")
        return torch.stack([m(x[i]).squeeze(-1) for i, m in enumerate(self.members)])

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Ensemble reward (the reference ``r_hat``): x (*, D) -> (*)."""
        return self(x).mean(0)

    # ------------------------------------------------------------------ batched numpy inference

    def predict(self, inputs: np.ndarray, chunk: int = 8192, bf16: bool = False) -> np.ndarray:
        """Ensemble-mean reward of many rows: inputs (N, D) -> (N,) float32, under ``torch.inference_mode``.

        Replaces the reference's relabel loop (200-row chunks, one call per member, autograd on;
        docs/reference-notes.md, 'Reward model'). The default chunk is 8192 rather than larger: measured on this
        2-core machine, 64k-row chunks are 1.3-2x slower (their ~64 MB of activations leave the cache). With
        ``bf16`` the matmuls run in bfloat16 (AMX on this CPU) and the mean accumulates in float32; on the
        reference walker ψ0 that costs max |Δr| ~ 2e-3, mean ~ 2e-4, and flips ~0.2% of 50-step pair preferences (bench/reward.py (a)).

        When every Linear slot of a member has a plain equivalent (ψ0, full fine-tune, or merged LoRA) the member
        runs as ``F.linear`` + in-place activations (no module dispatch); otherwise (unmerged LoRA) its module
        forward is used.

        Rows are computed on the ensemble's :attr:`device` and copied back into the numpy output; ``bf16`` must
        already be resolved for that device (:func:`flora.hardware.bf16_on`).
        """
        x = np.ascontiguousarray(inputs, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.in_dim:
            raise ValueError(f"predict expects (N, {self.in_dim}) inputs, got shape {x.shape}")
        out = np.empty(x.shape[0], dtype=np.float32)
        chunk = max(1, int(chunk))
        dtype = torch.bfloat16 if bf16 else torch.float32
        device = self.device
        with torch.inference_mode():
            plans = [self._fast_plan(cast(nn.Sequential, m), dtype) for m in self.members]
            for s in range(0, x.shape[0], chunk):
                part = x[s:s + chunk]
                # Banks hand out read-only arrays; torch warns on those even though inference never writes.
                # On the CPU ``.to`` returns the same tensor, so that path is copy-free as before devices existed.
                xb = torch.from_numpy(part if part.flags.writeable else part.copy()).to(device)
                acc = torch.zeros(xb.shape[0], dtype=torch.float32, device=device)
                for member, plan in zip(self.members, plans):
                    if plan is None:
                        with autocast(device, bf16):
                            acc += member(xb).squeeze(-1).float()
                    else:
                        acc += _run_plan(plan, xb.to(dtype))
                torch.from_numpy(out[s:s + chunk]).copy_(acc.div_(self.num_members))  # copy_ crosses devices
        return out

    @staticmethod
    def _fast_plan(member: nn.Sequential, dtype: torch.dtype) -> list[tuple] | None:
        """[('lin', W, b) | ('leaky', slope) | ('tanh',)] for a member made of plain parts, else None."""
        plan: list[tuple] = []
        for mod in member:
            if _is_linear_slot(mod):
                lin = mod if isinstance(mod, nn.Linear) else cast(_LinearWrapper, mod).as_linear()
                if lin is None:
                    return None
                plan.append(("lin", lin.weight.detach().to(dtype), lin.bias.detach().to(dtype)))
            elif isinstance(mod, nn.LeakyReLU):
                plan.append(("leaky", mod.negative_slope))
            elif isinstance(mod, nn.Tanh):
                plan.append(("tanh",))
            else:
                return None
        return plan

    # ------------------------------------------------------------------ ψ0 weights through any adapter

    def linear_slots(self) -> dict[str, nn.Module]:
        """``members.{m}.{j}`` -> the module in that Linear slot (plain Linear or adapter wrapper), in order."""
        return {f"members.{i}.{j}": mod for i, member in enumerate(self.members)
                for j, mod in enumerate(cast(nn.Sequential, member)) if _is_linear_slot(mod)}

    def psi0_state_dict(self) -> dict[str, torch.Tensor]:
        """The base weights under their un-adapted keys (``members.{m}.{j}.weight|bias``), detached clones.

        Works with or without an attached adapter (wrappers are looked through), so ψ0 stays savable.
        Raises RuntimeError if a wrapper is merged: its base weight then contains the adapter delta.
        """
        out: dict[str, torch.Tensor] = {}
        for key, mod in self.linear_slots().items():
            if getattr(mod, "merged", False):
                raise RuntimeError(f"{key} is merged; call adapter.unmerge() before reading ψ0 weights")
            lin = unwrap_linear(mod)
            out[f"{key}.weight"] = lin.weight.detach().clone()
            out[f"{key}.bias"] = lin.bias.detach().clone()
        return out

    def psi0_parameters(self) -> dict[str, nn.Parameter]:
        """The live base parameters under the same keys as :meth:`psi0_state_dict` (for strict loading)."""
        out: dict[str, nn.Parameter] = {}
        for key, mod in self.linear_slots().items():
            lin = unwrap_linear(mod)
            out[f"{key}.weight"], out[f"{key}.bias"] = cast(nn.Parameter, lin.weight), cast(nn.Parameter, lin.bias)
        return out

    def describe(self) -> dict[str, object]:
        """Architecture facts written to checkpoint manifests."""
        return {"in_dim": self.in_dim, "members": self.num_members, "hidden": self.hidden, "layers": self.layers,
                "activation": "leaky_relu(0.01) hidden, tanh output"}


def _run_plan(plan: list[tuple], h: torch.Tensor) -> torch.Tensor:
    """One member's forward from a fast plan: h (N, D) -> (N,) float32."""
    for step in plan:
        if step[0] == "lin":
            h = torch.nn.functional.linear(h, step[1], step[2])  # measured faster than addmm(b, h, W.t()) in bf16
        elif step[0] == "leaky":
            h = torch.nn.functional.leaky_relu_(h, step[1])
        else:
            h = torch.tanh_(h)
    return h.squeeze(-1).float()
