"""What a person waits for on the labelling page: the two clips of a pair, rendered from a bank's qpos.

    python bench/clips.py [--runs 5] [--length 50]

Per run, a fresh clip cache: the first pair (the render env's start included) and a second pair, through
:class:`labelling.clips.ClipCache` (what `flora label serve` does), and as the baseline in the same run, the
frames alone (:func:`flora.envs.video.render_qpos`, no MP4 encoding): the ratio says what encoding and caching add.
Prints the median and range over runs. Offscreen: MUJOCO_GL=egl unless set.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported: it picks its GL backend once


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--length", type=int, default=50, help="steps per segment (query.segment)")
    args = ap.parse_args()

    from flora.envs.video import render_env, render_qpos
    from flora.preferences.bank import collect_bank
    from labelling.clips import ClipCache

    bank = collect_bank("walker-walk", 3000, "random", 0, progress=False)
    work = tempfile.mkdtemp(prefix="flora-bench-clips-")
    path = bank.save(os.path.join(work, "bank.npz"))
    digest, first, last = bank.content_hash(), int(bank.episode[0]), int(bank.episode[-1])
    L = args.length

    def pair(start: int) -> dict:
        return {"bank_path": str(path), "bank_hash": digest, "env": bank.env, "length": L,
                "first": {"episode": first, "start": start}, "second": {"episode": last, "start": start}}

    rows = []
    for k in range(args.runs):
        cache = ClipCache(tempfile.mkdtemp(dir=work))
        t0 = time.perf_counter()
        for side in ("first", "second"):
            cache.clip(pair(10 * k), side)
        t1 = time.perf_counter()
        for side in ("first", "second"):
            cache.clip(pair(100 + k), side)
        t2 = time.perf_counter()
        cache.clip(pair(100 + k), "first")  # cached: a file lookup
        t3 = time.perf_counter()
        cache.close()
        env = render_env(bank.env)
        rows_q = [bank.physics[bank.episode == e][200 + k:200 + k + L] for e in (first, last)]
        t4 = time.perf_counter()
        for q in rows_q:
            render_qpos(bank.env, q, env)
        t5 = time.perf_counter()
        env.close()
        rows.append((t1 - t0, t2 - t1, t3 - t2, t5 - t4))
        print(f"run {k}: first pair {t1 - t0:.2f} s, next pair {t2 - t1:.2f} s, cached clip {1e3 * (t3 - t2):.1f} ms; "
              f"frames only {t5 - t4:.2f} s (clip / frames {(t2 - t1) / (t5 - t4):.2f}x)", flush=True)

    def med(i: int) -> str:
        vals = [r[i] for r in rows]
        return f"{statistics.median(vals):.2f} s ({min(vals):.2f}-{max(vals):.2f})"

    ratios = [r[1] / r[3] for r in rows]
    print(f"{args.runs} runs, two {L}-step clips per pair: first pair {med(0)}, next pair {med(1)}, frames alone "
          f"{med(3)}; clip / frames median {statistics.median(ratios):.2f}x ({min(ratios):.2f}-{max(ratios):.2f}); "
          f"{2 * L / statistics.median(r[1] for r in rows):.0f} frames/s through the cache")


if __name__ == "__main__":
    main()
