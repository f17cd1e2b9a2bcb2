"""DVC matrix stage `quantizers@<method>-<size>`: train one quantizer of the paper's comparison
and score it on the held-out windows; also reconstruct the test spiral.

Usage: python pipeline/quantizer.py METHOD SIZE, METHOD in kdisk | vq | resvq | resvq_hist and
SIZE in 0 | 1 | 2 (an index into quantizers.flat_sizes or quantizers.residual_sizes).
Writes reports/quantizers/<method>-<size>/{result.json, mlflow_run.json}.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lapla.config import sections_or_exit

METHODS = ("kdisk", "vq", "resvq", "resvq_hist")


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in METHODS or argv[1] not in ("0", "1", "2"):
        print(f"quantizer: usage: quantizer.py {{{'|'.join(METHODS)}}} {{0|1|2}}, got {argv}", file=sys.stderr)
        return 2
    base, extract, prior, params = sections_or_exit("quantizer", "base", "extract", "prior", "quantizers")

    import mlflow
    import torch

    from lapla.data.sources.bicycle import spiral_trajectory
    from lapla.io import atomic_file
    from lapla.prior import train
    from lapla.tracking import stage_run

    method, size_index = argv[0], int(argv[1])
    lay = extract.layout
    flat = method in ("kdisk", "vq")
    sizes = [params.flat_sizes[size_index]] if flat else list(params.residual_sizes[size_index])
    name = f"{method}-{size_index}"
    spiral = torch.as_tensor(spiral_trajectory(steps=params.spiral_steps, dt=lay.dt), dtype=torch.float32)
    out = Path(base.reports_dir) / "quantizers" / name
    with stage_run("quantizers", base, {"quantizers": params.model_dump(), "prior": prior.model_dump(),
                                        "method": method, "codebook_sizes": sizes}, record_dir=out,
                   run_name=f"quantizers@{name}"):
        corpus = train.load_corpus(prior.corpus, lay.history_steps, lay.future_steps, lay.dt,
                                   prior.train.val_windows, base.seed)
        if method == "kdisk":
            codebook, metrics = train.fit_kdisk_baseline(sizes[0], corpus, lay.history_steps, base.seed, params.kdisk_samples)
            recon = train.reconstruct_poses_kdisk(codebook, spiral.numpy())
        else:
            config = train.prior_config(prior, lay.history_steps, lay.future_steps, lay.dt, codebook_sizes=tuple(sizes),
                                        history_window=prior.history_window if method == "resvq_hist" else 1)
            schedule = prior.train.model_copy(update={"steps": params.steps, "val_every": params.steps})
            module, metrics = train.fit_prior(config, corpus, schedule, base.seed)
            recon = train.reconstruct_poses(module.model, spiral).numpy()
        metrics["usage"] = sum(metrics[f"usage_l{i}"] for i in range(len(sizes))) / len(sizes)
        mlflow.log_metrics({f"quantizer/{k}": float(v) for k, v in metrics.items()})
        seconds = metrics.pop("train_seconds")  # run history stays in the MLflow run: same inputs, same result.json
        result = {"method": method, "size_index": size_index, "codebook_sizes": sizes, "metrics": metrics,
                  "spiral": {"truth": spiral[:, :2].tolist(), "reconstruction": recon.tolist()}}
        with atomic_file(out / "result.json") as f:
            json.dump(result, f, indent=1)
    print(f"quantizer {name} {sizes}: ADE {metrics['ade']:.4f} m, FDE {metrics['fde']:.4f} m, usage {metrics['usage']:.1f} %, "
          f"{seconds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
