"""The ``lapla`` command line: ``prior reconstruct`` through a frozen tiny prior (in process and
through the installed console script) and ``params check``."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import PARAMS_PATH, REPO, repo_params, write_params

from lapla.cli import main
from lapla.config import validate_section
from lapla.data.sources.bicycle import iter_trajectories
from lapla.prior.features import features_from_poses, reconstruct_trajectories, windows_from_trajectory
from lapla.prior.frozen import export_frozen, load_frozen, save_prior
from lapla.prior.rvq_vae import PriorConfig, ResidualVQVAE

PRIOR = validate_section("prior", repo_params()["prior"])
LAYOUT = validate_section("extract", repo_params()["extract"]).layout


def bicycle_windows(count: int, seed: int) -> np.ndarray:
    rows = iter_trajectories(count, 40, LAYOUT.dt, seed=seed)
    return np.concatenate(
        [windows_from_trajectory(np.asarray(r["poses"]), LAYOUT.history_steps, LAYOUT.future_steps) for r in rows]
    )


@pytest.fixture(scope="module")
def frozen_prior(tmp_path_factory) -> Path:
    """A tiny prior (the repo's `prior` section, shrunk) with k-means-initialised, EMA-updated
    codebooks, saved and exported frozen."""
    root = tmp_path_factory.mktemp("cli-prior")
    config = PriorConfig.from_params(
        PRIOR,
        LAYOUT.history_steps,
        LAYOUT.future_steps,
        LAYOUT.dt,
        codebook_sizes=(8, 8, 16, 16),
        hidden_dim=16,
        latent_dim=4,
    )
    torch.manual_seed(0)
    model = ResidualVQVAE(config)
    x = features_from_poses(torch.from_numpy(bicycle_windows(8, seed=0)))
    model.set_feature_scale(x.pow(2).mean(dim=(0, 1)).sqrt())
    model.train()
    with torch.no_grad():
        model.reconstruct(x)
    model.eval()
    save_prior(model, root / "prior")
    export_frozen(root / "prior", root / "frozen")
    return root / "frozen"


@pytest.fixture
def poses_file(tmp_path) -> tuple[Path, np.ndarray]:
    poses = bicycle_windows(2, seed=3)[:6]  # (6, 11, 3) ego-frame windows
    path = tmp_path / "traj.npy"
    np.save(path, poses)
    return path, poses


def reconstruct(prior, inp, out) -> int:
    return main(["prior", "reconstruct", "--prior", str(prior), "--input", str(inp), "--output", str(out)])


# ------------------------------------------------------------------ prior reconstruct


def test_reconstruct_round_trip(frozen_prior, poses_file, tmp_path, capsys):
    path, poses = poses_file
    out = tmp_path / "sub" / "recon.npy"
    assert reconstruct(frozen_prior, path, out) == 0
    recon = np.load(out)
    assert recon.shape == poses.shape == (6, 11, 3) and recon.dtype == np.float32
    np.testing.assert_array_equal(recon[:, 0], poses[:, 0])  # the first pose is kept as given
    assert np.isfinite(recon).all() and not np.array_equal(recon, poses)
    expected = reconstruct_trajectories(load_frozen(frozen_prior), torch.from_numpy(poses)).numpy()
    np.testing.assert_array_equal(recon, expected)
    printed = capsys.readouterr().out
    error = np.linalg.norm(recon[..., :2] - poses[..., :2], axis=-1)
    assert "reconstructed 6 x 11 poses" in printed and "prior dt 0.5 s" in printed
    assert f"mean position error {error.mean():.4f} m" in printed and f"final {error[:, -1].mean():.4f} m" in printed
    assert str(out) in printed
    assert [p.name for p in out.parent.iterdir()] == ["recon.npy"]  # no temporary left behind


def test_reconstruct_accepts_float64_and_int_inputs(frozen_prior, poses_file, tmp_path):
    path, poses = poses_file
    np.save(tmp_path / "f64.npy", poses.astype(np.float64))
    assert reconstruct(frozen_prior, tmp_path / "f64.npy", tmp_path / "a.npy") == 0
    np.save(tmp_path / "int.npy", np.round(poses).astype(np.int32))
    assert reconstruct(frozen_prior, tmp_path / "int.npy", tmp_path / "b.npy") == 0
    assert np.load(tmp_path / "a.npy").shape == np.load(tmp_path / "b.npy").shape == poses.shape


def nan_at(poses):
    bad = poses.copy()
    bad[2, 5, 1] = np.nan
    bad[4, 0, 0] = np.inf
    return bad


BAD_INPUTS = {
    "2d": (lambda p: p[..., 0], r"expected shape \[N, L, 3\].*got \[6, 11\]"),
    "two-channels": (lambda p: p[..., :2], r"expected shape \[N, L, 3\].*got \[6, 11, 2\]"),
    "nan": (nan_at, r"2 non-finite values.*first at \[2, 5, 1\]"),
    "too-short": (lambda p: p[:, :1], r"sequences of 1 pose\(s\) are too short"),
    "empty": (lambda p: p[:0], r"no sequences \(N = 0\)"),
    "strings": (lambda p: np.full(p.shape, "x"), r"dtype <U1 is not numeric"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_reconstruct_rejects_bad_input(case, frozen_prior, poses_file, tmp_path, capsys):
    make, message = BAD_INPUTS[case]
    path, poses = poses_file
    bad = tmp_path / "bad.npy"
    np.save(bad, make(poses))
    out = tmp_path / "out.npy"
    assert reconstruct(frozen_prior, bad, out) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"lapla: {bad}:"), err
    assert re.search(message, err), err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.npy", "traj.npy"]


def test_reconstruct_rejects_a_non_npy_file(frozen_prior, tmp_path, capsys):
    text = tmp_path / "traj.csv"
    text.write_text("0,0,0\n1,0,0\n")
    out = tmp_path / "out.npy"
    assert reconstruct(frozen_prior, text, out) == 2
    err = capsys.readouterr().err
    assert f"lapla: {text}: cannot read a .npy array" in err
    assert reconstruct(frozen_prior, tmp_path / "missing.npy", out) == 2
    assert "missing.npy: cannot read a .npy array" in capsys.readouterr().err
    assert not out.exists()


def test_reconstruct_rejects_an_npz_archive(frozen_prior, poses_file, tmp_path, capsys):
    path, poses = poses_file
    archive = tmp_path / "traj.npz"
    np.savez(archive, poses=poses)
    out = tmp_path / "out.npy"
    assert reconstruct(frozen_prior, archive, out) == 2
    assert f"lapla: {archive}:" in capsys.readouterr().err and not out.exists()


def test_reconstruct_refuses_a_tampered_prior(frozen_prior, poses_file, tmp_path, capsys):
    path, _ = poses_file
    prior = tmp_path / "prior"
    shutil.copytree(frozen_prior, prior)
    data = bytearray((prior / "model.safetensors").read_bytes())
    data[-3] ^= 0x10
    (prior / "model.safetensors").write_bytes(bytes(data))
    out = tmp_path / "out.npy"
    assert reconstruct(prior, path, out) == 1
    err = capsys.readouterr().err
    assert err.startswith("lapla: ") and "model.safetensors" in err and "does not match the manifest" in err
    assert not out.exists()
    (prior / "manifest.json").unlink()
    assert reconstruct(prior, path, out) == 1
    assert "no manifest.json" in capsys.readouterr().err
    assert reconstruct(tmp_path / "no-such-prior", path, out) == 1
    assert "not a directory" in capsys.readouterr().err
    assert not out.exists()


def test_reconstruct_refuses_a_truncated_manifest(frozen_prior, poses_file, tmp_path, capsys):
    path, _ = poses_file
    prior = tmp_path / "prior"
    shutil.copytree(frozen_prior, prior)
    manifest = (prior / "manifest.json").read_text()
    (prior / "manifest.json").write_text(manifest[: len(manifest) // 2])
    assert reconstruct(prior, path, tmp_path / "out.npy") == 1
    assert "manifest.json" in capsys.readouterr().err


def test_console_script(frozen_prior, poses_file, tmp_path):
    path, poses = poses_file
    out = tmp_path / "recon.npy"
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env["OMP_NUM_THREADS"] = "1"
    done = subprocess.run(
        [
            str(REPO / ".venv" / "bin" / "lapla"),
            "prior",
            "reconstruct",
            "--prior",
            str(frozen_prior),
            "--input",
            str(path),
            "--output",
            str(out),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "mean position error" in done.stdout
    np.testing.assert_array_equal(
        np.load(out), reconstruct_trajectories(load_frozen(frozen_prior), torch.from_numpy(poses)).numpy()
    )


# ------------------------------------------------------------------ params check


def test_params_check_repo_params(capsys):
    assert main(["params", "check", "--params", str(PARAMS_PATH)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [f"{name}: ok" for name in repo_params()]
    assert {"base", "extract", "prior", "quantizers", "freeze"} <= {line.split(":")[0] for line in out}


@pytest.mark.parametrize(
    "mutate, expected",
    [
        pytest.param(lambda p: p["prior"]["train"].update(batch_size=4), "prior.train.batch_size = 4", id="range"),
        pytest.param(lambda p: p["prior"].update(codebook_sizes=[64, 1]), "prior.codebook_sizes.1 = 1", id="list-item"),
        pytest.param(lambda p: p["freeze"].update(registered_model=""), "freeze.registered_model = ''", id="empty"),
        pytest.param(lambda p: p["quantizers"].update(stepz=3), "quantizers.stepz: unknown key", id="unknown-key"),
        pytest.param(lambda p: p.update(nonsense={"a": 1}), "no params section named 'nonsense'", id="unknown-section"),
        pytest.param(
            lambda p: p.update(prior=[1, 2]), "prior = [1, 2]: the section must be a mapping", id="not-mapping"
        ),
    ],
)
def test_params_check_bad_params(mutate, expected, tmp_path, capsys):
    params = repo_params()
    mutate(params)
    path = write_params(tmp_path, params)
    assert main(["params", "check", "--params", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lapla: ") and expected in err, err


def test_params_check_missing_or_malformed_file(tmp_path, capsys):
    assert main(["params", "check", "--params", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml does not exist" in capsys.readouterr().err
    (tmp_path / "params.yaml").write_text("base: [unclosed\n")
    assert main(["params", "check", "--params", str(tmp_path / "params.yaml")]) == 2
    assert "is not valid YAML" in capsys.readouterr().err


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as info:
        main(["prior", "reconstruct", "--prior", "x"])  # --input and --output are required
    assert info.value.code == 2
    assert "--input" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main([])
    assert info.value.code == 2
