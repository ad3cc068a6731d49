"""Adam for the reward learner, without ``torch.optim``.

Why not ``torch.optim.Adam``: every ``torch.optim`` optimizer imports ``torch._dynamo`` when it is built and on each
step (``torch/optim/optimizer.py``), and that import, sympy and ``torch.distributed`` with it, costs about 0.7 s of
every fresh process that trains a reward — a third of ``flora adapt``'s start-up, and the same again in every Ray
learner actor. The reward learner needs none of what dynamo guards (no compile, no CUDA graphs).

The update is Adam as Kingma & Ba (2015, Algorithm 1) state it, with PyTorch's defaults (β = (0.9, 0.999),
ε = 1e-8 added after the bias-corrected square root, no weight decay), written with the same tensor operations in
the same order as ``torch.optim.Adam``'s single-tensor path, which is the path PyTorch takes for CPU tensors:

    m ← lerp(m, g, 1 − β1)            v ← β2 v + (1 − β2) g²
    θ ← θ − lr / (1 − β1^t) · m / (√v / √(1 − β2^t) + ε)

so a CPU run is bitwise what it was with ``torch.optim.Adam`` (tests/unit/test_adam.py pins this step by step).
On a GPU, where PyTorch would take its multi-tensor kernel, results agree within rounding.
"""

from __future__ import annotations

from typing import Iterable

import torch


class Adam:
    """Adam over ``params`` with the two calls the training schemes make: ``zero_grad`` and ``step``.

    Args:
      params: the trainable tensors; a tensor without a gradient at ``step`` is skipped (its moments wait), as in
        ``torch.optim``.
      lr: learning rate. betas: (β1, β2). eps: ε.

    Attributes:
      state: per parameter, in ``params`` order once it has had a gradient: ``{"step": t, "exp_avg": m,
        "exp_avg_sq": v}`` (m, v shaped as the parameter).
    """

    def __init__(self, params: Iterable[torch.Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params = list(params)
        if not (lr >= 0.0 and 0.0 <= betas[0] < 1.0 and 0.0 <= betas[1] < 1.0 and eps >= 0.0):
            raise ValueError(f"bad Adam settings: lr={lr} betas={betas} eps={eps}")
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self.state: dict[int, dict] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if p.grad is None:
                continue
            if set_to_none:
                p.grad = None
            else:
                p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        for i, p in enumerate(self.params):
            grad = p.grad
            if grad is None:
                continue
            s = self.state.get(i)
            if s is None:
                s = self.state[i] = {"step": 0, "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                                     "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
            s["step"] += 1
            m, v = s["exp_avg"], s["exp_avg_sq"]
            m.lerp_(grad, 1 - beta1)
            v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            t = float(s["step"])  # torch keeps t as a float32 tensor and reads it back: exact for any t < 2**24
            step_size = self.lr / (1 - beta1 ** t)
            denom = (v.sqrt() / (1 - beta2 ** t) ** 0.5).add_(self.eps)
            p.addcdiv_(m, denom, value=-step_size)
