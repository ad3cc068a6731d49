"""ψ0 checkpoints: flora's safetensors format, the paper authors' ``.pt`` files, and the D_orig dataset.

A flora checkpoint is a directory::

    DIR/ensemble.safetensors   members.{m}.{j}.weight|bias, float32 (the un-adapted ensemble's state-dict keys)
    DIR/d_orig.npz             optional: the original-reward preferences co-training needs (the reference keeps none)
    DIR/manifest.json          format, env, dims, architecture, provenance, sha256 of the files above

Writes are atomic (temp file + ``os.replace``) and the manifest is written last, so a directory with a
manifest is complete. Loading is strict (the reference's ``strict=False`` hid mismatches; docs/reference-notes.md,
'Pretrained checkpoints'): every missing or unexpected key and every shape mismatch is a
:class:`~flora.errors.DataError`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from flora.bounds import INPUT_BOUND, check_array, check_segments
from flora.cache import file_sha256
from flora.errors import DataError
from flora.files import atomic_write
from flora.rewards.identity import BUNDLED_PSI0, bundled_dir, resolve_psi0  # noqa: F401  (loaders' API)
from flora.rewards.nets import RewardEnsemble
from flora.types import PairBatch, Preferences, SegmentBatch

FORMAT = "flora-reward-ensemble"
FORMAT_VERSION = 1
TENSORS, MANIFEST, D_ORIG = "ensemble.safetensors", "manifest.json", "d_orig.npz"
REFERENCE_GLOB = "*_reward_model_*.pt"
_SEGMENT_FIELDS = ("obs", "act", "original", "style", "episode", "start")


# ---------------------------------------------------------------------------------------------- helpers

_sha256 = file_sha256


def _json_default(obj: Any) -> Any:
    """Provenance may carry numpy scalars/arrays (bank metadata): write them as plain JSON values."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"provenance value of type {type(obj).__name__} is not JSON serialisable")


def load_state_strict(ensemble: RewardEnsemble, state: Mapping[str, Any], source: str) -> None:
    """Copy ψ0 weights ``state`` (tensors or arrays under ``members.{m}.{j}.*`` keys) into ``ensemble``.

    Works through attached adapters (the base layers are written). Raises DataError naming ``source`` and the
    first offending key: missing, unexpected, or a shape mismatch with both shapes.
    """
    params = ensemble.psi0_parameters()
    missing = [k for k in params if k not in state]
    unexpected = [k for k in state if k not in params]
    if missing or unexpected:
        raise DataError(f"{source}: state does not match the reward ensemble: missing keys {missing}, "
                        f"unexpected keys {unexpected}")
    for key, p in params.items():
        shape = tuple(np.shape(state[key]))
        if shape != tuple(p.shape):
            raise DataError(f"{source}: key {key!r} has shape {shape} in the file but {tuple(p.shape)} in the model")
    with torch.no_grad():
        for key, p in params.items():
            p.copy_(torch.as_tensor(np.array(state[key]), dtype=p.dtype))  # a copy: Ray hands read-only arrays


# ---------------------------------------------------------------------------------------------- flora format

def save_ensemble(directory: str | Path, ensemble: RewardEnsemble, *, env: str, obs_dim: int, act_dim: int,
                  provenance: Mapping[str, Any] | None = None, d_orig: Preferences | None = None) -> Path:
    """Write ψ0 (the base weights; adapters are looked through, never saved here) to ``directory``.

    Returns the directory. ``d_orig`` (optional) is stored as ``d_orig.npz`` before the manifest.
    """
    from safetensors.torch import save as st_save  # local: keeps ``import flora.rewards`` light

    directory = Path(directory)
    if obs_dim + act_dim != ensemble.in_dim:
        raise DataError(f"{directory}: obs_dim {obs_dim} + act_dim {act_dim} != ensemble input width {ensemble.in_dim}")
    state = {k: v.contiguous() for k, v in ensemble.psi0_state_dict().items()}
    for k, v in state.items():  # a diverged fit is never written (and so never cached) as a ψ0
        if not torch.isfinite(v).all():
            raise DataError(f"{directory}: ψ0 weight {k} is not finite (training diverged); nothing was saved")
    blob = st_save(state, metadata={"format": FORMAT, "env": env})
    atomic_write(directory / TENSORS, lambda f: f.write(blob))
    manifest: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION, "env": env,
                                "obs_dim": int(obs_dim), "act_dim": int(act_dim), **ensemble.describe(),
                                "provenance": dict(provenance or {}), "sha256": {TENSORS: _sha256(directory / TENSORS)}}
    if d_orig is not None:
        save_preferences(directory / D_ORIG, d_orig)
        manifest["sha256"][D_ORIG] = _sha256(directory / D_ORIG)
    text = json.dumps(manifest, indent=2, sort_keys=True, default=_json_default).encode()
    atomic_write(directory / MANIFEST, lambda f: f.write(text))  # last: its presence marks a complete checkpoint
    return directory


