"""A pipeline's outputs round-trip through a local-directory DVC remote (the shared-filesystem
remote of the README), and the run-cache lets another workspace skip finished stages.

A throwaway git + DVC project with three stages shaped like lapla's: ``prepare`` (a directory out
and metrics with ``cache: false``, like extract), ``features`` (cached outs only) and ``train`` (a
``persist`` out, like finetune's checkpoints). Each command appends its name to a log outside the
workspace, so the test knows which stages really ran. What the run-cache can restore on another
machine depends on the stage (DVC 3.67):

* through a remote (``dvc push/pull --run-cache`` + ``dvc repro --pull``): stages whose outs are
  all cached; ``dvc push`` never uploads ``cache: false`` outs, so such a stage runs again;
* through a shared cache directory (``dvc cache dir`` on a shared filesystem): also stages with
  ``cache: false`` outs (DVC commits those to the cache for the run-cache);
* never: a stage with a ``persist`` out (DVC keeps no run-cache for it); such a stage is skipped
  through the committed ``dvc.lock`` + ``dvc pull`` instead.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

import pytest
from conftest import venv_env

pytestmark = pytest.mark.slow

DVC_YAML = """stages:
  prepare:
    cmd: python prepare.py
    deps: [prepare.py]
    params: [prepare]
    outs: [data/prepared]
    metrics:
      - reports/prepare/metrics.json:
          cache: false
  features:
    cmd: python features.py
    deps: [features.py, data/prepared]
    outs: [data/features.bin]
  train:
    cmd: python train.py
    deps: [train.py, data/prepared, data/features.bin]
    params: [train]
    outs:
      - models/checkpoints:
          persist: true
      - models/planner
    metrics:
      - reports/train/metrics.json:
          cache: false
"""

PREPARE = """import json, os, pathlib, yaml
p = yaml.safe_load(open("params.yaml"))["prepare"]
open(os.environ["RUN_LOG"], "a").write("prepare\\n")
out = pathlib.Path("data/prepared"); out.mkdir(parents=True, exist_ok=True)
for i in range(p["shards"]):
    (out / f"shard-{i}.bin").write_bytes(bytes([i]) * (1000 + 10 * p["scale"]))
pathlib.Path("reports/prepare").mkdir(parents=True, exist_ok=True)
json.dump({"shards": p["shards"]}, open("reports/prepare/metrics.json", "w"))
"""

FEATURES = """import hashlib, os, pathlib
open(os.environ["RUN_LOG"], "a").write("features\\n")
data = b"".join(f.read_bytes() for f in sorted(pathlib.Path("data/prepared").iterdir()))
pathlib.Path("data/features.bin").write_bytes(hashlib.sha512(data).digest() * 16)
"""

TRAIN = """import hashlib, json, os, pathlib, yaml
p = yaml.safe_load(open("params.yaml"))["train"]
open(os.environ["RUN_LOG"], "a").write("train\\n")
h = hashlib.sha256(b"".join(f.read_bytes() for f in sorted(pathlib.Path("data/prepared").iterdir())))
h.update(str(p["steps"]).encode())
for d in ("models/checkpoints", "models/planner", "reports/train"):
    pathlib.Path(d).mkdir(parents=True, exist_ok=True)
pathlib.Path("models/checkpoints/last.ckpt").write_text(h.hexdigest())
pathlib.Path("models/planner/weights.bin").write_bytes(h.digest() * 64)
json.dump({"loss": int(h.hexdigest()[:6], 16) / 2**24}, open("reports/train/metrics.json", "w"))
"""


def _params(scale: int) -> str:
    return f"prepare:\n  shards: 3\n  scale: {scale}\ntrain:\n  steps: 4\n"


def _run(cwd: Path, env: dict, *cmd: str) -> subprocess.CompletedProcess:
    proc = subprocess.run(list(cmd), cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


def _digest(root: Path) -> dict[str, str]:
    """sha256 of every file of the pipeline's outputs."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for d in ("data", "models", "reports")
        for p in sorted((root / d).rglob("*"))
        if p.is_file()
    }


