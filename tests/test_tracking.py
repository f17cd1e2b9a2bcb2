"""lapla.tracking: where runs go (local SQLite anchored at the project root, or a team server),
one MLflow run per stage with flat params, and the run record in reports/<stage>/mlflow_run.json."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import uuid
from pathlib import Path

import pytest
from conftest import REPO, FrameFactory, git_commit_all, sections, tiny_params, venv_env
from mlflow.tracking import MlflowClient
from mlflow_store import fresh_store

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
    store = tmp_path_factory.mktemp("shared-store")
    fresh_store(store)
    return store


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
    fresh_store(root)  # an empty store where the run must land (creating the tables takes seconds)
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
    assert {k: v for k, v in got.data.metrics.items() if not k.startswith("system/")} == {"m": 1.5}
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
    assert tags["lapla.git_dirty_files"] == "README"


def test_pipeline_outputs_do_not_make_the_tree_dirty(shared):
    """DVC rewrites dvc.lock and the uncached reports during a run: those changes are not dirt."""
    root, base, params, store = shared
    (root / "reports" / "eval").mkdir(parents=True, exist_ok=True)
    (root / "reports" / "eval" / "metrics.json").write_text("{}\n")
    (root / "dvc.lock").write_text(
        "schema: '2.0'\nstages:\n  eval:\n    cmd: x\n    outs:\n    - path: reports/eval/metrics.json\n      md5: 0\n"
    )
    git_commit_all(root)
    (root / "reports" / "eval" / "metrics.json").write_text('{"x": 1}\n')
    (root / "dvc.lock").write_text((root / "dvc.lock").read_text() + "\n")
    with stage_run("extract", base, params) as run:
        pass
    client = local_client(store)
    tags = client.get_run(run.info.run_id).data.tags
    assert tags["lapla.git_dirty"] == "false" and "lapla.git_dirty_files" not in tags
    exp = client.get_experiment(run.info.experiment_id)
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"  # MLflow 3 opens it on the runs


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


@pytest.fixture(scope="module")
def postgres_db():
    """A throwaway PostgreSQL database on the CI machine's server, dropped afterwards."""
    import psycopg

    try:
        admin = psycopg.connect(dbname="postgres", connect_timeout=3, autocommit=True, **PG)
    except psycopg.OperationalError as e:
        pytest.skip(f"PostgreSQL is not reachable at {PG['host']}:{PG['port']}: {e}")
    name = f"lapla_test_{uuid.uuid4().hex[:10]}"
    with admin.cursor() as cur:
        cur.execute(f'CREATE DATABASE "{name}"')
    yield name
    with admin.cursor() as cur:
        cur.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    admin.close()


class TeamServer:
    """`mlflow server` with a PostgreSQL backend store and a separate (proxied) artifact root, as
    README documents it; ``kill()`` and ``start()`` simulate an outage on the same port."""

    def __init__(self, database: str, workdir: Path):
        self.workdir, self.port = workdir, free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.backend = f"postgresql://{PG['user']}@{PG['host']}:{PG['port']}/{database}"
        self.artifacts = workdir / "artifacts"
        self.proc, self.starts = None, 0

    def start(self, timeout: float = 120) -> float:
        mlflow_bin = REPO / ".venv" / "bin" / "mlflow"
        cmd = [str(mlflow_bin)] if mlflow_bin.exists() else [sys.executable, "-m", "mlflow"]
        cmd += [
            "server",
            "--backend-store-uri",
            self.backend,
            "--artifacts-destination",
            str(self.artifacts),
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            "1",
        ]
        self.starts += 1
        log = open(self.workdir / f"server-{self.starts}.log", "w")
        env = venv_env(MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false")
        env.pop("MLFLOW_TRACKING_URI", None)
        self.proc = subprocess.Popen(
            cmd, cwd=self.workdir, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, env=env
        )
        deadline = time.monotonic() + timeout
        while True:
            try:
                with urllib.request.urlopen(f"{self.url}/health", timeout=2) as r:
                    if r.status == 200:
                        return time.monotonic()
            except OSError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                text = (self.workdir / f"server-{self.starts}.log").read_text()[-3000:]
                pytest.fail(f"mlflow server did not come up:\n{text}")
            time.sleep(0.3)

    def kill(self, sig: int = 9) -> None:
        if self.proc is None:
            return
        try:
            os.killpg(self.proc.pid, sig)
            self.proc.wait(timeout=15)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, 9)
            self.proc.wait()
        self.proc = None


