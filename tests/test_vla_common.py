"""Shared builders of the VLA tests: synthetic frames on disk, a tiny frozen prior, tiny vla params."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

TINY_VLA = {  # the paper's training recipe (LoRA, Best-of-N); the defaults' (full, N = 1) are tested beside it
    "tune": "lora",
    "deterministic": False,
    "candidates": 4,
    "vqa_max_tokens": 24,
    "backbone": {
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_layers": 2,
        "num_heads": 2,
        "text_vocab_size": 300,
        "image_size": 16,
        "vq_codebook_size": 32,
        "vq_levels": 3,
        "vq_pretrain_steps": 0,
    },
    "lora": {"r": 4, "alpha": 8.0},
    "train": {"steps": 4, "batch_size": 4, "warmup_steps": 1, "lr": 0.01, "lora_lr": 0.01},
}


def write_dataset(root: Path, factory, n_train: int = 8, n_val: int = 4) -> Path:
    from lapla.data.shards import FrameShardWriter, write_manifest, write_trajectories

    for split, n in (("train", n_train), ("val", n_val)):
        w = FrameShardWriter(root / "frames" / split, factory.layout, shard_frames=64)
        for i in range(n):
            f = factory(scene=f"{split}0", step=i, split=split)
            f.history_valid[:] = True
            f.future_valid[:] = True
            f.ego_history[-1] = 0.0
            w.write(f)
        w.flush()
    write_trajectories(root / "trajectories" / "synthetic.parquet", corpus_rows(factory.layout.dt))
    write_manifest(root, {"frames": n_train + n_val})
    return root


def corpus_rows(dt: float, n: int = 6, steps: int = 30) -> list[dict]:
    """A few gently curving trajectories at ``dt`` for the trajectory corpus (train and val)."""
    rng = np.random.default_rng(5)
    rows = []
    for i in range(n):
        yaw = np.cumsum(rng.normal(0, 0.05, steps))
        speed = rng.uniform(3, 12)
        xy = np.cumsum(np.c_[np.cos(yaw), np.sin(yaw)] * speed * dt, axis=0)
        rows.append(
            {
                "trajectory_id": f"synthetic/{i}",
                "source": "synthetic",
                "split": "val" if i == n - 1 else "train",
                "kind": "driving",
                "dt": float(dt),
                "poses": np.c_[xy, yaw].astype(np.float32).tolist(),
            }
        )
    return rows


def write_prior(root: Path) -> Path:
    import torch

    from lapla.config.prior import Params as PriorParams
    from lapla.prior.frozen import export_frozen, save_prior
    from lapla.prior.rvq_vae import PriorConfig, ResidualVQVAE

    torch.manual_seed(0)
    model = ResidualVQVAE(
        PriorConfig.from_params(
            PriorParams(), 4, 6, 0.5, codebook_sizes=(8, 8), hidden_dim=16, latent_dim=4, kmeans_init=False
        )
    )
    save_prior(model, root / "prior")
    export_frozen(root / "prior", root / "prior_frozen")
    return root / "prior_frozen"


def vla_params(tmp: Path, data: Path, **changes):
    from lapla.config import validate_section

    raw = {**TINY_VLA, "data": str(data), "checkpoints": str(tmp / "ckpt"), "output": str(tmp / "planner")}
    for k, v in changes.items():
        if isinstance(v, dict) and isinstance(raw.get(k), dict):
            raw[k] = {**raw[k], **v}
        else:
            raw[k] = v
    return validate_section("vla", raw)


def random_batch(layout, n_visual_per_view: int, vocab_ids, b: int = 2, seed: int = 0):
    import torch

    g = np.random.default_rng(seed)
    n_views = (layout.history_frames + 1) * len(layout.cameras)
    return {
        "visual_ids": torch.tensor(g.choice(vocab_ids, (b, n_views * n_visual_per_view))),
        "hist_feat": torch.tensor(g.normal(size=(b, layout.history_steps, 3)), dtype=torch.float32),
        "command": torch.tensor(g.integers(0, 3, b)),
        "future": torch.tensor(g.normal(size=(b, layout.future_steps, 3)), dtype=torch.float32),
        "future_valid": torch.ones(b, layout.future_steps, dtype=torch.bool),
        "route": torch.tensor(np.c_[5.0 * np.arange(1, 13), g.normal(0, 1, 12)], dtype=torch.float32)[None].repeat(
            b, 1, 1
        ),
        "route_valid": torch.ones(b, dtype=torch.bool),
    }


def tiny_planner(tmp: Path, factory, variant: str = "M3", **changes) -> Path:
    """Train (a few steps) and export a tiny planner on synthetic frames; returns its directory.
    Seconds on one core; for tests of everything downstream of the planner (serving, closed loop,
    registry)."""
    from lapla.vla.planner import export_planner
    from lapla.vla.train import fit_vla

    tmp = Path(tmp)
    data = write_dataset(tmp / "data", factory)
    prior = write_prior(tmp)
    params = vla_params(tmp, data, variant=variant, **changes)
    result = fit_vla(params, factory.layout, str(prior), 0, log=lambda *_: None)
    export_planner(result, params, factory.layout, params.output, {"val/l2_3s": 1.0})
    return Path(params.output)


def assert_headed_along_travel(poses, tol: float = 0.05, min_step: float = 0.05) -> int:
    """(..., T, 3) plans in the current ego frame (p_0 the origin, heading 0): at a step that moves,
    |yaw - the step's direction| < ``tol``; at one that stands, the previous yaw (0 before the first
    move). Steps within 1 % of ``min_step`` are skipped. Returns the number of moving steps."""
    poses = np.asarray(poses, np.float64)
    moving = 0
    for plan in poses.reshape(-1, *poses.shape[-2:]):
        prev_xy, prev_yaw = np.zeros(2), 0.0
        for x, y, yaw in plan:
            step = np.array([x, y]) - prev_xy
            length = np.hypot(*step)
            if length >= 1.01 * min_step:
                err = np.angle(np.exp(1j * (yaw - np.arctan2(step[1], step[0]))))
                assert abs(err) < tol, (plan, step, yaw)
                moving += 1
            elif length < 0.99 * min_step:
                assert abs(np.angle(np.exp(1j * (yaw - prev_yaw)))) < 1e-6, (plan, step, yaw)
            prev_xy, prev_yaw = np.array([x, y]), yaw
    return moving


def finetune_project(
    root: Path,
    data: Path,
    prior: Path,
    launcher: str = "local",
    devices: int = 1,
    global_batch: int = 4,
    steps: int = 4,
    **vla,
) -> Path:
    """A scratch project for the finetune stage's real entry: the repo's params.yaml with TINY_VLA
    (``vla`` overrides its top-level keys), ``data`` and ``prior``, ``steps`` of ``global_batch``
    samples over ``devices`` processes, and a project-local SQLite tracking store."""
    import yaml
    from conftest import repo_params

    root.mkdir()
    params = repo_params()
    params["base"].update(launcher=launcher, tracking_uri="sqlite:///mlflow.db")
    params["freeze"]["output"] = str(prior)
    raw = json.loads(json.dumps(TINY_VLA))
    raw.update(
        data=str(data),
        checkpoints="models/finetune",
        output="models/planner",
        devices=devices,
        strategy="ddp" if devices > 1 else "auto",
        **vla,
    )
    raw["train"].update(steps=steps, batch_size=global_batch // devices, threads=1)
    params["vla"] = raw
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return root


def run_finetune(root: Path, *args: str, preexec_fn=None, timeout: int = 500) -> subprocess.CompletedProcess:
    """``python -m lapla.launch pipeline/finetune.py ARGS`` in ``root``: one torch thread, a free
    rendezvous port, none of the caller's tracking, DVC or rank variables."""
    from conftest import REPO, venv_env

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = venv_env(OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true", PYTHONWARNINGS="ignore", MASTER_PORT=str(port))
    for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT", "RANK", "LOCAL_RANK", "WORLD_SIZE", "NODE_RANK", "MASTER_ADDR"):
        env.pop(var, None)
    cmd = [sys.executable, "-m", "lapla.launch", str(REPO / "pipeline" / "finetune.py"), *args]
    return subprocess.run(
        cmd, cwd=root, env=env, capture_output=True, text=True, timeout=timeout, preexec_fn=preexec_fn
    )
