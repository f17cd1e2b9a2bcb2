"""The `quantizers` stage's params: the paper's quantization table."""

from __future__ import annotations

from pydantic import Field

from lapla.config import PosInt, Section
from lapla.config.prior import CodebookSize

# The compared quantizers, in the table's order: K-Disk, flat VQ, residual VQ without and with the
# history window (pipeline/quantizers.py fits each at three sizes; lapla.prior.report tabulates them).
METHODS = ("kdisk", "vq", "resvq", "resvq_hist")


class Params(Section):
    """The quantizer comparison (the paper's quantization table): every method at three sizes,
    trained with the same budget and scored on the same held-out windows."""

    steps: PosInt = 500  # training steps of each learned variant
    flat_sizes: list[CodebookSize] = Field([96, 192, 384], min_length=3, max_length=3)
    residual_sizes: list[list[CodebookSize]] = Field(
        [[16, 16, 32, 32], [32, 32, 64, 64], [64, 64, 128, 128]], min_length=3, max_length=3
    )
    kdisk_samples: int = Field(8000, ge=100, le=10_000_000)
    spiral_steps: int = Field(40, ge=12, le=1000)
    workers: int = Field(2, ge=1, le=64)  # processes over the 12 fits (a fit's result does not depend on it)
