"""Checkpoints of an online run, so ``--resume`` continues it (the reference saves only at the end).

A checkpoint is one directory ``RUN_DIR/checkpoint`` holding

* ``meta.json``   step, episode, feedback rounds done, labels used, the trial config, RNG states and
                  the evaluation curve so far;
* ``agent.safetensors`` + ``agent.json``: SAC networks, optimisers and generator
  (:meth:`flora.agents.sac.SAC.state_dict`, stored by :mod:`flora.tree_io`);
* ``adapter.npz`` the reward learner's adapter weights; ``preferences.npz`` every label trained on;
* ``buffer.safetensors`` + ``buffer.json``: the replay buffer (optional: ``online.checkpoint_buffer``).

Nothing in it is a pickle, and nothing is unpickled on resume: a run directory from elsewhere is data, never code.

Devices: everything is stored from host copies (an agent on a GPU holds its weights and Adam moments there) and
:func:`load` returns host tensors and arrays; the agent's and buffer's ``load_state_dict`` put them back on the
trial's device. A checkpoint therefore does not depend on the device that wrote it.

It is written to a sibling temp directory and swapped in with renames, so a crash while saving leaves
the previous checkpoint intact (nothing half-written; what finished stays finished).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from flora.config import flatten
from flora.errors import ConfigError, DataError
from flora.tree_io import load_tree, save_tree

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
    save_tree(tmp / "agent", _on_host(agent_state))
    if adapter is not None:
        # dict[str, Any]: numpy's stub lets a **dict[str, ndarray] fill savez's allow_pickle: bool
        np.savez(tmp / "adapter.npz", **cast(dict[str, Any], adapter))
    if prefs is not None and len(prefs):
        save_preferences(tmp / "preferences.npz", prefs)
    if buffer_state is not None:
        save_tree(tmp / "buffer", _on_host(buffer_state))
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


def _on_host(tree: Any) -> Any:
    """``tree`` with every tensor on the CPU; host tensors pass as they are (``Tensor.cpu`` copies nothing)."""
    if isinstance(tree, torch.Tensor):
        return tree.detach().cpu()
    if isinstance(tree, dict):
        return {k: _on_host(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_on_host(v) for v in tree]
    if isinstance(tree, tuple):  # Adam's betas: tree_io keeps tuples apart from lists
        return tuple(_on_host(v) for v in tree)
    return tree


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
    pickles = sorted(p.name for p in d.iterdir() if p.suffix in (".pt", ".pth", ".pkl", ".pickle"))
    if pickles:
        raise DataError(f"{d}: holds pickle files {pickles}; flora checkpoints are safetensors + JSON and a pickle "
                        "is never loaded (it could run code). Start the run again with this flora.")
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
        out: dict[str, Any] = {"meta": meta, "agent": load_tree(d / "agent")}
        if (d / "adapter.npz").exists():
            with np.load(d / "adapter.npz", allow_pickle=False) as z:
                out["adapter"] = {k: z[k] for k in z.files}
            bad = [k for k, v in out["adapter"].items() if v.dtype.kind == "f" and not np.isfinite(v).all()]
            if bad:
                raise DataError(f"{d / 'adapter.npz'}: {bad[:3]} hold NaN or inf")
        else:
            out["adapter"] = None
        out["preferences"] = load_preferences(d / "preferences.npz") if (d / "preferences.npz").exists() else None
        out["buffer"] = load_tree(d / "buffer") if (d / "buffer.json").exists() else None
    except (OSError, RuntimeError, ValueError, KeyError) as exc:
        raise DataError(f"{d}: unreadable checkpoint ({exc})") from None
    return out
