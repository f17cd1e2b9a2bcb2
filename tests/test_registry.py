"""The model registry: `lapla-planner` (an MLflow pyfunc wrapping the Planner) from the register
stage, the promotion gate of the promote stage and `lapla promote`, rollback and concurrent
promotions.

One module-scoped project: a tiny planner at models/planner, evaluation files that scored it,
the real dvc.yaml / pipeline / src copied into a git + DVC repo, and `dvc repro --single-item
register promote` run for real (a parent run with the two stages; v1 becomes the first champion).
The gate tests then add versions with chosen evaluation tags next to v1."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import yaml
from conftest import REPO, FrameFactory, git_commit_all, repo_params, venv_env
from mlflow.tracking import MlflowClient
from mlflow_store import fresh_store
from test_vla_common import tiny_planner

from lapla.config import validate_section
from lapla.tracking import lineage
from lapla.tracking import promote as promo
from lapla.tracking.registry import RegistrationError, read_eval_closed, read_eval_open
from lapla.vla.planner import artifact_digest

NAME = "lapla-planner"
pytestmark = pytest.mark.slow  # a real `dvc repro` of register + promote, a fresh-process model load


def open_row(l2_3s: float) -> dict:
    """A row of reports/eval_open/metrics.json as eval_open writes it."""
    conv = {
        "collision_1s": 0.0,
        "collision_2s": 0.0,
        "collision_3s": 0.0,
        "collision_avg": 0.0,
        "l2_1s": l2_3s / 5,
        "l2_2s": l2_3s / 2,
        "l2_3s": l2_3s,
        "l2_avg": l2_3s / 1.8,
    }
    per_step = {k: [0.0] * 6 for k in ("collision", "collision_stp3", "gt_collision", "gt_collision_stp3")}
    per_step.update({"l2": [l2_3s * (i + 1) / 6 for i in range(6)], "valid_fraction": [1.0] * 6})
    any_col = {k: 0.0 for k in ("collision_1s", "collision_2s", "collision_3s", "collision_avg")}
    return {
        "any_collision": any_col,
        "num_samples": 51,
        "per_step": per_step,
        "stp3": dict(conv),
        "uniad": dict(conv),
        "oracle": {
            "any_collision": any_col,
            "num_candidates": 4,
            "num_samples": 51,
            "per_step": per_step,
            "stp3": dict(conv),
            "uniad": dict(conv),
        },
    }


def write_evals(
    root: Path, digest: str, l2_3s: float = 1.5, sr: float = 60.0, fault: float = 5.0, closed_digest: str | None = None
) -> None:
    """reports/eval_open/metrics.json and a realistic reports/eval_closed/metrics.json."""
    ev_open = {
        "samples": 51,
        "source": "metadrive",
        "by_command": {},
        "planner": {"variant": "M3", "candidates": 4, "digest": digest},
        "rows": {"LaPla M3 (N=1 plan)": open_row(l2_3s), "constant velocity": open_row(3.1)},
    }
    agg = {
        "success_rate": sr,
        "fault_collision_rate": fault,
        "offroad_rate": 3.33,
        "route_completion": 81.2,
        "planner_fps": 9.5,
        "jerk": 1.1,
        "lateral_acceleration": 0.7,
    }
    ev_closed = {
        "planner_digest": closed_digest or digest,
        "scenarios": 60,
        "scenario_file_version": 1,
        "closed_loop": agg,
        "rows": {"LaPla M3": agg, "expert (IDM)": {**agg, "success_rate": 95.0, "planner_fps": None}},
        "replan_hz": 2.0,
    }
    for kind, data in (("eval_open", ev_open), ("eval_closed", ev_closed)):
        (root / "reports" / kind).mkdir(parents=True, exist_ok=True)
        (root / "reports" / kind / "metrics.json").write_text(json.dumps(data, indent=1))


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("registry-project")
    planner = tiny_planner(tmp_path_factory.mktemp("tiny-planner"), FrameFactory())
    shutil.copytree(planner, root / "models" / "planner")
    for name in ("dvc.yaml", ".dvcignore"):
        shutil.copy(REPO / name, root / name)
    (root / ".gitignore").write_text("mlflow.db\nmlartifacts/\n/models\n")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    shutil.copytree(REPO / "pipeline", root / "pipeline", ignore=ignore)
    shutil.copytree(REPO / "src" / "lapla", root / "src" / "lapla", ignore=ignore)
    (root / "params.yaml").write_text(yaml.safe_dump(repo_params(), sort_keys=False))
    digest = artifact_digest(root / "models" / "planner")
    write_evals(root, digest)
    fresh_store(root)
    env = venv_env(
        PYTHONPATH=str(root / "src"), OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true", DVC_NO_ANALYTICS="1"
    )
    for var in (
        "MLFLOW_TRACKING_URI",
        "DVC_ROOT",
        "DVC_EXP_NAME",
        "DVC_EXP_BASELINE_REV",
        "DVC_STAGE",
        "LAPLA_PIPELINE_KEY",
    ):
        env.pop(var, None)
    git_commit_all(root, "code")
    subprocess.run(["dvc", "init", "-q"], cwd=root, env=env, check=True)
    git_commit_all(root, "dvc init")
    proc = subprocess.run(
        ["dvc", "repro", "--single-item", "register", "promote"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    if proc.returncode != 0:
        pytest.fail(f"dvc repro register promote failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    uri = f"sqlite:///{root}/mlflow.db"
    return {"root": root, "env": env, "uri": uri, "digest": digest, "output": proc.stdout + proc.stderr}


@pytest.fixture
def client(project, monkeypatch):
    monkeypatch.chdir(project["root"])
    monkeypatch.setenv("MLFLOW_TRACKING_URI", project["uri"])
    import mlflow

    mlflow.set_tracking_uri(project["uri"])
    return MlflowClient(project["uri"])


def gates(**changes):
    return validate_section("promote", {"gates": changes}).gates


def add_version(client, sr=None, fault=5.0, l2=1.5, digest=None, closed_digest=None, open_digest=None, closed=True):
    """A new version of the model with v1's run, chosen evaluation digests (tags) and metrics
    (those of its own logged model, as the register stage writes them; it holds no artifact)."""
    import mlflow

    v1 = client.get_model_version(NAME, "1")
    tags = {k: v for k, v in v1.tags.items() if not k.startswith("lapla.promotion.")}
    tags["lapla.artifact_digest"] = digest = digest or v1.tags["lapla.artifact_digest"]
    tags["lapla.eval_open.planner_digest"] = open_digest or digest
    metrics = {"open_loop/uniad/l2_3s": l2}
    if closed:
        tags["lapla.eval_closed.planner_digest"] = closed_digest or digest
        metrics.update({"closed_loop/success_rate": sr, "closed_loop/fault_collision_rate": fault})
    else:
        tags["lapla.eval_closed"] = "missing"
        del tags["lapla.eval_closed.planner_digest"]
    run = client.get_run(v1.run_id)
    model = client.create_logged_model(run.info.experiment_id, name="planner", source_run_id=v1.run_id)
    mlflow.log_metrics(metrics, run_id=v1.run_id, model_id=model.model_id)
    return str(
        client.create_model_version(
            NAME, source=f"models:/{model.model_id}", run_id=v1.run_id, tags=tags, model_id=model.model_id
        ).version
    )


def logged_model(client, version):
    """(metrics, tags) of a version's logged model."""
    model = client.get_logged_model(promo.logged_model_id(client.get_model_version(NAME, str(version))))
    return {m.key: m.value for m in model.metrics}, model.tags


