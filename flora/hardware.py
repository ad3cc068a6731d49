"""What this machine's hardware does fast, so configs can ask for speed without paying for emulation.

``bf16: true`` in a config (``reward.bf16``, ``agent.bf16``) means "use bfloat16 matmuls where the CPU has them".
On CPUs with AMX or AVX-512 BF16 units, bf16 autocast is 2-3x faster than fp32 for flora's small MLPs
(bench/reward.py, bench/agent.py). On CPUs without them (an AVX2-only AMD EPYC, for one) PyTorch emulates
bfloat16 and the same matmuls run about 14x *slower* than fp32 (measured: 10,000 x 30 -> 128 -> 128, one thread,
0.38 s vs 0.028 s). There the request falls back to fp32, which also makes results on such machines fp32-exact.
``FLORA_BF16=force`` keeps bf16 regardless (to reproduce a bf16 run bit for bit elsewhere); ``FLORA_BF16=off``
disables it everywhere.
"""

from __future__ import annotations

import contextlib
import functools
import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch


@functools.cache
def cpu_has_fast_bf16() -> bool:
    """True when the CPU multiplies bfloat16 in hardware (Intel AMX tiles or AVX-512 BF16)."""
    import torch

    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    found = [getattr(torch.cpu, name, None) for name in checks]
    if any(f is not None for f in found):
        return any(bool(f()) for f in found if f is not None)
    try:  # older torch: read the kernel's view of the CPU flags
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def _bf16_override() -> str:
    """``FLORA_BF16``: auto (the default), force or off."""
    return os.environ.get("FLORA_BF16", "auto").strip().lower()


def use_bf16(requested: bool) -> bool:
    """Whether a component that ``requested`` bf16 should run it on this machine (see the module docstring)."""
    mode = _bf16_override()
    if mode == "off":
        return False
    if mode == "force":
        return bool(requested)
    return bool(requested) and cpu_has_fast_bf16()


# ------------------------------------------------------------------------------------------------ threads
def resolve_threads(requested: int) -> int:
    """torch intra-op threads for ``resources.learner_threads``: a count as given; 0 (auto) is
    ``$OMP_NUM_THREADS`` where it is set (Ray sets it in every actor to the CPUs the actor reserved, at least 1),
    else every CPU this process may run on. Resolved in the process that computes, like the device.

    Why auto is safe as the reward learner's default: its matmuls split their rows, never their reductions, across
    threads, so an offline trial on 1 and on 2 threads is bitwise the same (tests/unit/test_threads.py), and the
    count only changes the wall time (a walker trial about 1.6x faster on 2 cores than on 1, bench/reward.py (e)).
    SAC's batch reductions do split, so an online trial takes one thread unless told otherwise
    (:mod:`flora.online.trial`).
    """
    n = int(requested)
    if n > 0:
        return n
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def set_threads(requested: int) -> int:
    """``torch.set_num_threads`` (process-wide) with :func:`resolve_threads`'s count; returns the count."""
    import torch

    n = resolve_threads(requested)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


# ------------------------------------------------------------------------------------------------ devices
DEVICES = ("auto", "cpu", "cuda")


def resolve_device(requested: str) -> torch.device:
    """The torch device a computing role uses for ``resources.device``.

    ``cpu`` is always the CPU; ``cuda`` is the first CUDA device this process sees (under Ray, the GPUs the role
    reserved: Ray sets CUDA_VISIBLE_DEVICES per actor, to none when it reserved none) and an error naming the key
    when it sees none; ``auto`` is ``cuda`` when one is visible, else ``cpu``. On a machine without CUDA every
    choice but ``cuda`` is the CPU, so CPU results are bitwise what they were before devices existed.
    """
    import torch

    from flora.errors import ConfigError

    if requested not in DEVICES:
        raise ConfigError("resources.device", f"must be one of {list(DEVICES)}, got {requested!r}")
    visible = torch.cuda.is_available()
    if requested == "cuda" and not visible:
        raise ConfigError("resources.device", "cuda was asked for, but this process sees no CUDA device (under Ray, "
                                              "give the role GPUs: resources.learner_gpus / coordinator_gpus > 0)")
    return torch.device("cuda" if requested == "cuda" or (requested == "auto" and visible) else "cpu")


def bf16_on(device: torch.device, requested: bool) -> bool:
    """Whether bf16 autocast runs on ``device``: on a GPU when the card multiplies bf16 (Ampere and later), on
    the CPU by :func:`use_bf16`'s rule."""
    if device.type == "cuda":
        import torch

        return bool(requested) and _bf16_override() != "off" and torch.cuda.is_bf16_supported()
    return use_bf16(requested)


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager:
    """bf16 autocast on ``device`` when ``enabled`` (already resolved by :func:`bf16_on`), else a no-op."""
    import torch

    return torch.autocast(device.type, dtype=torch.bfloat16) if enabled else contextlib.nullcontext()
