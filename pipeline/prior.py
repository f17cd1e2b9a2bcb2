"""DVC stage `prior`: pretrain the residual VQ-VAE trajectory prior (Lightning, logged to MLflow).

Reads `base`, `extract.layout` (the window: history/future steps, dt) and `prior`; writes
`prior.output` (model.safetensors + config.json) and reports/prior/{metrics.json, curve.csv}.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

from lapla.config import sections_or_exit


def main() -> int:
    base, extract, params = sections_or_exit("prior", "base", "extract", "prior")

    import mlflow

    from lapla.io import atomic_file
    from lapla.prior import train
    from lapla.prior.frozen import save_prior
    from lapla.prior.rvq_vae import PriorConfig
    from lapla.tracking import lightning_logger, stage_run

    lay = extract.layout
    reports = Path(base.reports_dir) / "prior"
    with stage_run(
        "prior", base, {"base": base.model_dump(), "extract.layout": lay.model_dump(), "prior": params.model_dump()}
    ) as run:
        corpus = train.load_corpus(
            params.corpus, lay.history_steps, lay.future_steps, lay.dt, params.train.val_windows, base.seed
        )
        mlflow.log_params(
            {"prior.corpus.train_windows": len(corpus.train), "prior.corpus.val_windows": len(corpus.val)}
        )
        config = PriorConfig.from_params(params, lay.history_steps, lay.future_steps, lay.dt)
        logger = lightning_logger(run)  # async + buffered: a tracking outage never stops training
        module, final = train.fit_prior(config, corpus, params.train, base.seed, logger=logger)
        save_prior(module.model, params.output)
        mlflow.log_metrics({f"prior/{k}": float(v) for k, v in final.items()})
        with atomic_file(reports / "metrics.json") as f:
            json.dump(final, f, indent=2, sort_keys=True)
        with atomic_file(reports / "curve.csv") as f:
            writer = csv.DictWriter(f, fieldnames=list(module.history[0]))
            writer.writeheader()
            writer.writerows(module.history)
        for name in ("metrics.json", "curve.csv"):
            mlflow.log_artifact(str(reports / name))
    print(
        f"prior: val ADE {final['ade']:.4f} m, FDE {final['fde']:.4f} m, "
        f"usage {[round(final[f'usage_l{i}'], 1) for i in range(len(config.codebook_sizes))]} %, "
        f"{final['train_seconds']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
