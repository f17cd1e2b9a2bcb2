"""The residual VQ-VAE trajectory prior (paper Sec. "Latent Prior Learning").

    m_t   = g1(x_t)                                    shared per-step MLP
    c_t   = (1/omega) sum_{tau=t-omega+1..t} m_tau     mean over the history window
    z_t   = g2([c_t ; m_t])                            latent action feature
    r^0   = z_t;  i^l = argmin_k ||r^{l-1} - e^l_k||;  r^l = r^{l-1} - e^l_{i^l}
    z_q,t = sum_l e^l_{i^l}                            L residual codebooks of sizes K_l
    x^_t  = f_dec(z_q,t)                               per-step MLP decoder

    L_prior = mean ||x_t - x^_t||^2 + beta * sum_l ||r^{l-1} - sg[e^l_{i^l}]||^2

Codebooks are updated by EMA with k-means initialisation and dead-code revival
(vector-quantize-pytorch's ``ResidualVQ``). At the first steps of a sequence, where fewer than
omega steps exist, c_t averages the steps that do. ``history_window = 1`` is the "w/o history"
variant; a single codebook (``codebook_sizes = (K,)``) is the flat VQ baseline.

Features are normalised by a fixed per-channel ``feature_scale`` (fitted on the training corpus
and saved with the weights) inside :meth:`encode`; :meth:`decode` returns physical units, and
accepts any continuous latent (the VLA feeds it predicted z, not codebook sums).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import torch
from torch import nn
from vector_quantize_pytorch import ResidualVQ


@dataclass
class PriorConfig:
    """The prior's architecture and training window, saved with the weights. Its defaults live in
    one place, the params (the `prior` section's fields and extract.layout's window):
    :meth:`from_params` builds it from them, :meth:`from_dict` from a saved artifact."""

    codebook_sizes: tuple[int, ...]  # K_l, one per residual layer
    history_window: int  # omega
    hidden_dim: int
    latent_dim: int  # d_z, the decoder's input size
    commitment_weight: float  # beta
    ema_decay: float
    kmeans_init: bool
    dead_code_threshold: float  # a code is dead below this share of the mean cluster size
    history_steps: int  # poses before the current one in a training window
    future_steps: int  # poses after it
    dt: float  # seconds between poses (the prior's sampling interval)
    feature_scale: tuple[float, float, float] = field(default=(1.0, 1.0, 1.0))

    @classmethod
    def from_params(cls, params, history_steps: int, future_steps: int, dt: float, **overrides) -> PriorConfig:
        """From a `prior` params section (every field of this config it has, by name), the
        window, and overrides (the quantizer comparison's variants)."""
        names = [f.name for f in fields(cls) if f.name in type(params).model_fields]
        values = {name: getattr(params, name) for name in names}
        values.update(history_steps=history_steps, future_steps=future_steps, dt=dt, **overrides)
        values["codebook_sizes"] = tuple(values["codebook_sizes"])
        return cls(**values)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PriorConfig:
        d = dict(d)
        d["codebook_sizes"] = tuple(d["codebook_sizes"])
        d["feature_scale"] = tuple(d["feature_scale"])
        return cls(**d)


class MLP(nn.Module):
    """Two hidden GELU layers plus a linear shortcut: out = W x + mlp(x). The shortcut lets the
    encoder and decoder represent the (near-)linear part of the map exactly, which the
    reconstruction accuracy of a metre-scale quantity at millimetre precision depends on."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int):
        super().__init__()
        self.shortcut = nn.Linear(d_in, d_out)
        self.body = nn.Sequential(
            nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.shortcut(x) + self.body(x)


def window_mean(m: torch.Tensor, window: int) -> torch.Tensor:
    """c_t: the mean of m over steps max(1, t - window + 1) .. t, along dim -2."""
    total = torch.cumsum(m, dim=-2)
    shifted = torch.zeros_like(total)
    if window < m.shape[-2]:
        shifted[..., window:, :] = total[..., :-window, :]
    steps = torch.arange(1, m.shape[-2] + 1, device=m.device, dtype=m.dtype).clamp(max=window)
    return (total - shifted) / steps[:, None]


class ResidualVQVAE(nn.Module):
    def __init__(self, config: PriorConfig):
        super().__init__()
        self.config = config
        h, d = config.hidden_dim, config.latent_dim
        self.g1 = MLP(3, h, h)
        self.g2 = MLP(2 * h, h, d)
        self.quantizer = ResidualVQ(
            dim=d,
            codebook_size=tuple(config.codebook_sizes),
            decay=config.ema_decay,
            kmeans_init=config.kmeans_init,
            kmeans_iters=10,
            dead_code_threshold_ratio=config.dead_code_threshold,
            commitment_weight=config.commitment_weight,
        )
        self.f_dec = MLP(d, h, 3)
        self.register_buffer("feature_scale", torch.tensor(config.feature_scale, dtype=torch.float32))
        self.revived_codes = 0  # dead codes replaced by batch samples so far (training forwards)
        for layer in self.quantizer.layers:
            layer._codebook.replace = self._counting(layer._codebook.replace)

    def _counting(self, replace):
        """Wrap a codebook's dead-code replacement so that each revived code is counted once."""

        def counted(batch_samples, batch_mask, seq_mask=None):
            self.revived_codes += int(batch_mask.sum())
            return replace(batch_samples, batch_mask, seq_mask)

        return counted

    def set_feature_scale(self, scale) -> None:
        self.feature_scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
        self.config.feature_scale = tuple(float(s) for s in self.feature_scale)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Features (B, L, 3) in physical units -> continuous latents z (B, L, d_z)."""
        m = self.g1(x / self.feature_scale)
        c = window_mean(m, self.config.history_window)
        return self.g2(torch.cat([c, m], dim=-1))

    def quantize(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """z (B, L, d_z) -> (z_q, code indices (B, L, n_layers), beta-weighted commitment loss)."""
        z_q, indices, commit = self.quantizer(z)
        return z_q, indices, commit.sum()

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Any latent (..., d_z), quantized or continuous -> features (..., 3) in physical units."""
        return self.f_dec(z) * self.feature_scale

    def reconstruct(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """encode -> quantize -> decode; returns (x_hat, indices, commitment loss)."""
        z_q, indices, commit = self.quantize(self.encode(x))
        return self.decode(z_q), indices, commit

    def loss(self, x: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """L_prior on a batch of features (B, L, 3); MSE in normalised units."""
        x_hat, indices, commit = self.reconstruct(x)
        recon = torch.mean(((x - x_hat) / self.feature_scale) ** 2)
        return recon + commit, {
            "recon_loss": recon.detach(),
            "commit_loss": commit.detach(),
            "x_hat": x_hat.detach(),
            "indices": indices.detach(),
        }

    def dead_codes(self) -> list[int]:
        """Per layer, how many codes are below the revival threshold now (they are replaced by
        batch samples at the next training forward)."""
        counts = []
        for layer in self.quantizer.layers:
            book = layer._codebook
            size = book.cluster_size
            dead = size < size.mean(dim=-1, keepdim=True) * self.config.dead_code_threshold
            counts.append(int(dead.sum()) if bool(book.initted) else 0)
        return counts
