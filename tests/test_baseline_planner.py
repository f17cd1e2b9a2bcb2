"""The open-loop baselines as planner artifacts (lapla.eval.baseline_planner): export, load and plan
for constant velocity and the ego-status MLP, eval_open's export of both, the closed-loop report's
row names, and both served through `lapla serve` (in-process, and a real process) like a VLA
planner."""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import FrameFactory

from lapla.eval import baseline_planner as bp
from lapla.eval import baselines

os.environ.setdefault("OMP_NUM_THREADS", "1")

T0 = 5_000_000
DT_US = 500_000


@pytest.fixture(scope="module")
def factory():
    return FrameFactory()


@pytest.fixture(scope="module")
def mlp(factory):
    frames = [factory(step=i) for i in range(16)]
    return baselines.fit_ego_mlp(frames, factory.layout.future_steps, hidden=16, steps=20, lr=0.01, seed=0)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, factory, mlp):
    root = tmp_path_factory.mktemp("baselines") / "models" / "baselines"
    paths = bp.export_baselines(
        root, factory.layout, mlp, {"dataset_digest": "d" * 64, "ego_mlp": {"fit": {"steps": 20}}}
    )
    return paths


def straight_history(p: int, step_m: float, accel: float = 0.0, dt: float = 0.5) -> np.ndarray:
    """(p+1, 3) ego-frame poses of a straight drive ending at the origin: ``step_m`` over the last
    dt, constant acceleration ``accel``."""
    t = -dt * np.arange(p, -1, -1, dtype=np.float64)
    v0 = step_m / dt + accel * dt / 2  # speed now, so that the last step is step_m long
    x = v0 * t + accel * t**2 / 2
    return np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1).astype(np.float32)


def test_artifacts_look_like_planners(exported, factory):
    from lapla.data.schema import Layout
    from lapla.vla.planner import artifact_digest

    assert sorted(exported) == ["constant_velocity", "ego_mlp"]
    for name, path in exported.items():
        config = json.loads((path / "config.json").read_text())
        assert config["kind"] == "baseline" and config["name"] == name and config["dataset_digest"] == "d" * 64
        assert Layout.from_json(json.dumps(config["layout"])) == factory.layout  # as export_planner stores it
        assert bp.is_baseline(path) and bp.resolve(str(path)) == path
        assert len(artifact_digest(path)) == 64
    assert sorted(p.name for p in exported["constant_velocity"].iterdir()) == ["config.json"]
    assert sorted(p.name for p in exported["ego_mlp"].iterdir()) == ["config.json", "weights.safetensors"]
    spec = json.loads((exported["ego_mlp"] / "config.json").read_text())["ego_mlp"]
    assert spec["hidden"] == 16 and spec["future_steps"] == factory.layout.future_steps and spec["fit"] == {"steps": 20}


def test_resolve_rejects_broken_artifacts(tmp_path, exported, factory):
    (tmp_path / "mlp").mkdir()
    (tmp_path / "mlp" / "config.json").write_text((exported["ego_mlp"] / "config.json").read_text())
    with pytest.raises(FileNotFoundError, match="weights.safetensors"):
        bp.resolve(tmp_path / "mlp")
    (tmp_path / "odd").mkdir()
    (tmp_path / "odd" / "config.json").write_text(json.dumps({"kind": "baseline", "name": "oracle"}))
    with pytest.raises(ValueError, match="unknown baseline 'oracle'"):
        bp.resolve(tmp_path / "odd")
    with pytest.raises(FileNotFoundError, match="not a planner artifact"):
        bp.resolve(tmp_path / "nothing")
    with pytest.raises(ValueError, match="needs the fitted EgoMLP"):
        bp.export_baseline("ego_mlp", factory.layout, tmp_path / "x")


