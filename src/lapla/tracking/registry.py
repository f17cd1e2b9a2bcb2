"""The MLflow model registry: one version per distinct artifact, aliases for promotion."""

from __future__ import annotations

import json
import math
from pathlib import Path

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
            name,
            source=mlflow.get_artifact_uri(artifact_path),
            run_id=run.info.run_id,
            tags={"artifact_sha256": sha256, **(tags or {})},
        )
    client.set_registered_model_alias(name, alias, version.version)
    return version


# ------------------------------------------------------------------ lapla-planner: an MLflow pyfunc model

PLANNER_MODEL_FILE = Path(__file__).with_name("planner_model.py")
REQUIREMENTS = (
    "mlflow",
    "torch",
    "transformers",
    "peft",
    "lightning",
    "safetensors",
    "tokenizers",
    "vector-quantize-pytorch",
    "pydantic",
    "numpy",
    "pandas",
    "opencv-python-headless",
)


class RegistrationError(ValueError):
    """An evaluation file or the planner artifact is malformed (the message names the file and key)."""


def _load_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RegistrationError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise RegistrationError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def _number(path: Path, data: dict, *keys: str) -> float:
    node = data
    for key in keys:
        if not isinstance(node, dict) or key not in node:
            raise RegistrationError(f"{path}: missing {'.'.join(keys)}")
        node = node[key]
    if isinstance(node, bool) or not isinstance(node, (int, float)) or not math.isfinite(node):
        raise RegistrationError(f"{path}: {'.'.join(keys)} = {node!r} is not a finite number")
    return float(node)


def _run_id_beside(path: Path) -> str | None:
    record = _load_json(path.parent / "mlflow_run.json")
    return record.get("run_id") if record else None


def read_eval_open(path: str | Path, variant: str) -> dict | None:
    """The open-loop evaluation of the planner's own plan (row ``LaPla <variant> (N=1 plan)``):
    ``{"planner_digest", "metrics": {"open_loop/uniad/l2_3s": ..., ...}, "run_id"}``, or None when
    the file does not exist."""
    from lapla.eval.open_loop import flatten_metrics

    path = Path(path)
    data = _load_json(path)
    if data is None:
        return None
    digest = (data.get("planner") or {}).get("digest")
    if not digest:
        raise RegistrationError(f"{path}: missing planner.digest (the scored planner's artifact digest)")
    from lapla.vla.policies import policy  # here: the freeze stage imports this module too

    label = policy(variant).open_loop_row()
    rows = data.get("rows") or {}
    if label not in rows:
        raise RegistrationError(f"{path}: no row {label!r} (rows: {sorted(rows)})")
    _number(path, data, "rows", label, "uniad", "l2_3s")
    metrics = {k: v for k, v in flatten_metrics(rows[label], prefix="open_loop").items() if "/per_step/" not in k}
    return {"planner_digest": digest, "metrics": metrics, "run_id": _run_id_beside(path)}


def read_eval_closed(path: str | Path) -> dict | None:
    """The closed-loop evaluation: ``{"planner_digest", "metrics": {"closed_loop/success_rate": %,
    ...}, "run_id"}``, or None when the file does not exist."""
    path = Path(path)
    data = _load_json(path)
    if data is None:
        return None
    if not data.get("planner_digest"):
        raise RegistrationError(f"{path}: missing planner_digest (the scored planner's artifact digest)")
    for key in ("success_rate", "fault_collision_rate"):
        _number(path, data, "closed_loop", key)
    metrics = {
        f"closed_loop/{k}": float(v)
        for k, v in data["closed_loop"].items()
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    }
    if isinstance(data.get("scenarios"), int):
        metrics["closed_loop/scenarios"] = float(data["scenarios"])
    return {"planner_digest": data["planner_digest"], "metrics": metrics, "run_id": _run_id_beside(path)}


