"""Reward-model benchmarks: every ratio below is measured in ONE run, on the same machine and thread count.

  (a) relabelling N transitions (walker dims, 3 members): our ``RewardEnsemble.predict`` (fp32 at two chunk
      sizes, bf16 autocast) vs the reference's loop (200-row chunks, one call per member, autograd on;
      B-Pref's ``relabel_with_predictor``, docs/reference-notes.md, 'Reward model'). Target >= 4x. Plus the
      accuracy cost of bf16: max/mean |Δr| vs fp32 and the fraction of 50-step segment-pair preferences that flip.
  (b) inference with merged LoRA vs ψ0 (target <= 1.05x) and with unmerged LoRA vs ψ0.
  (c) Bradley-Terry training steps/s, fp32 vs bf16 autocast (128 pairs x 50 steps, per-member batches),
      for LoRA r=16 and full fine-tuning; the cosine between the fp32 and bf16 gradients; and the wall time of
      one real-SURF iteration (128 labelled + 512 unlabelled 60-step pairs per member).
  (d) peft vs our LoRA: import cost (fresh subprocesses), train step and unmerged inference (same process,
      identical weights).
  (e) one ``flora adapt`` trial at budget 100: hook left for the trial owner (``bench_trial``).

Usage: ``.venv/bin/python bench/reward.py [--quick] [--only a,b] [--rows N] [--threads T] [--json out.json]``.
Timings are the minimum over ``--repeats`` interleaved runs, in process CPU time when torch uses one thread (the
machine is shared: wall time swung 2-3x under other engineers' load, CPU time much less); ``--clock wall``
to override.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# These benchmarks compare bf16 with fp32 on purpose: run bf16 even where the CPU emulates it (flora.hardware
# would fall back to fp32 there) and say which kind of CPU this is.
import os as _os  # noqa: E402

_os.environ.setdefault("FLORA_BF16", "force")

from flora.config import RewardConfig  # noqa: E402
from flora.rewards.adapters import FullAdapter, LoRAAdapter  # noqa: E402
from flora.rewards.bradley_terry import bt_loss, pair_logits  # noqa: E402
from flora.rewards.nets import RewardEnsemble  # noqa: E402
from flora.rewards.schemes import FitContext  # noqa: E402

OBS, ACT = 24, 6
RESULTS: dict[str, float] = {}


CLOCK: Callable[[], float] = time.perf_counter  # set in main(): process CPU time when torch uses one thread


def best_interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Min time of each fn, alternating between them each round so load from other processes hits all alike.

    With one torch thread all compute runs on this thread, so CPU time (the default clock then) is not inflated
    by other processes competing for the 2 shared cores the way wall time is.
    """
    best = {k: math.inf for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = CLOCK()
            fn()
            best[k] = min(best[k], CLOCK() - t)
    return best


def record(key: str, value: float, fmt: str = "{:.3f}") -> None:
    RESULTS[key] = float(value)
    print(f"  {key:<44} {fmt.format(value)}")


def psi0() -> RewardEnsemble:
    from flora.rewards.checkpoint import load_psi0

    return load_psi0("authors/walker")  # the paper authors' walker ψ0, bundled


def walker_rows(n: int, seed: int = 0) -> np.ndarray:
    """Synthetic (N, 30) inputs: obs ~ N(0, 1), actions ~ U[-1, 1] (only the cost and the bf16 error are measured)."""
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.standard_normal((n, OBS)), rng.uniform(-1, 1, (n, ACT))], 1).astype(np.float32)


def lora_on(ens: RewardEnsemble, rank: int = 16, seed: int = 0) -> tuple[RewardEnsemble, LoRAAdapter]:
    """A copy of ``ens`` with LoRA attached and B randomised (so the adapter is not a no-op)."""
    ens = copy.deepcopy(ens)
    ad = LoRAAdapter(rank=rank, alpha=rank, seed=seed)
    ad.attach(ens)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in ad.layers().values():
            layer.lora_B.copy_(torch.randn(layer.lora_B.shape, generator=g) * 0.01)
    return ens, ad


# ---------------------------------------------------------------------------------------------- (a)

def reference_relabel(ens: RewardEnsemble, x: np.ndarray, chunk: int = 200) -> np.ndarray:
    """The reference's relabel loop, re-stated: 200-row chunks, each member called separately with autograd
    enabled (the reference never uses no_grad there), the mean taken in numpy."""
    out = np.empty(x.shape[0], dtype=np.float32)
    for s in range(0, x.shape[0], chunk):
        xb = torch.from_numpy(x[s:s + chunk]).float()
        out[s:s + chunk] = np.mean([m(xb).detach().cpu().numpy() for m in ens.members], axis=0)[:, 0]
    return out


