"""The `promote` stage's params (also read by `lapla promote`): the champion gate."""

from __future__ import annotations

from pydantic import Field, field_validator

from lapla.config import Section
from lapla.config.register import check_alias, check_model_name


class Gates(Section):
    sr_margin: float = Field(0.0, ge=0, le=100)  # closed-loop SR >= champion's + this (points)
    max_fault_collision_rate: float = Field(10.0, ge=0, le=100)  # closed-loop fault-collision rate, %
    max_open_l2_3s: float = Field(3.0, gt=0)  # open-loop UniAD L2 at 3 s, m


class Params(Section):
    registered_model: str = Field("lapla-planner", min_length=1)
    candidate: str = "reports/register/candidate.json"  # the register stage's record: the version to judge
    candidate_alias: str = Field("candidate", min_length=1)  # `lapla promote` without --version
    champion_alias: str = Field("champion", min_length=1)
    gates: Gates = Gates()
    dry_run: bool = False  # judge and write the decision, move nothing
    decision: str = "reports/register/decision.json"

    _name = field_validator("registered_model")(check_model_name)
    _aliases = field_validator("candidate_alias", "champion_alias")(check_alias)
