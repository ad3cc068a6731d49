"""What a ψ0 is - its task, input layout and architecture - read cheaply, and checked against a trial.

A ψ0 of the wrong task can have the right input width (every Meta-World task takes 39 + 4 inputs), and a
ψ0 of another width than ``reward.hidden`` would run while the logged config claims a different model. So a
named ψ0 (``psi0.path``) must agree with the trial on all of:

* env: the manifest's ``env`` (flora checkpoints) or :data:`BUNDLED_PSI0`'s (the ψ0s shipped with flora);
* input layout: (obs, action) widths, the manifest's ``obs_dim``/``act_dim`` against the task's;
* architecture: ``reward.ensemble``, ``reward.hidden``, ``reward.layers``.

A folder of reference ``*_reward_model_*.pt`` files that is not bundled records no env or layout: only its
input width and architecture (read from the tensors' shapes) can be checked. :func:`check_psi0` runs before
any work (the CLIs and both trial kinds call it first) and also loads the weights (sha256, finite values);
:func:`check_loaded` repeats the architecture check where a learner loads them, for callers that build
learners directly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, NamedTuple

from flora.cache import file_sha256
from flora.errors import ConfigError, DataError


class Bundled(NamedTuple):
    """A ψ0 that ships with flora. Its files (the authors' ``.pt``) record no env or layout, so its identity -
    task, (obs, action) widths, architecture - is recorded here, from its README, and checked on load."""

    env: str
    folder: str
    digests: dict[str, str]
    obs_dim: int
    act_dim: int
    ensemble: int
    hidden: int
    layers: int


# ψ0 checkpoints that ship inside the package, by name. Each file is checked against its sha256 before it is
# read, so a damaged install never yields a silently different reward. Provenance: the folder's README.md.
BUNDLED_PSI0: dict[str, Bundled] = {
    "authors/walker": Bundled("walker-walk", "authors-walker", {
        "walker_reward_model_0.pt": "380dd5510d5e45983b55cf28ed0a7b3c715e5acee7e9528030975f711a8b868e",
        "walker_reward_model_1.pt": "7c8180848211c592ad8db3c73e21d3a95730b5b7d23b9f73c83cf446e743e2aa",
        "walker_reward_model_2.pt": "3fee6af2a3caa60c4dd296f7f958966e3891563a2d4ea7f43f70677caa5f711f",
    }, obs_dim=24, act_dim=6, ensemble=3, hidden=256, layers=3),
}
_VERIFIED: set[str] = set()


def bundled_dir(name: str) -> Path:
    """The package folder of bundled ψ0 ``name`` (e.g. ``authors/walker``), its files checked by sha256.

    Raises DataError naming the file if one is missing or differs from the recorded digest.
    """
    folder, digests = BUNDLED_PSI0[name].folder, BUNDLED_PSI0[name].digests
    directory = Path(__file__).resolve().parents[1] / "data" / "psi0" / folder
    if name not in _VERIFIED:
        for fname, digest in digests.items():
            path = directory / fname
            if not path.is_file() or file_sha256(path) != digest:
                raise DataError(f"{path}: bundled ψ0 {name!r} is missing or does not match its sha256 {digest[:12]}…"
                                " (reinstall flora)")
        _VERIFIED.add(name)
    return directory


# Resolvers of ψ0 URIs by scheme prefix (``runs:/`` -> an MLflow artifact on disk). flora's core names none: the
# layers that know a store register theirs (orchestration.artifacts, installed by the CLI and the Ray trial hosts).
URI_RESOLVERS: dict[str, Callable[[str], Path]] = {}
ARTIFACT_SCHEMES = ("runs:/", "mlflow-artifacts:/", "models:/")


def register_resolver(prefix: str, resolve: Callable[[str], Path]) -> None:
    """``psi0.path`` values starting with ``prefix`` become ``resolve(path)``, a folder on disk."""
    URI_RESOLVERS[prefix] = resolve


def psi0_digest(directory: Path) -> str:
    """Content hash of a ψ0 folder's weight files (manifest and D_orig left out): what an adapted reward records
    as the ψ0 it was trained on."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted(p for p in directory.iterdir() if p.is_file() and p.name not in ("manifest.json", "d_orig.npz")):
        h.update(f"{f.name}:{file_sha256(f)}\n".encode())
    return h.hexdigest()


def resolve_psi0(path: str | Path, env: str | None = None) -> Path:
    """``psi0.path`` as a folder: a bundled name (``authors/walker``), an MLflow artifact URI (``runs:/...``,
    downloaded once) or a path on disk, which must exist.

    ``env`` (a canonical task name, optional) must be the bundled ψ0's task.
    """
    if str(path).startswith(ARTIFACT_SCHEMES):
        for prefix, resolve in URI_RESOLVERS.items():
            if str(path).startswith(prefix):
                return resolve(str(path))
        raise ConfigError("psi0.path", f"{path} is an MLflow artifact URI, which needs flora's MLflow integration "
                                       "(the flora command line and sweeps install it; pip install "
                                       "'flora-rl[sweeps]')")
    if str(path) in BUNDLED_PSI0:
        own = BUNDLED_PSI0[str(path)].env
        if env is not None and env != own:
            raise DataError(f"psi0.path: bundled ψ0 {str(path)!r} is a {own} reward, but the trial's env is {env}")
        return bundled_dir(str(path))
    p = Path(path)
    if not p.exists():
        names = ", ".join(sorted(BUNDLED_PSI0))
        raise DataError(f"psi0.path: {p} does not exist (bundled ψ0 names: {names})")
    return p



@dataclass(frozen=True)
class Psi0Identity:
    source: str  # where these facts come from, for error messages
    env: str | None  # None: the files do not say
    obs_dim: int | None
    act_dim: int | None
    in_dim: int
    ensemble: int
    hidden: int
    layers: int


def _manifest_identity(directory: Path) -> Psi0Identity:
    from flora.rewards.checkpoint import MANIFEST, read_manifest

    m = read_manifest(directory)
    source = f"its {MANIFEST}"
    try:
        ints = {k: int(m[k]) for k in ("obs_dim", "act_dim", "in_dim", "members", "hidden", "layers")}
        env = str(m["env"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{directory / MANIFEST}: missing or malformed field {exc}") from None
    return Psi0Identity(source, env, ints["obs_dim"], ints["act_dim"], ints["in_dim"], ints["members"],
                        ints["hidden"], ints["layers"])


def _reference_identity(directory: Path) -> Psi0Identity:
    """Shapes of the reference files' tensors (``torch.load(weights_only=True)``: tensors only)."""
    import torch

    from flora.rewards.checkpoint import REFERENCE_GLOB, _reference_files

    files = _reference_files(directory)
    try:
        state = torch.load(files[0], map_location="cpu", weights_only=True)
        hidden, in_dim = (int(x) for x in state["0.weight"].shape)
    except Exception as exc:  # torch raises its own unpickling errors
        raise DataError(f"{files[0]}: not a reference reward state dict ({exc})") from None
    layers = sum(1 for k in state if k.endswith(".weight")) - 1
    return Psi0Identity(f"the shapes in its {REFERENCE_GLOB} files", None, None, None, in_dim, len(files), hidden,
                        max(layers, 1))


def psi0_identity(path: str | Path) -> tuple[Path, Psi0Identity]:
    """(directory, identity) of a ψ0 named like ``psi0.path``: a bundled name, a flora checkpoint or a reference
    folder. Bundled files are checked against their sha256 first. Raises DataError naming the path."""
    from flora.rewards.checkpoint import MANIFEST, _reference_files

    directory = resolve_psi0(path)
    if str(path) in BUNDLED_PSI0:
        b = BUNDLED_PSI0[str(path)]
        return directory, Psi0Identity(f"bundled ψ0 {str(path)!r}", b.env, b.obs_dim, b.act_dim, b.obs_dim + b.act_dim,
                                       b.ensemble, b.hidden, b.layers)
    if (directory / MANIFEST).is_file():
        return directory, _manifest_identity(directory)
    if directory.is_dir() and _reference_files(directory):
        return directory, _reference_identity(directory)
    raise DataError(f"psi0.path: {directory} is neither a flora checkpoint ({MANIFEST}) nor a folder of reference "
                    "reward files")


def check_psi0(cfg: Any) -> Path | None:
    """Refuse a trial whose named ψ0 is another task's, layout's or architecture's; both values are named.
    Returns ψ0's directory, or None when the trial pretrains its own (``psi0.path`` "" or scratch)."""
    from flora.envs import registry
    from flora.online.pretrain import SCRATCH

    name = cfg.psi0.path
    if not name or name == SCRATCH:
        return None
    directory, ident = psi0_identity(name)
    spec = registry.spec(cfg.env.name)
    what = f"ψ0 {name} ({ident.source})"
    if ident.env is not None and ident.env != spec.name:
        raise ConfigError("psi0.path", f"{what} is a reward for env {ident.env!r}, but env.name is {spec.name!r}")
    if ident.obs_dim is not None and (ident.obs_dim, ident.act_dim) != (spec.obs_dim, spec.act_dim):
        raise ConfigError("psi0.path", f"{what} takes (obs, action) widths ({ident.obs_dim}, {ident.act_dim}), but "
                                       f"{spec.name} has ({spec.obs_dim}, {spec.act_dim})")
    if ident.in_dim != spec.obs_dim + spec.act_dim:
        raise ConfigError("psi0.path", f"{what} takes {ident.in_dim} inputs, but {spec.name} gives "
                                       f"{spec.obs_dim + spec.act_dim} (obs‖action)")
    for field, have in (("ensemble", ident.ensemble), ("hidden", ident.hidden), ("layers", ident.layers)):
        want = getattr(cfg.reward, field)
        if have != want:
            raise ConfigError(f"reward.{field}", f"{what} has {field} {have}, but reward.{field} is {want} "
                                                 f"(set reward.{field}={have} to adapt this ψ0)")
    from flora.rewards.checkpoint import load_psi0

    # the weights themselves (sha256, finite, strict shapes) before any work: a few MB, read in milliseconds
    check_loaded(str(directory), load_psi0(name, env=spec.name), spec.obs_dim + spec.act_dim, cfg.reward)
    return directory


def check_loaded(source: str, ensemble: Any, in_dim: int, reward: Any) -> None:
    """The loaded ψ0 ``ensemble`` must be the model the trial's config describes (DataError naming both)."""
    have = {"inputs": ensemble.in_dim, "reward.ensemble": ensemble.num_members, "reward.hidden": ensemble.hidden,
            "reward.layers": ensemble.layers}
    want = {"inputs": in_dim, "reward.ensemble": reward.ensemble, "reward.hidden": reward.hidden,
            "reward.layers": reward.layers}
    for key in have:
        if have[key] != want[key]:
            raise DataError(f"{source}: ψ0 has {key} {have[key]}, but the trial's config says {want[key]}")
