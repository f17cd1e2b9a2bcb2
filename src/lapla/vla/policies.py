"""Planner variants as registered policies: what ``vla.variant`` selects, in one table.

A :class:`Policy` names the model class a variant builds, the LightningModule that trains it, and
the facts the rest of the pipeline asks of a variant (how many candidates it plans, whether it has
the VQA suffix, whether it needs an action vocabulary, how its rows are labelled). Nothing else
compares variant names: ``config/vla.py`` validates ``vla.variant`` against :data:`POLICIES`,
:func:`lapla.vla.build.build_model` and :func:`lapla.vla.train.build_module` build what the policy
names, the reports label rows with :meth:`Policy.label`.

This module imports nothing heavy: the classes are named ``"module:Class"`` and imported when a
model is built, so the config can read the table without torch.

Adding a variant: a model class (an ``nn.Module`` with LaPlaModel's interface: ``forward(batch)``
-> ``{"candidates", ...}``, ``trainable_names``, ``load_trainable``, ``parameter_counts``), a
LightningModule where its losses differ from :class:`lapla.vla.module.VLAModule`'s, and one entry
below; its params go in ``config/vla.py`` (README "How to add a variant").
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class Policy:
    name: str  # the vla.variant value
    model: str  # "module:Class" of the nn.Module
    module: str  # "module:Class" of the LightningModule that trains it
    description: str
    single_candidate: bool = False  # plans one trajectory whatever vla.candidates (no perturbation head)
    vqa: bool = True  # the VQA suffix is part of its training (with vla.vqa_weight > 0)
    action_vocabulary: bool = False  # needs a K-Disk codebook fitted before the model is built
    label_prefix: str = "LaPla "  # the closed-loop row is "<label_prefix><name>"

    def label(self) -> str:
        """The row name in the closed-loop table."""
        return f"{self.label_prefix}{self.name}"

    def open_loop_row(self, blanked: bool = False) -> str:
        """The open-loop row of the policy's own plan (``eval_open``'s table and the registry's gate);
        ``blanked``: the same plan with every camera view black (the camera-use check)."""
        return f"LaPla {self.name} (N=1 plan{', cameras blanked' if blanked else ''})"

    def model_class(self):
        return _resolve(self.model)

    def module_class(self):
        return _resolve(self.module)


def _resolve(ref: str):
    module, name = ref.split(":")
    return getattr(importlib.import_module(module), name)


_LAPLA, _VLA_MODULE = "lapla.vla.model:LaPlaModel", "lapla.vla.module:VLAModule"

POLICIES: dict[str, Policy] = {
    p.name: p
    for p in (
        Policy("M3", _LAPLA, _VLA_MODULE, "LaPla: phi_fut into the frozen prior's latent space, its frozen decoder"),
        Policy("M3_no_vqa", _LAPLA, _VLA_MODULE, "M3 without the VQA suffix", vqa=False),
        Policy(
            "M2",
            "lapla.vla.m2_trainable_decoder:TrainableDecoderModel",
            _VLA_MODULE,
            "M3 with a trainable copy of the prior's decoder",
        ),
        Policy(
            "M1",
            "lapla.vla.m1_mlp:MLPHeadModel",
            _VLA_MODULE,
            "an MLP regressing waypoints from the query states, no prior",
            single_candidate=True,
        ),
        Policy(
            "ar_tokens",
            "lapla.vla.ar_tokens:ARTokensModel",
            "lapla.vla.module:ARModule",
            "the AutoVLA-style baseline: K-Disk action tokens decoded autoregressively",
            single_candidate=True,
            action_vocabulary=True,
            label_prefix="",
        ),
    )
}
VARIANTS = tuple(POLICIES)


def policy(variant: str) -> Policy:
    try:
        return POLICIES[variant]
    except KeyError:
        raise ValueError(f"unknown vla.variant {variant!r}: one of {', '.join(POLICIES)}") from None