def planner_signature():
    from mlflow.models import ModelSignature
    from mlflow.types.schema import Array, ColSpec, DataType, Schema

    inputs = Schema(
        [
            ColSpec(Array(DataType.string), "images"),
            ColSpec(Array(Array(DataType.double)), "ego_history"),
            ColSpec(DataType.string, "command"),
            ColSpec(Array(DataType.boolean), "history_valid", required=False),
            ColSpec(Array(Array(DataType.double)), "route", required=False),
        ]
    )
    outputs = Schema(
        [ColSpec(Array(Array(DataType.double)), "plan"), ColSpec(Array(Array(Array(DataType.double))), "candidates")]
    )
    return ModelSignature(inputs, outputs)


def input_example(planner_dir: str | Path):
    """One observation in the planner's layout: flat grey views, a straight 5 m/s history."""
    import base64

    import numpy as np
    import pandas as pd

    from lapla.data.images import encode_png
    from lapla.data.route import ROUTE_POINTS

    layout = json.loads((Path(planner_dir) / "config.json").read_text())["layout"]
    n = (layout["history_frames"] + 1) * len(layout["cameras"])
    png = encode_png(np.full((layout["image_height"], layout["image_width"], 3), 128, np.uint8))
    steps = layout["history_steps"]
    history = [[-5.0 * layout["dt"] * (steps - i), 0.0, 0.0] for i in range(steps + 1)]
    route = [[5.0 * (i + 1), 0.0] for i in range(ROUTE_POINTS)]
    return pd.DataFrame(
        [
            {
                "images": [base64.b64encode(png).decode()] * n,
                "ego_history": history,
                "command": "straight",
                "route": route,
            }
        ]
    )


def pip_requirements() -> list[str]:
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for name in REQUIREMENTS:
        try:
            out.append(f"{name}=={version(name)}")
        except PackageNotFoundError:
            continue
    return out


HEADLINE = (
    ("closed_loop/success_rate", "closed-loop SR", "%"),
    ("closed_loop/fault_collision_rate", "FC", "%"),
    ("closed_loop/offroad_rate", "OR", "%"),
    ("closed_loop/route_completion", "RC", "%"),
    ("open_loop/uniad/l2_3s", "open-loop UniAD L2@3s", "m"),
)


def version_intro(variant: str, digest: str, tags: dict, metrics: dict) -> str:
    """The first paragraph of a version's description: what it is and its headline numbers (the
    promote stage adds its decisions below)."""
    numbers = ", ".join(f"{label} {metrics[k]:.2f} {unit}" for k, label, unit in HEADLINE if k in metrics)
    commit = tags.get("mlflow.source.git.commit", "")[:12] or "unknown"
    missing = [k for k in ("eval_open", "eval_closed") if tags.get(f"lapla.{k}") == "missing"]
    return (
        f"LaPla planner `{variant}`, artifact `{digest[:12]}`, commit `{commit}`: {numbers or 'no evaluation'}"
        + (f" (missing: {', '.join(missing)})" if missing else "")
        + ". Every evaluation metric is in the "
        "logged model's metrics."
    )


def version_record(digest: str, config: dict, evals: dict, lineage: dict | None, dvc_md5: str | None):
    """(version tags, logged-model tags, metrics) of a planner artifact and its evaluations (None:
    missing). The registration key hashes the artifact and what the evaluations scored, so the
    same registration twice reuses the version."""
    import hashlib

    metrics: dict[str, float] = {}
    tags = {
        "lapla.artifact_digest": digest,
        "lapla.prior_sha256": config["prior_sha256"],
        "lapla.variant": config["vla"]["variant"],
        "lapla.config_hash": config.get("config_hash", ""),
        "lapla.dvc_md5": dvc_md5 or "unknown",
        **(lineage or {}),
    }
    for kind, ev in evals.items():
        if ev is None:
            tags[f"lapla.{kind}"] = "missing"
            continue
        tags[f"lapla.{kind}"] = "present"
        tags[f"lapla.{kind}.planner_digest"] = ev["planner_digest"]
        if ev["run_id"]:
            tags[f"lapla.{kind}.run_id"] = ev["run_id"]
        metrics.update(ev["metrics"])
    model_tags = {k: tags.pop(k) for k in list(tags) if k.startswith("dvc.deps.")}  # the model's data lineage
    key_src = json.dumps(
        {"digest": digest, "evals": {k: v and {"d": v["planner_digest"], "m": v["metrics"]} for k, v in evals.items()}},
        sort_keys=True,
    )
    tags["lapla.registration_key"] = hashlib.sha256(key_src.encode()).hexdigest()
    return tags, model_tags, metrics


