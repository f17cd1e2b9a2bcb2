"""The `eval_open` stage's params: which planners and baselines are scored open-loop."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from lapla.config import PosInt, Section


class EgoMLPParams(Section):
    hidden: int = Field(64, ge=4, le=4096)
    steps: PosInt = 400
    lr: float = Field(3e-3, gt=0, le=1)


class Params(Section):
    planner: str | None = "models/planner"  # the finetune stage's artifact; null scores baselines only
    baselines: list[Literal["constant_velocity", "ego_mlp"]] = ["constant_velocity", "ego_mlp"]
    ego_mlp: EgoMLPParams = EgoMLPParams()
    blank_cameras: bool = True  # also score the planner with every camera view blanked (does it use them?)
    plot_frames: int = Field(6, ge=0, le=64)  # val frames drawn in the BEV figure (a fixed, spread set)
    output: str = "reports/eval_open"
    # both baselines exported as planner artifacts (<dir>/constant_velocity, <dir>/ego_mlp: the MLP
    # scored here) for the closed-loop rows (lapla.eval.baseline_planner); null exports none
    baselines_output: str | None = "models/baselines"
    threads: int = Field(1, ge=1, le=256)  # torch threads, fixed: the planner's rows move by ~1e-8 with the count