def save_ensemble_state(directory: str | Path, state: Mapping[str, np.ndarray], *, env: str, obs_dim: int,
                        act_dim: int, reward_cfg: Any = None, provenance: Mapping[str, Any] | None = None,
                        d_orig: Preferences | None = None) -> Path:
    """:func:`save_ensemble` from ψ weights as numpy (a full adapter's ``RewardLearner.get_state()``).

    The architecture is read from the keys and shapes (``members.{m}.{j}.weight``); if ``reward_cfg`` (a
    RewardConfig) is given, its ensemble/hidden/layers must agree. The state is then loaded strictly.
    """
    weights = sorted((k for k in state if k.endswith(".weight")),
                     key=lambda k: tuple(int(t) for t in k.split(".")[1:3]))
    if not weights or not all(k.startswith("members.") for k in state):
        raise DataError(f"{directory}: not an ensemble state (keys {sorted(state)[:4]}...)")
    members = len({k.split(".")[1] for k in weights})
    first = [k for k in weights if k.startswith("members.0.")]
    hidden, in_dim = np.shape(state[first[0]])
    arch = {"ensemble": members, "hidden": int(hidden), "layers": len(first) - 1}
    if reward_cfg is not None:
        for name, value in arch.items():
            if getattr(reward_cfg, name) != value:
                raise DataError(f"{directory}: state has reward.{name}={value}, "
                                f"config says {getattr(reward_cfg, name)}")
    ens = RewardEnsemble(int(in_dim), members=members, hidden=arch["hidden"], layers=arch["layers"])
    load_state_strict(ens, state, str(directory))
    return save_ensemble(directory, ens, env=env, obs_dim=obs_dim, act_dim=act_dim, provenance=provenance,
                         d_orig=d_orig)


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The manifest of a flora checkpoint. Raises DataError naming the path if it is missing or unreadable."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise DataError(f"no flora checkpoint manifest at {path}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: unreadable manifest ({exc})") from None
    if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise DataError(f"{path}: format {manifest.get('format')!r} v{manifest.get('format_version')}, "
                        f"expected {FORMAT!r} v{FORMAT_VERSION}")
    return manifest


def load_ensemble(directory: str | Path, env: str | None = None) -> RewardEnsemble:
    """Load a flora checkpoint strictly. ``env`` (if given) must match the manifest's env."""
    from safetensors.torch import load as st_load

    directory = Path(directory)
    manifest = read_manifest(directory)
    if env is not None and manifest["env"] != env:
        raise DataError(f"{directory}: checkpoint is for env {manifest['env']!r}, but the trial's env is {env!r}")
    path = directory / TENSORS
    if not path.is_file():
        raise DataError(f"missing tensor file {path}")
    if _sha256(path) != manifest["sha256"][TENSORS]:
        raise DataError(f"{path}: sha256 does not match the manifest (file truncated or replaced)")
    try:
        state = st_load(path.read_bytes())
    except Exception as exc:  # safetensors raises its own error types
        raise DataError(f"{path}: unreadable safetensors file ({exc})") from None
    for k, v in state.items():
        check_array(str(path), f"weight {k}", v.numpy(), float("inf"))
    _check_claimed_shapes(manifest, state, path)
    ens = RewardEnsemble(manifest["in_dim"], manifest["members"], manifest["hidden"], manifest["layers"])
    load_state_strict(ens, state, str(path))
    return ens