def register_planner(
    planner_dir: str | Path,
    eval_open: str | Path,
    eval_closed: str | Path,
    name: str = "lapla-planner",
    alias: str = "candidate",
    lineage: dict[str, str] | None = None,
    dvc_md5: str | None = None,
) -> dict:
    """Register the planner at ``planner_dir`` as a version of ``name`` (a pyfunc model whose
    artifact is the planner directory), point ``alias`` at it and return its record. Call inside
    the register stage's active run. Both evaluations' metrics (stable names,
    ``open_loop/uniad/l2_3s``, ``closed_loop/success_rate``) are the logged model's metrics (MLflow
    shows them on the logged model's page, which the version's page links as its source model; the
    promotion gate reads them there). The version's tags identify it and what the gate checks: the
    planner's ``lapla.artifact_digest``, variant, DVC md5, prior sha256, the artifact digests the
    evaluations scored, the commit and the runs; the md5 of every dep of the register stage
    (``dvc.deps.*``) are the logged model's tags. An evaluation file that does not exist is
    recorded as missing (``lapla.eval_<kind> = missing``; the gate refuses such a version); a
    registration with
    the same artifact and evaluations as an existing version reuses it."""
    from lapla.vla.planner import artifact_digest

    planner_dir = Path(planner_dir)
    digest = artifact_digest(planner_dir)
    config = json.loads((planner_dir / "config.json").read_text())
    variant = config["vla"]["variant"]
    evals = {"eval_open": read_eval_open(eval_open, variant), "eval_closed": read_eval_closed(eval_closed)}
    tags, model_tags, metrics = version_record(digest, config, evals, lineage, dvc_md5)
    client = MlflowClient()
    run = mlflow.active_run()
    if metrics:
        mlflow.log_metrics(metrics)
    existing = [
        v
        for v in client.search_model_versions(f"name='{name}'")
        if v.tags.get("lapla.registration_key") == tags["lapla.registration_key"]
    ]
    if existing:
        version = max(existing, key=lambda v: int(v.version))
        reused = True
    else:
        info = mlflow.pyfunc.log_model(
            name="planner",
            python_model=str(PLANNER_MODEL_FILE),
            artifacts={"planner": str(planner_dir)},
            signature=planner_signature(),
            input_example=input_example(planner_dir),
            pip_requirements=pip_requirements(),
            metadata={"lapla_artifact_digest": digest, "variant": variant},
        )
        if metrics:  # the version's metrics: shown on the logged model's page, the version's source model
            mlflow.log_metrics(metrics, model_id=info.model_id)
        if model_tags:
            client.set_logged_model_tags(info.model_id, model_tags)
        version = mlflow.register_model(info.model_uri, name, tags={**tags, "lapla.register_run_id": run.info.run_id})
        client.update_model_version(name, version.version, description=version_intro(variant, digest, tags, metrics))
        reused = False
    client.set_registered_model_alias(name, alias, version.version)
    return {
        "registered_model": name,
        "version": int(version.version),
        "alias": alias,
        "reused": reused,
        "artifact_digest": digest,
        "dvc_md5": tags["lapla.dvc_md5"],
        "prior_sha256": config["prior_sha256"],
        "variant": variant,
        "evaluations": {k: ("present" if v else "missing") for k, v in evals.items()},
        "metrics": metrics,
        "register_run_id": run.info.run_id,
    }
