"""Lineage of a stage's MLflow run, in DVC's own terms: the md5 of each dep and out, a hash of the
stage's params, and the data it read or wrote as MLflow datasets whose digest is the DVC md5.

DVC writes a stage's ``dvc.lock`` entry only after the stage's command exits, so

* at stage start, :func:`stage_lineage` hashes the deps with DVC's own hashing (``dvc.repo.Repo``,
  ``.dvcignore`` applied, the same ``<md5>.dir`` tree hashes) and reads the params the way DVC
  records them (params sha256 over the canonical JSON of ``{params file: {key: value}}``);
* at stage end (after ``mlflow_run.json`` is written), :meth:`StageLineage.outs` hashes the outs;
* the next stage of the same pipeline run (and ``register``) compares what each earlier child run
  recorded with the ``dvc.lock`` entry DVC then wrote, and tags ``lapla.lineage.dvc_lock`` with
  ``match`` or the differences (:func:`lock_mismatches`).

Tag names: ``dvc.deps.<path>``, ``dvc.outs.<path>`` (the md5 as in dvc.lock), ``lapla.params_sha256``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mlflow.data.dataset import Dataset
from mlflow.data.dataset_source import DatasetSource
from mlflow.data.dataset_source_registry import register_dataset_source

LOCK_FILE = "dvc.lock"
CODE_DIRS = ("src/", "pipeline/")  # deps under these (and *.py files) are code, not data


def params_sha256(params: dict) -> str:
    """sha256 over the canonical JSON of ``{params file: {key: value}}`` (dvc.lock's ``params``)."""
    return hashlib.sha256(json.dumps(params, sort_keys=True, separators=(",", ":"), default=str).encode()).hexdigest()


def is_data(path: str) -> bool:
    return not (path.endswith(".py") or path.startswith(CODE_DIRS))


# ------------------------------------------------------------------ MLflow datasets with a DVC md5 digest


class DVCDatasetSource(DatasetSource):
    """A path tracked by DVC at one md5 (and the git commit of the pipeline that saw it)."""

    def __init__(self, path: str, md5: str, rev: str | None = None):
        self.path, self.md5, self.rev = path, md5, rev

    @staticmethod
    def _get_source_type() -> str:
        return "dvc"

    def load(self, **kwargs):
        raise NotImplementedError("fetch the data with `dvc pull` / `dvc checkout` at the recorded revision")

    @staticmethod
    def _can_resolve(raw_source: Any) -> bool:
        return False

    @classmethod
    def _resolve(cls, raw_source: Any):
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "md5": self.md5, "rev": self.rev}

    @classmethod
    def from_dict(cls, source_dict: dict[str, Any]) -> DVCDatasetSource:
        return cls(source_dict["path"], source_dict["md5"], source_dict.get("rev"))


register_dataset_source(DVCDatasetSource)


class DVCDataset(Dataset):
    """A DVC-tracked dep or out as an MLflow dataset: name = its path, digest = its DVC md5."""

    def __init__(self, path: str, md5: str, rev: str | None = None):
        super().__init__(source=DVCDatasetSource(path, md5, rev), name=path, digest=md5)

    def _compute_digest(self) -> str:
        return self.source.md5

    def to_dict(self) -> dict[str, str]:
        return {**super().to_dict(), "profile": json.dumps({"dvc_md5": self.source.md5})}

    @property
    def profile(self):
        return {"dvc_md5": self.source.md5}

    @property
    def schema(self):
        return None


def dataset_inputs(hashes: dict[str, str], context: str, rev: str | None = None) -> list:
    """MLflow DatasetInputs for the data paths of ``hashes`` ({path: md5})."""
    from mlflow.entities import DatasetInput, InputTag
    from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT

    return [
        DatasetInput(DVCDataset(path, md5, rev)._to_mlflow_entity(), tags=[InputTag(MLFLOW_DATASET_CONTEXT, context)])
        for path, md5 in sorted(hashes.items())
        if is_data(path)
    ]


# ------------------------------------------------------------------ hashing with DVC


