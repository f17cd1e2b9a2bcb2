"""DVC stage `finetune`: the LaPla VLA on Emu3 (LoRA + heads), logged to MLflow, exported as a planner.

Reads `base`, `extract.layout`, `freeze.output` (the frozen prior) and `vla`; writes `vla.checkpoints`
(a persist out: `last.ckpt` resumes a killed run), `vla.output` (the planner) and reports/finetune/metrics.json.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from lapla.config import ParamsError, load_section


def main() -> int:
    try:
        base, extract, freeze, params = (load_section(s) for s in ("base", "extract", "freeze", "vla"))
        from lapla.vla.module import strategy_for

        strategy_for(params)
    except (ParamsError, NotImplementedError) as e:  # bad params, or an unsupported combination
        print(f"finetune: {e}", file=sys.stderr)
        return 2

    import mlflow
    from lightning.pytorch.loggers import MLFlowLogger

    from lapla.data.shards import read_layout
    from lapla.io import atomic_file
    from lapla.tracking import stage_run, tracking_uri
    from lapla.vla.module import camera_check, fit_vla
    from lapla.vla.planner import export_planner

    start = time.perf_counter()
    layout = read_layout(params.data)
    lay = extract.layout
    for key in ("history_frames", "history_steps", "future_steps", "dt"):
        if getattr(layout, key) != getattr(lay, key):
            print(f"finetune: {params.data} has {key} = {getattr(layout, key)}, extract.layout.{key} = "
                  f"{getattr(lay, key)}: re-run extract", file=sys.stderr)
            return 2
    reports = Path(base.reports_dir) / "finetune"
    with stage_run("finetune", base, {"base": base.model_dump(), "extract.layout": lay.model_dump(),
                                      "freeze.output": freeze.output, "vla": params.model_dump()}) as run:
        logger = MLFlowLogger(run_id=run.info.run_id, tracking_uri=tracking_uri(base.tracking_uri))
        result = fit_vla(params, layout, freeze.output, base.seed, logger=logger)
        counts = result["counts"]
        mlflow.log_params({f"vla.parameters.{k}": v for k, v in counts.items()})
        metrics = {**camera_check(result, params, layout), "trainable_parameters": counts["trainable"],
                   "backbone_parameters": counts["backbone"], "train_seconds": result["train_seconds"],
                   "backbone_seconds": result["backbone_seconds"], "global_step": result["global_step"],
                   "resumed": result["resumed"]}
        export_planner(result, params, layout, params.output, metrics)
        metrics["planner_mb"] = sum(p.stat().st_size for p in Path(params.output).rglob("*") if p.is_file()) / 2**20
        metrics["checkpoint_mb"] = (Path(params.checkpoints) / "last.ckpt").stat().st_size / 2**20
        metrics["stage_seconds"] = time.perf_counter() - start
        mlflow.log_metrics({f"finetune/{k}": float(v) for k, v in metrics.items()})
        with atomic_file(reports / "metrics.json") as f:
            json.dump(metrics, f, indent=2, sort_keys=True)
        mlflow.log_artifact(str(reports / "metrics.json"))
        mlflow.log_artifact(str(Path(params.output) / "config.json"), "planner")
    print(f"finetune: {params.variant}: val L2 1s/2s/3s {metrics['val/l2_1s']:.3f}/{metrics['val/l2_2s']:.3f}/"
          f"{metrics['val/l2_3s']:.3f} m (cameras blanked: {metrics['val_blank/l2_avg']:.3f} avg), "
          f"{counts['trainable']:,} trained of {counts['backbone']:,}, {metrics['stage_seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