def champion(client) -> str:
    return str(client.get_model_version_by_alias(NAME, "champion").version)


# ------------------------------------------------------------------ the register and promote stages


def test_register_stage_creates_candidate_with_lineage(project, client):
    root = project["root"]
    record = json.loads((root / "reports" / "register" / "candidate.json").read_text())
    assert record["registered_model"] == NAME and record["version"] == 1 and record["alias"] == "candidate"
    assert record["evaluations"] == {"eval_open": "present", "eval_closed": "present"}
    v = client.get_model_version_by_alias(NAME, "candidate")
    assert str(v.version) == "1"
    tags = v.tags
    config = json.loads((root / "models" / "planner" / "config.json").read_text())
    lock = lineage.read_lock(root)["register"]
    lock_md5 = {d["path"]: d["md5"] for d in lock["deps"]}
    assert tags["lapla.artifact_digest"] == project["digest"]
    assert tags["lapla.dvc_md5"] == lock_md5["models/planner"] and tags["lapla.dvc_md5"].endswith(".dir")
    assert tags["lapla.prior_sha256"] == config["prior_sha256"] and tags["lapla.variant"] == "M3"
    assert tags["lapla.eval_open.planner_digest"] == tags["lapla.eval_closed.planner_digest"] == project["digest"]
    # the metrics are the logged model's (the registry page shows them), not tags; so is the deps' lineage
    metrics, model_tags = logged_model(client, v.version)
    assert metrics["open_loop/uniad/l2_3s"] == 1.5 and metrics["closed_loop/success_rate"] == 60.0
    assert not any("per_step" in k for k in metrics)
    assert model_tags["dvc.deps.reports/eval_closed/metrics.json"] == lock_md5["reports/eval_closed/metrics.json"]
    assert not any("/" in k and not k.startswith(("lapla.", "mlflow.")) for k in tags)  # no metric tags
    assert not any(k.startswith("dvc.deps.") for k in tags) and len(tags) <= 20
    assert v.description.startswith("LaPla planner `M3`, artifact") and "closed-loop SR 60.00 %" in v.description
    run_record = json.loads((root / "reports" / "register" / "mlflow_run.json").read_text())
    assert tags["lapla.register_run_id"] == run_record["run_id"]
    assert tags["lapla.pipeline_run_id"] == run_record["parent_run_id"] is not None
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True).stdout.strip()
    assert tags["mlflow.source.git.commit"] == commit
    # the pipeline run: one parent, the two stages as children, every other stage cached
    parent = client.get_run(run_record["parent_run_id"])
    assert parent.data.tags["lapla.stages_ran"] == "register,promote"
    assert "finetune" in parent.data.tags["lapla.stages_cached"].split(",")
    promote_run = json.loads((root / "reports" / "promote" / "mlflow_run.json").read_text())
    assert promote_run["parent_run_id"] == run_record["parent_run_id"]
    assert parent.data.metrics["closed_loop/success_rate"] == 60.0  # headline numbers on the pipeline run
    register_run = client.get_run(run_record["run_id"])
    assert register_run.data.metrics["open_loop/uniad/l2_3s"] == 1.5
    assert register_run.data.tags["lapla.lineage.dvc_lock"] == "match"  # verified by the promote stage
    assert client.get_registered_model(NAME).name == NAME
    assert [m.name for m in client.search_registered_models()] == [NAME]  # no promotion lock left behind


