"""Would fusing a trial's seed replicates into one batched computation pay on this machine?

Fused replicates stack S seeds' networks along a leading axis and run them as one batched matmul (``baddbmm``)
instead of S separate matmuls. That pays where one seed's small network leaves the device idle (a GPU: kernel
launches, not FLOPs, bound a 256-wide MLP). On a CPU the separate matmuls already run near the core's peak, so
the question is only whether the batched kernel is as fast per FLOP. This measures exactly that, for the three
shapes flora trains, forward + backward of a 3-layer MLP, S = 3 seeds, both ways interleaved in one run:

  sac-cpu     SAC critic of the CPU preset: 256 rows (batch) x 256 wide
  sac-paper   the paper's SAC nets: 1024 rows x 1024 wide
  reward      one reward-model minibatch: 64 pairs x 2 x 50 steps = 6400 rows x 256 wide

and prints separate / fused (> 1: fusing is faster). ``--device cuda`` runs the same on a GPU.

Run: ``.venv/bin/python bench/fused_replicates.py [--threads 1] [--seeds 3] [--device cpu|cuda] [--repeats 3]
[--shapes sac-cpu,reward] [--work 0.2]``
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

SHAPES = {"sac-cpu": (256, 256), "sac-paper": (1024, 1024), "reward": (6400, 256)}
IN_DIM = 29  # walker: 24 observation + 6 action - 1; any small input width behaves alike


def _mlp(seeds: int, rows: int, width: int, device: torch.device, g: torch.Generator):
    def p(*shape: int, scale: float = 0.1) -> torch.Tensor:
        return (torch.randn(*shape, generator=g) * scale).to(device).requires_grad_(True)

    ws = [p(seeds, IN_DIM, width), p(seeds, width, width), p(seeds, width, 1)]
    bs = [p(seeds, 1, width, scale=0.0), p(seeds, 1, width, scale=0.0), p(seeds, 1, 1, scale=0.0)]
    x = torch.randn(seeds, rows, IN_DIM, generator=g).to(device)
    return x, ws, bs


def fused(x: torch.Tensor, ws: list, bs: list) -> None:
    """All seeds in one batched matmul per layer."""
    h = torch.relu(torch.baddbmm(bs[0], x, ws[0]))
    h = torch.relu(torch.baddbmm(bs[1], h, ws[1]))
    torch.baddbmm(bs[2], h, ws[2]).square().mean().backward()


def separate(x: torch.Tensor, ws: list, bs: list) -> None:
    """One seed after another, as separate trials run."""
    for s in range(x.shape[0]):
        h = torch.relu(torch.addmm(bs[0][s], x[s], ws[0][s]))
        h = torch.relu(torch.addmm(bs[1][s], h, ws[1][s]))
        torch.addmm(bs[2][s], h, ws[2][s]).square().mean().backward()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def measure(name: str, seeds: int, device: torch.device, repeats: int, work: float = 1.0) -> float:
    rows, width = SHAPES[name]
    x, ws, bs = _mlp(seeds, rows, width, device, torch.Generator().manual_seed(0))
    calls = max(3, int(work * 3e8 // (rows * width * seeds)))  # calls per timing; --work scales them
    best = {"fused": float("inf"), "separate": float("inf")}
    for fn in (fused, separate):  # warm-up: kernel selection, allocator
        fn(x, ws, bs)
    for _ in range(repeats):
        for label, fn in (("fused", fused), ("separate", separate)):
            _sync(device)
            t0 = time.perf_counter()
            for _ in range(calls):
                fn(x, ws, bs)
            _sync(device)
            best[label] = min(best[label], (time.perf_counter() - t0) / calls)
    ratio = best["separate"] / best["fused"]
    print(f"  {name:<10} {rows:>5} rows x {width:>4} wide: fused {best['fused'] * 1e3:8.2f} ms   separate "
          f"{best['separate'] * 1e3:8.2f} ms   separate / fused {ratio:.2f}x")
    return ratio


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--shapes", default=",".join(SHAPES), help=f"comma-separated, of {', '.join(SHAPES)}")
    ap.add_argument("--work", type=float, default=1.0,
                    help="scales the calls per timing (0.2 on a slow CPU: the paper's shape runs minutes)")
    a = ap.parse_args(argv)
    shapes = a.shapes.split(",")
    unknown = [s for s in shapes if s not in SHAPES]
    if unknown or a.work <= 0:
        ap.error(f"--shapes: unknown {', '.join(unknown)}" if unknown else f"--work must be > 0, got {a.work}")
    torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    what = torch.cuda.get_device_name(0) if device.type == "cuda" else f"CPU, {a.threads} thread(s)"
    print(f"{a.seeds} seeds, forward + backward of a 3-layer MLP, best of {a.repeats}: {what}")
    for name in shapes:
        measure(name, a.seeds, device, a.repeats, a.work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
