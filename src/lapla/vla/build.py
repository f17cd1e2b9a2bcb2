"""Construction of a planner's model from its config, without Lightning, which `lapla serve`
need not import (loading the default planner in a fresh process took 15.6 s of CPU without it
against 19.1 s with it, the mean of three each, on a 2-core AMD EPYC under load).

:func:`build_model` is the one place a variant name picks its model class; training wraps the
model in its LightningModule (:func:`lapla.vla.module.build_module`), serving loads the trained
tensors into it (:meth:`lapla.vla.planner.Planner.load`)."""

from __future__ import annotations

import random

import numpy as np
import torch


def seed_all(seed: int) -> None:
    """Python's, numpy's and torch's generators, as ``lightning.seed_everything(seed)`` seeds them."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def build_model(params, layout, backbone, tok, prior, n_visual: int, codebook: np.ndarray | None = None):
    """The variant's model (LoRA + heads around ``backbone``), built from the generators' current
    state; ``codebook``: ar_tokens' K-Disk codebook (None: the one :func:`lapla.vla.ar_tokens.set_codebook`
    handed over)."""
    if params.variant == "ar_tokens":
        from lapla.vla.ar_tokens import ARTokensModel

        return ARTokensModel(
            backbone,
            tok,
            prior,
            params,
            layout.future_steps,
            layout.history_steps,
            n_visual,
            layout.dt,
            codebook=codebook,
        )
    from lapla.vla.model import LaPlaModel

    return LaPlaModel(backbone, tok, prior, params, layout.future_steps, layout.history_steps, n_visual, layout.dt)