def test_promote_stage_sets_the_first_champion(project, client):
    decision = json.loads((project["root"] / "reports" / "register" / "decision.json").read_text())
    assert decision["decision"] == "promoted" and decision["promoted"] is True
    assert decision["champion_before"] is None and decision["champion_after"] == 1
    assert decision["reasons"] == ["all gates passed"]
    assert {c["gate"] for c in decision["checks"]} == {
        "eval_open_present",
        "eval_closed_present",
        "same_artifact",
        "open_loop_l2_3s",
        "fault_collision_rate",
        "success_rate_vs_champion",
    }
    v1 = client.get_model_version(NAME, "1")
    assert v1.aliases == ["candidate", "champion"] or set(v1.aliases) == {"candidate", "champion"}
    assert v1.tags["lapla.promotion.decision"] == "promoted"
    assert v1.tags["lapla.promotion.previous_champion"] == "none"
    # the decision in the description, below the register stage's headline: every gate and its reason
    intro, block = v1.description.split("\n\n### ", 1)
    assert intro.startswith("LaPla planner") and "promote → **promoted**" in block.splitlines()[0]
    assert all(f"| {c['gate']} | pass | {c['reason']} |" in block for c in decision["checks"])
    assert "@champion: none → v1" in block


def test_fresh_process_loads_the_champion(project, client):
    """`mlflow.pyfunc.load_model("models:/lapla-planner@champion")` in a new process predicts the
    local planner's plan for the model's input example; the registry URI resolves (as `lapla serve
    --planner models:/lapla-planner@champion` does) to the same planner artifact."""
    import numpy as np

    from lapla.tracking.planner_model import observation
    from lapla.tracking.registry import input_example
    from lapla.vla.planner import Planner, resolve_planner

    script = textwrap.dedent("""
        import json
        import mlflow, numpy as np
        from lapla.tracking.registry import input_example
        model = mlflow.pyfunc.load_model("models:/lapla-planner@champion")
        out = model.predict(input_example("models/planner"))
        print(json.dumps({"plan": np.stack(out["plan"][0]).tolist(), "cands": np.stack(out["candidates"][0]).shape,
                          "inputs": [c.name for c in model.metadata.get_input_schema().inputs]}))
    """)
    env = {**project["env"], "MLFLOW_TRACKING_URI": project["uri"]}
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=project["root"], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    example = input_example(project["root"] / "models" / "planner").iloc[0].to_dict()
    local = Planner.load(project["root"] / "models" / "planner").plan(observation(example))
    assert np.asarray(got["plan"]).shape == (6, 3) and tuple(got["cands"]) == (4, 6, 3)
    np.testing.assert_allclose(got["plan"], local["plan"], atol=1e-5)
    assert got["inputs"] == ["images", "ego_history", "command", "history_valid", "route"]
    served = resolve_planner("models:/lapla-planner@champion")
    assert artifact_digest(served) == project["digest"]