@pytest.fixture(scope="module")
def team_server(postgres_db, tmp_path_factory):
    server = TeamServer(postgres_db, tmp_path_factory.mktemp("team-server"))
    server.start()
    yield server
    server.kill(15)


@pytest.mark.slow
def test_team_mode_postgres_server(project, team_server, monkeypatch):
    """A tiny pipeline (a parent run, three stages) through the team server: runs, params, DVC
    lineage and datasets, the lapla-prior and lapla-planner registrations and the gated champion,
    read back over REST."""
    import mlflow
    import yaml
    from test_vla_common import write_prior

    from lapla.config import validate_section
    from lapla.tracking import lineage, promote
    from lapla.tracking.registry import register_artifact

    root, base, params = project
    url = team_server.url
    # a DVC project whose `extract` stage reads data_in/ and writes out/ (run here in process)
    (root / "data_in").mkdir()
    (root / "data_in" / "raw.txt").write_text("raw\n")
    (root / "dvc.yaml").write_text(
        yaml.safe_dump(
            {
                "stages": {
                    "extract": {
                        "cmd": "python stage.py",
                        "deps": ["data_in"],
                        "params": ["base.seed"],
                        "outs": ["out"],
                        "metrics": [{"reports/extract/mlflow_run.json": {"cache": False}}],
                    }
                }
            }
        )
    )
    (root / "params.yaml").write_text(yaml.safe_dump({"base": base.model_dump()}))
    subprocess.run(["dvc", "init", "--no-scm", "-q"], cwd=root, env=venv_env(), check=True)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
    monkeypatch.setenv("LAPLA_PIPELINE_KEY", f"team-{uuid.uuid4().hex[:8]}")
    monkeypatch.setenv("DVC_STAGE", "extract")
    with stage_run("extract", base, params) as run:
        mlflow.log_metric("frames", 14)
        (root / "out").mkdir()
        (root / "out" / "frames.txt").write_text("14\n")
    record = json.loads((root / "reports" / "extract" / "mlflow_run.json").read_text())
    assert record["tracking_uri"] == url and record["run_id"] == run.info.run_id and record["parent_run_id"]
    assert not (root / "mlflow.db").exists() and not (root / "mlartifacts").exists()
    seen = MlflowClient(url).get_run(run.info.run_id).data.tags
    entry = {
        "deps": [{"path": "data_in", "md5": seen["dvc.deps.data_in"]}],
        "outs": [{"path": p, "md5": seen[f"dvc.outs.{p}"]} for p in ("out", "reports/extract/mlflow_run.json")],
        "params": {"params.yaml": {"base.seed": base.seed}},
    }
    (root / "dvc.lock").write_text(yaml.safe_dump({"schema": "2.0", "stages": {"extract": entry}}))  # as DVC would
    monkeypatch.setenv("DVC_STAGE", "freeze")
    prior = write_prior(root / "prior_build")
    with stage_run("freeze", base, {"freeze": {"registered_model": "lapla-prior"}}):
        mlflow.log_artifacts(str(prior), artifact_path="prior")
        register_artifact("lapla-prior", "prior", "a" * 64, "candidate")
    monkeypatch.setenv("DVC_STAGE", "promote")
    with stage_run("promote", base, {"promote": {"dry_run": False}}) as promote_run:
        client = MlflowClient()
        client.create_registered_model("lapla-planner")
        tags = {
            "lapla.artifact_digest": "d" * 64,
            "lapla.eval_open": "present",
            "lapla.eval_closed": "present",
            "lapla.eval_open.planner_digest": "d" * 64,
            "lapla.eval_closed.planner_digest": "d" * 64,
            "open_loop/uniad/l2_3s": "1.2",
            "closed_loop/success_rate": "70.0",
            "closed_loop/fault_collision_rate": "3.0",
        }
        mlflow.log_text("{}", "planner/config.json")  # stands in for the pyfunc model (tested on SQLite)
        source, run_id = mlflow.get_artifact_uri("planner"), promote_run.info.run_id
        v1 = client.create_model_version("lapla-planner", source, run_id=run_id, tags=tags)
        gates = validate_section("promote", {}).gates
        decision = promote.promote(client, "lapla-planner", gates, version=v1.version)
        worse = client.create_model_version(
            "lapla-planner", source, run_id=run_id, tags={**tags, "closed_loop/success_rate": "40.0"}
        )
        refused = promote.promote(client, "lapla-planner", gates, version=worse.version)
    assert decision["decision"] == "promoted" and refused["decision"] == "refused"

    rest = MlflowClient(tracking_uri=url)  # what a teammate's client sees
    got = rest.get_run(record["run_id"])
    assert got.info.status == "FINISHED" and got.data.metrics["frames"] == 14.0
    assert got.data.tags["lapla.lineage.dvc_lock"] == "match"  # checked by the next stage, over REST
    assert got.data.tags["lapla.params_sha256"] == lineage.params_sha256(entry["params"])
    assert {(d.dataset.name, d.dataset.digest, d.tags[0].value) for d in got.inputs.dataset_inputs} == {
        ("data_in", seen["dvc.deps.data_in"], "dvc.dep"),
        ("out", seen["dvc.outs.out"], "dvc.out"),
    }
    assert got.data.params["extract.metadrive.train_maps"] == "1"
    assert got.data.params["extract.cameras.1.name"] == "CAM_FRONT_LEFT"
    assert got.data.tags["lapla.stage"] == "extract"
    assert rest.get_experiment_by_name("lapla").experiment_id == record["experiment_id"]
    parent = rest.get_run(record["parent_run_id"])
    assert parent.data.tags["lapla.stages_ran"] == "extract,freeze,promote" and parent.info.status == "FINISHED"
    kids = rest.search_runs([record["experiment_id"]], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    assert {k.data.tags["lapla.stage"] for k in kids} == {"extract", "freeze", "promote"}
    assert {m.name for m in rest.search_registered_models()} == {"lapla-prior", "lapla-planner"}
    assert str(rest.get_model_version_by_alias("lapla-prior", "candidate").version) == "1"
    champion = rest.get_model_version_by_alias("lapla-planner", "champion")
    assert str(champion.version) == str(v1.version) and champion.tags["lapla.promotion.decision"] == "promoted"
    assert rest.get_model_version("lapla-planner", worse.version).tags["lapla.promotion.decision"] == "refused"
    artifacts = list(team_server.artifacts.rglob("model.safetensors"))
    assert artifacts, "the prior's artifacts went to the server's artifact root"


@pytest.mark.slow
def test_training_survives_a_server_outage(tmp_path, team_server, monkeypatch):
    """Kill the team server early in a tiny fine-tune and bring it back only after training ended:
    training runs on (asynchronous logging), and every logged step is in the run afterwards (the
    batches MLflow gave up on during the outage are re-sent when the stage ends)."""
    import lightning as L
    from test_vla_common import vla_params, write_dataset, write_prior

    from lapla.config import validate_section
    from lapla.tracking import lightning_logger
    from lapla.vla.train import fit_vla

    factory = FrameFactory()
    data, prior = write_dataset(tmp_path / "data", factory), write_prior(tmp_path)
    params = vla_params(tmp_path, data, train={"steps": 12})
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", team_server.url)
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "1")  # give up quickly: the re-send path must save them
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")
    base = validate_section("base", {})
    events: dict[str, float] = {}

    class Outage(L.Callback):
        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            step = trainer.global_step
            trainer.logger.log_metrics({"outage/step": float(step)}, step=step)
            if step == 3:
                team_server.kill()
                events["killed"] = time.monotonic()

    def restart_after_training():
        while "trained" not in events:
            time.sleep(0.1)
        events["back"] = team_server.start()

    restarter = threading.Thread(target=restart_after_training, daemon=True)
    restarter.start()
    with stage_run("finetune", base, {"vla": params.model_dump()}) as run:
        logger = lightning_logger(run)
        result = fit_vla(
            params, factory.layout, str(prior), 0, logger=logger, callbacks=[Outage()], log=lambda *_: None
        )
        events["trained"] = time.monotonic()
    restarter.join(120)
    assert result.global_step == 12
    assert events["killed"] < events["trained"] < events["back"]  # the whole rest of training ran during the outage
    assert logger._mlflow_client.resent > 0  # MLflow gave up on some batches; they were re-sent
    client = MlflowClient(team_server.url)
    history = client.get_metric_history(run.info.run_id, "outage/step")
    assert {m.step for m in history} == set(range(1, 13))
    assert {m.step for m in client.get_metric_history(run.info.run_id, "train/loss")} >= {4, 9}
    got = client.get_run(run.info.run_id)
    assert got.info.status == "FINISHED" and got.data.params["vla.train.steps"] == "12"
    runs = client.search_runs([got.info.experiment_id], "attributes.run_name = 'finetune'")
    assert [r.info.run_id for r in runs] == [run.info.run_id]  # Lightning opened no run of its own


