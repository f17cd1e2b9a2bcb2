"""The `eval_closed` stages' params: which planners are driven closed-loop, on which scenarios,
how often they replan, the controller's gains, the GIFs and the output folder."""

from __future__ import annotations

import re
from typing import Literal

from pydantic import Field, field_validator, model_validator

from lapla.config import KeyValueError, PosInt, Section

EXPERT = "expert"  # the row driven by MetaDrive's IDM expert itself (no planner)


class ControllerParams(Section):
    """Pure pursuit + speed PID, and with ``track = pose`` a heading term (see
    lapla.closed_loop.controller for what each gain does)."""

    lookahead_min_m: float = Field(4.0, gt=0, le=50)
    lookahead_s: float = Field(0.6, ge=0, le=5)
    wheelbase_m: float = Field(2.47, gt=0.5, le=10)
    max_steer_deg: float = Field(40.0, gt=1, le=90)
    kp: float = Field(0.4, ge=0, le=10)
    ki: float = Field(0.1, ge=0, le=10)
    kd: float = Field(0.0, ge=0, le=10)
    integral_limit: float = Field(3.0, ge=0, le=100)
    speed_preview_s: float = Field(0.3, ge=0, le=3)
    stop_speed: float = Field(0.3, ge=0, le=5)
    track: Literal["path", "pose"] = "path"  # pose: also steer towards the plan's yaw (heading_gain)
    heading_gain: float = Field(0.5, ge=0, le=5)


class Params(Section):
    scenarios: str = "configs/scenarios/closed_loop_v1.yaml"  # the versioned scenario file
    planners: dict[str, str] = {"lapla": "models/planner", "ar_tokens": "models/planner_ar_tokens"}
    default: str = "lapla"  # the planner whose aggregate is metrics.json's closed_loop (and MLflow's)
    shards: PosInt = 1  # the dvc.yaml matrix lists shard ids 0 .. shards - 1
    workers: int = Field(2, ge=1, le=64)  # processes per shard (own env and server each); rows do not depend on it
    replan_hz: float = Field(2.0, gt=0, le=10)  # must divide the simulator's 10 Hz
    controller: ControllerParams = ControllerParams()
    gif_scenarios: list[str] = ["cl_000", "cl_001", "cl_002"]  # rolled out as GIFs for every row
    gif_every: int = Field(2, ge=1, le=20)  # a GIF frame every this many 0.1 s steps
    server_timeout_s: float = Field(30.0, gt=0, le=600)  # each RPC's deadline
    output: str = "reports/eval_closed"

    @field_validator("planners")
    @classmethod
    def _names(cls, value: dict[str, str]) -> dict[str, str]:
        for name in value:
            if not re.fullmatch(r"[a-z0-9_]+", name) or name == EXPERT:
                raise ValueError(f"planner name {name!r}: lower-case letters, digits and _, and not {EXPERT!r}")
        if not value:
            raise ValueError("at least one planner is needed")
        return value

    @model_validator(mode="after")
    def _check(self) -> Params:
        if self.default not in self.planners:
            raise KeyValueError("default", self.default, f"must be one of the planners {sorted(self.planners)}")
        every = 10.0 / self.replan_hz
        if abs(every - round(every)) > 1e-6:
            raise KeyValueError(
                "replan_hz", self.replan_hz, "must divide the simulator's 10 Hz (10, 5, 2.5, 2, 1, ...)"
            )
        return self

    def rows(self) -> list[str]:
        """Every row's name: the planners, then the expert."""
        return [*self.planners, EXPERT]
