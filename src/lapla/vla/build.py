"""Construction of a planner's model from its config, without Lightning, which `lapla serve`
need not import (loading the default planner in a fresh process took 15.6 s of CPU without it
against 19.1 s with it, the mean of three each, on a 2-core AMD EPYC under load).

:func:`build_model` builds the model class of the variant's policy (:mod:`lapla.vla.policies`);
training wraps it in the policy's LightningModule (:func:`lapla.vla.train.build_module`), serving loads the trained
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
    """The model of ``vla.variant``'s policy (:mod:`lapla.vla.policies`: LoRA + heads around
    ``backbone``), built from the generators' current state; ``codebook``: the K-Disk action
    vocabulary of a policy that has one (ar_tokens), required there and refused elsewhere."""
    from lapla.vla.policies import policy

    pol = policy(params.variant)
    if pol.action_vocabulary != (codebook is not None):
        raise ValueError(
            f"vla.variant {params.variant}: "
            + (
                "needs its K-Disk codebook (fit_vla fits it, Planner.load reads it from the artifact)"
                if pol.action_vocabulary
                else "has no action vocabulary, but a codebook was given"
            )
        )
    extra = {"codebook": codebook} if pol.action_vocabulary else {}
    return pol.model_class()(
        backbone, tok, prior, params, layout.future_steps, layout.history_steps, n_visual, layout.dt, **extra
    )
