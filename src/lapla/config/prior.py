"""The `prior` stage's params: the residual VQ-VAE and its training schedule."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from lapla.config import NonNegInt, PosInt, Section

CodebookSize = Annotated[int, Field(ge=2, le=65536)]


class TrainParams(Section):
    steps: PosInt = 3000
    batch_size: int = Field(256, ge=8, le=65536)
    lr: float = Field(3e-3, gt=0, le=1)
    weight_decay: float = Field(0.0, ge=0, le=1)
    val_every: PosInt = 500
    val_windows: PosInt = 8192  # held-out windows scored (a fixed random subset)
    threads: NonNegInt = 0  # torch threads; 0 keeps torch's default


class Params(Section):
    """The residual VQ-VAE prior (the `prior` stage trains this configuration)."""

    corpus: str = "data/extract/trajectories"
    output: str = "models/prior"
    codebook_sizes: list[CodebookSize] = Field([64, 64, 128, 128], min_length=1, max_length=16)
    history_window: int = Field(4, ge=1, le=32)  # omega
    hidden_dim: int = Field(64, ge=4, le=4096)
    latent_dim: int = Field(8, ge=1, le=1024)  # d_z
    commitment_weight: float = Field(0.25, ge=0, le=10)  # beta
    ema_decay: float = Field(0.95, gt=0, lt=1)
    kmeans_init: bool = True
    dead_code_threshold: float = Field(0.05, ge=0, lt=1)
    train: TrainParams = TrainParams()
