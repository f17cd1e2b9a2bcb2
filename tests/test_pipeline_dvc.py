"""The real DVC pipeline on the shrunk params, in a throwaway git + DVC repo.

The repo holds copies of dvc.yaml, the shrunk params.yaml, pipeline/ and src/lapla; PYTHONPATH
points at the copy, so the code under test is the copy DVC hashes (the editable install points at
the checkout). The tests run in file order and each leaves the stage up to date. Every DVC
command names the extract stage."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from conftest import dvc_project, git_commit_all, tiny_params, write_params

pytestmark = pytest.mark.slow
# Every command targets this stage, so stages added to dvc.yaml later do not run here.
STAGE = "extract"


def dvc(repo, *args, check=True, timeout=300):
    proc = subprocess.run(
        ["dvc", *args], cwd=repo["root"], env=repo["env"], capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode != 0:
        pytest.fail(f"dvc {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def runs(root: Path) -> list[tuple]:
    """(run_uuid, status, name) of every stage run (not the pipeline parents) in the project's store."""
    with sqlite3.connect(root / "mlflow.db") as db:
        return db.execute(
            "SELECT run_uuid, status, name FROM runs WHERE run_uuid NOT IN (SELECT run_uuid FROM tags "
            "WHERE key = 'lapla.pipeline_key') ORDER BY start_time"
        ).fetchall()


def parent_runs(root: Path) -> list[str]:
    with sqlite3.connect(root / "mlflow.db") as db:
        return [r[0] for r in db.execute("SELECT run_uuid FROM tags WHERE key = 'lapla.pipeline_key'").fetchall()]


def run_tags(root: Path, run_id: str) -> dict[str, str]:
    with sqlite3.connect(root / "mlflow.db") as db:
        return dict(db.execute("SELECT key, value FROM tags WHERE run_uuid = ?", (run_id,)).fetchall())


def run_param(root: Path, run_id: str, key: str) -> str:
    with sqlite3.connect(root / "mlflow.db") as db:
        return db.execute("SELECT value FROM params WHERE run_uuid = ? AND key = ?", (run_id, key)).fetchone()[0]


def status_changed(repo) -> bool:
    out = json.loads(dvc(repo, "status", "--json", STAGE).stdout or "{}")
    return "extract" in out


@pytest.fixture(scope="module")
def repo(tmp_path_factory):
    root = tmp_path_factory.mktemp("dvc-project")
    repo = {"root": root, "env": dvc_project(root, tiny_params())}
    start = time.monotonic()
    repo["first"] = dvc(repo, "repro", STAGE)
    repo["first_seconds"] = time.monotonic() - start
    return repo


