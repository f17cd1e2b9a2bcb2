"""Per-step trajectory features of the prior, and their inverse.

A *window* is ``history_steps + future_steps + 1`` poses (x, y, heading) at the prior's sampling
interval ``dt`` (0.5 s by default, the dataset's), expressed in the ego frame of the *current*
pose, index ``history_steps``, which is therefore (0, 0, 0).

Feature of step t (t = 1 .. L, L = history_steps + future_steps), paper Sec. "Latent Prior":

    x_t = (dx_t, dy_t, theta_t),   (dx_t, dy_t) = p_t - p_{t-1},   theta_t = heading of p_t

all in the current ego frame. Features 1 .. history_steps describe the past (they end at the
current pose); features history_steps + 1 .. L are the future. Waypoints come back by cumulative
summation of the displacements from a known pose (:func:`waypoints_from_features`).
"""

from __future__ import annotations

import numpy as np
import torch

from lapla.data.bev import to_ego_frame


def features_from_poses(poses: torch.Tensor) -> torch.Tensor:
    """(..., L+1, 3) poses -> (..., L, 3) features (displacement, heading)."""
    displacement = poses[..., 1:, :2] - poses[..., :-1, :2]
    return torch.cat([displacement, poses[..., 1:, 2:3]], dim=-1)


def waypoints_from_features(features: torch.Tensor, start: torch.Tensor | None = None) -> torch.Tensor:
    """(..., T, 3) features -> (..., T, 2) positions: start + cumulative sum of displacements."""
    positions = torch.cumsum(features[..., :2], dim=-2)
    if start is not None:
        positions = positions + start[..., None, :2]
    return positions


def windows_from_trajectory(poses: np.ndarray, history_steps: int, future_steps: int, stride: int = 1) -> np.ndarray:
    """All windows of one world-frame trajectory (N, 3) -> (W, P+F+1, 3) in each window's
    current ego frame. Trajectories shorter than a window give none."""
    length = history_steps + future_steps + 1
    poses = np.asarray(poses, np.float64)
    starts = range(0, len(poses) - length + 1, stride)
    return (
        np.stack([to_ego_frame(poses[s : s + length], poses[s + history_steps]) for s in starts]).astype(np.float32)
        if len(poses) >= length
        else np.zeros((0, length, 3), np.float32)
    )


def ade_fde(predicted: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and final displacement errors (metres) of (..., T, 2) positions, averaged over ..."""
    error = torch.linalg.norm(predicted - target, dim=-1)
    return error.mean(), error[..., -1].mean()


@torch.no_grad()
def reconstruct_trajectories(model, poses: torch.Tensor) -> torch.Tensor:
    """(N, L, 3) ego-frame poses at the prior's dt -> (N, L, 3) reconstructed poses: encode ->
    quantize -> decode -> cumulative sum of displacements from each first pose; the heading is
    the decoded heading (the first pose is kept as given)."""
    x_hat, _, _ = model.reconstruct(features_from_poses(poses))
    xy = waypoints_from_features(x_hat, start=poses[:, 0])
    rest = torch.cat([xy, x_hat[..., 2:3]], dim=-1)
    return torch.cat([poses[:, :1], rest], dim=1)
