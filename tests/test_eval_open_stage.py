"""The eval_open stage's logic on a tiny trained planner: every row, the camera-use check, the
planner's identity, the table and the BEV figures."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from conftest import FrameFactory
from test_vla_common import tiny_planner

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    from lapla.config import validate_section
    from lapla.eval import run_open

    tmp = tmp_path_factory.mktemp("eval_open")
    planner = tiny_planner(tmp, FrameFactory())
    params = validate_section("eval_open", {"planner": str(planner), "ego_mlp": {"steps": 5}, "plot_frames": 2})
    return tmp, planner, run_open.run(params, str(tmp / "data"), 0)


def test_rows_cover_planner_oracle_blanked_and_baselines(scored):
    _, planner, result = scored
    labels = [label for label, _ in result["rows"]]
    assert sorted(labels) == sorted(
        [
            "LaPla M3 (N=1 plan)",
            "LaPla M3 (N=4 oracle)",
            "LaPla M3 (N=1 plan, cameras blanked)",
            "constant velocity",
            "ego-status MLP",
        ]
    )
    rows = dict(result["rows"])
    for label, r in rows.items():
        if "oracle" in label:
            continue
        for conv in ("uniad", "stp3"):
            assert np.isfinite(r[conv]["l2_avg"]) and 0 <= r[conv]["collision_avg"] <= 100, (label, conv)
    from lapla.vla.planner import artifact_digest

    info = result["planner"]
    assert info["digest"] == artifact_digest(planner) and info["variant"] == "M3" and info["candidates"] == 4
    assert info["cameras_blanked_plan_change_m"] >= 0
    assert info["heading_vs_travel_max_rad"] < 0.05  # returned yaws follow the returned path on the val set


def test_heading_vs_travel_measures_disagreement():
    from lapla.eval.run_open import heading_vs_travel

    t = np.arange(1, 7, dtype=np.float64)
    straight = np.stack([3 * t, 0 * t, 0 * t], -1)[None]
    assert heading_vs_travel(straight) == 0.0
    assert heading_vs_travel(straight + [0, 0, 0.6]) == pytest.approx(0.6)


def test_table_and_figures(scored, tmp_path):
    from lapla.eval import run_open

    _, _, result = scored
    text = run_open.table(result)
    assert "cameras blanked" in text and "paper" in text.lower()
    paths = run_open.write_figures(result["figures"], tmp_path / "bev")
    assert sorted(p.name for p in paths) == sorted({"lapla_m3.png", "constant_velocity.png", "ego-status_mlp.png"})
    assert all(p.stat().st_size > 1000 for p in paths)
    json.dumps(result["by_command"])  # serialisable


def test_blanking_changes_the_plan(scored):
    """The tiny model reads its cameras at all: blanking them moves the plan."""
    _, _, result = scored
    assert result["planner"]["cameras_blanked_plan_change_m"] > 1e-4


def test_stage_script_logs_every_row_to_mlflow(scored):
    """pipeline/eval_open.py end to end in a throwaway project: metrics.json, table, figures, and
    every row's metrics accepted by MLflow (names are sanitised), the planner's under stable names."""
    import sqlite3
    import subprocess
    import sys

    from conftest import REPO, repo_params, venv_env, write_params

    tmp, planner, _ = scored
    project = tmp / "project"
    project.mkdir()
    params = repo_params()
    params["extract"]["output"] = str(tmp / "data")
    params["eval_open"].update(
        {"planner": str(planner), "ego_mlp": {"hidden": 16, "steps": 5, "lr": 0.01}, "plot_frames": 2}
    )
    write_params(project, params)
    env = venv_env(OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true")
    for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT", "DVC_EXP_NAME", "LAPLA_PIPELINE_RUN_ID"):
        env.pop(var, None)
    proc = subprocess.run(
        [sys.executable, str(REPO / "pipeline" / "eval_open.py")],
        cwd=project,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((project / "reports" / "eval_open" / "metrics.json").read_text())
    assert "LaPla M3 (N=1 plan, cameras blanked)" in metrics["rows"]
    assert (project / "reports" / "eval_open" / "table.md").is_file()
    run_id = json.loads((project / "reports" / "eval_open" / "mlflow_run.json").read_text())["run_id"]
    with sqlite3.connect(project / "mlflow.db") as db:
        keys = {k for (k,) in db.execute("SELECT DISTINCT key FROM metrics WHERE run_uuid = ?", (run_id,))}
    assert "open_loop/uniad/l2_3s" in keys and "open_loop/stp3/collision_avg" in keys
    assert any(k.startswith("open_loop/lapla_m3_n_1_plan_cameras_blanked/uniad/") for k in keys)
    assert any(k.startswith("open_loop/constant_velocity/uniad/") for k in keys)
