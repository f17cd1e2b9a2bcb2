"""An empty MLflow SQLite store, created once per test session and copied where a test needs a
fresh one (creating the tables takes seconds)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

_TEMPLATE: Path | None = None


def fresh_store(directory: Path) -> Path:
    """Copy an empty, migrated ``mlflow.db`` into ``directory``; returns its path."""
    global _TEMPLATE
    if _TEMPLATE is None:
        from mlflow.tracking import MlflowClient

        path = Path(tempfile.mkdtemp(prefix="lapla-mlflow-template-")) / "mlflow.db"
        MlflowClient(f"sqlite:///{path}").search_experiments()  # creates and migrates the tables
        _TEMPLATE = path
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    return Path(shutil.copy(_TEMPLATE, directory / "mlflow.db"))