def _md5(item) -> str:
    """DVC's md5 of a dep or out as dvc.lock records it (``<md5>.dir`` for a directory)."""
    from dvc_data.hashfile.build import build

    _, _, obj = build(item.local_cache, item.fs_path, item.fs, item.hash_name, ignore=item.dvcignore, dry_run=True)
    return obj.hash_info.value


@dataclass
class StageLineage:
    addressing: str
    root: Path
    deps: dict[str, str]  # path -> md5
    params: dict[str, dict]  # params file -> {key: value}
    stages: list[str]  # every stage of the project, as DVC addresses them
    out_paths: list[str]
    cached_outs: list[str] = field(default_factory=list)  # outs DVC caches (data, models)
    _stage: Any = None
    _repo: Any = None

    @property
    def params_sha256(self) -> str:
        return params_sha256(self.params)

    def start_tags(self) -> dict[str, str]:
        tags = {f"dvc.deps.{p}": md5 for p, md5 in self.deps.items()}
        tags["lapla.params_sha256"] = self.params_sha256
        return tags

    def outs(self) -> dict[str, str]:
        """Hash the outs now (call after the stage wrote them); missing outs are left out."""
        return {item.def_path: _md5(item) for item in self._stage.outs if item.exists}

    def close(self) -> None:
        if self._repo is not None:
            self._repo.close()
            self._repo = None


def stage_lineage(addressing: str, root: str | Path | None = None) -> StageLineage | None:
    """The lineage of stage ``addressing`` (``extract``, ``eval_closed@lapla-0``) of the DVC project
    at ``root`` (default: the current directory), or None outside a DVC project or when the
    project has no such single stage."""
    root = Path(root or os.getcwd()).resolve()
    if not (root / ".dvc").is_dir() or not (root / "dvc.yaml").is_file():
        return None
    from dvc.exceptions import DvcException
    from dvc.repo import Repo

    repo = None
    try:
        repo = Repo(str(root))  # no lock taken: the `dvc repro` that runs this stage holds it
        found = list(repo.stage.collect(addressing))
        if len(found) != 1:
            repo.close()
            return None
        stage = found[0]
        deps, params = {}, {}
        for dep in stage.deps:
            if hasattr(dep, "read_params"):  # a ParamsDependency: the values, as dvc.lock records them
                params[dep.def_path] = dep.read_params()
            elif dep.exists:
                deps[dep.def_path] = _md5(dep)
        return StageLineage(
            addressing=stage.addressing,
            root=root,
            deps=deps,
            params=params,
            stages=[s.addressing for s in repo.index.stages],
            out_paths=[o.def_path for o in stage.outs],
            cached_outs=[o.def_path for o in stage.outs if o.use_cache],
            _stage=stage,
            _repo=repo,
        )
    except DvcException:
        if repo is not None:
            repo.close()
        return None


# ------------------------------------------------------------------ dvc.lock


def read_lock(root: str | Path | None = None) -> dict:
    path = Path(root or os.getcwd()) / LOCK_FILE
    if not path.is_file():
        return {}
    return (yaml.safe_load(path.read_text()) or {}).get("stages", {})


def lock_tags(entry: dict) -> dict[str, str]:
    """The lineage tags a run of a stage must carry for its dvc.lock ``entry``."""
    tags = {f"dvc.deps.{d['path']}": d["md5"] for d in entry.get("deps", []) if "md5" in d}
    tags.update({f"dvc.outs.{o['path']}": o["md5"] for o in entry.get("outs", []) if "md5" in o})
    tags["lapla.params_sha256"] = params_sha256(entry.get("params", {}))
    return tags


def lock_mismatches(run_tags: dict[str, str], entry: dict) -> list[str]:
    """Each lineage tag of ``entry`` the run lacks or records differently ("key: run X, dvc.lock Y")."""
    return [
        f"{key}: run {run_tags.get(key, 'missing')}, dvc.lock {value}"
        for key, value in sorted(lock_tags(entry).items())
        if run_tags.get(key) != value
    ]
