"""One MLflow parent run per pipeline execution (``dvc repro``, ``make repro``, ``dvc exp run``).

DVC has no hooks, so each stage finds the execution it belongs to: the nearest ``dvc`` process it
descends from (DVC runs every stage command as its child), keyed by host, pid and start time (plus
``DVC_EXP_NAME`` under ``dvc exp run``), or ``LAPLA_PIPELINE_KEY`` when a wrapper sets one. The
first stage that runs creates the parent (named after ``DVC_EXP_NAME`` when set, tagged with the
key, logging the whole params.yaml flat); every stage nests its run under it and, when it ends,
updates the parent's ``lapla.stages_ran`` / ``lapla.stages_cached`` / ``lapla.stages_failed`` tags
(cached: the project's stages that have not run in this execution; stages DVC skips start no
process, so they log nothing) and its status. A stage started outside DVC has no parent.

Each stage run carries ``lapla.process`` (host, pid, start time). A stage that starts first marks
the runs left RUNNING by a process that is gone (:func:`mark_dead_runs`: ``kill -9``, a crash) as
KILLED, and a run of the same stage that follows a killed one is tagged ``lapla.resumes_run``.
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

from mlflow.tracking import MlflowClient

KEY_TAG = "lapla.pipeline_key"
KEY_ENV = "LAPLA_PIPELINE_KEY"


def dvc_args(cmdline: list[str]) -> list[str] | None:
    """The arguments after ``dvc`` when ``cmdline`` runs DVC (``dvc ...``, ``python .../dvc ...``,
    ``python -m dvc ...``), else None."""
    if not cmdline:
        return None
    first = os.path.basename(cmdline[0])
    if first in ("dvc", "dvc.exe"):
        return cmdline[1:]
    if first.startswith("python") and len(cmdline) > 1:
        if os.path.basename(cmdline[1]) == "dvc":
            return cmdline[2:]
        if cmdline[1:3] == ["-m", "dvc"]:
            return cmdline[3:]
    return None


def dvc_ancestor():
    """The nearest ancestor process running DVC, or None."""
    import psutil

    try:
        for proc in psutil.Process().parents():
            try:
                if dvc_args(proc.cmdline()) is not None:
                    return proc
            except (psutil.AccessDenied, psutil.ZombieProcess):
                continue
    except psutil.Error:
        return None
    return None


def pipeline_key() -> tuple[str, str] | None:
    """(key, the command that runs the pipeline) of this stage's pipeline execution, or None when
    the stage does not run under DVC (and no ``LAPLA_PIPELINE_KEY`` is set)."""
    if os.environ.get(KEY_ENV):
        return os.environ[KEY_ENV], f"{KEY_ENV}={os.environ[KEY_ENV]}"
    if not os.environ.get("DVC_STAGE"):
        return None
    proc = dvc_ancestor()
    if proc is None:
        return None
    key = f"{socket.gethostname()}:{proc.pid}:{proc.create_time():.2f}"
    if os.environ.get("DVC_EXP_NAME"):
        key += f":{os.environ['DVC_EXP_NAME']}"
    return key, " ".join(["dvc", *dvc_args(proc.cmdline())])


def _split(value: str | None) -> list[str]:
    return [s for s in (value or "").split(",") if s]


def find_parent(client: MlflowClient, experiment_id: str, key: str):
    runs = client.search_runs([experiment_id], filter_string=f"tags.`{KEY_TAG}` = '{key}'", max_results=1)
    return runs[0] if runs else None


def open_parent(
    client: MlflowClient, experiment_id: str, key: str, command: str, tags: dict[str, str], params: dict[str, str]
) -> str:
    """The id of the parent run of pipeline execution ``key`` (created on first use), set RUNNING."""
    run = find_parent(client, experiment_id, key)
    if run is None:
        name = os.environ.get("DVC_EXP_NAME") or f"pipeline {time.strftime('%Y-%m-%d %H:%M:%S')}"
        run = client.create_run(
            experiment_id,
            run_name=name,
            tags={**tags, KEY_TAG: key, "lapla.pipeline_command": command, "lapla.stages_ran": ""},
        )
        items = list(params.items())
        for i in range(0, len(items), 100):
            from mlflow.entities import Param

            client.log_batch(run.info.run_id, params=[Param(k, v) for k, v in items[i : i + 100]])
    elif run.info.status != "RUNNING":
        client.update_run(run.info.run_id, status="RUNNING")
    return run.info.run_id


PROCESS_TAG = "lapla.process"  # host:pid:start time of the process that runs a stage (or a pipeline)


def process_tag() -> str:
    """``host:pid:start`` of this process (the start time tells a reused pid apart)."""
    import psutil

    return f"{socket.gethostname()}:{os.getpid()}:{psutil.Process().create_time():.2f}"


def _alive(tag: str) -> bool | None:
    """Whether the process of a ``host:pid:start`` tag still runs (None: another host, unknown)."""
    import psutil

    try:
        host, pid, start = tag.split(":")[:3]
        pid, start = int(pid), float(start)
    except ValueError:
        return None
    if host != socket.gethostname():
        return None
    try:
        return abs(psutil.Process(pid).create_time() - start) < 0.05
    except psutil.Error:
        return False


def mark_dead_runs(client: MlflowClient, experiment_id: str) -> list:
    """Set every RUNNING run of this experiment whose process is gone (a ``kill -9``, a machine that
    rebooted: its stage process for a stage run, its ``dvc`` process for a pipeline parent; this
    host's runs only) to KILLED, tagged ``lapla.killed`` with when and why; returns those runs."""
    runs = client.search_runs([experiment_id], filter_string="attributes.status = 'RUNNING'", max_results=1000)
    dead = []
    for run in runs:
        tags = run.data.tags
        tag = tags.get(PROCESS_TAG) or tags.get(KEY_TAG)
        if not tag or _alive(tag) is not False:
            continue
        note = f"process {tag} is gone; marked KILLED on {time.strftime('%Y-%m-%d %H:%M:%S')} by {process_tag()}"
        client.set_tag(run.info.run_id, "lapla.killed", note)
        client.set_terminated(run.info.run_id, "KILLED")
        dead.append(run)
    return dead


def stage_done(client: MlflowClient, parent_id: str, stage: str, stages: list[str], ok: bool) -> None:
    """Record ``stage`` as ran (or failed) on the parent and end the parent for now (FINISHED, or
    FAILED when a stage failed); the next stage of the same execution sets it RUNNING again."""
    tags = client.get_run(parent_id).data.tags
    ran, failed = _split(tags.get("lapla.stages_ran")), _split(tags.get("lapla.stages_failed"))
    (ran if ok else failed).append(stage)
    done = set(ran) | set(failed)
    client.set_tag(parent_id, "lapla.stages_ran", ",".join(ran))
    client.set_tag(parent_id, "lapla.stages_failed", ",".join(failed))
    if stages:
        client.set_tag(parent_id, "lapla.stages_cached", ",".join(s for s in stages if s not in done))
    client.set_terminated(parent_id, "FINISHED" if not failed else "FAILED")


def verify_children(client: MlflowClient, experiment_id: str, parent_id: str, root: str | Path | None = None) -> None:
    """Tag each earlier child run of the parent with ``lapla.lineage.dvc_lock``: ``match`` when its
    lineage tags equal the stage's dvc.lock entry (written by DVC after that stage ended), else the
    differences."""
    from lapla.tracking.lineage import lock_mismatches, read_lock

    lock = read_lock(root)
    if not lock:
        return
    children = client.search_runs(
        [experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{parent_id}'", max_results=1000
    )
    for child in children:
        tags = child.data.tags
        stage = tags.get("dvc.stage")
        if not stage or "lapla.lineage.dvc_lock" in tags or child.info.status != "FINISHED":
            continue
        entry = lock.get(stage)
        if entry is None:
            continue
        bad = lock_mismatches(tags, entry)
        client.set_tag(
            child.info.run_id, "lapla.lineage.dvc_lock", "match" if not bad else "mismatch: " + "; ".join(bad)
        )
