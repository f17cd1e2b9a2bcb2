"""DVC stage `quantizers`: the paper's quantizer comparison. Each of the 12 quantizers (K-Disk, flat
VQ, residual VQ, residual VQ with the history window; three sizes each) is trained and scored on
the held-out windows, and reconstructs the test spiral.

The 12 fits run in `quantizers.workers` processes (one torch thread each: a fit's result does not
depend on the process it ran in). They are one stage because they read the same params and code:
any change reruns all 12 either way, and one stage starts the interpreter, torch and MLflow once.
Each fit is an MLflow child run `quantizers@<method>-<size>` of the stage's run.

Usage: python pipeline/quantizers.py. Reads `base`, `extract.layout`, `prior`, `quantizers`; writes
reports/quantizers/<method>-<size>/result.json (12) and reports/quantizers/mlflow_run.json.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lapla.config import sections_or_exit
from lapla.config.quantizers import METHODS

ITEMS = [(method, size) for method in METHODS for size in range(3)]


def fit(method: str, size_index: int, base, extract, prior, params) -> tuple[dict, dict, float]:
    """One quantizer: (result.json content, its metrics, training seconds)."""
    import torch

    from lapla.data.sources.bicycle import spiral_trajectory
    from lapla.prior import train
    from lapla.prior.rvq_vae import PriorConfig

    torch.set_num_threads(1)
    lay = extract.layout
    sizes = [params.flat_sizes[size_index]] if method in ("kdisk", "vq") else list(params.residual_sizes[size_index])
    spiral = torch.as_tensor(spiral_trajectory(steps=params.spiral_steps, dt=lay.dt), dtype=torch.float32)
    corpus = train.load_corpus(
        prior.corpus, lay.history_steps, lay.future_steps, lay.dt, prior.train.val_windows, base.seed
    )
    if method == "kdisk":
        codebook, metrics = train.fit_kdisk_baseline(
            sizes[0], corpus, lay.history_steps, base.seed, params.kdisk_samples
        )
        recon = train.reconstruct_poses_kdisk(codebook, spiral.numpy())
    else:
        config = PriorConfig.from_params(
            prior,
            lay.history_steps,
            lay.future_steps,
            lay.dt,
            codebook_sizes=tuple(sizes),
            history_window=prior.history_window if method == "resvq_hist" else 1,
        )
        schedule = prior.train.model_copy(update={"steps": params.steps, "val_every": params.steps})
        module, metrics = train.fit_prior(config, corpus, schedule, base.seed)
        recon = train.reconstruct_poses(module.model, spiral).numpy()
    metrics["usage"] = sum(metrics[f"usage_l{i}"] for i in range(len(sizes))) / len(sizes)
    seconds = metrics.pop("train_seconds")  # run history stays in the MLflow run: same inputs, same result.json
    result = {
        "method": method,
        "size_index": size_index,
        "codebook_sizes": sizes,
        "metrics": metrics,
        "spiral": {"truth": spiral[:, :2].tolist(), "reconstruction": recon.tolist()},
    }
    return result, metrics, seconds


def _fit(args):
    return fit(*args)


def _worker_init() -> None:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> int:
    base, extract, prior, params = sections_or_exit("quantizers", "base", "extract", "prior", "quantizers")

    import multiprocessing as mp

    import mlflow

    from lapla.io import atomic_directory
    from lapla.tracking import stage_run

    out = Path(base.reports_dir) / "quantizers"
    jobs = [(method, size, base, extract, prior, params) for method, size in ITEMS]
    with stage_run(
        "quantizers", base, {"quantizers": params.model_dump(), "prior": prior.model_dump()}, record_dir=out
    ):
        with atomic_directory(out) as tmp:
            if params.workers > 1:
                with mp.get_context("spawn").Pool(min(params.workers, len(jobs)), initializer=_worker_init) as pool:
                    fitted = pool.map(_fit, jobs, chunksize=1)
            else:
                fitted = [_fit(job) for job in jobs]
            for (method, size), (result, metrics, seconds) in zip(ITEMS, fitted):
                name = f"{method}-{size}"
                with mlflow.start_run(run_name=f"quantizers@{name}", nested=True):
                    mlflow.set_tag("lapla.quantizer", name)
                    mlflow.log_params(
                        {"method": method, "size_index": size, "codebook_sizes": result["codebook_sizes"]}
                    )
                    mlflow.log_metrics(
                        {f"quantizer/{k}": float(v) for k, v in metrics.items()} | {"quantizer/train_seconds": seconds}
                    )
                (tmp / name).mkdir()
                (tmp / name / "result.json").write_text(json.dumps(result, indent=1))
                print(
                    f"quantizer {name} {result['codebook_sizes']}: ADE {metrics['ade']:.4f} m, "
                    f"FDE {metrics['fde']:.4f} m, "
                    f"usage {metrics['usage']:.1f} %, {seconds:.0f} s"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