def bench_relabel(args: argparse.Namespace, ens: RewardEnsemble) -> None:
    print(f"(a) relabel {args.rows:,} transitions, {ens.num_members} members")
    x = walker_rows(args.rows)
    for p in ens.parameters():
        p.requires_grad_(True)  # the reference's nets are trainable modules
    t = best_interleaved({"ref": lambda: reference_relabel(ens, x), "fp32": lambda: ens.predict(x),
                          "fp32_64k": lambda: ens.predict(x, chunk=65536), "bf16": lambda: ens.predict(x, bf16=True)},
                         args.repeats)
    record("a/reference_200row_s", t["ref"])
    record("a/predict_fp32_chunk8192_s", t["fp32"])
    record("a/speedup_fp32_chunk8192", t["ref"] / t["fp32"], "{:.2f}x")
    record("a/speedup_fp32_chunk65536", t["ref"] / t["fp32_64k"], "{:.2f}x")
    macs = args.rows * sum(p.numel() for n, p in ens.named_parameters() if n.endswith("weight"))
    record("a/predict_fp32_gflops", 2 * macs / t["fp32"] / 1e9, "{:.0f}  (1 AVX-512 core peaks at ~100-160)")
    record("a/predict_bf16_chunk8192_s", t["bf16"])
    record("a/speedup_bf16", t["ref"] / t["bf16"], "{:.2f}x  (target >= 4x)")
    r32, r16 = ens.predict(x), ens.predict(x, bf16=True)
    record("a/ref_vs_predict_max_abs", float(np.abs(reference_relabel(ens, x[:20000]) - r32[:20000]).max()), "{:.2e}")
    diff = np.abs(r16 - r32)
    record("a/bf16_max_abs_diff", float(diff.max()), "{:.2e}")
    record("a/bf16_mean_abs_diff", float(diff.mean()), "{:.2e}")
    record("a/fp32_mean_abs_reward", float(np.abs(r32).mean()), "{:.2e}")
    k = (args.rows // 100) * 2  # 50-step segments, paired (0,1), (2,3), ...
    ret32, ret16 = (r[:k * 50].reshape(k, 50).sum(1) for r in (r32, r16))
    flips = (ret32[1::2] > ret32[0::2]) != (ret16[1::2] > ret16[0::2])
    record("a/bf16_segment_pair_flip_frac", float(flips.mean()), "{:.4f}" + f"  ({k // 2:,} pairs)")


# ---------------------------------------------------------------------------------------------- (b)

def bench_merged(args: argparse.Namespace, ens: RewardEnsemble) -> None:
    n = args.infer_rows
    print(f"(b) inference on {n:,} rows: ψ0 vs LoRA r=16 merged / unmerged")
    x = walker_rows(n, seed=1)
    lora, ad = lora_on(ens)
    merged_copy, merged_ad = lora_on(ens)
    merged_ad.merge()
    t = best_interleaved({"base": lambda: ens.predict(x), "merged": lambda: merged_copy.predict(x),
                          "unmerged": lambda: lora.predict(x)}, args.repeats)
    unmerged, merged = lora.predict(x), merged_copy.predict(x)
    record("b/base_s", t["base"])
    record("b/merged_over_base", t["merged"] / t["base"], "{:.3f}x  (target <= 1.05x)")
    record("b/unmerged_over_base", t["unmerged"] / t["base"], "{:.3f}x")
    record("b/merged_vs_unmerged_max_abs", float(np.abs(merged - unmerged).max()), "{:.2e}")


# ---------------------------------------------------------------------------------------------- (c)

def train_batch(ens: RewardEnsemble, pairs: int, length: int = 50, seed: int = 2):
    g = torch.Generator().manual_seed(seed)
    m = ens.num_members
    def half() -> torch.Tensor:
        return torch.cat([torch.randn(m, pairs, length, OBS, generator=g),
                          torch.rand(m, pairs, length, ACT, generator=g) * 2 - 1], -1)

    f, s = half(), half()
    return f, s, (torch.rand(m, pairs, generator=g) > 0.5).float()


def bt_steps(ctx: FitContext, batch, steps: int) -> None:
    f, s, y = batch
    for _ in range(steps):
        with ctx.autocast():
            loss = bt_loss(pair_logits(ctx.ensemble, f, s), y)
        ctx.step(loss)


def flat_grad(ens: RewardEnsemble, params, batch, bf16: bool) -> torch.Tensor:
    f, s, y = batch
    for p in params:
        p.grad = None
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        bt_loss(pair_logits(ens, f, s), y).sum().backward()
    return torch.cat([p.grad.flatten() for p in params])


def bench_training(args: argparse.Namespace, ens: RewardEnsemble) -> None:
    print(f"(c) Bradley-Terry steps/s, {args.pairs} pairs x 50 steps x {ens.num_members} members (per-member batches)")
    cfg = RewardConfig()
    batch = train_batch(ens, args.pairs)
    for kind in ("lora", "full"):
        runs = {}
        for bf16 in (False, True):
            if kind == "lora":
                model, ad = lora_on(ens)
            else:
                model, ad = copy.deepcopy(ens), FullAdapter()
                ad.attach(model)
            params = ad.trainable_parameters()
            ctx = FitContext(model, torch.optim.Adam(params, lr=cfg.lr), params, cfg, bf16=bf16)
            bt_steps(ctx, batch, 1)  # warm-up (allocator, oneDNN kernels)
            runs["bf16" if bf16 else "fp32"] = (lambda c=ctx: bt_steps(c, batch, args.train_steps))
        times = best_interleaved(runs, args.repeats)
        rates = {k: args.train_steps / t for k, t in times.items()}
        for k, rate in rates.items():
            record(f"c/{kind}_{k}_steps_per_s", rate, "{:.2f}")
        record(f"c/{kind}_bf16_speedup", rates["bf16"] / rates["fp32"], "{:.2f}x")
        model, ad = lora_on(ens) if kind == "lora" else (copy.deepcopy(ens), FullAdapter())
        if kind == "full":
            ad.attach(model)
        params = ad.trainable_parameters()
        small = tuple(t[:, :16] for t in batch)
        g32, g16 = flat_grad(model, params, small, False), flat_grad(model, params, small, True)
        record(f"c/{kind}_bf16_grad_cosine", float(torch.nn.functional.cosine_similarity(g32, g16, dim=0)), "{:.5f}")
    bench_surf(args, ens)


def bench_surf(args: argparse.Namespace, ens: RewardEnsemble) -> None:
    """One real-SURF iteration (128 labelled + 512 unlabelled pairs of 60 steps, LoRA), fp32 vs bf16."""
    from flora.config import SchemeConfig
    from flora.rewards.schemes import SurfScheme
    from flora.types import PairBatch, Preferences, SegmentBatch

    rng = np.random.default_rng(4)

    def segs(b: int) -> SegmentBatch:
        rows = walker_rows(b * 60, seed=int(rng.integers(1 << 30))).reshape(b, 60, OBS + ACT)
        zeros = np.zeros((b, 60), np.float32)
        ids = np.zeros(b, np.int64)
        return SegmentBatch(rows[..., :OBS], rows[..., OBS:], zeros, zeros, ids, ids)

    labels = rng.integers(0, 2, args.pairs).astype(np.float32)
    labelled = Preferences(PairBatch(segs(args.pairs), segs(args.pairs)), labels)
    unlabelled = PairBatch(segs(4 * args.pairs), segs(4 * args.pairs))
    cfg = RewardConfig(epochs=1, batch_pairs=args.pairs)  # ceil(1 * n / batch) = 1 iteration per fit
    runs = {}
    for bf16 in (False, True):
        model, ad = lora_on(ens)
        params = ad.trainable_parameters()
        ctx = FitContext(model, torch.optim.Adam(params, lr=cfg.lr), params, cfg, bf16=bf16)
        runs["bf16" if bf16 else "fp32"] = (lambda c=ctx: SurfScheme(SchemeConfig()).fit(
            c, labelled, unlabelled, np.random.default_rng(0)))
    t = best_interleaved(runs, args.repeats)
    record("c/surf_iteration_fp32_s", t["fp32"])
    record("c/surf_iteration_bf16_s", t["bf16"])


# ---------------------------------------------------------------------------------------------- (d)

def import_seconds(module: str) -> float:
    """Wall time of ``import module`` in a fresh interpreter that has already imported torch (min of 2)."""
    clock = "process_time" if CLOCK is time.process_time else "perf_counter"
    code = f"import time, torch; t = time.{clock}(); import {module}; print(time.{clock}() - t)"
    runs = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                 cwd=ROOT).stdout.strip().splitlines()[-1]) for _ in range(2)]
    return min(runs)