def _ran(log: Path) -> list[str]:
    return log.read_text().split() if log.exists() else []


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dvc_remote")
    a, remote, log = tmp / "a", tmp / "remote", tmp / "runs.log"
    a.mkdir()
    env = venv_env(
        RUN_LOG=str(log),
        DVC_NO_ANALYTICS="1",
        GIT_AUTHOR_NAME="t",
        GIT_AUTHOR_EMAIL="t@t",
        GIT_COMMITTER_NAME="t",
        GIT_COMMITTER_EMAIL="t@t",
    )
    (a / "dvc.yaml").write_text(DVC_YAML)
    (a / "prepare.py").write_text(PREPARE)
    (a / "features.py").write_text(FEATURES)
    (a / "train.py").write_text(TRAIN)
    (a / "params.yaml").write_text(_params(1))
    _run(a, env, "git", "init", "-q", "-b", "main")
    _run(a, env, "dvc", "init", "-q")
    _run(a, env, "dvc", "config", "core.autostage", "true")
    _run(a, env, "dvc", "remote", "add", "-d", "shared", str(remote))  # a shared filesystem path
    _run(a, env, "dvc", "repro")
    _run(a, env, "git", "add", "-A")
    _run(a, env, "git", "commit", "-q", "-m", "pipeline and its lock")
    _run(a, env, "dvc", "push", "--run-cache")
    return {"tmp": tmp, "a": a, "remote": remote, "log": log, "env": env}


def test_pull_restores_the_outputs_in_a_fresh_clone(project):
    tmp, a, env, log = project["tmp"], project["a"], project["env"], project["log"]
    assert _ran(log) == ["prepare", "features", "train"]
    assert any((project["remote"] / "files" / "md5").rglob("*")), "nothing was pushed"
    assert any((project["remote"] / "runs").rglob("*")), "the run-cache was not pushed"
    b = tmp / "b"
    _run(tmp, env, "git", "clone", "-q", str(a), str(b))
    assert not (b / "data" / "prepared").exists() and not (b / "models" / "planner").exists()
    _run(b, env, "dvc", "pull")
    assert _digest(b) == _digest(a)
    status = json.loads(_run(b, env, "dvc", "status", "--json").stdout or "{}")
    assert status == {}, status
    _run(b, env, "dvc", "repro")
    assert _ran(log) == ["prepare", "features", "train"]  # nothing ran again


@pytest.fixture(scope="module")
def changed(project):
    """Workspace A runs a params change and pushes it with --run-cache, committing nothing."""
    a, env, log = project["a"], project["env"], project["log"]
    (a / "params.yaml").write_text(_params(7))
    _run(a, env, "dvc", "repro")
    assert _ran(log)[3:] == ["prepare", "features", "train"]
    _run(a, env, "dvc", "push", "--run-cache")
    return project


def _clone_with_the_change(project, name: str) -> Path:
    ws = project["tmp"] / name
    _run(project["tmp"], project["env"], "git", "clone", "-q", str(project["a"]), str(ws))  # the old lock
    (ws / "params.yaml").write_text(_params(7))
    return ws


def test_run_cache_through_the_remote(changed):
    """`dvc pull --run-cache` + `dvc repro --pull`: `features` (cached outs only) is restored from
    the run-cache; `prepare` runs again (its cache: false metrics were never pushed), and so does
    `train` (persist)."""
    project = changed
    c = _clone_with_the_change(project, "c")
    before = len(_ran(project["log"]))
    _run(c, project["env"], "dvc", "pull", "--run-cache")
    out = _run(c, project["env"], "dvc", "repro", "--pull").stdout
    assert "Stage 'features' is cached - skipping run" in out, out
    assert _ran(project["log"])[before:] == ["prepare", "train"], out
    assert _digest(c) == _digest(project["a"])


def test_run_cache_through_a_shared_cache(changed):
    """A workspace whose DVC cache is the shared one (here: A's) restores `prepare` and
    `features` from the run-cache; only `train` (persist) runs."""
    project = changed
    d = _clone_with_the_change(project, "d")
    _run(d, project["env"], "dvc", "cache", "dir", str(project["a"] / ".dvc" / "cache"))
    before = len(_ran(project["log"]))
    out = _run(d, project["env"], "dvc", "repro").stdout
    assert out.count("is cached - skipping run") == 2, out
    assert _ran(project["log"])[before:] == ["train"], out
    assert _digest(d) == _digest(project["a"])
