"""lapla.prior: the residual VQ-VAE trajectory prior (paper Sec. "Latent Prior Learning"), its
features, training, the frozen artifact and its loader, the K-Disk baseline, the quantization
report, and the freeze stage end to end against a throwaway MLflow store."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO, repo_params, write_params

from lapla.config import validate_section
from lapla.data.bev import to_ego_frame, wrap_angle
from lapla.data.sources.bicycle import iter_trajectories
from lapla.prior import kdisk, report, train
from lapla.prior.features import features_from_poses, waypoints_from_features, windows_from_trajectory
from lapla.prior.frozen import PriorArtifactError, export_frozen, load_frozen, load_prior, save_prior
from lapla.prior.module import evaluate
from lapla.prior.rvq_vae import PriorConfig, ResidualVQVAE, window_mean

PRIOR = validate_section("prior", repo_params()["prior"])
EXTRACT = validate_section("extract", repo_params()["extract"])
LAYOUT, STEPS = EXTRACT.layout, EXTRACT.bicycle.steps  # 40 poses a bicycle trajectory
P, F = LAYOUT.history_steps, LAYOUT.future_steps
L = P + F  # features per window
TINY = dict(codebook_sizes=(8, 8, 16, 16), hidden_dim=16, latent_dim=4)  # the repo's prior, shrunk


def tiny_config(**overrides):
    """PriorConfig from the repo's `prior` section and layout, shrunk (``TINY``)."""
    return PriorConfig.from_params(PRIOR, P, F, LAYOUT.dt, **{**TINY, **overrides})


def bicycle_windows(count: int, seed: int) -> torch.Tensor:
    """Ego-frame windows of ``count`` kinematic-bicycle trajectories."""
    rows = iter_trajectories(count, STEPS, LAYOUT.dt, seed=seed)
    return torch.from_numpy(np.concatenate([windows_from_trajectory(np.asarray(r["poses"]), P, F) for r in rows]))


def bicycle_features(count: int = 8, seed: int = 0) -> torch.Tensor:
    return features_from_poses(bicycle_windows(count, seed))


def initialised(config, x: torch.Tensor) -> ResidualVQVAE:
    """A fresh model whose codebooks are k-means-initialised on ``x`` (one eval forward: no EMA)."""
    torch.manual_seed(0)
    model = ResidualVQVAE(config)
    model.set_feature_scale(x.pow(2).mean(dim=(0, 1)).sqrt())
    model.eval()
    with torch.no_grad():
        model.reconstruct(x)
    return model


def embeds(model) -> list[torch.Tensor]:
    return [layer._codebook.embed.detach().clone() for layer in model.quantizer.layers]


@pytest.fixture(scope="module")
def corpus() -> train.Corpus:
    rows = list(iter_trajectories(60, STEPS, LAYOUT.dt, seed=0))
    split = {
        s: [windows_from_trajectory(np.asarray(r["poses"]), P, F) for r in rows if r["split"] == s]
        for s in ("train", "val")
    }
    return train.Corpus(
        torch.from_numpy(np.concatenate(split["train"])), torch.from_numpy(np.concatenate(split["val"]))
    )


@pytest.fixture(scope="module")
def trained(corpus):
    """A prior with the repo's architecture trained for 20 steps: (module, final metrics, config)."""
    schedule = PRIOR.train.model_copy(update={"steps": 20, "batch_size": 64, "val_every": 20})
    config = PriorConfig.from_params(PRIOR, P, F, LAYOUT.dt)
    module, final = train.fit_prior(config, corpus, schedule, seed=0)
    return module, final, config


@pytest.fixture(scope="module")
def frozen_dir(trained, tmp_path_factory) -> Path:
    """``trained`` saved and exported as a frozen artifact."""
    root = tmp_path_factory.mktemp("frozen")
    save_prior(trained[0].model, root / "prior")
    export_frozen(root / "prior", root / "frozen")
    return root / "frozen"


# ------------------------------------------------------------------ the model: shapes, method, gradients