def peft_ensemble(ens: RewardEnsemble, ours: RewardEnsemble, rank: int) -> list[torch.nn.Module]:
    """peft-injected copies of ψ0's members carrying our A/B values (so both compute the same function)."""
    import peft

    members = []
    for i, member in enumerate(ens.members):
        cfg = peft.LoraConfig(r=rank, lora_alpha=rank, target_modules=["0", "2", "4"], lora_dropout=0.0)
        pm = peft.inject_adapter_in_model(cfg, copy.deepcopy(member))
        with torch.no_grad():
            for j in (0, 2, 4):
                pm[j].lora_A["default"].weight.copy_(ours.members[i][j].lora_A)
                pm[j].lora_B["default"].weight.copy_(ours.members[i][j].lora_B)
        members.append(pm)
    return members


def bench_peft(args: argparse.Namespace, ens: RewardEnsemble) -> None:
    print("(d) peft LoRA vs ours (r=16, walker dims)")
    t_peft, t_ours = import_seconds("peft"), import_seconds("flora.rewards.learner")
    record("d/import_peft_s", t_peft)
    record("d/import_ours_s", t_ours)
    record("d/import_peft_over_ours", t_peft / t_ours, "{:.1f}x")
    ours, ad = lora_on(ens)
    members = peft_ensemble(ens, ours, 16)
    f, s, y = train_batch(ens, args.pairs)
    ours_params = ad.trainable_parameters()
    peft_params = [p for m in members for p in m.parameters() if p.requires_grad]
    assert sum(p.numel() for p in ours_params) == sum(p.numel() for p in peft_params)

    def peft_logits(ff, ss):
        both = torch.cat([ff, ss], dim=-3)
        r = torch.stack([m(both[i]).squeeze(-1) for i, m in enumerate(members)])
        return r.reshape(r.shape[0], 2, ff.shape[1], -1).sum(-1).permute(0, 2, 1)

    with torch.no_grad():
        gap = float((peft_logits(f[:, :8], s[:, :8]) - pair_logits(ours, f[:, :8], s[:, :8])).abs().max())
    record("d/logit_max_abs_diff", gap, "{:.2e}")
    opt_ours = torch.optim.Adam(ours_params, lr=3e-4)
    opt_peft = torch.optim.Adam(peft_params, lr=3e-4)

    def step(logits_fn, opt):
        def run():
            for _ in range(args.train_steps):
                opt.zero_grad(set_to_none=True)
                bt_loss(logits_fn(f, s), y).sum().backward()
                opt.step()
        return run

    runs = {"peft": step(peft_logits, opt_peft), "ours": step(lambda a, b: pair_logits(ours, a, b), opt_ours)}
    for fn in runs.values():
        fn()  # warm-up
    t = best_interleaved(runs, args.repeats)
    record("d/train_step_ours_s", t["ours"] / args.train_steps)
    record("d/train_step_peft_over_ours", t["peft"] / t["ours"], "{:.2f}x")
    x = torch.from_numpy(walker_rows(args.infer_rows, seed=3))

    def peft_infer():
        with torch.inference_mode():
            for c in range(0, x.shape[0], 8192):
                sum(m(x[c:c + 8192]) for m in members)

    def ours_merged():
        ad.merge()
        ours.predict(x.numpy())
        ad.unmerge()

    t = best_interleaved({"peft": peft_infer, "ours": lambda: ours.predict(x.numpy()), "merged": ours_merged},
                         args.repeats)
    record("d/infer_peft_unmerged_over_ours_unmerged", t["peft"] / t["ours"], "{:.2f}x")
    record("d/infer_peft_unmerged_over_ours_merged", t["peft"] / t["merged"], "{:.2f}x  (incl. merge+unmerge)")