def test_constant_velocity_repeats_the_last_displacement(exported, factory):
    planner = bp.load(exported["constant_velocity"])
    assert isinstance(planner, bp.BaselinePlanner) and planner.params.variant == "constant_velocity"
    assert planner.layout == factory.layout
    lay = factory.layout
    hist = straight_history(lay.history_steps, 3.0)
    theta = 0.3  # the last step points 0.3 rad left of the current heading (a turning car)
    hist[-2, :2] = [-3.0 * np.cos(theta), -3.0 * np.sin(theta)]
    out = planner.plan(
        {"images": [], "ego_history": hist, "history_valid": np.ones(len(hist), bool), "command": "left", "speed": 6.0}
    )
    k = np.arange(1, lay.future_steps + 1)[:, None]
    assert out["plan"].dtype == np.float32 and out["plan"].shape == (lay.future_steps, 3)
    assert out["candidates"].shape == (1, lay.future_steps, 3)
    np.testing.assert_allclose(out["plan"][:, :2], k * -hist[-2, :2], atol=1e-5)
    np.testing.assert_allclose(out["plan"][:, 2], theta, atol=1e-6)  # heading: the direction of motion
    np.testing.assert_array_equal(out["candidates"][0], out["plan"])
    # without a valid previous pose: speed x dt straight ahead (eval_open's rule)
    out = planner.plan(
        {"ego_history": hist, "history_valid": np.r_[np.zeros(len(hist) - 1, bool), True], "command": 1, "speed": 4.0}
    )
    np.testing.assert_allclose(out["plan"], np.c_[2.0 * k, 0 * k, 0 * k], atol=1e-6)
    # standing still: zero steps keep heading 0
    out = planner.plan({"ego_history": np.zeros_like(hist), "command": 1, "speed": 0.0})
    np.testing.assert_array_equal(out["plan"], np.zeros((lay.future_steps, 3), np.float32))


def test_ego_mlp_plans_what_eval_open_scores(exported, factory, mlp):
    planner = bp.load(str(exported["ego_mlp"]))
    assert planner.params.variant == "ego_mlp"
    frame = factory(step=99)
    obs = {
        "ego_history": frame.ego_history,
        "history_valid": frame.history_valid,
        "command": frame.command,
        "speed": frame.speed,
        "acceleration": frame.acceleration,
    }
    out = planner.plan(obs)
    want = baselines.predict_ego_mlp(mlp, [frame])[0]
    np.testing.assert_allclose(out["plan"][:, :2], want, atol=1e-5)  # the exported weights and scale
    np.testing.assert_allclose(out["plan"], bp.headings(want), atol=1e-5)
    assert out["candidates"].shape == (1, factory.layout.future_steps, 3) and out["plan"].dtype == np.float32


def test_ego_mlp_plan_follows_command_history_and_speed(exported, factory):
    planner = bp.load(exported["ego_mlp"])
    lay = factory.layout
    hist = straight_history(lay.history_steps, 3.0)
    obs = {"ego_history": hist, "history_valid": np.ones(len(hist), bool), "command": "straight", "speed": 6.0}
    base = planner.plan(obs)["plan"]
    for change in (
        {"command": "left"},
        {"command": 0},
        {"ego_history": straight_history(lay.history_steps, 1.0)},
        {"speed": 12.0},
        {"history_valid": np.r_[False, np.ones(len(hist) - 1, bool)]},
    ):
        other = planner.plan({**obs, **change})["plan"]
        assert np.abs(other - base).max() > 1e-4, change
    np.testing.assert_array_equal(planner.plan({**obs, "command": 1})["plan"], base)  # 1 == "straight"