def test_unreachable_server_fails_fast(project, monkeypatch):
    root, base, params = project
    for uri, named in (
        (f"http://127.0.0.1:{free_port()}", None),
        ("postgresql://lapla:secret@127.0.0.1:1/mlflow", "postgresql://lapla:***@127.0.0.1:1/mlflow"),
    ):
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
        start = time.monotonic()
        with pytest.raises(SystemExit) as info:
            with stage_run("extract", base, params):
                pytest.fail("the stage body must not run")
        assert time.monotonic() - start < 15
        message = str(info.value.code)
        assert message.startswith("extract: ") and (named or uri) in message and "unreachable" in message
        assert "secret" not in message
    assert not (root / "reports" / "extract" / "mlflow_run.json").exists()


# ------------------------------------------------------------------ the parent run, in process


def test_stage_runs_nest_under_one_parent(shared, monkeypatch):
    root, base, params, store = shared
    key = f"key-{uuid.uuid4().hex[:8]}"
    monkeypatch.setenv("LAPLA_PIPELINE_KEY", key)
    monkeypatch.setenv("DVC_EXP_NAME", "quick-fox")
    ids = []
    for stage in ("extract", "prior"):
        monkeypatch.setenv("DVC_STAGE", stage)
        with stage_run(stage, base, params) as run:
            ids.append(run.info.run_id)
    monkeypatch.setenv("DVC_STAGE", "freeze")
    with pytest.raises(RuntimeError):
        with stage_run("freeze", base, params) as run:
            ids.append(run.info.run_id)
            raise RuntimeError("boom")
    client = local_client(store)
    runs = [client.get_run(i) for i in ids]
    parents = {r.data.tags["mlflow.parentRunId"] for r in runs}
    assert len(parents) == 1
    parent = client.get_run(parents.pop())
    assert parent.info.run_name == "quick-fox" and parent.data.tags["lapla.pipeline_key"] == key
    assert parent.data.tags["lapla.stages_ran"] == "extract,prior"
    assert parent.data.tags["lapla.stages_failed"] == "freeze" and parent.info.status == "FAILED"
    assert [r.data.tags["dvc.stage"] for r in runs] == ["extract", "prior", "freeze"]
    assert runs[0].data.tags["lapla.lineage"].startswith("none")  # no DVC project here
    record = json.loads((root / "reports" / "prior" / "mlflow_run.json").read_text())
    assert record["parent_run_id"] == parent.info.run_id