def test_shapes():
    config = tiny_config()
    model = ResidualVQVAE(config)
    x = bicycle_features()
    b = len(x)
    z = model.encode(x)
    assert z.shape == (b, L, config.latent_dim)
    z_q, indices, commit = model.quantize(z)
    assert z_q.shape == z.shape
    assert indices.shape == (b, L, len(config.codebook_sizes)) and indices.dtype == torch.long
    for layer, size in enumerate(config.codebook_sizes):
        assert 0 <= int(indices[..., layer].min()) and int(indices[..., layer].max()) < size
    assert commit.ndim == 0 and torch.isfinite(commit) and float(commit.detach()) > 0
    assert model.decode(torch.randn(5, config.latent_dim)).shape == (5, 3)
    assert model.decode(torch.randn(2, 3, config.latent_dim)).shape == (2, 3, 3)
    x_hat, idx, _ = model.reconstruct(x)
    assert x_hat.shape == x.shape and idx.shape == indices.shape


def test_quantization_is_the_papers_residual_sum():
    """i^l = argmin_k ||r^{l-1} - e^l_k||, r^l = r^{l-1} - e^l_{i^l}, z_q = sum_l e^l_{i^l}."""
    x = bicycle_features()
    model = initialised(tiny_config(), x)
    with torch.no_grad():
        z = model.encode(x)
        z_q, indices, _ = model.quantize(z)
    residual, total = z.clone(), torch.zeros_like(z)
    for layer, book in enumerate(embeds(model)):
        book = book[0]  # (K, d)
        nearest = torch.cdist(residual.reshape(-1, z.shape[-1]), book).argmin(-1).reshape(z.shape[:-1])
        assert torch.equal(nearest, indices[..., layer]), layer
        residual = residual - book[nearest]
        total = total + book[nearest]
    torch.testing.assert_close(z_q, total, atol=1e-5, rtol=0)


def test_gradients_reach_encoder_and_decoder_not_ema_codebooks():
    model = ResidualVQVAE(tiny_config())
    model.train()
    loss, info = model.loss(bicycle_features())
    assert set(info) >= {"recon_loss", "commit_loss", "x_hat", "indices"}
    loss.backward()
    for part in (model.g1, model.g2, model.f_dec):
        for name, p in part.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert list(model.quantizer.parameters()) == []  # EMA codebooks are buffers: no gradient
    assert all(layer._codebook.embed.grad is None for layer in model.quantizer.layers)


def test_reconstruction_loss_alone_reaches_the_encoder():
    """Straight-through estimator: the reconstruction term trains g1/g2 through the quantizer."""
    model = ResidualVQVAE(tiny_config(commitment_weight=0.0))
    model.train()
    x = bicycle_features()
    x_hat, _, _ = model.reconstruct(x)
    ((x - x_hat) ** 2).mean().backward()
    for part in (model.g1, model.g2):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters())


def test_ema_codebooks_move_in_training_only():
    x = bicycle_features(8, seed=0)
    model = initialised(tiny_config(), x)
    after_init = embeds(model)
    with torch.no_grad():
        model.reconstruct(bicycle_features(8, seed=1))  # eval mode: the codebooks stay put
    assert all(torch.equal(a, b) for a, b in zip(after_init, embeds(model)))
    model.train()
    for seed in (1, 2, 3):
        with torch.no_grad():
            model.reconstruct(bicycle_features(8, seed=seed))
    for layer, (a, b) in enumerate(zip(after_init, embeds(model))):
        assert not torch.equal(a, b), f"layer {layer} codebook did not move"
        assert torch.isfinite(b).all()
    assert all(float(layer._codebook.cluster_size.sum()) > 0 for layer in model.quantizer.layers)


def test_dead_codes_are_counted_then_revived_from_the_batch():
    assert ResidualVQVAE(tiny_config()).dead_codes() == [0, 0, 0, 0]  # nothing to revive before k-means init
    x = bicycle_features(8, seed=0)
    model = initialised(tiny_config(), x)
    book = model.quantizer.layers[0]._codebook
    dead = torch.tensor([1, 4, 6])
    with torch.no_grad():
        book.cluster_size.fill_(10.0)
        book.embed_avg.copy_(book.embed * 10.0)
        book.cluster_size[0, dead] = 0.0  # never used ...
        book.embed_avg[0, dead] = 0.0
        book.embed[0, dead] = 1e4  # ... and far from every latent, so the next batch cannot use them either
    assert model.dead_codes()[0] == len(dead)
    batch = bicycle_features(8, seed=5)
    model.train()
    before = model.revived_codes
    with torch.no_grad():
        z = model.encode(batch).reshape(-1, model.config.latent_dim)  # layer 0 quantizes z itself
        model.reconstruct(batch)
    assert model.revived_codes - before >= len(dead)  # each replaced code is counted
    revived = book.embed[0, dead]
    assert (revived.abs() < 1e3).all(), "dead codes were not replaced"
    distance = torch.cdist(revived, z).min(dim=1).values
    assert (distance < 1e-5).all(), "revived codes are not samples of the batch"
    assert (book.cluster_size[0, dead] > 0).all()  # given a fresh (small) count to prove themselves


