"""The `freeze` stage's params."""

from __future__ import annotations

from pydantic import Field

from lapla.config import Section


class Params(Section):
    """Export of the trained prior as the frozen, hashed artifact later stages load."""

    output: str = "models/prior_frozen"
    registered_model: str = Field("lapla-prior", min_length=1)
    alias: str = Field("candidate", min_length=1)
