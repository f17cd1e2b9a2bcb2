"""Fitting priors and quantizer baselines, and scoring them on the same held-out windows."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, TensorDataset

from lapla.prior import kdisk
from lapla.prior.data import feature_scale, load_windows
from lapla.prior.features import reconstruct_trajectories
from lapla.prior.module import PriorModule, evaluate
from lapla.prior.rvq_vae import PriorConfig, ResidualVQVAE


@dataclass
class Corpus:
    train: torch.Tensor  # (W, P+F+1, 3) windows
    val: torch.Tensor


def load_corpus(
    corpus_dir: str, history_steps: int, future_steps: int, dt: float, val_windows: int, seed: int
) -> Corpus:
    """Train windows, and a fixed random subset of ``val_windows`` held-out windows."""
    train = load_windows(corpus_dir, history_steps, future_steps, dt, "train")
    val = load_windows(corpus_dir, history_steps, future_steps, dt, "val")
    if len(val) > val_windows:
        g = torch.Generator().manual_seed(seed)
        val = val[torch.randperm(len(val), generator=g)[:val_windows]]
    return Corpus(train, val)


def fit_prior(
    config: PriorConfig, corpus: Corpus, train, seed: int, logger=None, callbacks=()
) -> tuple[PriorModule, dict]:
    """Train with Lightning for ``train.steps`` steps; returns the module and final val metrics."""
    L.seed_everything(seed, workers=True, verbose=False)
    if train.threads:
        torch.set_num_threads(train.threads)
    config = dataclasses.replace(config, feature_scale=feature_scale(corpus.train))
    module = PriorModule(config, lr=train.lr, weight_decay=train.weight_decay, max_steps=train.steps)
    g = torch.Generator().manual_seed(seed)
    loader = DataLoader(
        TensorDataset(corpus.train),
        batch_size=train.batch_size,
        shuffle=True,
        generator=g,
        drop_last=True,
        collate_fn=lambda rows: torch.stack([r[0] for r in rows]),
    )
    val_loader = DataLoader(
        TensorDataset(corpus.val), batch_size=len(corpus.val), collate_fn=lambda rows: torch.stack([r[0] for r in rows])
    )
    trainer = L.Trainer(
        max_steps=train.steps,
        accelerator="cpu",
        devices=1,
        logger=logger or False,
        enable_checkpointing=False,
        enable_model_summary=False,
        enable_progress_bar=True,
        val_check_interval=min(train.val_every, len(loader)),
        check_val_every_n_epoch=None,
        num_sanity_val_steps=0,
        log_every_n_steps=50,
        callbacks=list(callbacks),
        deterministic=True,
    )
    start = time.perf_counter()
    trainer.fit(module, loader, val_loader)
    seconds = time.perf_counter() - start
    final = evaluate(module.model, corpus.val)
    final["train_seconds"] = seconds
    final["dead_code_revivals"] = module.revivals
    module.model.eval()
    return module, final


def fit_kdisk_baseline(
    size: int, corpus: Corpus, history_steps: int, seed: int, max_samples: int
) -> tuple[np.ndarray, dict]:
    """Fit a K-Disk codebook on train windows' motions and score it like a prior."""
    start = time.perf_counter()
    train = corpus.train.numpy().astype(np.float64)
    codebook = kdisk.fit_kdisk(kdisk.local_motions(train).reshape(-1, 3), size, seed=seed, max_samples=max_samples)
    seconds = time.perf_counter() - start
    return codebook, {**score_kdisk(codebook, corpus.val, history_steps), "train_seconds": seconds}


def score_kdisk(codebook: np.ndarray, windows: torch.Tensor, history_steps: int) -> dict:
    """ADE/FDE of tokenizing the future steps and chaining from the current pose; code usage."""
    w = windows.numpy().astype(np.float64)
    future = w[:, history_steps:]  # current pose, then the F future poses
    tokens = kdisk.tokenize(kdisk.local_motions(future), codebook)
    recon = kdisk.decode(tokens, codebook, future[:, 0])
    error = np.linalg.norm(recon[..., :2] - future[:, 1:, :2], axis=-1)
    counts = np.bincount(tokens.ravel(), minlength=len(codebook))
    p = counts / counts.sum()
    return {
        "ade": float(error.mean()),
        "fde": float(error[:, -1].mean()),
        "usage_l0": float((counts > 0).mean() * 100),
        "perplexity_l0": float(np.exp(-(p[p > 0] * np.log(p[p > 0])).sum())),
    }


def reconstruct_poses(model: ResidualVQVAE, poses: torch.Tensor) -> torch.Tensor:
    """Reconstruct a whole trajectory (N, 3) with a prior (:func:`reconstruct_trajectories`).
    Returns (N, 2) positions."""
    return reconstruct_trajectories(model, poses[None])[0, :, :2]


def reconstruct_poses_kdisk(codebook: np.ndarray, poses: np.ndarray) -> np.ndarray:
    motions = kdisk.local_motions(poses[None].astype(np.float64))
    tokens = kdisk.tokenize(motions, codebook)
    chained = kdisk.decode(tokens, codebook, poses[None, 0])[0]
    return np.concatenate([poses[:1, :2], chained[:, :2]])
