"""The LaPla heads: phi_hist, phi_fut, the learned perturbations, cumsum decoding, the BoN loss."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class MLP(nn.Module):
    def __init__(self, d_in: int, d_hidden: int, d_out: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))

    def forward(self, x):
        return self.net(x)


class Perturbation(nn.Module):
    """z^(n)_t = z_t + sigma^(n) b^(n) + 0.1 (z_t * b^(n)), broadcast over t. ``n = 1`` with
    ``deterministic`` is the identity (no parameters)."""

    def __init__(self, n: int, d_z: int, deterministic: bool = False, seed: int = 0):
        super().__init__()
        self.n, self.deterministic = n, deterministic
        if not deterministic:
            g = torch.Generator().manual_seed(seed)
            self.bases = nn.Parameter(torch.randn(n, d_z, generator=g) / d_z**0.5)
            self.scales = nn.Parameter(torch.linspace(0.0, 1.0, n))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """(B, T, d_z) -> (B, N, T, d_z)."""
        if self.deterministic:
            return z[:, None]
        b = self.bases[None, :, None, :]
        return z[:, None] + self.scales[None, :, None, None] * b + 0.1 * (z[:, None] * b)


def waypoints(features: torch.Tensor) -> torch.Tensor:
    """(..., T, 3) decoded (dx, dy, theta) -> (..., T, 3) poses: cumsum of displacements from the
    current pose (the origin of the ego frame), heading as decoded."""
    return torch.cat([torch.cumsum(features[..., :2], dim=-2), features[..., 2:3]], dim=-1)


def bon_loss(candidates: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, beta: float):
    """L_plan = min_n mean_t SmoothL1_beta(p^(n)_t, p_t) over valid future steps.

    candidates (B, N, T, >=2), target (B, T, >=2), valid (B, T) bool. Returns (loss, best index (B,))."""
    err = F.smooth_l1_loss(candidates[..., :2], target[:, None, :, :2].expand_as(candidates[..., :2]),
                           beta=beta, reduction="none").mean(-1)  # B N T
    w = valid[:, None, :].float()
    per = (err * w).sum(-1) / w.sum(-1).clamp(min=1)  # B N
    best, idx = per.min(dim=1)
    has = valid.any(-1).float()
    return (best * has).sum() / has.sum().clamp(min=1), idx


def select_loss(scores: torch.Tensor, best: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the selector's scores (B, N) against the Best-of-N winner (B,), over
    samples with at least one valid future step."""
    has = valid.any(-1).float()
    ce = F.cross_entropy(scores.float(), best, reduction="none")
    return (ce * has).sum() / has.sum().clamp(min=1)


def select(candidates: torch.Tensor, how: str, scores: torch.Tensor | None = None) -> torch.Tensor:
    """(B, N, T, 3) -> (B, T, 3). ``score``: the candidate the learned selector ranks first (its
    scores (B, N) predict which candidate Best-of-N training would pick); ``first``: candidate 0;
    ``mean``: the mean candidate; ``medoid``: the candidate with the smallest mean L2 to the others.
    ``score`` without scores (one candidate) is ``first``."""
    if how == "first" or candidates.shape[1] == 1 or (how == "score" and scores is None):
        return candidates[:, 0]
    if how == "score":
        return candidates[torch.arange(len(candidates)), scores.argmax(-1)]
    if how == "mean":
        return candidates.mean(1)
    xy = candidates[..., :2].flatten(2)  # B N T*2
    d = torch.cdist(xy, xy).mean(-1)  # B N
    return candidates[torch.arange(len(candidates)), d.argmin(-1)]