def test_acceleration_from_history_matches_the_training_definition():
    """MetaDrive's feature is (v(t) - v(t - dt)) / dt; on a constant-acceleration drive the central
    difference recovers it exactly, and the fallbacks stay finite."""
    for a in (-2.0, 0.0, 1.5):
        hist = straight_history(4, 4.0, accel=a)
        speed = 4.0 / 0.5 + a * 0.25
        got = bp.acceleration_from_history(hist, np.ones(5, bool), speed, 0.5)
        assert got == pytest.approx(a, abs=1e-4)
        got = bp.acceleration_from_history(hist, np.r_[np.zeros(3, bool), True, True], speed, 0.5)
        assert got == pytest.approx(a, abs=1e-4)  # speed at t - dt/2 over dt/2: exact too for constant a
    assert bp.acceleration_from_history(np.zeros((5, 3)), np.r_[np.zeros(4, bool), True], 5.0, 0.5) == 0.0


def test_headings_follow_the_motion():
    xy = np.array([[1.0, 0.0], [2.0, 1.0], [2.0, 1.0], [2.0, 3.0]])
    np.testing.assert_allclose(bp.headings(xy)[:, 2], [0.0, np.pi / 4, np.pi / 4, np.pi / 2], atol=1e-6)


def test_eval_open_exports_the_mlp_it_scores(tmp_path, factory):
    from test_vla_common import write_dataset

    from lapla.config import validate_section
    from lapla.data.shards import iter_frames
    from lapla.eval import run_open

    data = write_dataset(tmp_path / "data", factory)
    params = validate_section(
        "eval_open",
        {
            "planner": None,
            "ego_mlp": {"hidden": 8, "steps": 5},
            "plot_frames": 0,
            "baselines_output": str(tmp_path / "models" / "baselines"),
        },
    )
    result = run_open.run(params, str(data), 0)
    paths = run_open.export_baselines(result, params, str(data), 0)
    assert sorted(p.name for p in (tmp_path / "models" / "baselines").iterdir()) == ["constant_velocity", "ego_mlp"]
    config = json.loads((paths["ego_mlp"] / "config.json").read_text())
    assert config["ego_mlp"]["fit"] == {"train_frames": 8, "hidden": 8, "steps": 5, "lr": params.ego_mlp.lr, "seed": 0}
    assert config["dataset_digest"] == json.loads((data / "manifest.json").read_text())["dataset_digest"]
    val = list(iter_frames(data, "val"))
    planner = bp.load(paths["ego_mlp"])
    served = np.stack(
        [
            planner.plan(
                {
                    "ego_history": f.ego_history,
                    "history_valid": f.history_valid,
                    "command": f.command,
                    "speed": f.speed,
                    "acceleration": f.acceleration,
                }
            )["plan"]
            for f in val
        ]
    )
    rows = dict(result["rows"])
    scored = run_open.score(served[..., :2], run_open.arrays(val))
    assert scored["uniad"]["l2_avg"] == pytest.approx(rows["ego-status MLP"]["uniad"]["l2_avg"], abs=1e-5)
    cv = bp.load(paths["constant_velocity"])
    served = np.stack([cv.plan(run_open.observation(f))["plan"][:, :2] for f in val])
    np.testing.assert_allclose(
        served, np.stack([baselines.constant_velocity(f, factory.layout.future_steps) for f in val]), atol=1e-6
    )
    off = validate_section("eval_open", {"planner": None, "baselines": ["constant_velocity"], "baselines_output": None})
    assert run_open.export_baselines(run_open.run(off, str(data), 0), off, str(data), 0) == {}


def test_report_names_the_baseline_rows(exported):
    from lapla.closed_loop.report import row_label

    params = SimpleNamespace(planners={k: str(v) for k, v in exported.items()})
    assert row_label("constant_velocity", params) == "constant velocity"
    assert row_label("ego_mlp", params) == "ego-status MLP"
    assert row_label("expert", params) == "IDM expert"


def test_repo_params_add_the_baseline_rows():
    from conftest import repo_params

    from lapla.config import validate_section

    closed = validate_section("eval_closed", repo_params()["eval_closed"])
    assert closed.planners["constant_velocity"] == "models/baselines/constant_velocity"
    assert closed.planners["ego_mlp"] == "models/baselines/ego_mlp" and closed.default == "lapla"
    assert closed.rows()[-1] == "expert"
    opened = validate_section("eval_open", repo_params()["eval_open"])
    assert all(p.startswith(opened.baselines_output + "/") for k, p in closed.planners.items() if k in bp.NAMES)