# ---------------------------------------------------------------------------------------------- (e)

def bench_trial(args: argparse.Namespace, ens: RewardEnsemble) -> None:
    """(e) one ``flora adapt`` trial at budget 100 on walker, defaults otherwise (targets: <= 5 s in-process,
    <= 7 s as a fresh CLI process).

    The bank and ψ0 are built first (cached by content hash, as every later trial finds them), then timed, each
    way alternately ``--repeats`` times (median printed): the whole CLI command in a fresh process (imports
    included, what a user waits for) with the default threads (``resources.learner_threads`` 0 = every CPU of the
    process) and with one thread (the default before), and the trial in-process, default threads and one thread,
    bf16 training (the default) and fp32. This section ignores ``--threads``: the trial's own setting is measured.
    """
    import os
    import statistics

    from flora.config import trial_config
    from flora.trial import run_offline_trial

    def trial(bf16: bool, threads: int) -> dict:
        return run_offline_trial(trial_config(**{"query.budget": 100, "reward.bf16": bf16,
                                                 "resources.learner_threads": threads}))

    trial(True, 1), trial(False, 1)  # warm the cache (bank, both ψ0s, ψ0 metrics)
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}  # auto: every CPU, as for a user
    cmd = [sys.executable, "-m", "flora_cli", "adapt", "--env", "walker", "--method", "flora", "--budget", "100"]
    runs: dict[str, list[float]] = {}
    steps: dict[str, float] = {}
    ways = {"cli_auto": None, "cli_1thread": 1, "inprocess_bf16_auto": (True, 0),
            "inprocess_bf16_1thread": (True, 1), "inprocess_fp32_auto": (False, 0)}
    for _ in range(max(1, args.repeats)):
        for name, how in ways.items():
            t0 = time.perf_counter()
            if name.startswith("cli"):
                extra = [] if how is None else ["--set", f"resources.learner_threads={how}"]
                subprocess.run(cmd + extra, check=True, capture_output=True, cwd=Path.cwd(), env=env)
            else:
                r = trial(*how)
                steps[name] = sum(x.get("reward/steps", 0) for x in r["rounds"])
            runs.setdefault(name, []).append(time.perf_counter() - t0)
    torch.set_num_threads(args.threads)  # the trials set it process-wide
    med = {k: statistics.median(v) for k, v in runs.items()}
    cpus = len(os.sched_getaffinity(0))
    record("e/trial_cli_wall_s", med["cli_auto"], f"{{:.1f}} s  (flora adapt, fresh process, warm cache, {cpus} "
           f"threads; runs {', '.join(f'{x:.1f}' for x in runs['cli_auto'])})")
    record("e/trial_cli_1thread_wall_s", med["cli_1thread"], "{:.1f} s  (the same, one thread: the old default)")
    record("e/trial_inprocess_bf16_s", med["inprocess_bf16_auto"],
           f"{{:.1f}} s  (runs {', '.join(f'{x:.1f}' for x in runs['inprocess_bf16_auto'])})")
    record("e/trial_inprocess_bf16_1thread_s", med["inprocess_bf16_1thread"], "{:.1f} s")
    record("e/trial_inprocess_fp32_s", med["inprocess_fp32_auto"], "{:.1f} s")
    record("e/threads_speedup_inprocess", med["inprocess_bf16_1thread"] / med["inprocess_bf16_auto"], "{:.2f}x")
    record("e/threads_speedup_cli", med["cli_1thread"] / med["cli_auto"], "{:.2f}x")
    record("e/trial_fp32_over_bf16", med["inprocess_fp32_auto"] / med["inprocess_bf16_auto"], "{:.2f}x")
    for name in ("inprocess_bf16_auto", "inprocess_fp32_auto"):
        record(f"e/{name}_train_steps", steps[name], "{:.0f} Adam steps")


