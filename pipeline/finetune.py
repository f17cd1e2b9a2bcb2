"""DVC stage `finetune`: the LaPla VLA on Emu3 (LoRA + heads), logged to MLflow, exported as a planner.

Reads `base`, `extract.layout`, `freeze.output` (the frozen prior) and `vla`; writes `vla.checkpoints`
(a persist out: `last.ckpt` resumes a killed run), `vla.output` (the planner) and reports/finetune/metrics.json.

`python pipeline/finetune.py --variant ar_tokens` is the `finetune_ar_tokens` stage: the same `vla`
settings with another variant, written beside the default (`<vla.checkpoints>_ar_tokens`,
`<vla.output>_ar_tokens`, reports/finetune_ar_tokens/), so the AR-tokens baseline is trained on the
same backbone and inputs for the evaluations.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from lapla.config import ParamsError, load_section
from lapla.vla.policies import policy


def variant_params(params, variant: str | None):
    """``params`` as they are, or with another variant whose checkpoints and planner go beside the
    default's (suffix ``_<variant>``)."""
    if variant is None or variant == params.variant:
        return params, "finetune"
    from lapla.config import validate_section

    raw = {
        **params.model_dump(),
        "variant": variant,
        "checkpoints": f"{params.checkpoints}_{variant}",
        "output": f"{params.output}_{variant}",
    }
    return validate_section("vla", raw), f"finetune_{variant}"


def layout_mismatch(layout, expected, data: str) -> str:
    """Why the extracted dataset does not fit ``extract.layout`` ("" when it does)."""
    for key in ("history_frames", "history_steps", "future_steps", "dt"):
        if getattr(layout, key) != getattr(expected, key):
            found, wanted = getattr(layout, key), getattr(expected, key)
            return f"{data} has {key} = {found}, extract.layout.{key} = {wanted}: re-run extract"
    return ""


def vocabulary_metrics(result, params, layout, seed: int) -> dict:
    """ar_tokens: the val reconstruction ADE of the K-Disk vocabulary fitted on each corpus (the
    trained one, and the one it was not trained with, fitted here)."""
    from lapla.vla.ar_tokens import fit_vocabulary, vocabulary_ade

    out = {}
    for corpus in ("prior", "frames"):
        if corpus == params.kdisk_corpus:
            book = result.model.codebook.numpy()
        else:
            trajectories = str(Path(params.data) / "trajectories")
            book = fit_vocabulary(result.train_enc, params.kdisk_size, seed, corpus, trajectories, layout)
        out[f"vocabulary/{corpus}/ade_val_m"] = vocabulary_ade(book, result.val_enc)
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", help="train this vla.variant beside the default (e.g. ar_tokens)")
    args = ap.parse_args(argv)
    try:
        base, extract, freeze, params = (load_section(s) for s in ("base", "extract", "freeze", "vla"))
        params, stage = variant_params(params, args.variant)
        from lapla.launch import resolve_device
        from lapla.vla.train import strategy_for

        device = resolve_device(base.device)
        strategy_for(params, device)
    except (ParamsError, NotImplementedError) as e:  # bad params, or an unsupported combination
        print(f"finetune: {e}", file=sys.stderr)
        return 2

    import mlflow
    from lightning.pytorch.loggers import MLFlowLogger

    from lapla.data.shards import read_layout
    from lapla.io import atomic_file
    from lapla.tracking import lightning_logger, stage_run, tracking_uri
    from lapla.vla.planner import export_planner
    from lapla.vla.train import camera_check, fit_vla

    start = time.perf_counter()
    layout, lay = read_layout(params.data), extract.layout
    stale = layout_mismatch(layout, lay, params.data)
    if not stale and params.train.lateral_shift_m > 0 and params.train.lateral_shift_share > 0:
        from lapla.vla.data import lateral_shift_error

        stale = lateral_shift_error(layout)
    if stale:
        print(f"finetune: {stale}", file=sys.stderr)
        return 2
    reports = Path(base.reports_dir) / stage
    seed = base.seed if params.seed is None else params.seed  # vla.seed: seeds of one setting (dvc exp run -S)
    from lapla.distributed.env import broadcast_object, init_process_group, is_rank_zero

    init_process_group(device)  # when launched externally: every rank, before rank 0 opens the run
    if not is_rank_zero():  # train only: rank 0 alone opens the MLflow run and writes outs and reports
        run_id = broadcast_object(None)
        logger = MLFlowLogger(run_id=run_id, tracking_uri=tracking_uri(base.tracking_uri)) if run_id else None
        fit_vla(params, layout, freeze.output, seed, logger=logger, accelerator=device)
        return 0
    with stage_run(
        stage,
        base,
        {
            "base": base.model_dump(),
            "extract.layout": lay.model_dump(),
            "freeze.output": freeze.output,
            "vla": params.model_dump(),
        },
    ) as run:
        broadcast_object(run.info.run_id)
        logger = lightning_logger(run)  # async + buffered: a tracking outage never stops training
        result = fit_vla(params, layout, freeze.output, seed, logger=logger, accelerator=device)
        counts = result.counts
        mlflow.log_params({f"vla.parameters.{k}": v for k, v in counts.items()})
        if result.checkpoint_rejected:  # a last.ckpt that did not load safely was set aside
            mlflow.set_tag("lapla.checkpoint.rejected", result.checkpoint_rejected)
        metrics = {
            **camera_check(result, params, layout),
            "trainable_parameters": counts["trainable"],
            "backbone_parameters": counts["backbone"],
            "train_seconds": result.train_seconds,
            "backbone_seconds": result.backbone_seconds,
            "global_step": result.global_step,
            "resumed": result.resumed,
            "world_size": result.world_size,
        }
        if policy(params.variant).action_vocabulary:  # what each candidate action vocabulary costs by itself
            metrics.update(vocabulary_metrics(result, params, layout, seed))
        export_planner(result, params, layout, params.output, metrics)
        metrics["planner_mb"] = sum(p.stat().st_size for p in Path(params.output).rglob("*") if p.is_file()) / 2**20
        metrics["checkpoint_mb"] = (Path(params.checkpoints) / "last.ckpt").stat().st_size / 2**20
        metrics["stage_seconds"] = time.perf_counter() - start
        mlflow.log_metrics({f"finetune/{k}": float(v) for k, v in metrics.items()})
        with atomic_file(reports / "metrics.json") as f:
            json.dump(metrics, f, indent=2, sort_keys=True)
        mlflow.log_artifact(str(reports / "metrics.json"))
        mlflow.log_artifact(str(Path(params.output) / "config.json"), "planner")
    print(
        f"finetune: {params.variant}: val L2 1s/2s/3s {metrics['val/l2_1s']:.3f}/{metrics['val/l2_2s']:.3f}/"
        f"{metrics['val/l2_3s']:.3f} m (cameras blanked: {metrics['val_blank/l2_avg']:.3f} avg), "
        f"{counts['trainable']:,} trained of {counts['backbone']:,}, {metrics['stage_seconds']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
