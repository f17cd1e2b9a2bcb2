"""Open-loop baselines that need no VLA training.

- ``constant_velocity``: the last history displacement repeated, in the current ego frame.
- ``ego_mlp``: an MLP on ego status only (history poses, speed, acceleration, command), fitted on
  the train split: the known "ego status is all you need" control for open-loop nuScenes numbers.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from lapla.data.schema import Frame


def constant_velocity(frame: Frame, future_steps: int) -> np.ndarray:
    """(F, 2): p_t = t * (p_0 - p_-1) in the current ego frame (p_0 is the origin)."""
    step = -frame.ego_history[-2, :2] if frame.history_valid[-2] else np.array([frame.speed * 0.5, 0.0])
    return np.arange(1, future_steps + 1, dtype=np.float32)[:, None] * step[None, :].astype(np.float32)


def ego_status(frames: list[Frame]) -> torch.Tensor:
    """(S, D) features: past poses (masked), speed, acceleration, one-hot command."""
    rows = []
    for f in frames:
        hist = np.where(f.history_valid[:, None], f.ego_history, 0.0).ravel()
        command = np.eye(3, dtype=np.float32)[f.command]
        rows.append(np.concatenate([hist, [f.speed, f.acceleration], command]).astype(np.float32))
    return torch.from_numpy(np.stack(rows))


class EgoMLP(nn.Module):
    def __init__(self, d_in: int, future_steps: int, hidden: int):
        super().__init__()
        self.future_steps = future_steps
        self.net = nn.Sequential(
            nn.Linear(d_in, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, future_steps * 2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).view(-1, self.future_steps, 2)


def fit_ego_mlp(train: list[Frame], future_steps: int, hidden: int, steps: int, lr: float, seed: int) -> EgoMLP:
    """Fit on the train split's valid future waypoints with an L1 loss (full batch, Adam)."""
    torch.manual_seed(seed)
    x = ego_status(train)
    y = torch.from_numpy(np.stack([f.ego_future[:, :2] for f in train]))
    mask = torch.from_numpy(np.stack([f.future_valid for f in train])).float()[..., None]
    scale = x.abs().amax(0).clamp(min=1e-3)
    model = EgoMLP(x.shape[1], future_steps, hidden)
    model.register_buffer("scale", scale)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        loss = ((model(x / scale) - y).abs() * mask).sum() / mask.sum().clamp(min=1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


@torch.no_grad()
def predict_ego_mlp(model: EgoMLP, frames: list[Frame]) -> np.ndarray:
    return model(ego_status(frames) / model.scale).numpy()
