"""End to end: two short scenarios driven through a real `lapla serve` process on loopback by the
stage scripts (a tiny planner trained on synthetic frames with the embedded rig), the IDM expert
row beside it, then the merge into metrics.json / table.md / scenarios.csv and MLflow. Also: the
expert reproduces the versioned file's route for its first scenario."""

from __future__ import annotations

import json
import sqlite3
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import REPO, FrameFactory, repo_params, venv_env

pytestmark = pytest.mark.slow


def rig_layout():
    from lapla.data.camera_rig import CameraSpec
    from lapla.data.schema import Layout

    specs = [
        CameraSpec("CAM_FRONT", 32, 32, 70.0, 1.5, 0.0, 1.5, 0.0, 5.0),
        CameraSpec("CAM_BACK", 32, 32, 110.0, -1.0, 0.0, 1.5, 180.0, 5.0),
    ]
    return Layout(
        cameras=tuple(s.name for s in specs),
        history_frames=1,
        history_steps=4,
        future_steps=6,
        dt=0.5,
        image_width=32,
        image_height=32,
        rig={s.name: s.to_dict() for s in specs},
    )


def run(root: Path, env: dict, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [str(REPO / ".venv" / "bin" / "python"), *args],
        cwd=root,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(proc: subprocess.Popen, timeout: float = 300) -> str:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"{proc.args} failed ({proc.returncode}):\n{out}\n{err[-4000:]}"
    return out


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    from test_vla_common import tiny_planner

    root = tmp_path_factory.mktemp("closed-loop")
    planner = root / "build" / "planner"  # where tiny_planner exports it
    scenario_file = root / "scenarios.yaml"
    scenario_file.write_text(
        yaml.safe_dump(
            {
                "version": 3,
                "name": "e2e",
                "simulator": "metadrive-simulator 0.4.3",
                "warmup_s": 2.0,
                "scenarios": [
                    {
                        "id": "s0",
                        "map": "CS",
                        "map_seed": 5000,
                        "traffic_density": 0.1,
                        "duration_s": 5.0,
                        "seed": 0,
                        "route_m": 20.0,
                    },
                    {
                        "id": "s1",
                        "map": "XS",
                        "map_seed": 5003,
                        "traffic_density": 0.2,
                        "duration_s": 4.0,
                        "seed": 1,
                        "route_m": 15.0,
                    },
                ],
            }
        )
    )
    params = repo_params()
    params["eval_closed"].update(
        scenarios=str(scenario_file), planners={"lapla": str(planner)}, shards=1, gif_scenarios=["s0"]
    )
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    env = venv_env(OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true")
    for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT"):
        env.pop(var, None)
    # the expert row needs no planner: it runs while the tiny planner trains (stages after it run
    # one at a time, as under DVC, so that one process creates the MLflow store)
    expert = run(root, env, str(REPO / "pipeline" / "eval_closed.py"), "expert", "0")
    assert tiny_planner(root / "build", FrameFactory(rig_layout())) == planner
    logs = [finish(expert), finish(run(root, env, str(REPO / "pipeline" / "eval_closed.py"), "lapla", "0"))]
    report = finish(run(root, env, str(REPO / "pipeline" / "eval_closed_report.py")))
    return {"root": root, "planner": planner, "logs": logs, "report": report, "env": env}


def test_planner_shard_drove_through_the_server(project):
    from lapla.closed_loop.shard import read_rows
    from lapla.vla.planner import artifact_digest

    d = project["root"] / "reports" / "eval_closed" / "shards" / "lapla-0"
    rows = read_rows(d / "scenarios.csv")
    assert [r["scenario"] for r in rows] == ["s0", "s1"]
    for r in rows:
        assert r["handover_t"] == pytest.approx(2.0)  # ready at the end of the warm-up
        assert r["drives"] == (r["duration_s"] - 2.0) * 2  # one drive every 0.5 s from 2 s on
        assert r["planner_fps"] > 0
    timing = json.loads((d / "timing.json").read_text())
    assert timing["planner_digest"] == artifact_digest(project["planner"])
    assert timing["workers"] == 2 and timing["scenarios"] == ["s0", "s1"]  # one scenario per process, merged in order
    assert len(timing["drive_s"]) == len(timing["plan_s"]) == 10 and timing["server_start_s"] > 0
    assert all(p <= dr for p, dr in zip(timing["plan_s"], timing["drive_s"]))  # the planner runs inside the drive RPC
    from PIL import Image

    gifs = project["root"] / "reports" / "eval_closed" / "gifs" / "lapla-0"
    with Image.open(gifs / "s0.gif") as gif:
        assert gif.n_frames == 25 and gif.size == (240, 240)  # 5 s at a frame every 0.2 s
    assert [p.name for p in gifs.iterdir()] == ["s0.gif"]
    assert json.loads((d / "mlflow_run.json").read_text())["run_id"]


def test_expert_shard_has_no_planner(project):
    from lapla.closed_loop.shard import read_rows

    rows = read_rows(project["root"] / "reports" / "eval_closed" / "shards" / "expert-0" / "scenarios.csv")
    assert [r["drives"] for r in rows] == [0.0, 0.0] and all(r["handover_t"] is None for r in rows)
    assert all(r["progress_m"] > 10 for r in rows)  # IDM drives off at once


def test_report(project):
    out = project["root"] / "reports" / "eval_closed"
    m = json.loads((out / "metrics.json").read_text())
    from lapla.vla.planner import artifact_digest

    assert m["planner_digest"] == artifact_digest(project["planner"])
    assert m["scenarios"] == 2 and m["scenario_file_version"] == 3
    assert list(m["rows"]) == ["LaPla M3", "IDM expert"] and m["closed_loop"] == m["rows"]["LaPla M3"]
    keys = {
        "success_rate",
        "fault_collision_rate",
        "offroad_rate",
        "route_completion",
        "planner_fps",
        "jerk",
        "lateral_acceleration",
    }
    assert all(set(r) == keys for r in m["rows"].values())
    assert m["closed_loop"]["planner_fps"] > 0 and m["rows"]["IDM expert"]["planner_fps"] is None
    assert 0 <= m["closed_loop"]["route_completion"] <= 100
    table = (out / "table.md").read_text()
    assert "| LaPla M3 | ours" in table and "| IDM expert | ours" in table and "paper, AlpaSim" in table
    assert len((out / "scenarios.csv").read_text().strip().splitlines()) == 5  # header + 2 rows x 2
    run_id = json.loads((out / "mlflow_run.json").read_text())["run_id"]
    with sqlite3.connect(project["root"] / "mlflow.db") as db:
        keys = {k for (k,) in db.execute("SELECT key FROM metrics WHERE run_uuid = ?", (run_id,))}
        artifacts = db.execute("SELECT artifact_uri FROM runs WHERE run_uuid = ?", (run_id,)).fetchone()[0]
    assert {"closed_loop/success_rate", "closed_loop/route_completion", "closed_loop/planner_fps"} <= keys
    gifs = list(Path(artifacts.removeprefix("file://")).rglob("*.gif"))
    assert [g.name for g in gifs] == ["s0.gif", "s0.gif"]  # the planner's and the expert's rollout


def test_bad_usage(project):
    bad = run(project["root"], project["env"], str(REPO / "pipeline" / "eval_closed.py"), "nope", "0")
    _, err = bad.communicate(timeout=120)
    assert bad.returncode == 2 and "usage: eval_closed.py {lapla|expert} SHARD" in err


def test_expert_reproduces_the_versioned_route():
    from lapla.closed_loop import scenarios
    from lapla.closed_loop.runtime import RuntimeSettings, run_scenario

    sset = scenarios.load(REPO / "configs" / "scenarios" / "closed_loop_v1.yaml")
    first = sset.scenarios[0]
    r = run_scenario(first, RuntimeSettings(warmup_s=sset.warmup_s))
    assert r.summary["success"] and r.summary["finished"]
    assert r.summary["progress_m"] == pytest.approx(first.route_m, abs=1.0)
    assert np.isfinite(r.summary["jerk"])


def test_lapla_eval_closed_scores_rows_on_any_scenario_file(project):
    """`lapla eval closed` (tuning on other scenario files): the planner and the expert on the
    fixture's file, two shards of one process each at once, rows identical to the stage's (one
    shard over two worker processes), and the rollout GIF of the scenario asked for with --gif, for
    each row and no other scenario."""
    from lapla.closed_loop.shard import read_rows

    root, out = project["root"], project["root"] / "tune"
    proc = run(
        root,
        project["env"],
        "-m",
        "lapla.cli",
        "eval",
        "closed",
        "--planner",
        f"lapla={project['planner']}",
        "--planner",
        "expert",
        "--scenarios",
        str(root / "scenarios.yaml"),
        "--output",
        str(out),
        "--gif",
        "s1",
    )
    log = finish(proc)
    for row in ("lapla", "expert"):
        gifs = sorted(p.name for p in (out / row / "gifs").iterdir())
        assert gifs == ["s1.gif"], (row, gifs)
        assert (out / row / "gifs" / "s1.gif").read_bytes()[:6] == b"GIF89a"
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["rows"]) == {"lapla", "expert"} and "lapla: SR" in log
    assert all(r["scenarios"] == 2 for r in summary["rows"].values())
    stage = {
        r["scenario"]: r for r in read_rows(root / "reports" / "eval_closed" / "shards" / "lapla-0" / "scenarios.csv")
    }
    mine = {r["scenario"]: r for r in read_rows(out / "lapla" / "scenarios.csv")}
    assert set(mine) == {"s0", "s1"}
    for sid, r in mine.items():  # deterministic: the same rollouts as the stage's
        same = {k: v for k, v in r.items() if k not in ("wall_s", "planner_fps")}
        assert same == {k: v for k, v in stage[sid].items() if k not in ("wall_s", "planner_fps")}
    bad = run(
        root,
        project["env"],
        "-m",
        "lapla.cli",
        "eval",
        "closed",
        "--planner",
        "nope",
        "--scenarios",
        str(root / "scenarios.yaml"),
        "--output",
        str(out),
    )
    _, err = bad.communicate(timeout=120)
    assert bad.returncode == 2 and "expected ROW=PATH" in err
    no_such = run(
        root,
        project["env"],
        "-m",
        "lapla.cli",
        "eval",
        "closed",
        "--planner",
        "expert",
        "--scenarios",
        str(root / "scenarios.yaml"),
        "--output",
        str(root / "tune_bad"),
        "--gif",
        "s9",
    )
    _, err = no_such.communicate(timeout=120)
    assert no_such.returncode == 2 and "no scenario s9" in err, err
    assert not (root / "tune_bad").exists()  # refused before any rollout
