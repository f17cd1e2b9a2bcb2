"""lapla.tracking: where runs go (local SQLite anchored at the project root, or a team server),
one MLflow run per stage with flat params, and the run record in reports/<stage>/mlflow_run.json."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from pathlib import Path

import pytest
from conftest import REPO, git_commit_all, sections, tiny_params, venv_env
from mlflow.tracking import MlflowClient

from lapla.tracking import flatten, stage_run, tracking_uri

PG = dict(host="127.0.0.1", port=5432, user="postgres")


# ------------------------------------------------------------------ tracking_uri

def test_relative_sqlite_anchored_at_dvc_root(tmp_path, monkeypatch):
    root = tmp_path / "project"
    root.mkdir()
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DVC_ROOT", str(root))
    assert tracking_uri("sqlite:///mlflow.db") == f"sqlite:///{root.resolve()}/mlflow.db"
    assert tracking_uri("sqlite:///stores/m.db") == f"sqlite:///{root.resolve()}/stores/m.db"


def test_relative_sqlite_anchored_at_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    uri = tracking_uri("sqlite:///mlflow.db")
    assert uri == f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    assert uri.startswith("sqlite:////")  # four slashes: an absolute path


def test_env_tracking_uri_wins(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://team.example:5000")
    assert tracking_uri("sqlite:///mlflow.db") == "http://team.example:5000"


def test_absolute_sqlite_untouched(tmp_path, monkeypatch):
    monkeypatch.setenv("DVC_ROOT", str(tmp_path))
    assert tracking_uri("sqlite:////var/lib/m.db") == "sqlite:////var/lib/m.db"
    assert tracking_uri("postgresql://u@h/db") == "postgresql://u@h/db"


def test_flatten_paths():
    flat = flatten({"a": {"b": 1, "c": [1, 2], "d": [{"e": "x"}, {"e": None}]}, "f": 2.5})
    assert flat == {"a.b": "1", "a.c": "[1, 2]", "a.d.0.e": "x", "a.d.1.e": "None", "f": "2.5"}


# ------------------------------------------------------------------ stage_run on a local store

@pytest.fixture
def project(tmp_path, monkeypatch):
    """A tmp git repo as cwd, with the shrunk params; returns (root, base, stage params)."""
    (tmp_path / "README").write_text("x\n")
    params = tiny_params()
    base, extract = sections(params)
    monkeypatch.chdir(tmp_path)
    return tmp_path, base, {"base": base.model_dump(), "extract": extract.model_dump()}


@pytest.fixture(scope="module")
def shared_store(tmp_path_factory):
    """One SQLite store for the tests that do not need a fresh one (creating one takes seconds)."""
    return tmp_path_factory.mktemp("shared-store")


@pytest.fixture
def shared(project, shared_store, monkeypatch):
    """``project`` logging to ``shared_store`` (DVC_ROOT points there, the cwd stays the project)."""
    monkeypatch.setenv("DVC_ROOT", str(shared_store))
    return (*project, shared_store)


def local_client(root: Path) -> MlflowClient:
    return MlflowClient(tracking_uri=f"sqlite:///{root.resolve()}/mlflow.db")


def test_stage_run_local_store(project):
    import mlflow

    root, base, params = project
    commit = git_commit_all(root)
    with stage_run("extract", base, params) as run:
        mlflow.log_metric("m", 1.5)
        mlflow.log_text("hello", "note.txt")
    record = json.loads((root / "reports" / "extract" / "mlflow_run.json").read_text())
    assert set(record) == {"run_id", "experiment_id", "parent_run_id", "tracking_uri"}
    assert record["parent_run_id"] is None  # not run by DVC: no pipeline parent
    assert record["run_id"] == run.info.run_id
    assert (root / "mlflow.db").is_file()
    client = local_client(root)
    got = client.get_run(record["run_id"])
    assert got.info.status == "FINISHED" and got.info.experiment_id == record["experiment_id"]
    assert client.get_experiment(record["experiment_id"]).name == base.experiment == "lapla"
    p = got.data.params
    assert p["extract.metadrive.train_maps"] == "1" and p["extract.bicycle.trajectories"] == "50"
    assert p["extract.cameras.0.name"] == "CAM_FRONT" and p["extract.cameras.3.yaw_deg"] == "180.0"
    assert p["base.seed"] == "0" and p["extract.nuscenes.dataroot"] == "None"
    assert len(p) == len(flatten(params))
    assert got.data.metrics == {"m": 1.5}
    tags = got.data.tags
    assert tags["lapla.stage"] == "extract" and got.info.run_name == "extract"
    assert tags["mlflow.source.git.commit"] == commit and tags["lapla.git_dirty"] == "false"
    artifact_uri = got.info.artifact_uri
    assert artifact_uri.startswith((root / "mlartifacts").resolve().as_uri())
    assert list((root / "mlartifacts").rglob("note.txt"))
    # a second stage run lands in the same experiment
    with stage_run("extract", base, params) as again:
        pass
    assert client.get_run(again.info.run_id).info.experiment_id == record["experiment_id"]


def test_stage_run_dirty_tree_and_dvc_tags(shared, monkeypatch):
    root, base, params, store = shared
    git_commit_all(root)
    (root / "README").write_text("changed\n")
    monkeypatch.setenv("DVC_EXP_NAME", "brave-exp")
    with stage_run("extract", base, params) as run:
        pass
    tags = local_client(store).get_run(run.info.run_id).data.tags
    assert tags["lapla.git_dirty"] == "true" and tags["dvc.dvc_exp_name"] == "brave-exp"


def test_stage_run_outside_git(shared):
    root, base, params, store = shared  # the cwd is a tmp dir, not a git repo
    with stage_run("extract", base, params) as run:
        pass
    tags = local_client(store).get_run(run.info.run_id).data.tags
    assert "lapla.git_dirty" not in tags and tags["lapla.stage"] == "extract"


def test_stage_run_records_configured_relative_uri(shared):
    root, base, params, _ = shared
    with stage_run("extract", base, params):
        pass
    record = json.loads((root / "reports" / "extract" / "mlflow_run.json").read_text())
    assert record["tracking_uri"] == "sqlite:///mlflow.db"


def test_stage_run_anchors_at_dvc_root(shared):
    root, base, params, elsewhere = shared
    with stage_run("extract", base, params) as run:
        pass
    assert (elsewhere / "mlflow.db").is_file() and not (root / "mlflow.db").exists()
    assert local_client(elsewhere).get_run(run.info.run_id).info.status == "FINISHED"
    assert (root / "reports" / "extract" / "mlflow_run.json").is_file()  # reports stay in the cwd


def test_stage_run_failure_marks_failed_and_writes_no_record(shared):
    import mlflow

    root, base, params, store = shared
    with pytest.raises(RuntimeError, match="stage blew up"):
        with stage_run("extract", base, params):
            run_id = mlflow.active_run().info.run_id
            raise RuntimeError("stage blew up")
    assert local_client(store).get_run(run_id).info.status == "FAILED"
    assert not (root / "reports" / "extract" / "mlflow_run.json").exists()
    assert mlflow.active_run() is None


def test_stage_run_logs_more_than_100_params(shared):
    root, base, _, store = shared
    params = {"big": {f"k{i:03d}": i for i in range(250)}}
    with stage_run("extract", base, params) as run:
        pass
    logged = local_client(store).get_run(run.info.run_id).data.params
    assert len(logged) == 250 and logged["big.k249"] == "249"


# ------------------------------------------------------------------ team mode: PostgreSQL + mlflow server

def test_plain_postgresql_uri_has_a_driver():
    import sqlalchemy

    sqlalchemy.create_engine("postgresql://postgres@127.0.0.1:5432/postgres")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def postgres_db(request):
    import psycopg

    try:
        admin = psycopg.connect(dbname="postgres", connect_timeout=3, autocommit=True, **PG)
    except psycopg.OperationalError as e:
        pytest.skip(f"PostgreSQL is not reachable at {PG['host']}:{PG['port']}: {e}")
    name = f"lapla_test_{uuid.uuid4().hex[:10]}"
    with admin.cursor() as cur:
        cur.execute(f'CREATE DATABASE "{name}"')

    def drop():
        with admin.cursor() as cur:
            cur.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()

    request.addfinalizer(drop)
    return name


@pytest.fixture
def mlflow_server(postgres_db, tmp_path, request):
    port = free_port()
    log = open(tmp_path / "mlflow-server.log", "w")
    cmd = [str(REPO / ".venv" / "bin" / "mlflow"), "server",
           "--backend-store-uri", f"postgresql://{PG['user']}@{PG['host']}:{PG['port']}/{postgres_db}",
           "--default-artifact-root", str(tmp_path / "art"),
           "--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    if not Path(cmd[0]).exists():
        cmd[0:1] = [sys.executable, "-m", "mlflow"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            env=venv_env(MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false"))

    def stop():
        try:
            os.killpg(proc.pid, 15)
            proc.wait(timeout=15)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()
        log.close()

    request.addfinalizer(stop)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while True:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                if r.status == 200:
                    break
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"mlflow server did not come up:\n{(tmp_path / 'mlflow-server.log').read_text()[-3000:]}")
        time.sleep(0.5)
    return url


@pytest.mark.slow
def test_team_mode_postgres_server(project, mlflow_server, monkeypatch):
    import mlflow

    root, base, params = project
    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_server)
    with stage_run("extract", base, params) as run:
        mlflow.log_metric("frames", 14)
    record = json.loads((root / "reports" / "extract" / "mlflow_run.json").read_text())
    assert record["tracking_uri"] == mlflow_server and record["run_id"] == run.info.run_id
    assert not (root / "mlflow.db").exists() and not (root / "mlartifacts").exists()
    client = MlflowClient(tracking_uri=mlflow_server)
    got = client.get_run(record["run_id"])
    assert got.info.status == "FINISHED" and got.data.metrics == {"frames": 14.0}
    assert got.data.params["extract.metadrive.train_maps"] == "1"
    assert got.data.params["extract.cameras.1.name"] == "CAM_FRONT_LEFT"
    assert got.data.tags["lapla.stage"] == "extract"
    assert client.get_experiment_by_name("lapla").experiment_id == record["experiment_id"]
