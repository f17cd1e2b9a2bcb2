"""The `quantizers` stage for real (`python pipeline/quantizers.py`, shrunk settings): the 12 fits
over two worker processes give the same result.json files as in one process, each fit is an MLflow
child run of the stage's run, and quantization_report reads them."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, repo_params, venv_env, write_params

from lapla.data.shards import write_trajectories
from lapla.data.sources.bicycle import iter_trajectories

pytestmark = pytest.mark.slow


def project(root: Path, workers: int) -> Path:
    params = repo_params()
    layout = params["extract"]["layout"]
    rows = list(iter_trajectories(24, 40, layout["dt"], seed=0))
    write_trajectories(root / "corpus" / "bicycle.parquet", rows)
    params["prior"]["corpus"] = str(root / "corpus")
    params["prior"]["train"].update(batch_size=32, val_windows=256)
    params["quantizers"].update(steps=3, kdisk_samples=300, spiral_steps=12, workers=workers)
    write_params(root, params)
    return root


def run(root: Path, script: str) -> str:
    env = venv_env(PYTHONPATH=str(REPO / "src"), OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true")
    for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT", "DVC_STAGE"):
        env.pop(var, None)
    proc = subprocess.run(
        [sys.executable, str(REPO / "pipeline" / script)],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr[-4000:]
    return proc.stdout


def results(root: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in (root / "reports" / "quantizers").glob("*/result.json")}


def test_twelve_fits_over_two_processes_equal_fits_in_this_one(tmp_path, monkeypatch):
    import importlib.util

    from lapla.config import load_section

    two = project(tmp_path / "two", workers=2)
    log = run(two, "quantizers.py")
    got = results(two)
    assert sorted(got) == sorted(f"{m}-{s}" for m in ("kdisk", "vq", "resvq", "resvq_hist") for s in range(3))
    spec = importlib.util.spec_from_file_location("quantizers_stage", REPO / "pipeline" / "quantizers.py")
    stage = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stage)
    monkeypatch.chdir(two)
    sections = [load_section(name, two / "params.yaml") for name in ("base", "extract", "prior", "quantizers")]
    for method, size in (("kdisk", 1), ("resvq_hist", 0)):  # bit for bit: a fit does not depend on its process
        result, _, _ = stage.fit(method, size, *sections)
        assert json.loads(json.dumps(result)) == got[f"{method}-{size}"]
    assert got["resvq_hist-2"]["codebook_sizes"] == [64, 64, 128, 128] and got["kdisk-0"]["codebook_sizes"] == [96]
    assert all("train_seconds" not in r["metrics"] for r in got.values())
    assert log.count("quantizer ") == 12
    record = json.loads((two / "reports" / "quantizers" / "mlflow_run.json").read_text())
    with sqlite3.connect(two / "mlflow.db") as db:
        children = dict(
            db.execute(
                "SELECT r.name, t.value FROM runs r JOIN tags t ON t.run_uuid = r.run_uuid "
                "WHERE t.key = 'mlflow.parentRunId'"
            )
        )
        ade = db.execute("SELECT COUNT(*) FROM metrics WHERE key = 'quantizer/ade'").fetchone()[0]
    assert {k for k, v in children.items() if v == record["run_id"]} == {f"quantizers@{n}" for n in got}
    assert ade == 12
    report = run(two, "quantization_report.py")
    assert "K-Disk" in report and (two / "reports" / "prior" / "quantization.json").is_file()
    # the table is also an image, logged beside the markdown (what the run page shows inline)
    assert (two / "reports" / "prior" / "quantization.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with sqlite3.connect(two / "mlflow.db") as db:
        (artifact_uri,) = db.execute("SELECT artifact_uri FROM runs WHERE name = 'quantization_report'").fetchone()
    assert (Path(artifact_uri.removeprefix("file://")) / "quantization.png").is_file()
