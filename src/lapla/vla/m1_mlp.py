"""The ``M1`` policy (paper Table "ablation", M1): an MLP regresses the waypoints from the query
states; no prior anywhere (the history enters phi_hist as scaled features, not prior latents)."""

from __future__ import annotations

import torch

from lapla.vla.heads import MLP, with_heading
from lapla.vla.model import LaPlaModel


class MLPHeadModel(LaPlaModel):
    uses_prior = False

    def build_heads(self, prior, params, d: int, wide: int) -> None:
        self.head = MLP(d, wide, 3)

    def decode(self, h: torch.Tensor) -> torch.Tensor:
        """Query states (B, T, d) -> one candidate (B, 1, T, 3); the head's third output is never
        read (the heading is each step's direction of travel)."""
        return with_heading(self.head(h))[:, None]