# ------------------------------------------------------------------ history window


def test_history_window_reaches_back_omega_steps():
    torch.manual_seed(0)
    model = ResidualVQVAE(tiny_config(history_window=4)).eval()
    x = bicycle_features()[:4]
    changed = x.clone()
    t = 6
    changed[:, t - 2] += torch.tensor([0.5, -0.3, 0.2])
    with torch.no_grad():
        z, z2 = model.encode(x), model.encode(changed)
    diff = (z - z2).abs().amax(dim=(0, 2))
    # steps t-2 .. t+1 see step t-2 in their window of 4; the others do not (causal, bounded)
    assert (diff[t - 2 : t + 2] > 1e-3).all(), diff
    assert (diff[: t - 2] < 1e-5).all() and (diff[t + 2 :] < 1e-5).all(), diff


def test_without_history_z_t_sees_only_x_t():
    torch.manual_seed(0)
    model = ResidualVQVAE(tiny_config(history_window=1)).eval()
    x = bicycle_features()[:4]
    changed = x.clone()
    t = 6
    changed[:, t - 2] += torch.tensor([0.5, -0.3, 0.2])
    with torch.no_grad():
        z, z2 = model.encode(x), model.encode(changed)
    torch.testing.assert_close(z[:, t], z2[:, t], atol=1e-5, rtol=0)
    diff = (z - z2).abs().amax(dim=(0, 2))
    assert diff[t - 2] > 1e-3
    assert (torch.cat([diff[: t - 2], diff[t - 1 :]]) < 1e-5).all(), diff


@pytest.mark.parametrize("window", [1, 3, 4, 10, 25])
def test_window_mean_by_hand(window):
    m = torch.randn(2, 10, 5, dtype=torch.float64)
    expected = torch.stack([m[:, max(0, t - window + 1) : t + 1].mean(dim=1) for t in range(10)], dim=1)
    torch.testing.assert_close(window_mean(m, window), expected, atol=1e-12, rtol=0)
    # the first steps average only the steps that exist: c_1 = m_1, c_2 = (m_1 + m_2) / 2
    torch.testing.assert_close(window_mean(m, window)[:, 0], m[:, 0], atol=1e-12, rtol=0)
    if window >= 2:
        torch.testing.assert_close(window_mean(m, window)[:, 1], (m[:, 0] + m[:, 1]) / 2, atol=1e-12, rtol=0)


# ------------------------------------------------------------------ the continuous-latent path of the VLA


def test_frozen_decoder_is_differentiable_in_z(frozen_dir):
    frozen = load_frozen(frozen_dir)
    d = frozen.config.latent_dim
    z = torch.randn(7, d, requires_grad=True)
    with torch.no_grad():
        snapped, _, _ = frozen.quantize(z.detach()[None])
    assert (snapped[0] - z.detach()).abs().amax() > 1e-3  # a continuous latent, not a codebook sum
    out = frozen.decode(z)
    assert out.shape == (7, 3)
    assert not torch.allclose(out, frozen.decode(snapped[0]))  # decode does not snap to the codebooks
    (out**2).sum().backward()
    assert z.grad is not None and z.grad.abs().sum() > 0
    assert all(not p.requires_grad and p.grad is None for p in frozen.parameters())


# ------------------------------------------------------------------ features


def test_features_round_trip_from_the_first_pose():
    g = torch.Generator().manual_seed(3)
    poses = torch.cumsum(torch.randn(3, 12, 3, generator=g, dtype=torch.float64), dim=1)
    x = features_from_poses(poses)
    assert x.shape == (3, 11, 3)
    torch.testing.assert_close(x[..., :2], poses[:, 1:, :2] - poses[:, :-1, :2], atol=0, rtol=0)
    assert torch.equal(x[..., 2], poses[:, 1:, 2])
    torch.testing.assert_close(waypoints_from_features(x, start=poses[:, 0]), poses[:, 1:, :2], atol=1e-12, rtol=0)
    torch.testing.assert_close(waypoints_from_features(x), poses[:, 1:, :2] - poses[:, :1, :2], atol=1e-12, rtol=0)


