"""Shared fixtures: the repo's real params.yaml shrunk to a seconds-long run, synthetic frames,
and an environment that never reaches a user's MLflow server."""

from __future__ import annotations

import copy
import os
import sys
from pathlib import Path

import lapla  # noqa: F401  first: pins numpy's and torch's CPU kernels before they load (lapla/__init__.py)

# isort: split
import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
PARAMS_PATH = REPO / "params.yaml"

# The shrink every end-to-end test runs on: two tiny maps (one train, one val), a short corpus.
# one process: the stage tests need no worker pool (test_extract's metadrive_run keeps two, the default)
TINY_METADRIVE = {
    "train_maps": 1,
    "val_maps": 1,
    "episode_seconds": 8,
    "map_blocks": 2,
    "recovery_share": 0.0,
    "workers": 1,
}
TINY_BICYCLE = {"trajectories": 50}


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: end-to-end tests that run the simulator or DVC (not skipped by default)")


def repo_params() -> dict:
    """The repo's params.yaml as a fresh dict."""
    return yaml.safe_load(PARAMS_PATH.read_text())


def tiny_params(**extract_overrides) -> dict:
    """The repo's params.yaml, shrunk (see TINY_*); ``extract_overrides`` replace top-level keys of
    the extract section."""
    params = repo_params()
    params["extract"]["metadrive"].update(TINY_METADRIVE)
    params["extract"]["bicycle"].update(TINY_BICYCLE)
    params["extract"].update(copy.deepcopy(extract_overrides))
    return params


def write_params(directory: Path, params: dict) -> Path:
    path = Path(directory) / "params.yaml"
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def sections(params: dict):
    """Validated (BaseParams, ExtractParams) of a params dict."""
    from lapla.config import validate_section

    return validate_section("base", params["base"]), validate_section("extract", params["extract"])


@pytest.fixture(autouse=True)
def _quiet_env(monkeypatch):
    """Single-threaded, no telemetry, and no MLflow/DVC location from the caller's shell.

    ``mlflow.set_tracking_uri`` (which lapla.tracking calls) also *exports* MLFLOW_TRACKING_URI, so
    the variable is set then deleted here, which makes monkeypatch restore the caller's value after
    each test instead of leaking one test's store into the next one's subprocesses. (Module-scoped
    fixtures run before this one: those that start processes build their environment themselves.)"""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    monkeypatch.setenv("DO_NOT_TRACK", "true")
    for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT", "DVC_EXP_NAME", "DVC_EXP_BASELINE_REV", "DVC_STAGE"):
        monkeypatch.setenv(var, "unset-by-conftest")
        monkeypatch.delenv(var)
    yield
    if "mlflow" in sys.modules:  # forget the process-wide tracking URI a test set
        import mlflow

        while mlflow.active_run() is not None:
            mlflow.end_run("KILLED")
        mlflow.tracking._tracking_service.utils._tracking_uri = None


# ---------------------------------------------------------------- synthetic frames