def test_code_under_test_is_the_copy(repo):
    out = subprocess.run(
        ["python", "-c", "import lapla; print(lapla.__file__)"],
        cwd=repo["root"],
        env=repo["env"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert Path(out).resolve() == (repo["root"] / "src" / "lapla" / "__init__.py").resolve()


def test_first_repro(repo):
    root = repo["root"]
    manifest = json.loads((root / "data" / "extract" / "manifest.json").read_text())
    assert manifest["files"] and manifest["dataset_digest"]
    metrics = json.loads((root / "reports" / "extract" / "metrics.json").read_text())
    assert metrics["frames/total"] > 0 and metrics["frames/train"] > 0 and metrics["frames/val"] > 0
    assert metrics["trajectories/bicycle"] == 50
    assert metrics["dataset_digest"] == manifest["dataset_digest"]
    assert (root / "reports" / "extract" / "samples.png").stat().st_size > 0
    record = json.loads((root / "reports" / "extract" / "mlflow_run.json").read_text())
    assert runs(root) == [(record["run_id"], "FINISHED", "extract")]
    assert run_param(root, record["run_id"], "extract.bicycle.trajectories") == "50"
    lock = yaml.safe_load((root / "dvc.lock").read_text())
    assert lock["stages"]["extract"]["params"]["params.yaml"]["extract"]["bicycle"]["trajectories"] == 50
    assert list((root / "mlartifacts").rglob("metrics.json"))  # artifacts of the local store


def test_first_repro_parent_and_lineage_match_dvc_lock(repo):
    from lapla.tracking.lineage import lock_mismatches, params_sha256

    root = repo["root"]
    record = json.loads((root / "reports" / "extract" / "mlflow_run.json").read_text())
    assert parent_runs(root) == [record["parent_run_id"]]
    parent = run_tags(root, record["parent_run_id"])
    assert parent["lapla.stages_ran"] == "extract" and parent["lapla.pipeline_command"] == "dvc repro extract"
    assert "finetune" in parent["lapla.stages_cached"].split(",")  # every other stage: not run here
    tags = run_tags(root, record["run_id"])
    assert tags["mlflow.parentRunId"] == record["parent_run_id"] and tags["dvc.stage"] == "extract"
    entry = yaml.safe_load((root / "dvc.lock").read_text())["stages"]["extract"]
    assert lock_mismatches(tags, entry) == []
    assert tags["dvc.outs.data/extract"] == next(o["md5"] for o in entry["outs"] if o["path"] == "data/extract")
    assert tags["dvc.deps.src/lapla/data"].endswith(".dir")
    assert tags["lapla.params_sha256"] == params_sha256(entry["params"])
    with sqlite3.connect(root / "mlflow.db") as db:  # the dataset the stage wrote, digest = its DVC md5
        datasets = db.execute(
            "SELECT d.name, d.digest FROM datasets d JOIN inputs i ON i.source_id = d.dataset_uuid "
            "WHERE i.destination_id = ?",
            (record["run_id"],),
        ).fetchall()
    assert datasets == [("data/extract", tags["dvc.outs.data/extract"])]


def test_second_repro_is_a_noop(repo):
    root = repo["root"]
    before, pipelines = runs(root), parent_runs(root)
    start = time.monotonic()
    proc = dvc(repo, "repro", STAGE)
    elapsed = time.monotonic() - start
    text = proc.stdout + proc.stderr
    assert "Stage 'extract' didn't change" in text or "Data and pipelines are up to date" in text, text
    assert "Running stage 'extract'" not in text
    assert elapsed < 20
    assert runs(root) == before and parent_runs(root) == pipelines  # nothing was logged, no pipeline run
    assert not status_changed(repo)


def test_param_change_reruns_stage(repo):
    root = repo["root"]
    params = yaml.safe_load((root / "params.yaml").read_text())
    params["extract"]["bicycle"]["trajectories"] = 60
    write_params(root, params)
    status = dvc(repo, "status", STAGE).stdout
    assert "extract" in status and "changed deps" in status and "params.yaml" in status, status
    before = runs(root)
    proc = dvc(repo, "repro", STAGE)
    assert "Running stage 'extract'" in proc.stdout + proc.stderr
    metrics = json.loads((root / "reports" / "extract" / "metrics.json").read_text())
    assert metrics["trajectories/bicycle"] == 60
    after = runs(root)
    assert len(after) == len(before) + 1 and after[-1][1] == "FINISHED"
    assert run_param(root, after[-1][0], "extract.bicycle.trajectories") == "60"
    assert len(parent_runs(root)) == 2  # a new pipeline execution


def test_exp_run_temp_logs_to_project_store(repo):
    root = repo["root"]
    git_commit_all(root, "baseline")
    params_before = (root / "params.yaml").read_text()
    before = runs(root)
    artifacts = len(list((root / "mlartifacts").rglob("metrics.json")))
    proc = dvc(repo, "exp", "run", "--temp", "-S", "extract.bicycle.trajectories=70", STAGE)
    assert "Ran experiment" in proc.stdout + proc.stderr, proc.stdout + proc.stderr
    after = runs(root)
    assert len(after) == len(before) + 1  # logged to the project root's mlflow.db
    new = after[-1]
    assert new[1] == "FINISHED"
    assert run_param(root, new[0], "extract.bicycle.trajectories") == "70"
    assert len(list((root / "mlartifacts").rglob("metrics.json"))) == artifacts + 1  # its artifacts too
    assert not list((root / ".dvc").rglob("mlflow.db"))  # nothing was left in a temporary copy
    with sqlite3.connect(root / "mlflow.db") as db:
        tags = dict(db.execute("SELECT key, value FROM tags WHERE run_uuid = ?", (new[0],)).fetchall())
    assert tags.get("dvc.dvc_exp_name") and tags["lapla.stage"] == "extract"
    with sqlite3.connect(root / "mlflow.db") as db:  # its pipeline run is named after the experiment
        parent_name = db.execute("SELECT name FROM runs WHERE run_uuid = ?", (tags["mlflow.parentRunId"],)).fetchone()[
            0
        ]
    assert parent_name == tags["dvc.dvc_exp_name"]
    # `dvc exp show` lists the MLflow run (and its pipeline run) of each experiment
    shown = json.loads(dvc(repo, "exp", "show", "--json").stdout)
    exps = {e["name"]: e["revs"][0]["data"]["metrics"] for row in shown for e in (row.get("experiments") or [])}
    record = exps[tags["dvc.dvc_exp_name"]]["reports/extract/mlflow_run.json"]["data"]
    assert record["run_id"] == new[0] and record["parent_run_id"] == tags["mlflow.parentRunId"]
    # the workspace keeps its own params and results
    assert (root / "params.yaml").read_text() == params_before
    assert not status_changed(repo)


def test_config_module_is_a_dependency(repo):
    if status_changed(repo):
        pytest.skip("the pipeline is not up to date (an earlier test failed), so the check would prove nothing")
    config = repo["root"] / "src" / "lapla" / "config" / "extract.py"
    original = config.read_text()
    try:
        config.write_text(original.replace("shard_frames: int = Field(256,", "shard_frames: int = Field(128,"))
        assert status_changed(repo)
    finally:
        config.write_text(original)