SECTIONS = {"a": bench_relabel, "b": bench_merged, "c": bench_training, "d": bench_peft, "e": bench_trial}


def main(argv: list[str] | None = None) -> int:
    from flora.hardware import cpu_has_fast_bf16

    print(f"CPU bf16 in hardware (AMX / AVX-512 BF16): {cpu_has_fast_bf16()}; bf16 rows run bf16 either way")
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=1_000_000, help="(a) transitions to relabel")
    ap.add_argument("--infer-rows", type=int, default=200_000, help="(b, d) rows for inference timings")
    ap.add_argument("--pairs", type=int, default=128, help="(c, d) pairs per training batch")
    ap.add_argument("--train-steps", type=int, default=5, help="(c, d) timed steps per measurement")
    ap.add_argument("--repeats", type=int, default=2, help="timings are the min over this many runs")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the learner's default is 1)")
    ap.add_argument("--only", default="a,b,c,d,e", help="comma-separated sections")
    ap.add_argument("--quick", action="store_true", help="shrink every size (smoke run, ~20 s)")
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    ap.add_argument("--clock", choices=("auto", "cpu", "wall"), default="auto",
                    help="auto = process CPU time with --threads 1 (robust on a shared machine), else wall time")
    args = ap.parse_args(argv)
    global CLOCK
    use_cpu = args.clock == "cpu" or (args.clock == "auto" and args.threads == 1)
    CLOCK = time.process_time if use_cpu else time.perf_counter
    if args.quick:
        args.rows, args.infer_rows, args.pairs, args.train_steps, args.repeats = 100_000, 50_000, 32, 2, 2
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, repeats {args.repeats}, "
          f"clock {'process CPU time' if use_cpu else 'wall time'}")
    ens = psi0()
    t0 = time.perf_counter()
    for key in args.only.split(","):
        SECTIONS[key.strip()](args, ens)
    print(f"total {time.perf_counter() - t0:.1f} s")
    if args.json:
        args.json.write_text(json.dumps(RESULTS, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
