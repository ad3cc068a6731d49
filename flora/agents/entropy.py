"""PEBBLE's unsupervised exploration reward: the particle-based state-entropy estimate (algorithms.md §4).

r_int(s) = distance from s to its k-th nearest neighbour among *every* observation in the replay
buffer (raw observation space, k = 5, the sample itself excluded), divided by a running standard
deviation. The reference computes ``norm(x[:, None] - buffer[None])`` chunk by chunk, materialising a
(B, 500, D_o) difference tensor per chunk and then ``kthvalue`` over the concatenated (B, N)
distances. Here the squared distances come from one matmul, ``|x|^2 + |y|^2 - 2 x y^T``, and only
the k + 1 smallest survive each chunk (``topk``), so memory is O(B (k + chunk)) and the work is a
GEMM (``bench/agent.py`` measures the two against each other).
"""

from __future__ import annotations

import torch


def knn_distance(x: torch.Tensor, buffer: torch.Tensor, k: int = 5, chunk: int = 16384) -> torch.Tensor:
    """Distance from each row of ``x`` (B, D) to its k-th nearest row of ``buffer`` (N, D), N >= k + 1.

    ``x`` rows are assumed to be buffer rows themselves (PEBBLE samples them from the buffer), so the
    nearest match (distance 0, itself) is skipped: the result is the (k+1)-th smallest distance,
    as the reference's ``kthvalue(k + 1)``. Returns (B,) float32.
    """
    n = buffer.shape[0]
    if n < k + 1:
        raise ValueError(f"need at least {k + 1} buffer rows for k={k}, got {n}")
    x = x.float()
    best = None
    for s in range(0, n, chunk):
        y = buffer[s:s + chunk].float()
        # |x|^2 is constant along a row, so it cannot change the ranking: rank |y|^2 - 2 x.y (one addmm
        # with a broadcast row, no (B, chunk) temporary) and add |x|^2 to the k + 1 survivors only.
        d2 = torch.addmm(y.pow(2).sum(1)[None, :], x, y.T, alpha=-2.0)
        m = min(k + 1, d2.shape[1])
        part = torch.topk(d2, m, dim=1, largest=False, sorted=False).values
        best = part if best is None else torch.topk(torch.cat([best, part], 1), k + 1, dim=1, largest=False,
                                                    sorted=False).values
    best = best.sort(dim=1).values + x.pow(2).sum(1, keepdim=True)
    return best[:, k].clamp_min(0.0).sqrt()


def knn_distance_reference(x: torch.Tensor, buffer: torch.Tensor, k: int = 5, chunk: int = 500) -> torch.Tensor:
    """The reference formulation (for ``bench/agent.py`` and the equivalence test only)."""
    dists = []
    for s in range(0, buffer.shape[0], chunk):
        dists.append(torch.norm(x[:, None, :] - buffer[None, s:s + chunk, :], dim=-1, p=2))
    return torch.cat(dists, 1).kthvalue(k + 1, dim=1).values


class RunningMeanStd:
    """Parallel-update running mean and variance (Chan et al.), with the reference's mean bug fixed:
    new_mean = mean + delta * n_b / n (the reference adds ``n_b / n`` instead, algorithms.md §4)."""

    def __init__(self, epsilon: float = 1e-4):
        self.mean, self.var, self.count = 0.0, 1.0, float(epsilon)

    def update(self, x: torch.Tensor) -> None:
        b_mean, b_var, b_n = float(x.mean()), float(x.var(unbiased=False)), float(x.numel())
        delta = b_mean - self.mean
        tot = self.count + b_n
        self.mean += delta * b_n / tot
        m2 = self.var * self.count + b_var * b_n + delta ** 2 * self.count * b_n / tot
        self.var = m2 / tot
        self.count = tot

    @property
    def std(self) -> float:
        return self.var ** 0.5

    def state_dict(self) -> dict:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, s: dict) -> None:
        self.mean, self.var, self.count = float(s["mean"]), float(s["var"]), float(s["count"])