def _check_claimed_shapes(manifest: Mapping[str, Any], state: Mapping[str, Any], path: Path) -> None:
    """The manifest's architecture against the tensors in the file, before the ensemble is built: the sha256
    covers the tensors, not the manifest, so an edited manifest (200 members of width 4000) would otherwise
    allocate that model first and only then fail load_state_strict."""
    from flora.rewards.nets import build_member

    arch: dict[str, Any] = {k: manifest.get(k) for k in ("in_dim", "members", "hidden", "layers")}
    if any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in arch.values()):
        raise DataError(f"{path}: the manifest's architecture {arch} is not four positive integers")
    if len(state) != 2 * arch["members"] * (arch["layers"] + 1):  # a weight and a bias per Linear
        raise DataError(f"{path}: the manifest claims {arch}, but the file holds {len(state)} tensors")
    with torch.device("meta"):  # shapes only: meta tensors have no storage (and draw no random numbers)
        net = build_member(arch["in_dim"], arch["hidden"], arch["layers"])
    member = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    for m in range(arch["members"]):
        for key, shape in member.items():
            got = state.get(f"members.{m}.{key}")
            if got is None or tuple(got.shape) != shape:
                raise DataError(f"{path}: the manifest claims {arch}, but members.{m}.{key} is "
                                f"{'missing' if got is None else tuple(got.shape)} in the file, not {shape}")


def load_d_orig(directory: str | Path) -> Preferences | None:
    """The checkpoint's D_orig, or None if there is none.

    Checked against the manifest's sha256 when the manifest records one (``save_ensemble(d_orig=...)``); a
    d_orig.npz written next to the checkpoint afterwards (``save_preferences``) is read unchecked.
    """
    directory = Path(directory)
    digest = read_manifest(directory)["sha256"].get(D_ORIG)
    if digest is None:
        return load_preferences(directory / D_ORIG) if (directory / D_ORIG).is_file() else None
    if not (directory / D_ORIG).is_file() or _sha256(directory / D_ORIG) != digest:
        raise DataError(f"{directory / D_ORIG}: missing or does not match the manifest's sha256")
    return load_preferences(directory / D_ORIG)


# ---------------------------------------------------------------------------------------------- preferences

def save_preferences(path: str | Path, prefs: Preferences) -> Path:
    """Atomically write ``prefs`` (both halves' arrays + labels) to ``path`` (a ``.npz``; a dir gets d_orig.npz)."""
    path = Path(path)
    if path.is_dir():
        path = path / D_ORIG
    arrays = {f"{half}_{f}": getattr(getattr(prefs.pairs, half), f)
              for half in ("first", "second") for f in _SEGMENT_FIELDS}
    arrays["label"] = prefs.label
    atomic_write(path, lambda f: np.savez(f, **arrays))
    return path


def load_preferences(path: str | Path) -> Preferences:
    """Read a file written by :func:`save_preferences` (a dir means its d_orig.npz). DataError names the path."""
    path = Path(path)
    if path.is_dir():
        path = path / D_ORIG
    if not path.is_file():
        raise DataError(f"no preference file at {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: unreadable preference file ({exc})") from None
    need = [f"{h}_{f}" for h in ("first", "second") for f in _SEGMENT_FIELDS] + ["label"]
    missing = [k for k in need if k not in data]
    if missing:
        raise DataError(f"{path}: missing arrays {missing}")
    check_segments(str(path), {k: data[k] for k in need if k.endswith(("_obs", "_act", "_original", "_style"))})
    label = data["label"]
    if not np.issubdtype(label.dtype, np.number) or not np.all((label >= 0) & (label <= 1)):  # NaN fails too
        raise DataError(f"{path}: labels must be numbers in [0, 1] (preference probabilities)")
    halves = [SegmentBatch(*(data[f"{h}_{f}"] for f in _SEGMENT_FIELDS)) for h in ("first", "second")]
    try:
        return Preferences(PairBatch(*halves), data["label"].astype(np.float32))
    except ValueError as exc:
        raise DataError(f"{path}: inconsistent arrays ({exc})") from None


# ---------------------------------------------------------------------------------------------- reference files

def _reference_files(directory: Path) -> list[Path]:
    """``*_reward_model_{i}.pt`` sorted by member index i."""
    def index(p: Path) -> int:
        try:
            return int(p.stem.rsplit("_", 1)[1])
        except ValueError:
            raise DataError(f"{p}: cannot read the member index from the file name") from None

    return sorted(directory.glob(REFERENCE_GLOB), key=index)