def test_buffered_logger_resends_what_the_async_queue_gave_up_on(monkeypatch):
    """The re-send path of lapla.tracking.logger, with a fake transport: a batch whose asynchronous
    send failed is re-sent until the server takes it; one the server refuses is dropped at once."""
    from concurrent.futures import Future

    from mlflow.entities import Metric
    from mlflow.exceptions import MlflowException
    from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE, TEMPORARILY_UNAVAILABLE
    from mlflow.utils.async_logging.run_operations import RunOperations

    from lapla.tracking.logger import BufferingClient

    sent, answers = [], []

    def fake_log_batch(self, run_id, metrics=(), params=(), tags=(), synchronous=None):
        if synchronous is False:  # the async queue: this send failed (connection refused)
            future = Future()
            future.set_exception(ConnectionError("refused"))
            return RunOperations([future])
        answer = answers.pop(0)
        if answer is not None:
            raise answer
        sent.append((run_id, [m.step for m in metrics]))

    monkeypatch.setattr(MlflowClient, "log_batch", fake_log_batch)
    monkeypatch.setattr(time, "sleep", lambda s: None)
    client = BufferingClient("http://127.0.0.1:1")
    client.log_batch("r1", metrics=[Metric("m", 1.0, 0, 1)], synchronous=False)
    client.log_batch("r1", metrics=[Metric("m", 2.0, 0, 2)], synchronous=False)
    answers[:] = [
        ConnectionError("still down"),
        MlflowException("bad gateway", error_code=TEMPORARILY_UNAVAILABLE),
        None,
        MlflowException("changing param values is not allowed", error_code=INVALID_PARAMETER_VALUE),
    ]
    assert client.drain(timeout=60) == 2
    assert sent == [("r1", [1])] and answers == []  # step 2 was refused by the server: dropped, not retried
    client.log_batch("r1", metrics=[Metric("m", 3.0, 0, 3)], synchronous=False)
    answers[:] = [ConnectionError("down")] * 3
    with pytest.raises(MlflowException, match="could not be sent to http://127.0.0.1:1 within 0 s"):
        client.drain(timeout=0)


