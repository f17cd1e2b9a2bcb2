"""`make check-repro` (scripts/check_repro.py): the judging of a reproduction against the committed
metrics, on a real git + DVC project whose metrics moved (the full rerun is the pipeline itself)."""

from __future__ import annotations

import json
import subprocess
import sys

import yaml
from conftest import REPO, git, git_commit_all, venv_env

sys.path.insert(0, str(REPO / "scripts"))
import check_repro  # noqa: E402

TOLERANCE = yaml.safe_load((REPO / "configs" / "repro_tolerance.yaml").read_text())


def test_judge_exact_by_default_and_skips_timings():
    metrics = {
        "reports/eval_closed/metrics.json:rows.LaPla M3.success_rate": {"old": 66.7, "new": 66.7},
        "reports/eval_closed/metrics.json:rows.LaPla M3.offroad_rate": {"old": 13.3, "new": 15.0},
        "reports/eval_closed/metrics.json:timing.LaPla M3.wall_s": {"old": 400.0, "new": 250.0},
        "reports/eval_closed/metrics.json:rows.LaPla M3.planner_fps": {"old": 12.1, "new": 20.3},
        "reports/extract/metrics.json:extract_seconds": {"old": 315.0, "new": 200.0},
        "reports/extract/metrics.json:dataset_digest": {"old": "9a92", "new": "d54e"},
        "reports/prior/mlflow_run.json:run_id": {"old": "a", "new": "b"},
        "reports/prior/metrics.json:ade": {"old": float("nan"), "new": float("nan")},
        "reports/finetune/metrics.json:val/l2_3s": {"old": 3.17, "new": None},  # vanished
    }
    moved, compared = check_repro.judge(metrics, TOLERANCE)
    assert compared == 5
    assert [m["metric"].split(":")[1] for m in moved] == ["rows.LaPla M3.offroad_rate", "dataset_digest", "val/l2_3s"]
    loose = {**TOLERANCE, "rules": [{"match": "*:rows.*_rate", "abs": 2.0}]}
    assert [m["metric"].split(":")[1] for m in check_repro.judge(metrics, loose)[0]] == ["dataset_digest", "val/l2_3s"]


def test_compare_only_names_what_moved(tmp_path):
    root = tmp_path / "proj"
    root.mkdir()
    env = venv_env(DVC_NO_ANALYTICS="1")
    git(root, "init", "-q")
    (root / "dvc.yaml").write_text(
        yaml.safe_dump({"stages": {"score": {"cmd": "true", "metrics": [{"metrics.json": {"cache": False}}]}}})
    )
    (root / "metrics.json").write_text(json.dumps({"success_rate": 66.7, "wall_s": 10.0, "rows": {"l2": 3.17}}))
    subprocess.run(["dvc", "init", "-q"], cwd=root, env=env, check=True, capture_output=True)
    git_commit_all(root, "committed run")
    script = [sys.executable, str(REPO / "scripts" / "check_repro.py"), "--compare-only", str(root)]

    (root / "metrics.json").write_text(json.dumps({"success_rate": 66.7, "wall_s": 7.0, "rows": {"l2": 3.17}}))
    same = subprocess.run(script, env=env, capture_output=True, text=True)
    assert same.returncode == 0, same.stdout + same.stderr
    assert "all 2 compared metrics within tolerance" in same.stdout  # wall_s is not compared

    (root / "metrics.json").write_text(json.dumps({"success_rate": 61.7, "wall_s": 7.0, "rows": {"l2": 3.17}}))
    moved = subprocess.run(script, env=env, capture_output=True, text=True)
    assert moved.returncode == 1
    assert "1 of 2 metrics moved" in moved.stdout and "metrics.json:success_rate" in moved.stdout
    assert "66.7" in moved.stdout and "61.7" in moved.stdout and "rows.l2" not in moved.stdout

    missing = subprocess.run(
        [*script, "--tolerance", str(tmp_path / "nope.yaml")], env=env, capture_output=True, text=True
    )
    assert missing.returncode == 2 and "nope.yaml not found" in missing.stderr