def test_dvc_yaml_runs_every_row_and_exports_the_baselines():
    import yaml
    from conftest import REPO, repo_params

    from lapla.config import validate_section

    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    closed = validate_section("eval_closed", repo_params()["eval_closed"])
    assert stages["eval_closed"]["matrix"]["planner"] == closed.rows()
    assert stages["eval_closed"]["matrix"]["shard"] == list(range(closed.shards))
    for name in closed.planners:
        assert f"${{eval_closed.planners.{name}}}" in stages["eval_closed"]["deps"], name
    outs = [o if isinstance(o, str) else next(iter(o)) for o in stages["eval_open"]["outs"]]
    assert repo_params()["eval_open"]["baselines_output"] in outs


# ------------------------------------------------------------------ served


def start(client, layout, uuid, steps=5, route_y=0.0):
    """A session fed ``steps`` 0.5 s steps of a straight 6 m/s drive along x; returns the last time."""
    from lapla.data.images import encode_png
    from lapla.serve.session import CameraInfo

    cams = [CameraInfo(c, 16, 16, 11.4, 11.4, 8.0, 8.0, (1.0, 0.0, 1.5, 1.0, 0.0, 0.0, 0.0)) for c in layout.cameras]
    client.start_session(uuid, random_seed=1, scene_id="scene", cameras=cams)
    for k in range(steps):
        t = T0 + k * DT_US
        client.submit_images(
            uuid, {c: encode_png(np.full((16, 16, 3), 40 * k % 256, np.uint8)) for c in layout.cameras}, t - 1000, t
        )
        client.submit_egomotion(uuid, [(t, 3.0 * k, 0.0, 0.5, 0.0)], linear_velocity=(6.0, 0.0, 0.0))
        x = np.arange(5.0, 81.0, 5.0)  # the route ahead, bending left by route_y per 10 m
        client.submit_route(uuid, np.c_[x, route_y * x / 10.0, np.zeros_like(x)], t)
    return T0 + (steps - 1) * DT_US


def test_served_in_process_through_load_planner(exported, factory):
    from lapla.serve.client import DriverClient
    from lapla.serve.server import load_planner, serve, stop

    planner, digest = load_planner(str(exported["ego_mlp"]))
    assert isinstance(planner, bp.BaselinePlanner) and len(digest) == 64
    srv, port = serve(str(exported["ego_mlp"]), "127.0.0.1", 0, max_workers=4)
    try:
        with DriverClient(f"127.0.0.1:{port}", timeout_s=20.0) as c:
            assert "planner ego_mlp" in c.get_version()["version_id"] and digest[:16] in c.get_version()["version_id"]
            now = start(c, factory.layout, "mlp-straight")
            straight = c.drive("mlp-straight", now)
            now = start(c, factory.layout, "mlp-left", route_y=8.0)
            left = c.drive("mlp-left", now)
    finally:
        stop(srv, 1.0)
    assert straight.ready and left.ready and (straight.command, left.command) == ("straight", "left")
    assert straight.poses.shape == (1 + factory.layout.future_steps, 4) and len(straight.candidates) == 1
    assert np.abs(straight.poses[1:, 1:3] - left.poses[1:, 1:3]).max() > 1e-4  # the command reaches the MLP


