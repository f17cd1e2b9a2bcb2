"""The LaPla heads: phi_hist, phi_fut, the learned perturbations, cumsum decoding, every plan's
headings (the direction of travel of its positions), the BoN loss."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from lapla.prior.features import waypoints_from_features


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


MIN_STEP_M = 0.05  # a plan step shorter than this (a standing car) keeps the previous heading


def heading_from_positions(xy: torch.Tensor, min_step: float = MIN_STEP_M) -> torch.Tensor:
    """(..., T, 2) waypoints p_1..p_T in the current ego frame -> (..., T) headings: yaw_t = atan2
    of the step p_t - p_{t-1} (p_0 = the origin), the previous yaw (0, the current heading, before
    the first move) where the step is shorter than ``min_step``.

    Every plan's heading comes from here (LaPla M3/M2, M1, ar_tokens, the baselines): the losses
    supervise x, y only, so a decoded heading channel would be unconstrained. The positions are
    detached (the heading carries no gradient: training is unchanged)."""
    xy = xy.detach()
    steps = torch.diff(xy, dim=-2, prepend=torch.zeros_like(xy[..., :1, :]))
    steps = steps.to(torch.promote_types(steps.dtype, torch.float32))  # bf16 under DeepSpeed: atan2 in fp32
    yaw = torch.atan2(steps[..., 1], steps[..., 0])
    moves = torch.linalg.norm(steps, dim=-1) >= min_step
    t = torch.arange(1, yaw.shape[-1] + 1, device=yaw.device).expand_as(yaw)
    last = torch.where(moves, t, 0).cummax(-1).values  # index (1-based) of the latest step that moved
    yaw = torch.cat([torch.zeros_like(yaw[..., :1]), yaw], dim=-1)
    return yaw.gather(-1, last).to(xy.dtype)


def with_heading(xy: torch.Tensor) -> torch.Tensor:
    """(..., T, >=2) positions -> (..., T, 3) poses (x, y, :func:`heading_from_positions`)."""
    return torch.cat([xy[..., :2], heading_from_positions(xy[..., :2])[..., None]], dim=-1)


def waypoints(features: torch.Tensor) -> torch.Tensor:
    """(..., T, 3) decoded (dx, dy, theta) -> (..., T, 3) poses: cumsum of displacements from the
    current pose (the origin of the ego frame); the heading is the direction of travel
    (:func:`heading_from_positions`), not the decoded theta."""
    return with_heading(waypoints_from_features(features))


def bon_loss(candidates: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, beta: float):
    """L_plan = min_n mean_t SmoothL1_beta(p^(n)_t, p_t) over valid future steps.

    candidates (B, N, T, >=2), target (B, T, >=2), valid (B, T) bool. Returns (loss, best index (B,))."""
    err = F.smooth_l1_loss(
        candidates[..., :2], target[:, None, :, :2].expand_as(candidates[..., :2]), beta=beta, reduction="none"
    ).mean(-1)  # B N T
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
    ``mean``: the mean path (headed along itself); ``medoid``: the candidate with the smallest mean
    L2 to the others. ``score`` without scores (one candidate) is ``first``."""
    if how == "first" or candidates.shape[1] == 1 or (how == "score" and scores is None):
        return candidates[:, 0]
    if how == "score":
        return candidates[torch.arange(len(candidates)), scores.argmax(-1)]
    if how == "mean":  # the mean path, headed along itself
        return with_heading(candidates[..., :2].mean(1))
    xy = candidates[..., :2].flatten(2)  # B N T*2
    d = torch.cdist(xy, xy).mean(-1)  # B N
    return candidates[torch.arange(len(candidates)), d.argmin(-1)]
