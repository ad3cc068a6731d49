"""Deterministic seed derivation: randomness is injected, never global, so runs replay exactly.

Every component gets its own stream derived from the trial's base seed and a path of keys, e.g.
``make_rng(seed, "oracle")`` or ``child_seed(seed, "env", worker_index)``. Derivation hashes a canonical encoding of
(base, *keys) with BLAKE2b, so it is identical across processes, machines and Python runs; Python's ``hash()`` is
salted per process (PYTHONHASHSEED) and must never be used for this.

Keys are typed: ``child_seed(0, 1)`` and ``child_seed(0, "1")`` differ, and so do ``(0, "a", "b")`` and
``(0, "ab")``.
"""

from __future__ import annotations

import hashlib
import numbers

import numpy as np

_SEED_BITS = 32  # child_seed range: accepted by every seeding API in the stack (np RandomState, dm_control, torch)


def _encode(base: int, keys: tuple[int | str, ...]) -> bytes:
    parts = []
    for k in (base, *keys):
        if isinstance(k, (bool, np.bool_)):
            raise TypeError(f"seed keys must be int or str, got bool {k!r}")
        if isinstance(k, numbers.Integral):
            parts.append(f"i{int(k)}")
        elif isinstance(k, str):
            parts.append(f"s{len(k)}:{k}")  # length prefix: no separator ambiguity
        else:
            raise TypeError(f"seed keys must be int or str, got {type(k).__name__} {k!r}")
    return "\x1f".join(parts).encode("utf-8")


def _digest(base: int, keys: tuple[int | str, ...]) -> bytes:
    if not isinstance(base, numbers.Integral) or isinstance(base, (bool, np.bool_)):
        raise TypeError(f"base seed must be an int, got {type(base).__name__} {base!r}")
    return hashlib.blake2b(_encode(base, keys), digest_size=16, person=b"flora-seed").digest()


def child_seed(base: int, *keys: int | str) -> int:
    """A seed in [0, 2**32) derived from ``base`` and ``keys``; stable across processes and runs.

    32 bits so it can be handed to any library (``np.random.RandomState`` and dm_control's ``random=`` reject
    larger values). Use :func:`make_rng` for numpy streams: it keeps the full 128-bit hash.
    """
    return int.from_bytes(_digest(base, keys)[:4], "little")


def make_rng(base: int, *keys: int | str) -> np.random.Generator:
    """A numpy Generator for (base, *keys), seeded with the full 128-bit hash via SeedSequence.

    Not the same stream as ``np.random.default_rng(child_seed(base, *keys))``; both are deterministic.
    """
    return np.random.default_rng(np.random.SeedSequence(int.from_bytes(_digest(base, keys), "little")))


class Streams:
    """The random streams of one role instance: every draw is keyed by (base seed, role, *keys).

    Roles that may run with equal base seeds — ψ0 pretraining (seeded by ``bank.seed``) and a trial (seeded by
    ``seed``), both 0 by default — take different ``role`` names, so no stream of one ever equals a stream of
    the other, whatever the two seeds are: the teachers' mistake draws, the reward nets' initial weights, the
    agent's init and its random actions all differ.
    """

    __slots__ = ("base", "role")

    def __init__(self, base: int, role: str):
        if not isinstance(role, str) or not role:
            raise TypeError(f"role must be a non-empty str, got {role!r}")
        _digest(base, (role,))  # type-checks base
        self.base, self.role = int(base), role

    def seed(self, *keys: int | str) -> int:
        """:func:`child_seed` of (base, role, *keys)."""
        return child_seed(self.base, self.role, *keys)

    def rng(self, *keys: int | str) -> np.random.Generator:
        """:func:`make_rng` of (base, role, *keys)."""
        return make_rng(self.base, self.role, *keys)

    def __repr__(self) -> str:
        return f"Streams({self.base}, {self.role!r})"