@pytest.mark.slow
def test_constant_velocity_through_a_real_lapla_serve_process(exported, factory):
    """The closed loop's path: ServerProcess runs `lapla serve --planner models/baselines/...`."""
    from conftest import venv_env

    from lapla.serve.client import DriverClient, ServerProcess
    from lapla.vla.planner import artifact_digest

    path = exported["constant_velocity"]
    with ServerProcess(path, port=0, env=venv_env(OMP_NUM_THREADS="1")) as srv:
        with DriverClient(srv, timeout_s=30.0) as c:
            assert artifact_digest(path)[:16] in c.get_version()["version_id"]
            now = start(c, factory.layout, "cv")
            r = c.drive("cv", now)
    assert srv.returncode == 0, srv.stderr_tail()
    assert r.ready and r.poses.shape == (1 + factory.layout.future_steps, 4)
    k = np.arange(factory.layout.future_steps + 1)
    x_now = 3.0 * 4
    np.testing.assert_allclose(r.poses[:, 0], now + k * DT_US)  # t_us
    np.testing.assert_allclose(r.poses[:, 1], x_now + 3.0 * k, atol=1e-4)  # 3 m per 0.5 s, local frame
    np.testing.assert_allclose(r.poses[:, 2:], 0.0, atol=1e-4)


@pytest.mark.slow
def test_closed_loop_rows_for_both_baselines(tmp_path):
    """pipeline/eval_closed.py drives each baseline row through a real `lapla serve` process on one
    short scenario (the embedded rig, as a planner trained on it has), then the report lists them."""
    import subprocess

    import yaml
    from conftest import REPO, repo_params, venv_env
    from test_closed_loop_e2e import rig_layout

    layout = rig_layout()
    rig_factory = FrameFactory(layout)
    frames = [rig_factory(step=i) for i in range(16)]
    for f in frames:
        f.history_valid[:] = True
    mlp = baselines.fit_ego_mlp(frames, layout.future_steps, hidden=16, steps=20, lr=0.01, seed=0)
    paths = bp.export_baselines(tmp_path / "models" / "baselines", layout, mlp)
    (tmp_path / "scenarios.yaml").write_text(
        yaml.safe_dump(
            {
                "version": 3,
                "name": "baselines",
                "simulator": "metadrive-simulator 0.4.3",
                "warmup_s": 2.0,
                "scenarios": [
                    {
                        "id": "s0",
                        "map": "CS",
                        "map_seed": 5000,
                        "traffic_density": 0.1,
                        "duration_s": 4.0,
                        "seed": 0,
                        "route_m": 15.0,
                    }
                ],
            }
        )
    )
    params = repo_params()
    params["eval_closed"].update(
        scenarios=str(tmp_path / "scenarios.yaml"),
        shards=1,
        gif_scenarios=[],
        planners={k: str(v) for k, v in paths.items()},
        default="constant_velocity",
    )
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    env = venv_env(OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true")
    for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT"):
        env.pop(var, None)
    python = str(REPO / ".venv" / "bin" / "python")
    for args in (
        ["eval_closed.py", "constant_velocity", "0"],
        ["eval_closed.py", "ego_mlp", "0"],
        ["eval_closed.py", "expert", "0"],
        ["eval_closed_report.py"],
    ):
        proc = subprocess.run(
            [python, str(REPO / "pipeline" / args[0]), *args[1:]],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert proc.returncode == 0, f"{args} failed:\n{proc.stdout}\n{proc.stderr[-4000:]}"
    from lapla.vla.planner import artifact_digest

    for name in ("constant_velocity", "ego_mlp"):
        timing = json.loads((tmp_path / "reports" / "eval_closed" / "shards" / f"{name}-0" / "timing.json").read_text())
        assert timing["planner_digest"] == artifact_digest(paths[name]) and timing["drive_s"]
    metrics = json.loads((tmp_path / "reports" / "eval_closed" / "metrics.json").read_text())
    assert list(metrics["rows"]) == ["constant velocity", "ego-status MLP", "IDM expert"]
    assert metrics["planner_digest"] == artifact_digest(paths["constant_velocity"])
    assert metrics["rows"]["constant velocity"]["route_completion"] > 0  # it drives forward
    table = (tmp_path / "reports" / "eval_closed" / "table.md").read_text()
    assert "| constant velocity | ours" in table and "| ego-status MLP | ours" in table
