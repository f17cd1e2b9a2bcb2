"""The one MLflow helper every stage uses: where to log, one run per stage (nested under one parent
run per pipeline execution), flat params, lineage tags from DVC, resilient training-loop logging.

Tracking URI: ``MLFLOW_TRACKING_URI`` when set (a team server or database), else
``base.tracking_uri`` from params.yaml. A relative SQLite path (the default
``sqlite:///mlflow.db``) is anchored at the project root, which is ``DVC_ROOT`` when DVC runs the
stage (``dvc exp run`` executes in a temporary copy but sets ``DVC_ROOT`` to the real repository)
or the current directory otherwise; artifacts of such a local store go to ``<root>/mlartifacts``.

See :func:`stage_run` for what each stage's run carries, :mod:`lapla.tracking.pipeline` for the
parent run, :mod:`lapla.tracking.lineage` for the DVC tags, :mod:`lapla.tracking.logger` for the
outage behaviour, :mod:`lapla.tracking.registry` and :mod:`lapla.tracking.promote` for the registry.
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
    if uri.startswith(prefix) and not uri[len(prefix) :].startswith("/"):
        uri = prefix + str(project_root() / uri[len(prefix) :])
    return uri


def _is_local_store(uri: str) -> bool:
    return uri.startswith("sqlite:") or uri.startswith("file:") or "://" not in uri


# MLflow 3's experiment kind: a model-training experiment opens on its runs table, not the GenAI overview.
EXPERIMENT_KIND, TRAINING = "mlflow.experimentKind", "custom_model_development"


def ensure_experiment(name: str, uri: str) -> str:
    """The id of experiment ``name``, created (with a project-local artifact root for a local
    store) when missing, and tagged a model-training experiment (``mlflow.experimentKind``)."""
    mlflow.set_tracking_uri(uri)
    exp = mlflow.get_experiment_by_name(name)
    if exp is None:
        location = (project_root() / "mlartifacts").as_uri() if _is_local_store(uri) else None
        experiment_id = mlflow.create_experiment(name, artifact_location=location, tags={EXPERIMENT_KIND: TRAINING})
        return experiment_id
    if exp.tags.get(EXPERIMENT_KIND) != TRAINING:  # MLflow 3's UI opens a training experiment on its runs
        mlflow.MlflowClient(uri).set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND, TRAINING)
    return exp.experiment_id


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


def pipeline_outputs(root: str | Path | None = None) -> set[str]:
    """``dvc.lock`` and every output it records: the files a running pipeline rewrites itself."""
    from lapla.tracking.lineage import read_lock

    outs = {"dvc.lock"}
    for entry in read_lock(root).values():
        outs.update(o["path"] for o in entry.get("outs", []) if "path" in o)
    return outs


def git_tags() -> dict[str, str]:
    """Commit and dirty flag of the working tree, when it is a git checkout. Dirty counts tracked
    files changed other than the pipeline's own outputs (``dvc.lock`` and the uncached reports DVC
    rewrites during a run): ``lapla.git_dirty_files`` names the first few."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        top = subprocess.run(
            ["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
            cwd=top,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return {}
    outs = pipeline_outputs(top)
    changed = [line[3:].split(" -> ")[-1].strip('"') for line in status.splitlines() if line.strip()]
    dirty = [p for p in changed if not any(p == o or p.startswith(o.rstrip("/") + "/") for o in outs)]
    tags = {"mlflow.source.git.commit": commit, "lapla.git_dirty": str(bool(dirty)).lower()}
    if dirty:
        tags["lapla.git_dirty_files"] = ", ".join(dirty[:10]) + (f" (+{len(dirty) - 10})" if len(dirty) > 10 else "")
    return tags


def dvc_env_tags() -> dict[str, str]:
    """``dvc.dvc_exp_name`` / ``dvc.dvc_exp_baseline_rev`` under ``dvc exp run``."""
    return {
        f"dvc.{var.lower()}": os.environ[var] for var in ("DVC_EXP_NAME", "DVC_EXP_BASELINE_REV") if os.environ.get(var)
    }


class TrackingUnavailable(RuntimeError):
    """The tracking server or database does not answer."""


def redact(uri: str) -> str:
    """``uri`` without a password (for messages and records)."""
    from urllib.parse import urlsplit, urlunsplit

    parts = urlsplit(uri)
    if parts.password:
        netloc = f"{parts.username}:***@{parts.hostname}" + (f":{parts.port}" if parts.port else "")
        return urlunsplit(parts._replace(netloc=netloc))
    return uri


def check_reachable(uri: str, timeout: float = 5.0) -> None:
    """Raise :class:`TrackingUnavailable` (naming ``uri``) when the tracking server (http/https)
    or database (postgresql/mysql/mssql) does not answer within ``timeout`` seconds. Any HTTP
    answer counts as reachable; a local SQLite or file store always is."""
    scheme = uri.split("://", 1)[0].split("+", 1)[0] if "://" in uri else ""
    if scheme in ("http", "https"):
        import requests

        try:
            requests.get(uri.rstrip("/") + "/health", timeout=timeout)
        except requests.RequestException as e:
            reason = type(e).__name__ if not e.args else str(e.args[0])[:300]
            raise TrackingUnavailable(
                f"the MLflow tracking server {redact(uri)} is unreachable ({reason}); start it, "
                "or point MLFLOW_TRACKING_URI / base.tracking_uri elsewhere"
            ) from None
    elif scheme in ("postgresql", "mysql", "mssql"):
        import sqlalchemy

        args = {"connect_timeout": max(1, int(timeout))} if scheme in ("postgresql", "mysql") else {}
        engine = sqlalchemy.create_engine(uri, connect_args=args)
        try:
            with engine.connect():
                pass
        except sqlalchemy.exc.SQLAlchemyError as e:
            reason = str(getattr(e, "orig", None) or e).strip().splitlines()[0][:300]
            raise TrackingUnavailable(f"the MLflow backend store {redact(uri)} is unreachable ({reason})") from None
        finally:
            engine.dispose()


def _pipeline_params() -> dict[str, str]:
    from lapla.config import ParamsError, read_params

    try:
        return flatten(read_params())
    except ParamsError:
        return {}


# The tracking URI as configured when the stage's run opened (MLflow exports the resolved, absolute
# one as MLFLOW_TRACKING_URI): child runs record this one, in the stage's process or in one it started.
CONFIGURED_URI_ENV = "LAPLA_TRACKING_URI_CONFIGURED"


def _log_params(params: Mapping) -> None:
    items = list(flatten(params).items())
    for i in range(0, len(items), 100):  # the REST API takes at most 100 params a call
        mlflow.log_params(dict(items[i : i + 100]))


@contextlib.contextmanager
def _drained() -> Iterator[None]:
    """Drain the run's training-loop loggers when the block ends: every batch lands before the run
    ends; after an error, what can be kept is kept, and the error is never hidden."""
    from lapla.tracking import logger

    try:
        yield
    except BaseException:
        with contextlib.suppress(Exception):
            logger.drain()
        raise
    logger.drain()


@contextlib.contextmanager
def stage_run(
    stage: str, base, params: Mapping, record_dir: str | Path | None = None, run_name: str | None = None
) -> Iterator[mlflow.ActiveRun]:
    """Open the MLflow run of one stage and yield it (the active run).

    The run: params flat with their params.yaml key paths; system metrics on; tags
    ``lapla.stage``, ``dvc.stage`` (DVC's address, ``DVC_STAGE``), git commit and dirty flag,
    ``dvc.dvc_exp_name`` / ``dvc.dvc_exp_baseline_rev``, and, in a DVC project, the lineage:
    ``dvc.deps.<path>`` (md5 at start), ``lapla.params_sha256``, ``dvc.outs.<path>`` (md5 at the
    end), with the data deps (and DVC-cached outs) logged as datasets whose digest is the md5. Under
    DVC it is the child of the pipeline execution's parent run (:mod:`lapla.tracking.pipeline`).
    When the stage succeeds, ``<record_dir>/mlflow_run.json`` (default ``reports/<stage>``) records
    the run id, experiment id, parent run id and the tracking URI as configured. A tracking server
    or database that does not answer at the start exits at once with a message naming the URI."""
    from mlflow.entities import RunTag
    from mlflow.tracking import MlflowClient

    from lapla.tracking import lineage as lin
    from lapla.tracking import pipeline

    configured = os.environ.get("MLFLOW_TRACKING_URI") or base.tracking_uri  # before set_tracking_uri exports it
    os.environ[CONFIGURED_URI_ENV] = configured
    uri = tracking_uri(base.tracking_uri)
    try:
        check_reachable(uri)
    except TrackingUnavailable as e:
        raise SystemExit(f"{stage}: {e}") from None
    experiment_id = ensure_experiment(base.experiment, uri)
    client = MlflowClient(uri)
    addressing = os.environ.get("DVC_STAGE") or stage
    common = {**git_tags(), **dvc_env_tags()}
    rev = common.get("mlflow.source.git.commit")
    lineage = lin.stage_lineage(addressing)
    parent_id = None
    found = pipeline.pipeline_key()
    if found:
        parent_id = pipeline.open_parent(client, experiment_id, *found, common, _pipeline_params())
        pipeline.verify_children(client, experiment_id, parent_id)
    killed = pipeline.mark_dead_runs(client, experiment_id)  # runs a kill -9 left RUNNING
    tags = {"lapla.stage": stage, "dvc.stage": addressing, pipeline.PROCESS_TAG: pipeline.process_tag(), **common}
    before = [r for r in killed if r.data.tags.get("dvc.stage") == addressing]
    if before:  # this run takes over from a killed run of the same stage (a resumed fine-tune, a rerun)
        tags["lapla.resumes_run"] = max(before, key=lambda r: r.info.start_time).info.run_id
    tags.update(lineage.start_tags() if lineage else {"lapla.lineage": "none: not a stage of a DVC project here"})
    ok = False
    try:
        with mlflow.start_run(
            experiment_id=experiment_id,
            run_name=run_name or stage,
            tags=tags,
            parent_run_id=parent_id,
            log_system_metrics=True,
        ) as run:
            _log_params(params)
            if lineage and lineage.deps:
                client.log_inputs(run.info.run_id, datasets=lin.dataset_inputs(lineage.deps, "dvc.dep", rev))
            with _drained():
                yield run
        _record(Path(record_dir or Path(base.reports_dir) / stage), run, experiment_id, parent_id, configured)
        if lineage:
            outs = lineage.outs()
            client.log_batch(run.info.run_id, tags=[RunTag(f"dvc.outs.{p}", md5) for p, md5 in sorted(outs.items())])
            cached = {p: outs[p] for p in lineage.cached_outs if p in outs}
            if cached:
                client.log_inputs(run.info.run_id, datasets=lin.dataset_inputs(cached, "dvc.out", rev))
        ok = True
    finally:
        if lineage:
            lineage.close()
        if parent_id:
            try:
                pipeline.stage_done(client, parent_id, addressing, lineage.stages if lineage else [], ok)
            except Exception:  # noqa: BLE001 - never hide the stage's own error behind this one
                if ok:
                    raise


def _record(directory: Path, run, experiment_id: str, parent_id: str | None, configured: str) -> None:
    """``<directory>/mlflow_run.json``: the run id, experiment, parent and the URI as configured
    (relative for the local store), not this machine's absolute path."""
    with atomic_file(directory / "mlflow_run.json") as f:
        json.dump(
            {
                "run_id": run.info.run_id,
                "experiment_id": experiment_id,
                "parent_run_id": parent_id,
                "tracking_uri": redact(configured),
            },
            f,
            indent=2,
        )


@contextlib.contextmanager
def child_run(
    name: str,
    base,
    params: Mapping,
    parent_run_id: str,
    run_name: str | None = None,
    record_dir: str | Path | None = None,
) -> Iterator[mlflow.ActiveRun]:
    """Open a nested run of a stage's run (``parent_run_id``) for a part the stage trains beside
    its own, in this process or in one the stage started, and yield it (the active run).

    The run: named ``run_name`` (default ``name``), tagged ``lapla.stage`` = ``name`` and
    ``lapla.part_of`` = the stage's, params flat, the git tags and the process tag (a killed
    process's run is marked KILLED by the next stage), system metrics on. No lineage tags: the
    stage's run carries them, as the stage's outs are hashed when all its parts are done. When the
    part succeeds, ``<record_dir>/mlflow_run.json`` (default ``reports/<name>``) records it as
    :func:`stage_run` does (its parent: the stage's run)."""
    from mlflow.tracking import MlflowClient

    from lapla.tracking import pipeline

    configured = os.environ.get(CONFIGURED_URI_ENV) or os.environ.get("MLFLOW_TRACKING_URI") or base.tracking_uri
    uri = tracking_uri(base.tracking_uri)
    mlflow.set_tracking_uri(uri)
    parent = MlflowClient(uri).get_run(parent_run_id)
    experiment_id = parent.info.experiment_id
    tags = {
        "lapla.stage": name,
        "lapla.part_of": parent.data.tags.get("lapla.stage", ""),
        pipeline.PROCESS_TAG: pipeline.process_tag(),
        **git_tags(),
        **dvc_env_tags(),
    }
    with mlflow.start_run(
        experiment_id=experiment_id,
        run_name=run_name or name,
        tags=tags,
        parent_run_id=parent_run_id,
        nested=True,
        log_system_metrics=True,
    ) as run:
        _log_params(params)
        with _drained():
            yield run
    _record(Path(record_dir or Path(base.reports_dir) / name), run, experiment_id, parent_run_id, configured)


def lightning_logger(run, tracking_uri: str | None = None):
    """Lightning's MLFlowLogger on the stage's run, asynchronous and buffered (see
    :mod:`lapla.tracking.logger`)."""
    from lapla.tracking.logger import lightning_logger as make

    return make(run, tracking_uri)
