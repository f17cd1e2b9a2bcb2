"""The `register` stage's params: which planner and evaluations become a `lapla-planner` version."""

from __future__ import annotations

import re

from pydantic import Field, field_validator

from lapla.config import Section


def check_model_name(value: str) -> str:
    if "/" in value or ":" in value:
        raise ValueError("a registered model name cannot contain '/' or ':'")
    return value


def check_alias(value: str) -> str:
    if (
        not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_-]*", value)
        or value.lower() == "latest"
        or re.fullmatch(r"[vV]\d+", value)
    ):
        raise ValueError("an alias is letters, digits, '_' and '-', not 'latest' and not of the form v<N>")
    return value


class Params(Section):
    planner: str = "models/planner"  # the finetune stage's exported planner
    eval_open: str = "reports/eval_open/metrics.json"  # with planner.digest and the UniAD/ST-P3 rows
    eval_closed: str = "reports/eval_closed/metrics.json"  # with planner_digest and closed_loop.*
    registered_model: str = Field("lapla-planner", min_length=1)
    alias: str = Field("candidate", min_length=1)
    output: str = "reports/register"  # candidate.json: the version this run registered

    _name = field_validator("registered_model")(check_model_name)
    _alias = field_validator("alias")(check_alias)