def test_windows_from_trajectory_in_the_current_ego_frame():
    poses = np.asarray(next(iter_trajectories(2, STEPS, LAYOUT.dt, seed=4))["poses"], np.float64)
    windows = windows_from_trajectory(poses, P, F)
    assert windows.shape == (STEPS - (L + 1) + 1, L + 1, 3) and windows.dtype == np.float32
    assert np.all(windows[:, P] == 0.0)
    for s in (0, 7, len(windows) - 1):
        expected = to_ego_frame(poses[s : s + L + 1], poses[s + P]).astype(np.float32)
        np.testing.assert_array_equal(windows[s], expected)
    # a rigid motion of the world leaves the ego-frame windows unchanged
    a, shift = 1.1, np.array([30.0, -12.0])
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = np.concatenate([poses[:, :2] @ rot.T + shift, poses[:, 2:] + a], axis=1)
    np.testing.assert_allclose(windows_from_trajectory(moved, P, F), windows, atol=1e-4)
    assert len(windows_from_trajectory(poses, P, F, stride=3)) == len(range(0, len(windows), 3))
    assert windows_from_trajectory(poses[:L], P, F).shape == (0, L + 1, 3)


# ------------------------------------------------------------------ save -> freeze -> load


def test_save_freeze_load_identical(trained, tmp_path):
    model = trained[0].model.eval()
    save_prior(model, tmp_path / "prior")
    assert sorted(p.name for p in (tmp_path / "prior").iterdir()) == ["config.json", "model.safetensors"]
    manifest = export_frozen(tmp_path / "prior", tmp_path / "frozen")
    files = sorted(p.name for p in (tmp_path / "frozen").iterdir())
    assert files == ["config.json", "manifest.json", "model.safetensors"]
    frozen = load_frozen(tmp_path / "frozen")
    x = bicycle_features(10, seed=9)
    with torch.no_grad():
        a, b = model.reconstruct(x), frozen.reconstruct(x)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not frozen.training and not any(m.training for m in frozen.modules())
    assert all(not p.requires_grad for p in frozen.parameters())
    assert frozen.config == model.config
    # the manifest hashes the files and the artifact
    on_disk = json.loads((tmp_path / "frozen" / "manifest.json").read_text())
    assert on_disk == json.loads(json.dumps(manifest))
    for name in ("model.safetensors", "config.json"):
        assert manifest["files"][name] == hashlib.sha256((tmp_path / "frozen" / name).read_bytes()).hexdigest()
    assert (
        manifest["artifact_sha256"]
        == hashlib.sha256(json.dumps(manifest["files"], sort_keys=True).encode()).hexdigest()
    )
    assert frozen.artifact_sha256 == manifest["artifact_sha256"]
    assert manifest["parameters"] == sum(p.numel() for p in model.parameters())
    # the same weights give the same artifact (the registry de-duplicates on it)
    save_prior(model, tmp_path / "again")
    assert export_frozen(tmp_path / "again", tmp_path / "frozen2")["artifact_sha256"] == manifest["artifact_sha256"]
    # a frozen model does not change when it is used (its codebooks are loaded, not re-initialised)
    with torch.no_grad():
        assert torch.equal(frozen.reconstruct(x)[0], b[0])


