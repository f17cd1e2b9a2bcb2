"""Lineage: one parent run per pipeline execution with a child per stage that ran, the DVC md5 of
every dep and out and a params hash on each child (equal to dvc.lock), and datasets whose digest
is the DVC md5.

A two-stage toy project (stages written here, each a real `lapla.tracking.stage_run` user) runs
under real `dvc repro` in a throwaway git + DVC repo; the tests run in file order. (The real
dvc.yaml under `dvc exp run`, no-op repros and `dvc exp show`: tests/test_pipeline_dvc.py.)"""

from __future__ import annotations

import json
import shutil
import subprocess
import textwrap
from pathlib import Path

import pytest
import yaml
from conftest import REPO, git_commit_all, venv_env
from mlflow.tracking import MlflowClient
from mlflow_store import fresh_store

from lapla.tracking import lineage, pipeline

STAGE_SCRIPT = """
import sys
from pathlib import Path
import yaml
from lapla.config import validate_section
from lapla.tracking import stage_run

name = sys.argv[1]
raw = yaml.safe_load(open("params.yaml"))
base = validate_section("base", raw["base"])
with stage_run(name, base, {"toy": raw["toy"]}):
    if name == "make":
        out = Path("data/out")
        out.mkdir(parents=True, exist_ok=True)
        n = raw["toy"]["n"]
        (out / "numbers.txt").write_text(" ".join(str(i) for i in range(n)) + "\\n")
        (out / "input_copy.txt").write_text(Path("data_in/raw.txt").read_text())
    else:
        total = sum(int(x) for x in Path("data/out/numbers.txt").read_text().split())
        Path("models").mkdir(exist_ok=True)
        Path("models/result.txt").write_text(f"{raw['toy']['label']} {total}\\n")
"""

DVC_YAML = """
stages:
  make:
    cmd: python stage.py make
    deps: [stage.py, data_in]
    params: [toy.n]
    outs: [data/out]
    metrics:
      - reports/make/mlflow_run.json:
          cache: false
  use:
    cmd: python stage.py use
    deps: [stage.py, data/out]
    params: [toy.label]
    outs: [models/result.txt]
    metrics:
      - reports/use/mlflow_run.json:
          cache: false
"""


pytestmark = pytest.mark.slow  # real DVC runs (the units at the end take a second)