def import_reference(directory: str | Path, env: str = "walker-walk", obs_dim: int = 24,
                     act_dim: int = 6) -> RewardEnsemble:
    """Load the paper authors' plain state dicts ``*_reward_model_{i}.pt`` strictly (their format:
    docs/reference-notes.md, 'Pretrained checkpoints').

    The architecture is rebuilt from the shapes of member 0 (layers = #Linears − 1, hidden = rows of 0.weight),
    checked against ``obs_dim + act_dim``; every member must then load with exactly the same keys and shapes.
    ``env`` is only used in error messages (the files do not record it).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise DataError(f"no reference checkpoint folder at {directory}")
    files = _reference_files(directory)
    if not files:
        raise DataError(f"{directory}: no {REFERENCE_GLOB} files")
    states = []
    for p in files:
        try:
            states.append(torch.load(p, map_location="cpu", weights_only=True))  # legacy (pre-1.6) format loads too
        except Exception as exc:
            raise DataError(f"{p}: not a torch state dict ({exc})") from None
    first = states[0]
    if "0.weight" not in first:
        raise DataError(f"{files[0]}: missing key '0.weight' (keys: {sorted(first)})")
    hidden, in_dim = (int(s) for s in first["0.weight"].shape)
    if in_dim != obs_dim + act_dim:
        raise DataError(f"{files[0]}: input width {in_dim} does not match {env} obs_dim {obs_dim} + act_dim {act_dim}"
                        f" = {obs_dim + act_dim}")
    layers = sum(1 for k in first if k.endswith(".weight")) - 1
    ens = RewardEnsemble(in_dim, members=len(files), hidden=hidden, layers=max(layers, 1))
    for m, (p, state) in enumerate(zip(files, states)):  # per file, so errors name the member's file
        want = {k: tuple(v.shape) for k, v in ens.members[m].state_dict().items()}
        missing, unexpected = sorted(want.keys() - state.keys()), sorted(state.keys() - want.keys())
        if missing or unexpected:
            raise DataError(f"{p}: missing keys {missing}, unexpected keys {unexpected}")
        for k, shape in want.items():
            if tuple(state[k].shape) != shape:
                raise DataError(f"{p}: key {k!r} has shape {tuple(state[k].shape)} in the file but {shape} "
                                "in the model")
    load_state_strict(ens, {f"members.{m}.{k}": v for m, s in enumerate(states) for k, v in s.items()}, str(directory))
    return ens


def load_psi0(path: str | Path, env: str | None = None) -> RewardEnsemble:
    """ψ0 from a bundled name (:data:`BUNDLED_PSI0`), a flora checkpoint dir (has manifest.json) or a folder of
    reference ``.pt`` files.

    For a reference folder the env defaults to walker-walk (the only one the authors ship) and its sizes come
    from the task table.
    """
    path = resolve_psi0(path)
    if (path / MANIFEST).is_file():
        return load_ensemble(path, env=env)
    if path.is_dir() and _reference_files(path):
        from flora.envs import registry  # the task table only; no simulator is imported

        spec = registry.spec(env or "walker-walk")
        return import_reference(path, env=spec.name, obs_dim=spec.obs_dim, act_dim=spec.act_dim)
    raise DataError(f"{path}: neither a flora checkpoint ({MANIFEST}) nor a folder of {REFERENCE_GLOB} files")


# ---------------------------------------------------------------------------------------------- CLI helper

def cli_score(psi0_dir: str | Path, input_npy: str | Path, out_npy: str | Path) -> int:
    """``flora score``: rows obs‖action from ``input_npy`` -> ensemble-mean reward (N,) float32 in ``out_npy``.

    Returns the exit code (0). A row-width mismatch raises DataError naming the file and both widths.
    """
    ens = load_psi0(psi0_dir)
    input_npy = Path(input_npy)
    if not input_npy.is_file():
        raise DataError(f"no input file at {input_npy}")
    try:
        rows = np.load(input_npy, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DataError(f"{input_npy}: unreadable .npy file ({exc})") from None
    if rows.ndim != 2 or rows.shape[1] != ens.in_dim:
        width = rows.shape[-1] if rows.ndim else 0
        raise DataError(f"{input_npy}: rows have width {width} (shape {rows.shape}), but the reward model expects "
                        f"width {ens.in_dim} (obs‖action)")
    if not np.issubdtype(rows.dtype, np.number):
        raise DataError(f"{input_npy}: rows are {rows.dtype}, not numbers")
    check_array(str(input_npy), "rows", rows.astype(np.float64, copy=False), INPUT_BOUND)  # NaN in, NaN out
    scores = ens.predict(rows.astype(np.float32, copy=False))
    atomic_write(Path(out_npy), lambda f: np.save(f, scores))
    return 0