def tampered_copy(frozen_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "copy"
    shutil.copytree(frozen_dir, target)
    return target


def test_flipped_weight_byte_is_refused(frozen_dir, tmp_path):
    art = tampered_copy(frozen_dir, tmp_path)
    data = bytearray((art / "model.safetensors").read_bytes())
    data[-5] ^= 0x01
    (art / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(PriorArtifactError, match=r"model\.safetensors.*does not match"):
        load_frozen(art)


def test_modified_config_is_refused(frozen_dir, tmp_path):
    art = tampered_copy(frozen_dir, tmp_path)
    config = json.loads((art / "config.json").read_text())
    config["dt"] = 0.25
    (art / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))
    with pytest.raises(PriorArtifactError, match=r"config\.json.*does not match"):
        load_frozen(art)


def test_missing_manifest_or_file_is_refused(frozen_dir, tmp_path):
    art = tampered_copy(frozen_dir, tmp_path)
    (art / "model.safetensors").unlink()
    with pytest.raises(PriorArtifactError, match=r"missing model\.safetensors"):
        load_frozen(art)
    (art / "manifest.json").unlink()
    with pytest.raises(PriorArtifactError, match=r"manifest\.json"):
        load_frozen(art)
    with pytest.raises(PriorArtifactError, match="not a directory"):
        load_frozen(tmp_path / "nowhere")


def test_truncated_manifest_is_refused(frozen_dir, tmp_path):
    art = tampered_copy(frozen_dir, tmp_path)
    text = (art / "manifest.json").read_text()
    (art / "manifest.json").write_text(text[: len(text) // 2])
    with pytest.raises(PriorArtifactError, match=r"manifest\.json"):
        load_frozen(art)


def test_manifest_must_cover_weights_and_config(frozen_dir, tmp_path):
    art = tampered_copy(frozen_dir, tmp_path)
    manifest = json.loads((art / "manifest.json").read_text())
    del manifest["files"]["model.safetensors"]
    (art / "manifest.json").write_text(json.dumps(manifest))
    data = bytearray((art / "model.safetensors").read_bytes())
    data[-5] ^= 0x01
    (art / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(PriorArtifactError, match=r"model\.safetensors"):
        load_frozen(art)


def _config_too_many_layers(c):
    c["codebook_sizes"] = [*c["codebook_sizes"], 8]


def _config_wider(c):
    c["hidden_dim"] *= 2


def _config_unknown_key(c):
    c["dropout"] = 0.1


BUILD_BUG = "src/lapla/prior/frozen.py, _build (load_prior, export_frozen, load_frozen): "


@pytest.mark.parametrize(
    "edit",
    [
        pytest.param(_config_too_many_layers, id="extra-layer"),
        pytest.param(_config_wider, id="size-mismatch"),
        pytest.param(_config_unknown_key, id="unknown-key"),
        pytest.param(None, id="malformed-json"),
    ],
)
def test_config_that_does_not_fit_the_weights_is_refused(edit, frozen_dir, tmp_path):
    """A saved prior (no manifest: load_prior, and export_frozen before it freezes) whose config.json
    does not describe its weights is a PriorArtifactError naming the file."""
    prior = tmp_path / "prior"
    prior.mkdir()
    shutil.copy(frozen_dir / "model.safetensors", prior)
    if edit is None:
        (prior / "config.json").write_text("{")
    else:
        config = json.loads((frozen_dir / "config.json").read_text())
        edit(config)
        (prior / "config.json").write_text(json.dumps(config))
    with pytest.raises(PriorArtifactError, match=r"model\.safetensors|config\.json"):
        load_prior(prior)
    with pytest.raises(PriorArtifactError):
        export_frozen(prior, tmp_path / "frozen")
    assert not (tmp_path / "frozen").exists()


def test_load_prior_roundtrip_is_trainable(frozen_dir):
    model = load_prior(frozen_dir)  # no manifest needed, trainable
    assert all(p.requires_grad for p in model.parameters())
    assert all(bool(layer._codebook.initted) for layer in model.quantizer.layers)


# ------------------------------------------------------------------ training


def test_fit_prior_metrics_and_beats_untrained(trained, corpus):
    module, final, config = trained
    assert {"ade", "fde", "recon_loss", "dead_code_revivals", "train_seconds"} <= set(final)
    for layer, size in enumerate(config.codebook_sizes):
        assert 0 < final[f"usage_l{layer}"] <= 100
        assert 1 <= final[f"perplexity_l{layer}"] <= size + 1e-3
    assert isinstance(final["dead_code_revivals"], int) and final["dead_code_revivals"] >= 0
    assert final["fde"] >= final["ade"] > 0
    assert module.history and module.history[-1]["step"] == 20 and "val/ade" in module.history[-1]
    assert not module.model.training
    fitted = module.model.config
    assert fitted.feature_scale != (1.0, 1.0, 1.0)  # fitted on the train windows and saved with the weights
    assert config.feature_scale == (1.0, 1.0, 1.0)  # the caller's config is not modified
    torch.testing.assert_close(module.model.feature_scale, torch.tensor(fitted.feature_scale))
    torch.manual_seed(0)
    untrained = evaluate(ResidualVQVAE(fitted), corpus.val)
    assert final["ade"] < 0.7 * untrained["ade"], (final["ade"], untrained["ade"])
    # evaluate() on the trained module reproduces the final metrics and leaves the mode alone
    again = evaluate(module.model, corpus.val)
    assert again["ade"] == pytest.approx(final["ade"], rel=1e-6) and not module.model.training


# ------------------------------------------------------------------ K-Disk


@pytest.fixture(scope="module")
def motions() -> np.ndarray:
    poses = np.stack([np.asarray(r["poses"], np.float64) for r in iter_trajectories(30, STEPS, LAYOUT.dt, seed=1)])
    return kdisk.local_motions(poses).reshape(-1, 3)


@pytest.mark.parametrize("size", [2, 16, 96])
def test_fit_kdisk_exactly_k_tokens(motions, size):
    codebook = kdisk.fit_kdisk(motions, size, seed=0, max_samples=1000)
    assert codebook.shape == (size, 3) and codebook.dtype == np.float32
    assert len(np.unique(codebook, axis=0)) == size
    # every token is one of the observed motions
    d = np.abs(codebook[:, None, :] - motions[None].astype(np.float32)).max(-1).min(1)
    assert (d < 1e-6).all()


def test_kdisk_tokenize_decode_exact_on_codebook_motions(motions):
    codebook = kdisk.fit_kdisk(motions, 16, seed=0, max_samples=1000)
    rng = np.random.default_rng(0)
    tokens = rng.integers(0, 16, (3, 12))
    start = np.array([[0.0, 0.0, 0.0], [5.0, -2.0, 0.4], [-3.0, 1.0, -1.2]])
    poses = [start]
    for t in range(12):  # chain by hand
        x, y, h = poses[-1].T
        m = codebook[tokens[:, t]].astype(np.float64)
        poses.append(
            np.stack(
                [
                    x + np.cos(h) * m[:, 0] - np.sin(h) * m[:, 1],
                    y + np.sin(h) * m[:, 0] + np.cos(h) * m[:, 1],
                    wrap_angle(h + m[:, 2]),
                ],
                axis=-1,
            )
        )
    trajectory = np.stack(poses, axis=1)  # (3, 13, 3)
    np.testing.assert_allclose(kdisk.local_motions(trajectory), codebook[tokens], atol=1e-9)
    found = kdisk.tokenize(kdisk.local_motions(trajectory), codebook)
    np.testing.assert_array_equal(found, tokens)
    np.testing.assert_allclose(kdisk.decode(found, codebook, start), trajectory[:, 1:], atol=1e-9)


def test_local_motions_of_a_straight_line():
    v, dt, h = 8.0, LAYOUT.dt, 0.7
    k = np.arange(9)[:, None]
    poses = np.concatenate([k * v * dt * np.array([np.cos(h), np.sin(h)]), np.full((9, 1), h)], axis=1)
    np.testing.assert_allclose(kdisk.local_motions(poses), np.tile([v * dt, 0.0, 0.0], (8, 1)), atol=1e-12)


# ------------------------------------------------------------------ the quantization report

# The paper's Table "Action quantization" (nuScenes), transcribed from /work/shared/paper/lapla.tex.
PAPER_TABLE = {
    "kdisk": [(0.2398, 0.4622, 100.00), (0.1705, 0.3242, 99.48), (0.1068, 0.1962, 96.35)],
    "vq": [(0.3154, 0.4438, 100.00), (0.1292, 0.3465, 100.00), (0.1227, 0.2413, 100.00)],
    "resvq": [(0.0184, 0.0299, 100.00), (0.0127, 0.0208, 100.00), (0.0097, 0.0162, 100.00)],
    "resvq_hist": [(0.0084, 0.0108, 100.00), (0.0071, 0.0086, 100.00), (0.0038, 0.0046, 100.00)],
}


def fake_results(ade_of=None) -> list[dict]:
    q = validate_section("quantizers", repo_params()["quantizers"])
    ranks = {"kdisk": 4, "vq": 3, "resvq": 2, "resvq_hist": 1}
    out = []
    for method in ("resvq_hist", "vq", "kdisk", "resvq"):  # deliberately unordered
        for i in (2, 0, 1):
            sizes = [q.flat_sizes[i]] if method in ("kdisk", "vq") else list(q.residual_sizes[i])
            ade = ade_of(method, i) if ade_of else 0.1 * ranks[method] + 0.01 * i
            truth = [[float(t), float(t) ** 0.5] for t in range(6)]
            out.append(
                {
                    "method": method,
                    "size_index": i,
                    "codebook_sizes": sizes,
                    "metrics": {"ade": ade, "fde": 2 * ade, "usage": 90.0 + i},
                    "spiral": {"truth": truth, "reconstruction": [[x + 0.1, y] for x, y in truth]},
                }
            )
    return out


def test_table_rows_and_markdown_put_paper_numbers_beside_ours():
    rows = report.table_rows(fake_results())
    assert [r["key"] for r in rows] == [f"{m}-{i}" for m in ("kdisk", "vq", "resvq", "resvq_hist") for i in range(3)]
    md = report.markdown(rows, "NOTE-TEXT")
    assert "NOTE-TEXT" in md
    header = next(line for line in md.splitlines() if line.startswith("| Method"))
    cells = [c.strip() for c in header.strip("|").split("|")]
    assert cells[2].startswith("ADE") and cells[3] == "paper, nuScenes"
    assert cells[4].startswith("FDE") and cells[5] == "paper, nuScenes"
    assert cells[6].startswith("Usage") and cells[7] == "paper, nuScenes"
    body = [line for line in md.splitlines() if line.startswith("| ") and not line.startswith("| Method")]
    assert len(body) == 12
    for line, row in zip(body, rows):
        method, i = row["key"].rsplit("-", 1)
        c = [x.strip() for x in line.strip("|").split("|")]
        paper = PAPER_TABLE[method][int(i)]
        assert c[2] == f"{row['ade']:.4f}" and c[3] == f"{paper[0]:.4f}"
        assert c[4] == f"{row['fde']:.4f}" and c[5] == f"{paper[1]:.4f}"
        assert c[6] == f"{row['usage']:.2f}" and c[7] == f"{paper[2]:.2f}"
    assert "| Res-VQ (w/ Hist) | {64, 64, 128, 128} |" in md and "| K-Disk | 384 |" in md


def test_ordering_holds():
    def chain(result):
        return {size: claims["full_chain"] for size, claims in result.items()}

    assert chain(report.ordering_holds(report.table_rows(fake_results()))) == {
        "size_0": True,
        "size_1": True,
        "size_2": True,
    }
    swapped = fake_results(
        lambda m, i: (
            {"kdisk": 0.4, "vq": 0.3, "resvq": 0.2, "resvq_hist": 0.1}[m]
            if i != 1
            else {"kdisk": 0.4, "vq": 0.3, "resvq": 0.1, "resvq_hist": 0.2}[m]
        )
    )
    result = report.ordering_holds(report.table_rows(swapped))
    assert chain(result) == {"size_0": True, "size_1": False, "size_2": True}
    assert result["size_1"] == {"full_chain": False, "residual_beats_flat": True, "history_helps": False}
    partial = [r for r in fake_results() if not (r["method"] == "vq" and r["size_index"] == 2)]
    assert chain(report.ordering_holds(report.table_rows(partial))) == {"size_0": True, "size_1": True}


def test_spiral_figure_writes_a_png(tmp_path):
    path = tmp_path / "spiral.png"
    report.spiral_figure(fake_results(), str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000


def test_table_figure_writes_a_png(tmp_path):
    path = tmp_path / "quantization.png"
    report.table_figure(report.table_rows(fake_results()), str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000


# ------------------------------------------------------------------ the freeze stage, end to end


def freeze_command(project: Path) -> dict:
    """subprocess arguments of one run of pipeline/freeze.py in ``project``."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("MLFLOW_TRACKING_URI", "DVC_ROOT", "DVC_EXP_NAME", "DVC_EXP_BASELINE_REV", "DVC_STAGE")
    }
    env.update(PYTHONPATH=str(REPO / "src"), OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true", DO_NOT_TRACK="true")
    return dict(
        args=[sys.executable, str(REPO / "pipeline" / "freeze.py")],
        cwd=project,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def run_freeze(project: Path) -> subprocess.CompletedProcess:
    return subprocess.run(**freeze_command(project), timeout=180)


class FreezeProject:
    """A tmp project (the repo's params.yaml, a trained prior in models/prior) and three runs of
    the freeze stage: the prior, the same prior again, a changed prior. The first run starts at
    once, in the background (it creates the MLflow store: the slow part), while the module's
    other tests run; :meth:`runs` finishes the sequence."""

    def __init__(self, root: Path, model):
        self.root = root
        params = repo_params()
        assert params["base"]["tracking_uri"] == "sqlite:///mlflow.db"  # relative: anchored at the project
        write_params(root, params)
        self.prior_dir = root / params["prior"]["output"]
        save_prior(model, self.prior_dir)
        self.proc = subprocess.Popen(**freeze_command(root))
        self._runs: list | None = None

    def _record(self, rc: int, stdout: str, stderr: str) -> tuple:
        metrics = self.root / "reports" / "freeze" / "metrics.json"
        return rc, stdout, stderr, json.loads(metrics.read_text()) if rc == 0 else None

    def runs(self) -> list[tuple]:
        """[(exit code, stdout, stderr, reports/freeze/metrics.json)] of the three runs."""
        if self._runs is None:
            out, err = self.proc.communicate(timeout=180)
            runs = [self._record(self.proc.returncode, out, err)]
            done = run_freeze(self.root)  # same artifact again
            runs.append(self._record(done.returncode, done.stdout, done.stderr))
            changed = load_prior(self.prior_dir)
            with torch.no_grad():
                changed.f_dec.shortcut.bias.add_(0.01)
            save_prior(changed, self.prior_dir)
            done = run_freeze(self.root)
            runs.append(self._record(done.returncode, done.stdout, done.stderr))
            self._runs = runs
        return self._runs

    def close(self) -> None:
        if self._runs is None:  # never waited for (tests deselected or failed early)
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.communicate()


@pytest.fixture(scope="module", autouse=True)
def freeze_project(trained, tmp_path_factory):
    project = FreezeProject(tmp_path_factory.mktemp("freeze-project"), trained[0].model)
    yield project
    project.close()


def test_freeze_stage_registers_one_version_per_artifact(freeze_project, trained, monkeypatch):
    import mlflow
    from mlflow.tracking import MlflowClient

    project, runs = freeze_project.root, freeze_project.runs()
    for rc, _, stderr, _ in runs:
        assert rc == 0, stderr[-3000:]
    first, second, third = (r[3] for r in runs)
    out = project / "models" / "prior_frozen"
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "manifest.json", "model.safetensors"]
    assert first["version"] == 1 and first["alias"] == "candidate" and first["registered_model"] == "lapla-prior"
    assert first["trainable_parameters"] == 0
    assert first["parameters"] == sum(p.numel() for p in trained[0].model.parameters())
    assert second["version"] == 1 and second["artifact_sha256"] == first["artifact_sha256"]
    assert third["version"] == 2 and third["artifact_sha256"] != first["artifact_sha256"]
    assert json.loads((out / "manifest.json").read_text())["artifact_sha256"] == third["artifact_sha256"]
    assert "lapla-prior v2 @candidate" in runs[2][1]
    record = json.loads((project / "reports" / "freeze" / "mlflow_run.json").read_text())
    assert record["tracking_uri"] == "sqlite:///mlflow.db"

    uri = f"sqlite:///{project.resolve()}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    versions = {int(v.version): v for v in client.search_model_versions("name='lapla-prior'")}
    assert sorted(versions) == [1, 2]
    assert versions[1].tags["artifact_sha256"] == first["artifact_sha256"]
    assert versions[2].tags["artifact_sha256"] == third["artifact_sha256"]
    assert int(client.get_model_version_by_alias("lapla-prior", "candidate").version) == 2
    assert client.get_run(record["run_id"]).data.tags["lapla.prior_sha256"] == third["artifact_sha256"]

    monkeypatch.chdir(project)
    mlflow.set_tracking_uri(uri)
    registered = load_frozen("models:/lapla-prior@candidate")
    assert registered.artifact_sha256 == third["artifact_sha256"]
    local = load_frozen(out)
    x = bicycle_features(4, seed=2)
    with torch.no_grad():
        assert torch.equal(registered.reconstruct(x)[0], local.reconstruct(x)[0])
        assert not torch.equal(registered.reconstruct(x)[0], trained[0].model.reconstruct(x)[0])
    assert load_frozen("models:/lapla-prior/1").artifact_sha256 == first["artifact_sha256"]


def test_freeze_stage_refuses_bad_params(tmp_path):
    params = repo_params()
    params["freeze"]["alias"] = ""
    write_params(tmp_path, params)
    done = run_freeze(tmp_path)
    assert done.returncode == 2 and "freeze.alias" in done.stderr
    assert not (tmp_path / "models").exists() and not (tmp_path / "mlflow.db").exists()


def test_unknown_registered_alias_is_a_prior_artifact_error(freeze_project, monkeypatch):
    import mlflow

    project = freeze_project.root
    assert freeze_project.runs()[0][0] == 0
    monkeypatch.chdir(project)
    mlflow.set_tracking_uri(f"sqlite:///{project.resolve()}/mlflow.db")
    with pytest.raises(PriorArtifactError, match="lapla-prior@champion"):
        load_frozen("models:/lapla-prior@champion")
