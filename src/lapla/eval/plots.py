"""BEV plots of open-loop predictions: a top-down view with forward up and left to the left."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lapla.data.bev import box_corners  # noqa: E402
from lapla.data.schema import COMMANDS, Frame  # noqa: E402

VIEW = 40.0  # metres shown around the ego


def _xy(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego (x forward, y left) -> plot (horizontal = rightward, vertical = forward)."""
    return -points[..., 1], points[..., 0]


def bev_panel(ax, frame: Frame, plan: np.ndarray, candidates: np.ndarray | None, title: str) -> None:
    half = frame.drivable.shape[0] * 0.25
    if frame.drivable_valid:  # the grid's rows grow forward: origin="lower" puts row 0 at the bottom
        ax.imshow(
            frame.drivable,
            cmap="Greys",
            alpha=0.25,
            origin="lower",
            extent=(-half, half, -half, half),
            vmin=0,
            vmax=1.5,
        )
    for box in box_corners(frame.agents[0][:, :5]) if len(frame.agents[0]) else []:
        ax.fill(*_xy(np.vstack([box, box[:1]])), color="tab:red", alpha=0.6)
    ego = box_corners(np.array([[0.0, 0.0, 0.0, 4.084, 1.85]]))[0]
    ax.fill(*_xy(np.vstack([ego, ego[:1]])), color="tab:blue", alpha=0.8)
    if candidates is not None:
        for c in candidates:
            ax.plot(*_xy(c[:, :2]), color="tab:orange", lw=0.6, alpha=0.5)
    gt = frame.ego_future[frame.future_valid]
    ax.plot(*_xy(gt[:, :2]), "o-", color="tab:green", ms=3, label="ground truth")
    ax.plot(*_xy(plan[:, :2]), "s-", color="tab:purple", ms=3, label="plan")
    ax.set_xlim(-VIEW / 2, VIEW / 2)
    ax.set_ylim(-VIEW / 4, VIEW)
    ax.set_aspect("equal")
    ax.set_title(f"{title}\n{frame.sample_id} ({COMMANDS[frame.command]})", fontsize=7)
    ax.tick_params(labelsize=6)


def bev_figure(
    frames: list[Frame], plans: list[np.ndarray], candidates: list[np.ndarray | None], title: str, path
) -> None:
    cols = min(3, len(frames))
    rows = int(np.ceil(len(frames) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4.6 * rows), squeeze=False)
    for ax in axes.ravel()[len(frames) :]:
        ax.axis("off")
    for ax, frame, plan, cand in zip(axes.ravel(), frames, plans, candidates):
        bev_panel(ax, frame, plan, cand, title)
    axes[0, 0].legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
