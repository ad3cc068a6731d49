"""Checkpoints of an online run (issue #6, item 6; the reference saves only at the end, algorithms.md §9.15).

A checkpoint is one directory ``RUN_DIR/checkpoint`` holding

* ``meta.json``   step, episode, feedback rounds done, labels used, the trial config, RNG states and
                  the evaluation curve so far;
* ``agent.pt``    SAC networks, optimisers and generator (:meth:`flora.agents.sac.SAC.state_dict`);
* ``adapter.npz`` the reward learner's adapter weights; ``preferences.npz`` every label trained on;
* ``buffer.pt``   the replay buffer (optional: ``online.checkpoint_buffer``).

It is written to a sibling temp directory and swapped in with renames, so a crash while saving leaves
the previous checkpoint intact (nothing half-written; what finished stays finished).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flora.config import flatten
from flora.errors import ConfigError, DataError

CKPT = "checkpoint"
# Keys a resumed run may change: how long it runs and how often it evaluates or saves.
RESUMABLE_CHANGES = ("online.steps", "online.eval_every", "online.checkpoint_every", "online.eval_episodes")


def save(run_dir: Path, meta: dict[str, Any], agent_state: dict, adapter: dict[str, np.ndarray] | None,
         prefs: Any, buffer_state: dict | None) -> Path:
    from flora.rewards.checkpoint import save_preferences

    run_dir.mkdir(parents=True, exist_ok=True)
    final = run_dir / CKPT
    tmp = run_dir / f".{CKPT}.{os.getpid()}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    torch.save(agent_state, tmp / "agent.pt")
    if adapter is not None:
        np.savez(tmp / "adapter.npz", **adapter)
    if prefs is not None and len(prefs):
        save_preferences(tmp / "preferences.npz", prefs)
    if buffer_state is not None:
        torch.save(buffer_state, tmp / "buffer.pt")
    (tmp / "meta.json").write_text(json.dumps(meta))
    old = run_dir / f".{CKPT}.old"
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    if old.exists():
        shutil.rmtree(old)
    return final


def load(run_dir: Path, config: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint of ``run_dir`` as a dict; its config must match ``config`` up to RESUMABLE_CHANGES.

    Raises:
      DataError: no checkpoint, or an unreadable one (names the file).
      ConfigError: ``config`` differs from the checkpointed run in a key that cannot change on resume.
    """
    from flora.rewards.checkpoint import load_preferences

    d = run_dir / CKPT
    meta_path = d / "meta.json"
    if not meta_path.exists():
        raise DataError(f"{run_dir}: no checkpoint to resume (expected {meta_path})")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{meta_path}: unreadable checkpoint ({exc})") from None
    saved, now = flatten(meta["config"]), flatten(config)
    for key in sorted(set(saved) | set(now)):
        if key in RESUMABLE_CHANGES:
            continue
        if saved.get(key) != now.get(key):
            raise ConfigError(key, f"the run in {run_dir} was started with {saved.get(key)!r}, now {now.get(key)!r}; "
                                   f"resume with the same config (only {', '.join(RESUMABLE_CHANGES)} may change)")
    try:
        out: dict[str, Any] = {"meta": meta, "agent": torch.load(d / "agent.pt", weights_only=False)}
        out["adapter"] = dict(np.load(d / "adapter.npz")) if (d / "adapter.npz").exists() else None
        out["preferences"] = load_preferences(d / "preferences.npz") if (d / "preferences.npz").exists() else None
        out["buffer"] = torch.load(d / "buffer.pt", weights_only=False) if (d / "buffer.pt").exists() else None
    except (OSError, RuntimeError, ValueError, KeyError) as exc:
        raise DataError(f"{d}: unreadable checkpoint ({exc})") from None
    return out
