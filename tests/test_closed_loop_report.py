"""The scenario file, the eval_closed params and the merge of shards into the report (hand-made
shards: no simulator, no planner)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from conftest import REPO, repo_params

from lapla.closed_loop import report, scenarios
from lapla.closed_loop.shard import write_rows
from lapla.config import ParamsError, validate_section

SCENARIO_FILE = REPO / "configs" / "scenarios" / "closed_loop_v1.yaml"


def test_the_versioned_scenario_file():
    sset = scenarios.load(SCENARIO_FILE)
    assert len(sset.scenarios) == 60 and sset.version == 1 and sset.warmup_s == 2.0
    maps = "".join(str(s.map) for s in sset.scenarios)
    for block in "CXTO":  # curves, intersections, T-junctions, roundabouts
        assert block in maps
    assert all(abs(s.duration_s - 20.0) < 1e-9 and s.route_m >= scenarios.MIN_ROUTE_M for s in sset.scenarios)
    assert len({s.map_seed for s in sset.scenarios}) == 60
    assert min(s.traffic_density for s in sset.scenarios) > 0
    # round-robin shards cover every scenario exactly once
    ids = [s.id for i in range(4) for s in sset.shard(i, 4)]
    assert sorted(ids) == sorted(s.id for s in sset.scenarios)
    with pytest.raises(ValueError, match="shard 4"):
        sset.shard(4, 4)


def write_scenarios(path: Path, n: int = 3, **changes) -> Path:
    doc = {
        "version": 7,
        "name": "t",
        "simulator": "metadrive-simulator 0.4.3",
        "warmup_s": 2.0,
        "scenarios": [
            {
                "id": f"s{i}",
                "map": "CS",
                "map_seed": 10 + i,
                "traffic_density": 0.1,
                "duration_s": 6.0,
                "seed": i,
                "route_m": 20.0,
            }
            for i in range(n)
        ],
    }
    doc.update(changes)
    path.write_text(yaml.safe_dump(doc))
    return path


def test_bad_scenario_files_name_the_problem(tmp_path):
    with pytest.raises(scenarios.ScenarioError, match="does not exist"):
        scenarios.load(tmp_path / "none.yaml")
    good = yaml.safe_load(write_scenarios(tmp_path / "a.yaml").read_text())
    bad = dict(good, scenarios=[*good["scenarios"], good["scenarios"][0]])
    (tmp_path / "b.yaml").write_text(yaml.safe_dump(bad))
    with pytest.raises(scenarios.ScenarioError, match=r"repeated: \['s0'\]"):
        scenarios.load(tmp_path / "b.yaml")
    bad = dict(good, scenarios=[dict(good["scenarios"][0], map="XQ")])
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(bad))
    with pytest.raises(scenarios.ScenarioError, match="scenarios.0.map"):
        scenarios.load(tmp_path / "c.yaml")
    bad = dict(good, scenarios=[dict(good["scenarios"][0], colour="red")])
    (tmp_path / "d.yaml").write_text(yaml.safe_dump(bad))
    with pytest.raises(scenarios.ScenarioError, match="colour"):
        scenarios.load(tmp_path / "d.yaml")


def test_params_section():
    params = validate_section("eval_closed", repo_params()["eval_closed"])
    assert (
        params.rows() == ["lapla", "ar_tokens", "constant_velocity", "ego_mlp", "expert"] and params.default == "lapla"
    )
    assert params.scenarios == "configs/scenarios/closed_loop_v1.yaml"
    with pytest.raises(ParamsError, match=r"eval_closed.replan_hz = 3"):
        validate_section("eval_closed", {"replan_hz": 3})
    with pytest.raises(ParamsError, match="eval_closed.default = 'nope'"):
        validate_section("eval_closed", {"default": "nope"})
    with pytest.raises(ParamsError, match="not 'expert'"):
        validate_section("eval_closed", {"planners": {"expert": "models/planner"}})
    with pytest.raises(ParamsError, match="eval_closed.controller.kp"):
        validate_section("eval_closed", {"controller": {"kp": -1}})


def fake_planner(path: Path, variant: str) -> Path:
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"vla": {"variant": variant}}))
    (path / "trained.safetensors").write_bytes(variant.encode())
    return path


def row(planner, scenario, success=True, rc=100.0):
    return {
        "planner": planner,
        "scenario": scenario,
        "map": "CS",
        "map_seed": 1,
        "traffic_density": 0.1,
        "duration_s": 6.0,
        "route_m": 20.0,
        "success": success,
        "fault_collision": not success,
        "contact": None if success else "front",
        "fault_collision_t": None if success else 3.0,
        "rear_ended": False,
        "offroad": False,
        "offroad_t": None,
        "progress_m": rc / 5,
        "route_completion": rc,
        "finished": rc >= 100,
        "jerk": 1.0,
        "jerk_max": 2.0,
        "lateral_acceleration": 0.5,
        "lateral_acceleration_max": 1.0,
        "mean_speed": 5.0,
        "ended": "time",
        "handover_t": 2.0,
        "drives": 8,
        "planner_fps": 10.0,
        "wall_s": 1.0,
    }


def write_shard(root: Path, name: str, shard: int, ids: list[str], digest, version=7, planner=True):
    d = report.shard_dir(root, name, shard)
    write_rows([row(name, i, success=(i != "s1")) for i in ids], d / "scenarios.csv")
    timing = {
        "wall_s": 2.0,
        "sim_s": 1.0,
        "render_s": 0.1,
        "scenario_file_version": version,
        "planner_digest": digest,
        "drive_s": [0.05, 0.07] if planner else [],
        "plan_s": [0.04, 0.05] if planner else [],
        "replan_s": [0.08, 0.1] if planner else [],
    }
    (d / "timing.json").write_text(json.dumps(timing))


@pytest.fixture
def setup(tmp_path):
    from lapla.vla.planner import artifact_digest

    lapla = fake_planner(tmp_path / "planner", "M3")
    ar = fake_planner(tmp_path / "planner_ar", "ar_tokens")
    params = validate_section(
        "eval_closed",
        {
            "scenarios": str(write_scenarios(tmp_path / "s.yaml")),
            "shards": 2,
            "planners": {"lapla": str(lapla), "ar_tokens": str(ar)},
            "output": str(tmp_path / "out"),
        },
    )
    digests = {"lapla": artifact_digest(lapla), "ar_tokens": artifact_digest(ar), "expert": None}
    root = tmp_path / "out"
    for name in params.rows():
        write_shard(root, name, 0, ["s0", "s2"], digests[name], planner=name != "expert")
        write_shard(root, name, 1, ["s1"], digests[name], planner=name != "expert")
    return params, root, digests


def test_merge_builds_the_report(setup):
    params, root, digests = setup
    merged = report.build(params, root)
    m = merged["metrics"]
    assert m["planner_digest"] == digests["lapla"] and m["scenarios"] == 3 and m["scenario_file_version"] == 7
    assert list(m["rows"]) == ["LaPla M3", "ar_tokens", "IDM expert"]
    assert m["closed_loop"] == m["rows"]["LaPla M3"]
    assert set(m["closed_loop"]) == {
        "success_rate",
        "fault_collision_rate",
        "offroad_rate",
        "route_completion",
        "planner_fps",
        "jerk",
        "lateral_acceleration",
    }
    assert m["closed_loop"]["success_rate"] == pytest.approx(200 / 3)
    assert m["closed_loop"]["planner_fps"] == pytest.approx(4 / 0.36)  # 4 replans in 0.36 s
    assert m["rows"]["IDM expert"]["planner_fps"] is None
    t = m["timing"]["LaPla M3"]
    assert t["drive_overhead_share"] == pytest.approx(1 - 0.18 / 0.24)
    assert [r["scenario"] for r in merged["rows"]][:3] == ["s0", "s1", "s2"]
    assert "paper, AlpaSim" in merged["table"] and "| LaPla M3 | ours" in merged["table"]
    assert "61.67" in merged["table"]


def test_merge_fails_naming_missing_shards_and_scenarios(setup):
    params, root, digests = setup
    import shutil

    shutil.rmtree(report.shard_dir(root, "ar_tokens", 1))
    write_shard(root, "expert", 1, [], None, planner=False)  # a shard that lost its scenario
    with pytest.raises(report.MergeError) as e:
        report.build(params, root)
    assert "ar_tokens: shard 1 is missing" in str(e.value)
    assert "expert: scenarios missing: ['s1']" in str(e.value)


def test_merge_fails_on_duplicates_versions_and_stale_planners(setup, tmp_path):
    params, root, digests = setup
    write_shard(root, "expert", 1, ["s1", "s0"], None, planner=False)
    write_shard(root, "ar_tokens", 1, ["s1"], "another", version=6)
    with pytest.raises(report.MergeError) as e:
        report.build(params, root)
    msg = str(e.value)
    assert "expert: scenarios present more than once: ['s0']" in msg
    assert "ar_tokens: shard 1 ran scenario file version 6" in msg and "different planner artifacts" in msg
    write_shard(root, "expert", 1, ["s1"], None, planner=False)
    write_shard(root, "ar_tokens", 1, ["s1"], digests["ar_tokens"])
    (Path(params.planners["lapla"]) / "trained.safetensors").write_bytes(b"retrained")
    with pytest.raises(report.MergeError, match="rerun its shards"):
        report.build(params, root)


def test_merge_refuses_shard_folders_of_no_current_shard(setup):
    """Lowering eval_closed.shards (or dropping a row) leaves folders no stage writes any more: the
    merge names them instead of hashing them into its inputs silently."""
    params, root, digests = setup
    write_shard(root, "lapla", 2, ["s1"], digests["lapla"])  # from a run with 3 shards
    (root / "shards" / "old_row-0").mkdir()
    with pytest.raises(report.MergeError) as e:
        report.build(params, root)
    assert "shard folders of no current row or shard (eval_closed.shards = 2" in str(e.value)
    assert "lapla-2, old_row-0; remove them" in str(e.value)
