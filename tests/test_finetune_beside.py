"""The finetune stage's `--beside ar_tokens` (dvc.yaml's cmd): the AR-tokens baseline trained with the
default's settings, side by side in a process of its own where there are cores for both, else one
after the other; the same planners either way, one stage run with the variant as its child run.

Each run goes through the stage's real entry (``python -m lapla.launch pipeline/finetune.py
--beside ar_tokens``) in a scratch project: the repo's params.yaml with the tiny VLA of
test_vla_common, synthetic frames and a tiny frozen prior. "serial" is pinned to one core (so the
variants cannot go side by side); "torchrun" is 2 DDP processes, where each rank trains both in turn.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import FrameFactory
from test_vla_common import finetune_project, run_finetune, write_dataset, write_prior

pytestmark = pytest.mark.slow

CORES = len(os.sched_getaffinity(0))
TIMING = {"train_seconds", "backbone_seconds", "stage_seconds"}


def _run(root: Path, preexec_fn=None) -> subprocess.CompletedProcess:
    return run_finetune(root, "--beside", "ar_tokens", preexec_fn=preexec_fn)


def _stage():
    from conftest import REPO

    spec = importlib.util.spec_from_file_location("finetune_stage", REPO / "pipeline" / "finetune.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(path)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    if CORES < 2:
        pytest.skip("side by side needs 2 cores")
    tmp = tmp_path_factory.mktemp("beside")
    data = write_dataset(tmp / "data", FrameFactory(), n_train=8, n_val=4)
    prior = write_prior(tmp)
    out = {}
    for name, launcher, devices, cores in (
        ("side", "local", 1, None),
        ("serial", "local", 1, {sorted(os.sched_getaffinity(0))[0]}),
        ("torchrun", "torchrun", 2, None),
    ):
        root = finetune_project(tmp / name, data, prior, launcher, devices)
        proc = _run(root, (lambda cores=cores: os.sched_setaffinity(0, cores)) if cores else None)
        assert proc.returncode == 0, f"{name}:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
        out[name] = (root, proc)
    return out


def test_side_by_side_only_where_there_are_cores(runs):
    assert "finetune: M3, ar_tokens: side by side, one process each" in runs["side"][1].stdout
    assert "one after the other (1 core for 2 variants at vla.train.threads = 1)" in runs["serial"][1].stdout
    assert "one after the other (each variant takes every device and process of the run)" in runs["torchrun"][1].stdout
    for name in runs:  # each variant's summary, printed once (rank 1 of the torchrun run trains only)
        out = runs[name][1].stdout
        assert out.count("finetune: M3: val L2") == out.count("finetune: ar_tokens: val L2") == 1, (name, out[-2000:])


def test_side_by_side_trains_the_same_planners(runs):
    (side, _), (serial, _) = runs["side"], runs["serial"]
    for planner in ("planner", "planner_ar_tokens"):
        assert (side / "models" / planner / "config.json").is_file()
        assert _digest(side / "models" / planner) == _digest(serial / "models" / planner), planner
    for report in ("finetune", "finetune_ar_tokens"):
        one, two = (json.loads((r / "reports" / report / "metrics.json").read_text()) for r in (side, serial))
        assert {k: v for k, v in one.items() if k not in TIMING} == {k: v for k, v in two.items() if k not in TIMING}
    ar = json.loads((side / "reports" / "finetune_ar_tokens" / "metrics.json").read_text())
    assert ar["global_step"] == 4 and "vocabulary/prior/ade_val_m" in ar  # the ar_tokens variant's own report
    ddp = json.loads((runs["torchrun"][0] / "reports" / "finetune_ar_tokens" / "metrics.json").read_text())
    assert ddp["world_size"] == 2 and ddp["global_step"] == 4


def test_the_variant_is_a_child_of_the_stage_run(runs):
    for name, (root, _) in runs.items():
        stage = json.loads((root / "reports" / "finetune" / "mlflow_run.json").read_text())
        child = json.loads((root / "reports" / "finetune_ar_tokens" / "mlflow_run.json").read_text())
        assert child["parent_run_id"] == stage["run_id"] != child["run_id"], name
        assert child["tracking_uri"] == stage["tracking_uri"] == "sqlite:///mlflow.db", name  # as configured
        with sqlite3.connect(root / "mlflow.db") as db:
            runs_ = dict(db.execute("SELECT run_uuid, status FROM runs").fetchall())
            names = dict(db.execute("SELECT run_uuid, name FROM runs").fetchall())
            tags = dict(db.execute("SELECT key, value FROM tags WHERE run_uuid = ?", (child["run_id"],)))
            keys = {r[0] for r in db.execute("SELECT DISTINCT key FROM metrics WHERE run_uuid = ?", (child["run_id"],))}
            variant = dict(db.execute("SELECT key, value FROM params WHERE run_uuid = ?", (child["run_id"],)))
        assert runs_ == {stage["run_id"]: "FINISHED", child["run_id"]: "FINISHED"}, (name, runs_)
        assert names[child["run_id"]] == "finetune@ar_tokens" and names[stage["run_id"]] == "finetune"
        assert tags["mlflow.parentRunId"] == stage["run_id"] and tags["lapla.stage"] == "finetune_ar_tokens"
        assert variant["vla.variant"] == "ar_tokens" and variant["vla.output"] == "models/planner_ar_tokens"
        assert {"finetune/val/l2_3s", "val/l2_3s"} <= keys  # the stage's summary and Lightning's curve


def test_a_failed_variant_fails_the_stage(tmp_path):
    if CORES < 2:
        pytest.skip("side by side needs 2 cores")
    data = write_dataset(tmp_path / "data", FrameFactory(), n_train=8, n_val=4)
    # LaPla's own training: minutes, unless the failure stops it
    root = finetune_project(tmp_path / "p", data, write_prior(tmp_path), steps=2000)
    (root / "models").mkdir()
    (root / "models" / "finetune_ar_tokens").write_text("not a folder\n")  # the variant cannot write here
    proc = _run(root, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))  # as `nohup dvc repro &`
    assert proc.returncode != 0
    assert "finetune: the variants trained beside M3 failed: ar_tokens (exit code 1)" in proc.stderr, proc.stderr[
        -3000:
    ]
    assert "finetune: ar_tokens (exit code 1) failed beside M3: stopping M3" in proc.stderr
    assert not (root / "reports" / "finetune" / "mlflow_run.json").exists()  # the stage recorded no success
    assert not (root / "reports" / "finetune" / "metrics.json").exists()  # LaPla stopped before its end
    with sqlite3.connect(root / "mlflow.db") as db:
        statuses = dict(db.execute("SELECT name, status FROM runs").fetchall())
    assert statuses == {"finetune": "FAILED", "finetune@ar_tokens": "FAILED"}, statuses
    assert (root / "models" / "finetune_ar_tokens").read_text() == "not a folder\n"


def test_the_stop_polls_the_variants_and_needs_no_signal():
    """The callback that stops the default's training raises at its next batch once a variant has
    failed, and not while the variants run or after they succeed."""
    stage = _stage()
    ok = subprocess.Popen([sys.executable, "-c", "pass"])
    running = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        ok.wait()
        stop = stage.stop_when_beside_fails([("ok", ok), ("running", running)], "M3")
        stop.on_train_batch_end(None, None, None, None, 0)  # nothing failed yet
        running.kill()
        running.wait()
        with pytest.raises(stage.BesideFailed, match=f"running \\(exit code {-signal.SIGKILL}\\)"):
            stop.on_train_batch_end(None, None, None, None, 1)
        with pytest.raises(stage.BesideFailed):
            stop.on_fit_start(None, None)
    finally:
        running.kill()
