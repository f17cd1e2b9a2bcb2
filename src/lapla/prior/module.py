"""Lightning training of the residual VQ-VAE prior on trajectory windows.

Logged per validation: ``val/recon_loss``, ``val/ade``, ``val/fde`` (metres, future steps, after
cumulative summation from the current pose), per layer ``val/usage_l{l}`` (% of codes used on the
held-out windows) and ``val/perplexity_l{l}``; per training step ``train/loss``,
``train/recon_loss``, ``train/commit_loss`` and the running total ``train/dead_code_revivals``.
"""

from __future__ import annotations

import lightning as L
import torch

from lapla.prior.features import ade_fde, features_from_poses, waypoints_from_features
from lapla.prior.rvq_vae import PriorConfig, ResidualVQVAE


def codebook_stats(indices: torch.Tensor, sizes: tuple[int, ...]) -> dict[str, float]:
    """Usage (% of codes used) and perplexity (exp of the code entropy) per layer."""
    stats = {}
    for layer, size in enumerate(sizes):
        counts = torch.bincount(indices[..., layer].reshape(-1), minlength=size).float()
        p = counts / counts.sum()
        entropy = -(p[p > 0] * p[p > 0].log()).sum()
        stats[f"usage_l{layer}"] = float((counts > 0).float().mean() * 100)
        stats[f"perplexity_l{layer}"] = float(entropy.exp())
    return stats


def evaluate(model: ResidualVQVAE, windows: torch.Tensor, batch_size: int = 4096) -> dict[str, float]:
    """Held-out reconstruction metrics of a prior on (W, P+F+1, 3) windows."""
    p = model.config.history_steps
    model_was_training = model.training
    model.eval()
    recon, ade, fde, indices = [], [], [], []
    with torch.no_grad():
        for chunk in windows.split(batch_size):
            x = features_from_poses(chunk)
            x_hat, idx, _ = model.reconstruct(x)
            recon.append(torch.mean(((x - x_hat) / model.feature_scale) ** 2, dim=(1, 2)))
            a, f = ade_fde(waypoints_from_features(x_hat[:, p:]), chunk[:, p + 1 :, :2])
            ade.append(a * len(chunk))
            fde.append(f * len(chunk))
            indices.append(idx)
    model.train(model_was_training)
    n = len(windows)
    out = {"recon_loss": float(torch.cat(recon).mean()), "ade": float(sum(ade) / n), "fde": float(sum(fde) / n)}
    out.update(codebook_stats(torch.cat(indices), model.config.codebook_sizes))
    return out


class PriorModule(L.LightningModule):
    def __init__(self, config: PriorConfig, lr: float, weight_decay: float, max_steps: int):
        super().__init__()
        self.save_hyperparameters(
            {"prior": config.to_dict(), "lr": lr, "weight_decay": weight_decay, "max_steps": max_steps}
        )
        self.model = ResidualVQVAE(config)
        self.lr, self.weight_decay, self.max_steps = lr, weight_decay, max_steps
        self.revivals = 0
        self.history: list[dict] = []  # one row per validation, for the DVC plots

    def training_step(self, windows: torch.Tensor, batch_idx: int) -> torch.Tensor:
        loss, info = self.model.loss(features_from_poses(windows))
        self.revivals = self.model.revived_codes
        self.log_dict(
            {
                "train/loss": loss.detach(),
                "train/recon_loss": info["recon_loss"],
                "train/commit_loss": info["commit_loss"],
                "train/dead_code_revivals": float(self.revivals),
            },
            on_step=True,
            prog_bar=False,
        )
        return loss

    def validation_step(self, windows: torch.Tensor, batch_idx: int) -> None:
        metrics = evaluate(self.model, windows)
        self.log_dict({f"val/{k}": v for k, v in metrics.items()}, batch_size=len(windows))
        self.history.append(
            {
                "step": int(self.global_step),
                **{f"val/{k}": v for k, v in metrics.items()},
                "train/dead_code_revivals": self.revivals,
            }
        )

    def configure_optimizers(self):
        opt = torch.optim.AdamW(self.model.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=self.lr, total_steps=self.max_steps, pct_start=0.1)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
