"""PEBBLE's unsupervised exploration reward: the particle-based state-entropy estimate.

r_int(s) = distance from s to its k-th nearest neighbour among *every* observation in the replay
buffer (raw observation space, k = 5, the sample itself excluded), divided by a running standard
deviation (rll-research/BPref ``agent/sac.py`` ``compute_state_entropy``). The reference computes
``norm(x[:, None] - buffer[None])`` chunk by chunk, materialising a (B, 500, D_o) difference tensor
per chunk and then ``kthvalue`` over the concatenated (B, N) distances.

Here the search has two passes:

1. *Candidate groups.* The buffer rows are split into groups of 16 (strided within each 4096-row
   chunk). Squared distances come from one GEMM per (256 queries x 4096 rows) tile, which stays in
   cache, as ``|y|^2 - 2 x.y`` (``|x|^2`` is constant along a row and cannot change the ranking);
   only each group's minimum survives (a vectorised ``amin``), and one ``topk`` over the group
   minima keeps the k + 1 + ``spare`` best groups per query. The k + 1 nearest rows always lie in the
   k + 1 groups with the smallest minima, so no per-tile ``topk`` over all columns is needed (it
   cost as much as the GEMM).
2. *Exact distances.* Every row of the kept groups is re-measured from direct float32 differences
   ``|x - y|``, and the (k+1)-th smallest is returned.

The expansion in pass 1 cancels catastrophically when the data sit far from the origin with a small
spread (Meta-World: hand and object coordinates around 0.2-0.7, nearest neighbours 1e-3 apart; up to
1e-1 relative error on random-action Meta-World buffers when it gave the distances themselves, against
1e-5 on the DMC tasks), so the data are centred on the queries' mean
first: only the spread enters the products, the group ranking can then err only between groups
whose minima lie within that rounding of each other, and the spare groups absorb such near-ties.
Pass 2 makes the returned distances exact to float32 rounding. ``bench/agent.py --only b`` measures
speed against the reference and accuracy against a float64 brute force on every task's observations.

The search runs on the device of ``buffer`` (the replay buffer's, a GPU when the agent has one): every index and
scratch tensor is made there, so a query batch costs no host-device copy.
"""

from __future__ import annotations

import torch

_BLOCK = 256  # queries per tile
_GROUP = 16  # buffer rows per candidate group


def _group_rows(body: int, chunk: int, group: int, device: torch.device | None = None) -> torch.Tensor:
    """(body // group, group) buffer rows of each group: in a chunk of w rows, group q holds rows
    q, q + w/group, q + 2 w/group, ... (a strided split keeps the ``amin`` over a contiguous axis)."""
    rows = torch.empty(body // group, group, dtype=torch.int64, device=device)
    for s in range(0, body, chunk):
        stride = min(chunk, body - s) // group
        o = s // group
        rows[o:o + stride] = (s + torch.arange(stride, device=device)[:, None]
                              + stride * torch.arange(group, device=device)[None, :])
    return rows


def knn_distance(x: torch.Tensor, buffer: torch.Tensor, k: int = 5, chunk: int = 4096,
                 spare: int = 2) -> torch.Tensor:
    """Distance from each row of ``x`` (B, D) to its k-th nearest row of ``buffer`` (N, D), N >= k + 1.

    ``x`` rows are assumed to be buffer rows themselves (PEBBLE samples them from the buffer), so the
    nearest match (distance 0, itself) is skipped: the result is the (k+1)-th smallest distance,
    as the reference's ``kthvalue(k + 1)``. ``chunk``: buffer rows per tile (rounded down to a
    multiple of the group size); ``spare``: candidate groups kept beyond k + 1. Returns (B,) float32
    exact to float32 rounding (``tests/unit/test_replay_entropy.py`` pins 1e-4 relative error against
    float64 on data with large offsets and small spreads).
    """
    n = buffer.shape[0]
    if n < k + 1:
        raise ValueError(f"need at least {k + 1} buffer rows for k={k}, got {n}")
    if chunk < 1 or spare < 0:
        raise ValueError(f"chunk must be >= 1 and spare >= 0, got {chunk} and {spare}")
    dev = buffer.device
    x = x.float().to(dev)
    g = _GROUP
    chunk = max(g, chunk // g * g)
    m = k + 1 + spare  # groups kept per query
    body = n // g * g  # the last n - body (< g) rows join every query's candidates
    rows = _group_rows(body, chunk, g, dev) if body // g > m else None  # None: few rows, all are candidates
    centre = x.mean(0)  # the queries are buffer rows: their mean is a cheap estimate of the data's centre
    out = torch.empty(x.shape[0], device=dev)
    tile = torch.empty(min(x.shape[0], _BLOCK) * min(chunk, body), device=dev) if rows is not None else None
    for q0 in range(0, x.shape[0], _BLOCK):
        xq = x[q0:q0 + _BLOCK]
        b = xq.shape[0]
        if rows is None:
            idx = torch.arange(n, device=dev).expand(b, n)
        else:
            assert tile is not None  # allocated whenever rows is
            xc = xq - centre
            mins = torch.empty(b, body // g, device=dev)
            for s in range(0, body, chunk):
                y = buffer[s:min(s + chunk, body)].float() - centre
                w = y.shape[0]
                d2 = tile[:b * w].view(b, w)  # reused: no fresh allocation (and page faults) per tile
                torch.addmm(y.pow(2).sum(1)[None, :], xc, y.T, alpha=-2.0, out=d2)
                mins[:, s // g:(s + w) // g] = d2.view(b, g, w // g).amin(1)
            best = torch.topk(mins, m, dim=1, largest=False, sorted=False).indices  # (b, m) groups
            idx = rows.index_select(0, best.reshape(-1)).view(b, m * g)
            if body < n:
                idx = torch.cat([idx, torch.arange(body, n, device=dev).expand(b, n - body)], 1)
        cand = buffer.index_select(0, idx.reshape(-1)).view(b, idx.shape[1], -1).float()
        d2 = (cand - xq[:, None, :]).pow_(2).sum(-1)  # direct differences: no cancellation
        out[q0:q0 + b] = d2.kthvalue(k + 1, dim=1).values
    return out.sqrt()


def knn_distance_reference(x: torch.Tensor, buffer: torch.Tensor, k: int = 5, chunk: int = 500) -> torch.Tensor:
    """The reference formulation (for ``bench/agent.py`` and the equivalence test only)."""
    dists = []
    for s in range(0, buffer.shape[0], chunk):
        dists.append(torch.norm(x[:, None, :] - buffer[None, s:s + chunk, :], dim=-1, p=2))
    return torch.cat(dists, 1).kthvalue(k + 1, dim=1).values


class RunningMeanStd:
    """Parallel-update running mean and variance (Chan et al.), with the reference's mean bug fixed:
    new_mean = mean + delta * n_b / n, where rll-research/BPref's ``TorchRunningMeanStd`` has
    ``mean + delta + n_b / n`` (it only rescales r_int, through the inflated delta^2 term)."""

    def __init__(self, epsilon: float = 1e-4):
        self.mean, self.var, self.count = 0.0, 1.0, float(epsilon)

    def update(self, x: torch.Tensor) -> None:
        # both moments in one device-to-host copy (x is on the buffer's device)
        b_mean, b_var = torch.stack([x.mean(), x.var(unbiased=False)]).tolist()
        b_n = float(x.numel())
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