def test_runs_of_a_killed_process_are_marked_killed_and_linked(shared, monkeypatch):
    """A run left RUNNING by a process that is gone (kill -9) is set KILLED by the next stage that
    starts, which links to it when it is the same stage; runs of live processes and of other hosts
    are left alone."""
    import psutil

    from lapla.tracking.pipeline import PROCESS_TAG, process_tag

    root, base, params, store = shared
    client = local_client(store)
    with stage_run("extract", base, params) as first:  # creates the experiment if needed
        pass
    exp = first.info.experiment_id
    host, me = socket.gethostname(), psutil.Process()
    stage = f"finetune-{uuid.uuid4().hex[:6]}"
    gone = client.create_run(
        exp,
        tags={
            PROCESS_TAG: f"{host}:{me.pid}:{me.create_time() - 100:.2f}",  # pid reused
            "dvc.stage": stage,
        },
    )
    live = client.create_run(exp, tags={PROCESS_TAG: process_tag(), "dvc.stage": stage})
    elsewhere = client.create_run(exp, tags={PROCESS_TAG: "another-host:1:1.00", "dvc.stage": stage})
    monkeypatch.setenv("DVC_STAGE", stage)
    with stage_run("finetune", base, params) as run:
        pass
    got = client.get_run(gone.info.run_id)
    assert got.info.status == "KILLED" and "is gone" in got.data.tags["lapla.killed"]
    assert client.get_run(live.info.run_id).info.status == "RUNNING"
    assert client.get_run(elsewhere.info.run_id).info.status == "RUNNING"
    new = client.get_run(run.info.run_id)
    assert new.data.tags["lapla.resumes_run"] == gone.info.run_id and new.data.tags[PROCESS_TAG] == process_tag()
    for r in (live, elsewhere):
        client.set_terminated(r.info.run_id, "FINISHED")