# ------------------------------------------------------------------ the gate


def test_gate_refuses_a_worse_candidate(project, client, tmp_path):
    v = add_version(client, sr=50.0)
    decision = promo.promote(client, NAME, gates(), version=v, decision_path=tmp_path / "d.json")
    assert decision["decision"] == "refused" and not decision["promoted"]
    assert champion(client) == "1"
    [reason] = decision["reasons"]
    assert "success rate 50.00 % < champion v1's 60.00 %" in reason
    check = next(c for c in decision["checks"] if c["gate"] == "success_rate_vs_champion")
    assert check == {
        "gate": "success_rate_vs_champion",
        "passed": False,
        "reason": reason,
        "value": 50.0,
        "champion": 60.0,
        "margin": 0.0,
        "champion_version": 1,
    }
    version = client.get_model_version(NAME, v)
    tags = version.tags
    assert tags["lapla.promotion.decision"] == "refused" and tags["lapla.promotion.reasons"] == reason
    assert f"| success_rate_vs_champion | **fail** | {reason} |" in version.description
    assert tags["lapla.promotion.champion_before"] == "1" and "lapla.promotion.previous_champion" not in tags
    assert json.loads((tmp_path / "d.json").read_text()) == decision
    # the margin: equal success rate passes with margin 0, not with margin 1
    same = add_version(client, sr=60.0)
    assert promo.promote(client, NAME, gates(sr_margin=1.0), version=same)["decision"] == "refused"


def test_gate_refuses_a_candidate_missing_an_evaluation(project, client):
    v = add_version(client, closed=False)
    decision = promo.promote(client, NAME, gates(), version=v)
    assert decision["decision"] == "refused" and champion(client) == "1"
    assert any(r.startswith("eval_closed missing") for r in decision["reasons"])
    assert any("did not score this artifact" in r for r in decision["reasons"])


def test_gate_refuses_another_artifacts_evaluation(project, client):
    v = add_version(client, sr=90.0, closed_digest="f" * 64)
    decision = promo.promote(client, NAME, gates(), version=v)
    assert decision["decision"] == "refused" and champion(client) == "1"
    assert decision["reasons"] == [
        f"the evaluations did not score this artifact: eval_open {project['digest'][:12]}, "
        f"eval_closed ffffffffffff vs artifact {project['digest'][:12]}"
    ]


def test_gate_refuses_over_the_limits(project, client):
    v = add_version(client, sr=90.0, fault=12.5, l2=3.4)
    decision = promo.promote(client, NAME, gates(), version=v)
    assert decision["decision"] == "refused" and champion(client) == "1"
    assert decision["reasons"] == [
        "open-loop L2@3s 3.400 m > limit 3.0 m",
        "fault-collision rate 12.50 % > limit 10.0 %",
    ]
    assert (
        promo.promote(client, NAME, gates(max_fault_collision_rate=15, max_open_l2_3s=4), version=v, dry_run=True)[
            "decision"
        ]
        == "would promote"
    )


