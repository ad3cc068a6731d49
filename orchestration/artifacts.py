"""MLflow artifacts as ψ0: ``psi0.path: runs:/RUN_ID/reward/seed0`` (a sweep trial's adapted reward) resolved to a
folder on disk. Registered with flora's ψ0 resolver table (:func:`flora.rewards.identity.register_resolver`) by
:func:`install`, which the command line and the Ray trial hosts call; flora's core imports no MLflow."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from flora.errors import ConfigError, DataError
from flora.rewards.identity import ARTIFACT_SCHEMES, register_resolver


def download_artifact(uri: str) -> Path:
    """The artifact folder ``uri`` on disk: downloaded once into the flora cache (keyed by the URI and the tracking
    URI that resolves it, ``$MLFLOW_TRACKING_URI``), atomically, then checked by the caller like any folder."""
    from flora import cache
    from flora.files import build_dir

    try:
        import mlflow.artifacts
    except ModuleNotFoundError:
        raise ConfigError("psi0.path", f"{uri} is an MLflow artifact URI, which needs mlflow: "
                                       "pip install 'flora-rl[sweeps]'") from None
    tracking = os.environ.get("MLFLOW_TRACKING_URI", "")
    key = hashlib.sha256(f"{tracking}\n{uri}".encode()).hexdigest()[:24]
    target = cache.cache_root() / "mlflow-artifacts" / key

    def fetch(tmp: Path) -> None:
        try:
            mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(tmp))
        except Exception as exc:  # noqa: BLE001 - MLflow raises many kinds: one line naming the URI
            raise DataError(f"psi0.path: cannot download {uri} (tracking URI {tracking or 'the default'}): "
                            f"{str(exc).splitlines()[0][:300]}") from None

    if not target.is_dir():
        build_dir(target, fetch)  # a failed or interrupted download leaves nothing behind
    inner = list(target.iterdir())
    # download_artifacts puts the artifact folder itself inside dst_path
    return inner[0] if len(inner) == 1 and inner[0].is_dir() else target


def install() -> None:
    """Resolve every MLflow artifact scheme through :func:`download_artifact`."""
    for prefix in ARTIFACT_SCHEMES:
        register_resolver(prefix, download_artifact)