def _png(rng, h=16, w=16) -> bytes:
    from lapla.data.images import encode_png

    return encode_png(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


class FrameFactory:
    """Hand-made frames with random content for ``layout`` (default: 2 cameras, H=1, P=4, F=6,
    16x16 images); the images are real PNGs (of 16x16 pixels whatever the layout says)."""

    def __init__(self, layout=None):
        from lapla.data.schema import Layout

        self.layout = layout or Layout(
            cameras=("CAM_A", "CAM_B"),
            history_frames=1,
            history_steps=4,
            future_steps=6,
            dt=0.5,
            image_width=16,
            image_height=16,
            rig={"note": "synthetic"},
        )
        self.rng = np.random.default_rng(1234)
        self._image_pool = [_png(self.rng) for _ in range(8)]

    def __call__(self, scene="s0", step=0, split="train", timestamp_us=None, **changes):
        from lapla.data.schema import Frame

        lay, rng = self.layout, self.rng
        p, f, g = lay.history_steps + 1, lay.future_steps, lay.grid_size
        n_images = (lay.history_frames + 1) * len(lay.cameras)
        frame = Frame(
            sample_id=f"synthetic/{scene}/{step:04d}",
            source="synthetic",
            scene_id=scene,
            split=split,
            timestamp_us=500_000 * step if timestamp_us is None else timestamp_us,
            images=[self._image_pool[(step + i) % len(self._image_pool)] for i in range(n_images)],
            ego_history=rng.normal(size=(p, 3)).astype(np.float32),
            history_valid=rng.random(p) < 0.7,
            ego_future=rng.normal(size=(f, 3)).astype(np.float32),
            future_valid=rng.random(f) < 0.7,
            speed=float(np.float32(rng.uniform(0, 20))),
            acceleration=float(np.float32(rng.normal())),
            command=int(rng.integers(0, 3)),
            agents=[rng.normal(size=(int(k), 8)).astype(np.float32) for k in rng.integers(0, 5, f + 1)],
            occupancy=rng.random((f, 2, g, g)) < 0.05,
            drivable=rng.random((g, g)) < 0.5,
            drivable_valid=bool(rng.random() < 0.5),
            vqa=[(f"question {i}?", f"answer {rng.integers(100)}.") for i in range(int(rng.integers(1, 4)))],
        )
        frame.route = (np.c_[5.0 * np.arange(1, 13), np.cumsum(rng.normal(0, 0.5, 12))]).astype(np.float32)
        frame.route_valid = bool(rng.random() < 0.8)
        for key, value in changes.items():
            setattr(frame, key, value)
        return frame


@pytest.fixture
def frame_factory():
    return FrameFactory()


def assert_frames_equal(a, b) -> None:
    """Field by field equality of two frames (arrays exact; floats at float32 precision)."""
    assert a.sample_id == b.sample_id and a.source == b.source and a.scene_id == b.scene_id
    assert a.split == b.split and a.timestamp_us == b.timestamp_us
    assert a.images == b.images
    for name in ("ego_history", "history_valid", "ego_future", "future_valid", "occupancy", "drivable", "route"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert np.float32(a.speed) == np.float32(b.speed)
    assert np.float32(a.acceleration) == np.float32(b.acceleration)
    assert a.command == b.command and a.drivable_valid == b.drivable_valid and a.route_valid == b.route_valid
    assert len(a.agents) == len(b.agents)
    for x, y in zip(a.agents, b.agents):
        assert x.shape == y.shape
        np.testing.assert_array_equal(x, y)
    assert a.vqa == b.vqa


@pytest.fixture
def frames_equal():
    return assert_frames_equal


def venv_env(**extra) -> dict:
    """os.environ with the venv's bin first on PATH (dvc, mlflow) plus ``extra``."""
    env = dict(os.environ)
    env["PATH"] = f"{REPO / '.venv' / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env.update(extra)
    return env


def git(cwd, *args) -> str:
    """Run git in ``cwd`` with a fixed identity; returns stdout."""
    import subprocess

    env = {
        **os.environ,
        "GIT_AUTHOR_NAME": "t",
        "GIT_AUTHOR_EMAIL": "t@example.com",
        "GIT_COMMITTER_NAME": "t",
        "GIT_COMMITTER_EMAIL": "t@example.com",
    }
    return subprocess.run(["git", *args], cwd=cwd, env=env, check=True, capture_output=True, text=True).stdout


def git_commit_all(cwd, message="snapshot") -> str:
    """``git init`` if needed, commit everything, return the commit sha."""
    if not (Path(cwd) / ".git").exists():
        git(cwd, "init", "-q", "-b", "main")
    git(cwd, "add", "-A")
    git(cwd, "commit", "-q", "--allow-empty", "-m", message)
    return git(cwd, "rev-parse", "HEAD").strip()


def dvc_project(root: Path, params: dict, extra_dirs=()) -> dict:
    """A throwaway git + DVC project in ``root``: copies of dvc.yaml, pipeline/ and src/lapla (plus
    ``extra_dirs`` of the repo), ``params`` as params.yaml, committed, ``dvc init`` committed.
    Returns the environment to run in it: PYTHONPATH at the copy (the code DVC hashes is the code
    that runs), no inherited tracking or DVC-experiment variables."""
    import shutil
    import subprocess

    for name in ("dvc.yaml", ".gitignore", ".dvcignore"):
        shutil.copy(REPO / name, root / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for rel in ("pipeline", "src/lapla", *extra_dirs):
        shutil.copytree(REPO / rel, root / rel, ignore=ignore)
    write_params(root, params)
    env = venv_env(
        PYTHONPATH=str(root / "src"), OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true", DVC_NO_ANALYTICS="1"
    )
    for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT", "DVC_EXP_NAME", "DVC_EXP_BASELINE_REV"):
        env.pop(var, None)
    git_commit_all(root, "code")
    subprocess.run(["dvc", "init", "-q"], cwd=root, env=env, check=True, capture_output=True)
    git_commit_all(root, "dvc init")
    return env