def test_refusing_the_champion_itself_keeps_the_decision_that_made_it(project, client):
    """Re-judging the champion with gates it no longer passes refuses it, but its decision tags stay
    the ones that made it champion (the refusal is logged beside them) and the alias stays."""
    current = champion(client)
    tags = client.get_model_version(NAME, current).tags
    decision = promo.promote(client, NAME, gates(max_open_l2_3s=0.01), version=current)
    assert decision["decision"] == "refused (stays champion)" and not decision["promoted"]
    assert champion(client) == current
    version = client.get_model_version(NAME, current)
    after = version.tags
    for key in ("decision", "reasons", "time"):
        assert after[f"lapla.promotion.{key}"] == tags[f"lapla.promotion.{key}"], key
    assert "refused" in after["lapla.promotion.rejudged"] and "limit 0.01 m" in after["lapla.promotion.rejudged"]
    # the description: the re-judgement on top, the decision that made it champion kept below
    blocks = version.description.split("\n\n### ")
    assert "**refused (stays champion)**" in blocks[1] and "limit 0.01 m" in blocks[1]
    assert any("**promoted**" in b for b in blocks[2:])


def test_dry_run_moves_nothing(project, client, tmp_path):
    v = add_version(client, sr=95.0)
    decision = promo.promote(client, NAME, gates(), version=v, dry_run=True, decision_path=tmp_path / "d.json")
    assert decision["decision"] == "would promote" and not decision["promoted"] and decision["dry_run"]
    assert champion(client) == "1"
    assert not any(k.startswith("lapla.promotion.") for k in client.get_model_version(NAME, v).tags)
    assert not client.get_model_version(NAME, v).description
    assert json.loads((tmp_path / "d.json").read_text())["decision"] == "would promote"


def test_promote_better_then_rollback(project, client, tmp_path):
    better = add_version(client, sr=75.0)
    decision = promo.promote(client, NAME, gates(), version=better, decision_path=tmp_path / "d.json")
    assert decision["decision"] == "promoted" and decision["champion_before"] == 1
    assert decision["champion_after"] == int(better) and champion(client) == better
    assert client.get_model_version(NAME, better).tags["lapla.promotion.previous_champion"] == "1"
    back = promo.rollback(client, NAME, decision_path=tmp_path / "d.json")
    assert back["decision"] == "rolled back" and back["champion_before"] == int(better)
    assert champion(client) == "1" and json.loads((tmp_path / "d.json").read_text())["action"] == "rollback"
    tags = client.get_model_version(NAME, better).tags
    assert tags["lapla.promotion.decision"] == "rolled back" and "lapla.promotion.rolled_back" in tags
    with pytest.raises(promo.PromotionError, match="v1 was the first @champion"):
        promo.rollback(client, NAME)
    assert champion(client) == "1"


def test_concurrent_promotions_are_serialised(project, client, monkeypatch):
    """Two promotions of equally good candidates at once: exactly one wins, the other is judged
    against the winner (and refused by the margin). Without the lock both would be promoted."""
    slow = promo.evaluate

    def evaluate_slowly(*args):  # widen the read-judge-write window so the two overlap
        time.sleep(1.0)
        return slow(*args)

    monkeypatch.setattr(promo, "evaluate", evaluate_slowly)

    def race(versions):
        results = {}

        def one(version):
            results[version] = promo.promote(MlflowClient(project["uri"]), NAME, gates(sr_margin=1.0), version=version)

        threads = [threading.Thread(target=one, args=(v,)) for v in versions]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        return results

    a, b = add_version(client, sr=80.0), add_version(client, sr=80.0)
    results = race([a, b])
    decided = sorted(r["decision"] for r in results.values())
    assert decided == ["promoted", "refused"], results
    winner = next(v for v, r in results.items() if r["promoted"])
    loser = next(v for v, r in results.items() if not r["promoted"])
    assert champion(client) == winner
    assert results[loser]["champion_before"] == int(winner)  # judged against the first one's result
    assert client.get_model_version(NAME, winner).tags["lapla.promotion.previous_champion"] == "1"
    assert [m.name for m in client.search_registered_models()] == [NAME]
    # the control: without the lock both read champion v1 and both "win"
    promo.rollback(client, NAME)
    monkeypatch.setattr(promo, "promotion_lock", lambda *a, **k: __import__("contextlib").nullcontext())
    c, d = add_version(client, sr=80.0), add_version(client, sr=80.0)
    unlocked = race([c, d])
    assert [r["decision"] for r in unlocked.values()] == ["promoted", "promoted"]
    assert {r["champion_before"] for r in unlocked.values()} == {1}
    promo.rollback(client, NAME)


