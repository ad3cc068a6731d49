"""One style's LoRA adapter on disk, bound to the ψ0 it was trained on.

A style adapter is a directory::

    DIR/adapter.safetensors   members.{m}.{j}.lora_A|lora_B, float32 (LoRAAdapter's ``adapter_state`` keys)
    DIR/manifest.json         format, name, style, rank, alpha, targets, env, ψ0's content hash, provenance,
                              sha256 of the tensor file

Several of them load into one :class:`~flora.rewards.adapters.library.AdapterLibrary` on that ψ0 and compose
by weight. An adapter learned on another ψ0 is meaningless on this one (its B A was fitted to ψ0's features), so
:func:`load_style_adapter` refuses any ψ0 whose content hash (:func:`flora.rewards.identity.psi0_digest`) is not
the one the manifest names. Files are untrusted: safetensors only, sha256 and finiteness checked, shapes checked
against the manifest's rank before anything is built. Writes are atomic, the manifest last.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

from flora.bounds import check_array
from flora.cache import file_sha256
from flora.errors import DataError
from flora.files import atomic_write

# The result key of a composition trial's trained adapters (flora.compose): a list of {"name", "style", "rank",
# "alpha", "targets", "env", "psi0_sha256", "provenance", "state": numpy arrays}. Like the adapted reward
# (flora.trial.REWARD_STATE) it crosses the trial's process boundary in the result and is stored as files by
# whoever receives it (a sweep: artifacts adapters/seed<k>/<style>), never as JSON.
STYLE_ADAPTERS = "style_adapters"
FORMAT = "flora-style-adapter"
FORMAT_VERSION = 1
TENSORS, MANIFEST = "adapter.safetensors", "manifest.json"


class StyleAdapter(NamedTuple):
    """A loaded adapter: its name and style, LoRA shape, and state (numpy, LoRAAdapter's keys)."""

    name: str
    style: str
    rank: int
    alpha: float
    targets: str
    state: dict[str, np.ndarray]
    manifest: dict[str, Any]


def save_style_adapter(directory: str | Path, state: Mapping[str, np.ndarray], *, name: str, style: str, rank: int,
                       alpha: float, targets: str, env: str, psi0_sha256: str,
                       provenance: Mapping[str, Any] | None = None) -> Path:
    """Write one adapter (``LoRAAdapter.adapter_state()`` / ``AdapterLibrary.adapter_state(name)``)."""
    from safetensors.numpy import save as st_save

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in state.items()}
    if not tensors or not all(k.endswith((".lora_A", ".lora_B")) for k in tensors):
        raise DataError(f"{directory}: not a LoRA adapter state (keys {sorted(tensors)[:4]})")
    for k, v in tensors.items():
        check_array(str(directory), f"adapter tensor {k}", v, float("inf"))  # a diverged fit is never written
    blob = st_save(tensors, metadata={"format": FORMAT, "name": name})
    atomic_write(directory / TENSORS, lambda f: f.write(blob))
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "name": name, "style": style, "rank": int(rank),
                "alpha": float(alpha), "targets": targets, "env": env, "psi0_sha256": psi0_sha256,
                "provenance": dict(provenance or {}), "sha256": {TENSORS: file_sha256(directory / TENSORS)}}
    text = json.dumps(manifest, indent=2, sort_keys=True, default=str).encode()
    atomic_write(directory / MANIFEST, lambda f: f.write(text))
    return directory


def load_style_adapter(directory: str | Path, psi0_sha256: str) -> StyleAdapter:
    """Load and check one adapter; ``psi0_sha256`` is the content hash of the ψ0 it is about to join.

    Raises DataError naming the file: no manifest, another format, a ψ0 other than ``psi0_sha256``, a tensor
    file whose sha256 differs, a non-finite value, or tensors whose shapes disagree with the manifest's rank.
    """
    from safetensors.numpy import load as st_load

    directory = Path(directory)
    path = directory / MANIFEST
    if not path.is_file():
        raise DataError(f"no style adapter manifest at {path}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or \
            manifest.get("format_version") != FORMAT_VERSION:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise DataError(f"{path}: format {got!r}, expected {FORMAT!r} v{FORMAT_VERSION}")
    if manifest.get("psi0_sha256") != psi0_sha256:
        raise DataError(f"{directory}: adapter {manifest.get('name')!r} was trained on ψ0 "
                        f"{str(manifest.get('psi0_sha256'))[:12]}…, not on this ψ0 ({psi0_sha256[:12]}…); an adapter "
                        "only means something on the ψ0 it was fitted to")
    rank, alpha = manifest.get("rank"), manifest.get("alpha")
    if isinstance(rank, bool) or not isinstance(rank, int) or rank < 1 or \
            not isinstance(alpha, (int, float)) or not np.isfinite(alpha) or alpha <= 0:
        raise DataError(f"{path}: rank {rank!r} / alpha {alpha!r} are not a positive integer and a positive number")
    tensor_path = directory / TENSORS
    if not tensor_path.is_file():
        raise DataError(f"missing tensor file {tensor_path}")
    if file_sha256(tensor_path) != (manifest.get("sha256") or {}).get(TENSORS):
        raise DataError(f"{tensor_path}: sha256 does not match the manifest (file truncated or replaced)")
    try:
        state = st_load(tensor_path.read_bytes())
    except Exception as exc:  # safetensors raises its own error types
        raise DataError(f"{tensor_path}: unreadable safetensors file ({exc})") from None
    for k, v in state.items():
        check_array(str(tensor_path), f"adapter tensor {k}", v, float("inf"))
        if not k.endswith((".lora_A", ".lora_B")):
            raise DataError(f"{tensor_path}: unexpected tensor {k!r} in a LoRA adapter")
        if v.ndim != 2 or (v.shape[0] if k.endswith(".lora_A") else v.shape[1]) != rank:
            raise DataError(f"{tensor_path}: {k} has shape {v.shape}, not rank {rank} as the manifest says")
    return StyleAdapter(str(manifest.get("name")), str(manifest.get("style")), int(rank), float(alpha),
                        str(manifest.get("targets", "hidden")), dict(state), manifest)


def save_style_adapters(directory: str | Path, result: Mapping[str, Any]) -> Path:
    """Every adapter of a composition trial's result (:data:`STYLE_ADAPTERS`) as ``directory/<style>`` (``+``
    and ``/`` of a style name become ``_``), each loadable with :func:`load_style_adapter`."""
    directory = Path(directory)
    for a in result.get(STYLE_ADAPTERS) or []:
        fields = {k: a[k] for k in ("name", "style", "rank", "alpha", "targets", "env", "psi0_sha256")}
        save_style_adapter(directory / a["name"].replace("/", "_").replace("+", "_"), a["state"],
                           provenance=a.get("provenance"), **fields)
    return directory
