"""The benchmark runner (`make bench`): a smoke run on the smallest settings writes every report
with the documented schema (not its timings), and the goals table judges the figures it is given."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import report  # noqa: E402

NAMES = ("camera_rig", "simulator", "pipeline", "training", "serving", "planner_latency", "startup")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MLFLOW_DISABLE_TELEMETRY": "true"}
    env.pop("MLFLOW_TRACKING_URI", None)
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "run.py"), "--smoke", "--out", str(out), "--workdir", str(out)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc.stdout


def _stat(d):
    assert set(d) >= {"n", "p50", "p99", "mean"} and d["n"] >= 1 and d["p50"] > 0 and d["p99"] >= d["p50"] * 0.999


@pytest.mark.slow
def test_smoke_run_writes_every_report(smoke):
    out, stdout = smoke
    for name in NAMES:
        data = json.loads((out / f"{name}.json").read_text())
        assert data["benchmark"] == name and data["smoke"] is True and "error" not in data
        assert data["run"]["seconds"] > 0 and data["run"]["options"]["smoke"] is True
        assert {"cpu", "usable_cores", "torch_threads", "load_average"} <= set(data["machine"])

    lat = json.loads((out / "planner_latency.json").read_text())["configs"]
    assert set(lat) == {"tiny", "mid_short", "mid_long"}
    for c in lat.values():
        n = c["candidates"]
        for k in (
            f"lapla_n{n}/model",
            "lapla_n1/model",
            "ar_tokens/model",
            "ar_tokens/prefill",
            "ar_tokens/context",
            "batch",
        ):
            _stat(c["ms"][k])
        assert c["ratios"][f"ar_over_lapla_n{n}_model_p50"] > 0 and c["ratios"][f"n{n}_over_n1_model_p50"] > 0
        assert c["context_tokens"] == c["sequence_tokens"] - c["future_steps"] > c["visual_tokens"]
    assert lat["mid_long"]["visual_tokens"] > lat["mid_short"]["visual_tokens"]  # the longer context
    _stat(lat["tiny"]["ms"]["ar_tokens_no_cache/model"])

    srv = json.loads((out / "serving.json").read_text())
    for k in ("plan", "session_step", "grpc_step"):
        _stat(srv["ms"][k])
    assert srv["images_per_step"] == 4 and srv["runs"] == srv["ms"]["grpc_step"]["n"]
    assert set(srv["overhead_ms"]) == {
        "grpc_step_minus_plan_p50",
        "grpc_step_minus_server_plan_p50",
        "session_step_minus_plan_p50",
        "drive_rpc_minus_server_plan_p50",
    }
    assert srv["overhead_ms"]["grpc_step_minus_server_plan_p50"] > 0  # six submits and a drive cost something

    tr = json.loads((out / "training.json").read_text())
    assert set(tr["samples_per_s"]) == {"loader", "step", "fit", "encode_frames"}
    assert tr["loader_over_step"] == pytest.approx(tr["samples_per_s"]["loader"] / tr["samples_per_s"]["step"])
    for check in (tr["thread_check"]["prior_step"], tr["thread_check"]["vla_step"]):
        assert "1" in check["ms"] and str(check["stage_threads"]) in check["ms"] and check["stage_over_this"] > 0

    pipe = json.loads((out / "pipeline.json").read_text())
    assert pipe["noop"]["measured"] is True and "smoke" in pipe["noop"]["project"]  # never the project itself
    assert pipe["recorded"]["summary"]["stages"] >= 1  # the project's dvc.yaml stages, recorded or not

    sim = json.loads((out / "simulator.json").read_text())
    assert sim["metadrive"]["steps_per_s"]["p50"] > 0 and "recorded" in sim["closed_loop"]
    rig = json.loads((out / "camera_rig.json").read_text())
    assert rig["views"] == 4 and rig["ms_per_step"]["render"]["p50"] > 0

    up = json.loads((out / "startup.json").read_text())
    assert up["venv"]["modules"] > 0 and 0 <= up["venv"]["share"] <= 1
    for t in up["targets"].values():
        _stat(t["s"]["bytecode"])
        _stat(t["s"]["source"])
        assert t["source_over_bytecode_p50"] > 0

    summary = json.loads((out / "summary.json").read_text())
    assert summary["smoke"] is True and summary["benchmarks"] == list(NAMES)
    assert {1, 2, 3, 4, 5, 6} <= {g["item"] for g in summary["goals"]}
    table = (out / "table.md").read_text()
    assert table.startswith("## Benchmarks") and "| # | figure | measured | goal | met | source |" in table
    assert summary["machine"]["cpu"] in table and "smoke settings" in table and "### 7. Process start-up" in table
    assert "## Benchmarks" in stdout


def _results(ratio_tiny: float, bon: float, overhead: float, loader_over_step: float, noop_s: float) -> dict:
    def cfg(r):
        return {
            "candidates": 20,
            "parameters": {"text_model": 1e5},
            "context_tokens": 366,
            "ratios": {"ar_over_lapla_n20_model_p50": r, "n20_over_n1_model_p50": bon},
        }

    return {
        "planner_latency": {"configs": {"tiny": cfg(ratio_tiny), "mid_short": cfg(1.2)}},
        "serving": {
            "images_per_step": 4,
            "overhead_ms": {"grpc_step_minus_plan_p50": overhead + 5.0, "grpc_step_minus_server_plan_p50": overhead},
        },
        "training": {"loader_over_step": loader_over_step, "samples_per_s": {"loader": 500.0, "step": 50.0}},
        "pipeline": {
            "smoke": False,
            "noop": {"measured": True, "s": {"p50": noop_s}},
            "recorded": {"summary": {"recorded": 0}},
            "cold": None,
        },
    }


def test_goals_judge_the_figures():
    rows = {g["key"]: g for g in report.goals(_results(3.4, 1.02, 1.5, 10.0, 4.0))}
    assert rows["latency_tiny"]["met"] is True and rows["latency_mid_short"]["met"] is False  # 1.2x
    assert rows["bon_tiny"]["met"] is True and rows["serving"]["met"] is True
    assert rows["loader"]["met"] is True and rows["noop"]["met"] is True
    bad = {g["key"]: g for g in report.goals(_results(2.0, 1.2, 7.0, 3.0, 12.0))}
    assert not any(bad[k]["met"] for k in ("latency_tiny", "bon_tiny", "serving", "loader", "noop"))
    older = _results(3.4, 1.02, 1.5, 10.0, 4.0)
    older["serving"]["run"] = {"date": "2029-12-31T00:00:00+00:00"}
    older["training"]["run"] = {"date": "2030-01-01T00:00:00+00:00"}
    dated = {g["key"]: g["source"] for g in report.goals(older, "2030-01-01T00:00:00+00:00")}
    assert dated["serving"] == "live 2029-12-31 (earlier run)" and dated["loader"] == "live"
    missing = report.goals(
        {
            "pipeline": {
                "noop": {"measured": False, "reason": "2 stage(s) out of date"},
                "recorded": {"summary": {}},
                "cold": None,
            }
        }
    )
    assert missing[0]["met"] is None and "out of date" in missing[0]["value"]


def test_readme_block_is_replaced_in_place():
    summary = {
        "date": "2030-01-01T00:00:00+00:00",
        "smoke": False,
        "seconds": 300.0,
        "benchmarks": ["serving"],
        "machine": {
            "cpu": "Some CPU",
            "usable_cores": 2,
            "logical_cores": 2,
            "torch": "2.x",
            "torch_threads": 1,
            "python": "3.11",
            "load_average": [0.5, 0.4, 0.3],
        },
        "results": _results(3.4, 1.02, 1.5, 10.0, 4.0),
    }
    text = f"# x\n\nbefore\n{report.BEGIN}\nold table\n{report.END}\nafter\n"
    new = report.update_readme(text, summary)
    assert new.startswith("# x\n\nbefore\n") and new.endswith("\nafter\n") and "old table" not in new
    assert "Some CPU" in new and "2030-01-01" in new and report.update_readme(new, summary) == new
    with pytest.raises(ValueError, match="bench:begin"):
        report.update_readme("# no markers\n", summary)
    readme = (REPO / "README.md").read_text()
    assert readme.count(report.BEGIN) == 1 and readme.count(report.END) == 1  # `make bench --readme` has its block


@pytest.mark.slow
def test_cold_repro_times_each_stage_in_a_throwaway_clone(tmp_path):
    import bench_pipeline

    repo = tmp_path / "project"
    repo.mkdir()
    (repo / "params.yaml").write_text("word: a\n")
    (repo / "dvc.yaml").write_text(
        "stages:\n  first:\n    cmd: cp params.yaml a.txt\n    params: [word]\n"
        "    outs: [a.txt]\n  second:\n    cmd: cp a.txt b.txt\n    deps: [a.txt]\n"
        "    outs: [b.txt]\n"
    )
    env = {
        **os.environ,
        "GIT_AUTHOR_NAME": "t",
        "GIT_AUTHOR_EMAIL": "t@t",
        "GIT_COMMITTER_NAME": "t",
        "GIT_COMMITTER_EMAIL": "t@t",
    }
    dvc = str(Path(sys.executable).parent / "dvc")
    for cmd in (["git", "init", "-q"], [dvc, "init", "-q"], ["git", "add", "-A"], ["git", "commit", "-q", "-m", "x"]):
        subprocess.run(cmd, cwd=repo, env=env, check=True, capture_output=True)
    result = bench_pipeline.cold(repo, install=False, workdir=str(tmp_path))
    assert list(result["stages_s"]) == ["first", "second"] and all(v > 0 for v in result["stages_s"].values())
    assert result["repro_s"] >= sum(result["stages_s"].values()) * 0.99 and result["noop_after_s"] > 0
    assert not (repo / "a.txt").exists()  # the project itself is untouched: the clone ran
    assert not list(tmp_path.glob("lapla_cold_*"))  # and the clone is gone
