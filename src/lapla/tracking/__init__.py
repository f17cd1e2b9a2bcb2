"""The one MLflow helper every stage uses: where to log, one run per stage, flat params.

Tracking URI: ``MLFLOW_TRACKING_URI`` when set (a team server or database), else
``base.tracking_uri`` from params.yaml. A relative SQLite path (the default
``sqlite:///mlflow.db``) is anchored at the project root, which is ``DVC_ROOT`` when DVC runs the
stage (``dvc exp run`` executes in a temporary copy but sets ``DVC_ROOT`` to the real repository)
or the current directory otherwise; artifacts of such a local store go to ``<root>/mlartifacts``.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
from collections.abc import Iterator, Mapping
from pathlib import Path

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("DO_NOT_TRACK", "true")

import mlflow  # noqa: E402

from lapla.io import atomic_file  # noqa: E402


def project_root() -> Path:
    return Path(os.environ.get("DVC_ROOT") or os.getcwd()).resolve()


def tracking_uri(configured: str) -> str:
    uri = os.environ.get("MLFLOW_TRACKING_URI") or configured
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri[len(prefix):].startswith("/"):
        uri = prefix + str(project_root() / uri[len(prefix):])
    return uri


def _is_local_store(uri: str) -> bool:
    return uri.startswith("sqlite:") or uri.startswith("file:") or "://" not in uri


def ensure_experiment(name: str, uri: str) -> str:
    """The id of experiment ``name``, created (with a project-local artifact root for a local
    store) when missing."""
    mlflow.set_tracking_uri(uri)
    exp = mlflow.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    location = (project_root() / "mlartifacts").as_uri() if _is_local_store(uri) else None
    return mlflow.create_experiment(name, artifact_location=location)


def flatten(params: Mapping, prefix: str = "") -> dict[str, str]:
    """Nested params -> {"extract.metadrive.train_maps": "12", "extract.cameras.0.name": ...}."""
    out: dict[str, str] = {}
    for key, value in params.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, path + "."))
        elif isinstance(value, (list, tuple)) and any(isinstance(v, Mapping) for v in value):
            for i, v in enumerate(value):
                out.update(flatten(v, f"{path}.{i}.") if isinstance(v, Mapping) else {f"{path}.{i}": str(v)})
        else:
            out[path] = str(value)
    return out


def git_tags() -> dict[str, str]:
    """Commit and dirty flag of the working tree, when it is a git checkout."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return {}
    return {"mlflow.source.git.commit": commit, "lapla.git_dirty": str(bool(dirty)).lower()}


@contextlib.contextmanager
def stage_run(stage: str, base, params: Mapping, record_dir: str | Path | None = None,
              run_name: str | None = None) -> Iterator[mlflow.ActiveRun]:
    """Open the MLflow run of one stage, log its params flat, and record the run in
    ``<record_dir>/mlflow_run.json`` (default ``reports/<stage>``) when the stage succeeds."""
    configured = os.environ.get("MLFLOW_TRACKING_URI") or base.tracking_uri  # before set_tracking_uri exports it
    uri = tracking_uri(base.tracking_uri)
    experiment_id = ensure_experiment(base.experiment, uri)
    tags = {"lapla.stage": stage, **git_tags()}
    for var in ("DVC_EXP_NAME", "DVC_EXP_BASELINE_REV"):
        if os.environ.get(var):
            tags[f"dvc.{var.lower()}"] = os.environ[var]
    with mlflow.start_run(experiment_id=experiment_id, run_name=run_name or stage, tags=tags) as run:
        flat = flatten(params)
        items = list(flat.items())
        for i in range(0, len(items), 100):  # the REST API takes at most 100 params a call
            mlflow.log_params(dict(items[i : i + 100]))
        yield run
    out = Path(record_dir or Path(base.reports_dir) / stage) / "mlflow_run.json"
    with atomic_file(out) as f:
        # the URI as configured (relative for the local store), not this machine's absolute path
        json.dump({"run_id": run.info.run_id, "experiment_id": experiment_id, "tracking_uri": configured}, f, indent=2)
