"""The ``M2`` policy (paper Table "ablation", M2): LaPla with a trainable copy of the prior's
decoder, initialised from the frozen one, in place of the frozen decoder."""

from __future__ import annotations

import copy

import torch

from lapla.vla.model import LaPlaModel


class TrainableDecoderModel(LaPlaModel):
    def build_heads(self, prior, params, d: int, wide: int) -> None:
        super().build_heads(prior, params, d, wide)
        self.decoder = copy.deepcopy(prior.f_dec)
        for p in self.decoder.parameters():
            p.requires_grad_(True)

    def decode_features(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z) * self.prior.feature_scale
