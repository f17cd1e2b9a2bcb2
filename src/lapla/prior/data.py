"""The prior's training data: windows cut from the extract stage's trajectory corpus."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from lapla.io import DamagedFile
from lapla.prior.features import features_from_poses, windows_from_trajectory


def load_windows(
    corpus_dir: str | Path,
    history_steps: int,
    future_steps: int,
    dt: float,
    split: str,
    sources: tuple[str, ...] | None = None,
) -> torch.Tensor:
    """All (W, P+F+1, 3) windows of one split of ``<corpus_dir>/*.parquet`` trajectories.

    Every trajectory must be sampled at ``dt`` (the prior's interval); others raise."""
    files = sorted(Path(corpus_dir).glob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"no trajectory corpus under {corpus_dir} (expected <source>.parquet files)")
    windows = []
    for path in files:
        try:
            table = pq.read_table(path, columns=["source", "split", "dt", "poses"])
        except (pa.ArrowException, OSError) as e:
            raise DamagedFile(
                f"{path}: not a readable trajectory corpus ({type(e).__name__}: {e}); re-run extract"
            ) from None
        for source, row_split, row_dt, poses in zip(*(table.column(c).to_pylist() for c in table.column_names)):
            if row_split != split or (sources and source not in sources):
                continue
            if abs(row_dt - dt) > 1e-6:
                raise ValueError(
                    f"{path.name}: a {source} trajectory is sampled every {row_dt} s, the prior needs {dt} s"
                )
            windows.append(windows_from_trajectory(np.asarray(poses, np.float32), history_steps, future_steps))
    if not windows:
        raise ValueError(f"the corpus under {corpus_dir} has no '{split}' trajectories")
    return torch.from_numpy(np.concatenate(windows))


def feature_scale(windows: torch.Tensor) -> tuple[float, float, float]:
    """Per-channel RMS of the features: the prior's fixed normalisation."""
    x = features_from_poses(windows)
    return tuple(float(v) for v in x.pow(2).mean(dim=(0, 1)).sqrt().clamp(min=1e-3))
