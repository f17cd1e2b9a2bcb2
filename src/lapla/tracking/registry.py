"""The MLflow model registry: one version per distinct artifact, aliases for promotion."""

from __future__ import annotations

import mlflow
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient


def register_artifact(name: str, artifact_path: str, sha256: str, alias: str, tags: dict[str, str] | None = None):
    """Register ``artifact_path`` of the active run as a version of model ``name`` unless a
    version with the same ``artifact_sha256`` tag exists; point ``alias`` at it. Returns the
    model version."""
    client = MlflowClient()
    try:
        client.create_registered_model(name)
    except MlflowException as e:
        if "already exists" not in str(e).lower() and "RESOURCE_ALREADY_EXISTS" not in str(e):
            raise
    for version in client.search_model_versions(f"name='{name}'"):
        if version.tags.get("artifact_sha256") == sha256:
            break
    else:
        run = mlflow.active_run()
        version = client.create_model_version(
            name, source=mlflow.get_artifact_uri(artifact_path), run_id=run.info.run_id,
            tags={"artifact_sha256": sha256, **(tags or {})},
        )
    client.set_registered_model_alias(name, alias, version.version)
    return version