def test_stale_lock_is_broken_and_live_lock_waits(project, client):
    lock = f"{NAME}.promotion-lock"
    client.create_registered_model(lock, tags={"holder": "crashed", "acquired_at": f"{time.time() - 3600:.3f}"})
    with promo.promotion_lock(client, NAME, timeout=5):
        assert client.get_registered_model(lock).tags["holder"] != "crashed"
        with pytest.raises(promo.PromotionError, match="is held by"):
            with promo.promotion_lock(MlflowClient(project["uri"]), NAME, timeout=0.5):
                pass
    assert [m.name for m in client.search_registered_models()] == [NAME]


# ------------------------------------------------------------------ lapla promote


def test_cli_promote_and_rollback(project, client, capsys):
    from lapla.cli import main

    worse = add_version(client, sr=10.0)
    assert main(["promote", "--version", worse]) == 1
    out = capsys.readouterr().out
    assert f"{NAME} v{worse}: refused" in out and "FAIL closed-loop success rate 10.00 %" in out
    decision = json.loads((project["root"] / "reports" / "register" / "decision.json").read_text())
    assert decision["version"] == int(worse) and decision["decision"] == "refused"
    better = add_version(client, sr=99.0)
    assert main(["promote", "--version", better, "--dry-run"]) == 0 and champion(client) == "1"
    assert main(["promote", "--version", better]) == 0 and champion(client) == better
    assert main(["promote", "--rollback"]) == 0 and champion(client) == "1"
    assert main(["promote", "--version", "999"]) == 2
    assert "has no version 999" in capsys.readouterr().err
    # without --version: the @candidate version (v1, the champion already)
    assert main(["promote"]) == 1
    assert "v1 is the champion already" in capsys.readouterr().out


def test_cli_unreachable_server_fails_fast(project, monkeypatch, capsys):
    from lapla.cli import main

    monkeypatch.chdir(project["root"])
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")  # the discard port: nothing listens
    start = time.monotonic()
    assert main(["promote", "--version", "1"]) == 2
    assert time.monotonic() - start < 15
    assert "http://127.0.0.1:9 is unreachable" in capsys.readouterr().err


# ------------------------------------------------------------------ evaluation files


def test_evaluation_files_are_checked(tmp_path):
    write_evals(tmp_path, "d" * 64, l2_3s=1.25, sr=55.0)
    ev = read_eval_open(tmp_path / "reports/eval_open/metrics.json", "M3")
    assert ev["planner_digest"] == "d" * 64 and ev["metrics"]["open_loop/uniad/l2_3s"] == 1.25
    assert ev["metrics"]["open_loop/oracle/uniad/l2_3s"] == 1.25 and not any("per_step" in k for k in ev["metrics"])
    closed = read_eval_closed(tmp_path / "reports/eval_closed/metrics.json")
    assert closed["metrics"]["closed_loop/success_rate"] == 55.0 and closed["metrics"]["closed_loop/scenarios"] == 60
    assert "closed_loop/planner_fps" in closed["metrics"]
    assert read_eval_closed(tmp_path / "nope.json") is None
    with pytest.raises(RegistrationError, match="no row 'LaPla M1 \\(N=1 plan\\)'"):
        read_eval_open(tmp_path / "reports/eval_open/metrics.json", "M1")
    path = tmp_path / "reports/eval_closed/metrics.json"
    data = json.loads(path.read_text())
    data["closed_loop"]["success_rate"] = None
    path.write_text(json.dumps(data))
    with pytest.raises(RegistrationError, match="closed_loop.success_rate = None is not a finite number"):
        read_eval_closed(path)
    path.write_text("{not json")
    with pytest.raises(RegistrationError, match="not valid JSON"):
        read_eval_closed(path)
    del data["planner_digest"]
    path.write_text(json.dumps(data))
    with pytest.raises(RegistrationError, match="missing planner_digest"):
        read_eval_closed(path)