def dvc(repo, *args, timeout=300):
    proc = subprocess.run(
        ["dvc", *args], cwd=repo["root"], env=repo["env"], capture_output=True, text=True, timeout=timeout
    )
    if proc.returncode != 0:
        pytest.fail(f"dvc {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc.stdout + proc.stderr


def all_runs(repo) -> list:
    client = repo["client"]
    exp = client.get_experiment_by_name("lapla")
    return client.search_runs([exp.experiment_id], max_results=1000, order_by=["start_time ASC"]) if exp else []


def parents(repo) -> list:
    return [r for r in all_runs(repo) if pipeline.KEY_TAG in r.data.tags]


def children(repo, parent_id: str) -> dict:
    return {r.data.tags["dvc.stage"]: r for r in all_runs(repo) if r.data.tags.get("mlflow.parentRunId") == parent_id}


def write_params(root: Path, label: str = "a", n: int = 5) -> None:
    params = {"base": {"tracking_uri": "sqlite:///mlflow.db", "experiment": "lapla"}, "toy": {"n": n, "label": label}}
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


@pytest.fixture(scope="module")
def repo(tmp_path_factory):
    root = tmp_path_factory.mktemp("lineage-project")
    (root / "stage.py").write_text(textwrap.dedent(STAGE_SCRIPT))
    (root / "dvc.yaml").write_text(DVC_YAML)
    (root / "data_in").mkdir()
    (root / "data_in" / "raw.txt").write_text("raw input\n")
    (root / ".gitignore").write_text("mlflow.db\nmlartifacts/\n")
    shutil.copy(REPO / ".dvcignore", root / ".dvcignore")
    write_params(root)
    fresh_store(root)
    env = venv_env(OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true", DVC_NO_ANALYTICS="1")
    for var in (
        "MLFLOW_TRACKING_URI",
        "DVC_ROOT",
        "DVC_EXP_NAME",
        "DVC_EXP_BASELINE_REV",
        "DVC_STAGE",
        pipeline.KEY_ENV,
    ):
        env.pop(var, None)
    git_commit_all(root, "toy")
    subprocess.run(["dvc", "init", "-q"], cwd=root, env=env, check=True)
    git_commit_all(root, "dvc init")
    repo = {"root": root, "env": env, "client": MlflowClient(f"sqlite:///{root}/mlflow.db")}
    repo["first_output"] = dvc(repo, "repro")
    return repo


def test_one_parent_with_a_child_per_stage(repo):
    [parent] = parents(repo)
    kids = children(repo, parent.info.run_id)
    assert set(kids) == {"make", "use"} and len(all_runs(repo)) == 3
    tags = parent.data.tags
    assert tags["lapla.stages_ran"] == "make,use" and tags["lapla.stages_cached"] == ""
    assert tags["lapla.stages_failed"] == "" and parent.info.status == "FINISHED"
    assert tags["lapla.pipeline_command"] == "dvc repro"
    assert parent.data.params["toy.n"] == "5" and parent.data.params["base.experiment"] == "lapla"
    commit = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=repo["root"], capture_output=True, text=True
    ).stdout.strip()
    for name, run in kids.items():
        assert run.info.status == "FINISHED" and run.info.run_name == name
        assert run.data.tags["lapla.stage"] == name and run.data.tags["mlflow.source.git.commit"] == commit
        assert run.data.tags["lapla.git_dirty"] == "false"
        record = json.loads((repo["root"] / "reports" / name / "mlflow_run.json").read_text())
        assert record["run_id"] == run.info.run_id and record["parent_run_id"] == parent.info.run_id
        assert record["tracking_uri"] == "sqlite:///mlflow.db"
    assert tags["mlflow.source.git.commit"] == commit


def test_lineage_tags_match_dvc_lock(repo):
    lock = lineage.read_lock(repo["root"])
    [parent] = parents(repo)
    kids = children(repo, parent.info.run_id)
    for name, run in kids.items():
        entry, tags = lock[name], run.data.tags
        assert lineage.lock_mismatches(tags, entry) == []
        for dep in entry["deps"]:
            assert tags[f"dvc.deps.{dep['path']}"] == dep["md5"]
        for out in entry["outs"]:
            assert tags[f"dvc.outs.{out['path']}"] == out["md5"]
        assert tags["lapla.params_sha256"] == lineage.params_sha256(entry["params"])
    assert kids["make"].data.tags["dvc.deps.data_in"].endswith(".dir")
    assert kids["make"].data.tags["dvc.outs.data/out"] == kids["use"].data.tags["dvc.deps.data/out"]
    # the next stage of the pipeline run compared the earlier child with the dvc.lock DVC wrote after it
    assert kids["make"].data.tags["lapla.lineage.dvc_lock"] == "match"


def test_datasets_carry_the_dvc_md5(repo):
    lock = lineage.read_lock(repo["root"])
    md5 = {e["path"]: e["md5"] for st in lock.values() for e in st["deps"] + st["outs"]}
    [parent] = parents(repo)
    kids = children(repo, parent.info.run_id)

    def inputs(run):
        return {
            (d.dataset.name, d.dataset.digest, d.tags[0].value, d.dataset.source_type)
            for d in run.inputs.dataset_inputs
        }

    assert inputs(kids["make"]) == {
        ("data_in", md5["data_in"], "dvc.dep", "dvc"),
        ("data/out", md5["data/out"], "dvc.out", "dvc"),
    }
    assert inputs(kids["use"]) == {
        ("data/out", md5["data/out"], "dvc.dep", "dvc"),
        ("models/result.txt", md5["models/result.txt"], "dvc.out", "dvc"),
    }
    source = json.loads(kids["use"].inputs.dataset_inputs[0].dataset.source)
    assert set(source) == {"path", "md5", "rev"} and source["rev"] == kids["use"].data.tags["mlflow.source.git.commit"]


def test_cached_stage_is_recorded_on_the_new_parent(repo):
    before = {r.info.run_id for r in all_runs(repo)}
    write_params(repo["root"], label="b")
    dvc(repo, "repro")
    new = [r for r in all_runs(repo) if r.info.run_id not in before]
    assert len(new) == 2  # a new parent and the one stage whose params changed
    [parent] = [r for r in new if pipeline.KEY_TAG in r.data.tags]
    assert parent.data.tags["lapla.stages_ran"] == "use" and parent.data.tags["lapla.stages_cached"] == "make"
    kids = children(repo, parent.info.run_id)
    assert set(kids) == {"use"}
    assert kids["use"].data.tags["lapla.git_dirty"] == "true"  # params.yaml changed since the commit
    assert lineage.lock_mismatches(kids["use"].data.tags, lineage.read_lock(repo["root"])["use"]) == []


# ------------------------------------------------------------------ units


def test_dvc_args():
    assert pipeline.dvc_args(["/venv/bin/python", "/venv/bin/dvc", "repro", "-q"]) == ["repro", "-q"]
    assert pipeline.dvc_args(["dvc", "exp", "run"]) == ["exp", "run"]
    assert pipeline.dvc_args(["python3", "-m", "dvc", "repro"]) == ["repro"]
    assert pipeline.dvc_args(["python", "pipeline/extract.py"]) is None
    assert pipeline.dvc_args(["bash", "-c", "dvc repro"]) is None
    assert pipeline.dvc_args([]) is None


def test_pipeline_key(monkeypatch):
    assert pipeline.pipeline_key() is None  # not run by DVC
    monkeypatch.setenv("DVC_STAGE", "extract")
    assert pipeline.pipeline_key() is None  # DVC_STAGE alone: no dvc process above this one
    monkeypatch.setenv(pipeline.KEY_ENV, "ci-build-42")
    assert pipeline.pipeline_key() == ("ci-build-42", "LAPLA_PIPELINE_KEY=ci-build-42")


def test_params_hash_and_mismatches():
    entry = {
        "deps": [{"path": "a", "md5": "1" * 32}],
        "outs": [{"path": "o", "md5": "2" * 32 + ".dir"}],
        "params": {"params.yaml": {"x.y": 1, "z": {"b": [1, 2], "a": 0.5}}},
    }
    same = {"params.yaml": {"z": {"a": 0.5, "b": [1, 2]}, "x.y": 1}}
    assert lineage.params_sha256(same) == lineage.params_sha256(entry["params"])
    assert lineage.params_sha256({"params.yaml": {"x.y": 2}}) != lineage.params_sha256({"params.yaml": {"x.y": 1}})
    tags = lineage.lock_tags(entry)
    assert lineage.lock_mismatches(tags, entry) == []
    bad = lineage.lock_mismatches({**tags, "dvc.outs.o": "3" * 32}, entry)
    assert bad == [f"dvc.outs.o: run {'3' * 32}, dvc.lock {'2' * 32}.dir"]
    assert lineage.lock_mismatches({}, entry)[0].startswith("dvc.deps.a: run missing")


def test_verify_children_flags_a_mismatch(tmp_path):
    fresh_store(tmp_path)
    client = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    exp = client.create_experiment("lapla", artifact_location=(tmp_path / "art").as_uri())
    entry = {"deps": [{"path": "d", "md5": "a" * 32}], "outs": [{"path": "o", "md5": "b" * 32}], "params": {}}
    (tmp_path / "dvc.lock").write_text(yaml.safe_dump({"schema": "2.0", "stages": {"s1": entry, "s2": entry}}))
    parent = client.create_run(exp).info.run_id
    good = {**lineage.lock_tags(entry), "dvc.stage": "s1", "mlflow.parentRunId": parent}
    ids = []
    for tags in (good, {**good, "dvc.stage": "s2", "dvc.outs.o": "c" * 32}):
        run = client.create_run(exp, tags=tags)
        client.set_terminated(run.info.run_id)
        ids.append(run.info.run_id)
    pipeline.verify_children(client, exp, parent, tmp_path)
    assert client.get_run(ids[0]).data.tags["lapla.lineage.dvc_lock"] == "match"
    assert client.get_run(ids[1]).data.tags["lapla.lineage.dvc_lock"].startswith("mismatch: dvc.outs.o: run ccc")
