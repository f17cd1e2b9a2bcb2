"""DVC stage `finetune`: the LaPla VLA on Emu3 (LoRA + heads), logged to MLflow, exported as a planner.

Reads `base`, `extract.layout`, `freeze.output` (the frozen prior) and `vla`; writes `vla.checkpoints`
(a persist out: `last.ckpt` resumes a killed run), `vla.output` (the planner) and reports/finetune/metrics.json.

`--beside ar_tokens` (dvc.yaml's cmd) also trains that variant with the same `vla` settings, written
beside the default (`<vla.checkpoints>_ar_tokens`, `<vla.output>_ar_tokens`,
reports/finetune_ar_tokens/), so the AR-tokens baseline has the same backbone, inputs, data, steps
and schedule. Its MLflow run is a child `finetune@ar_tokens` of the stage's run. On one CPU process
per variant (`base.launcher: local`, `vla.devices: 1`) and enough cores for each variant's
`vla.train.threads`, the variants train side by side, one process each; else one after the other
(a GPU or multi-process run: each variant gets all the devices). A variant's result does not depend
on which: its training is deterministic on a fixed thread count. A variant that fails beside the
default stops the default's training and fails the stage (a `last.ckpt` written so far resumes the next run).

`--variant V` trains only variant V, as a stage of its own (`finetune_V`); `--parent-run ID` (what
the stage starts for a variant side by side) logs it as a child of that run.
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


def side_by_side(params, device: str, variants: int) -> str:
    """Why the variants train one after the other ("" when they can train side by side)."""
    import os

    from lapla.distributed.env import launched_externally

    if variants < 2:
        return "one variant"
    if launched_externally() or device != "cpu" or params.devices != 1:
        return "each variant takes every device and process of the run"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    need = variants * max(1, params.train.threads)
    if cores < need:
        return f"{cores} core{'s' * (cores != 1)} for {variants} variants at vla.train.threads = {params.train.threads}"
    return ""


def train(params, stage: str, base, extract, freeze, layout, seed: int, device: str, run, callbacks=()) -> dict:
    """Train (or resume) one variant, export its planner, write reports/<stage>/metrics.json; its
    metrics. ``run``: this variant's MLflow run on rank 0, its run id (broadcast) on the others;
    ``callbacks``: more Lightning callbacks for its trainer."""
    import mlflow
    from lightning.pytorch.loggers import MLFlowLogger

    from lapla.distributed.env import broadcast_object, is_rank_zero
    from lapla.io import atomic_file
    from lapla.tracking import lightning_logger, tracking_uri
    from lapla.vla.planner import export_planner
    from lapla.vla.train import camera_check, fit_vla

    start = time.perf_counter()
    if not is_rank_zero():  # train only: rank 0 alone logs and writes outs and reports
        run_id = broadcast_object(None)
        logger = MLFlowLogger(run_id=run_id, tracking_uri=tracking_uri(base.tracking_uri)) if run_id else None
        fit_vla(params, layout, freeze.output, seed, logger=logger, accelerator=device)
        return {}
    broadcast_object(run.info.run_id)
    logger = lightning_logger(run)  # async + buffered: a tracking outage never stops training
    result = fit_vla(params, layout, freeze.output, seed, logger=logger, callbacks=callbacks, accelerator=device)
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
    reports = Path(base.reports_dir) / stage
    with atomic_file(reports / "metrics.json") as f:
        json.dump(metrics, f, indent=2, sort_keys=True)
    mlflow.log_artifact(str(reports / "metrics.json"))
    mlflow.log_artifact(str(Path(params.output) / "config.json"), "planner")
    print(
        f"finetune: {params.variant}: val L2 1s/2s/3s {metrics['val/l2_1s']:.3f}/{metrics['val/l2_2s']:.3f}/"
        f"{metrics['val/l2_3s']:.3f} m (cameras blanked: {metrics['val_blank/l2_avg']:.3f} avg), "
        f"{counts['trainable']:,} trained of {counts['backbone']:,}, {metrics['stage_seconds']:.0f} s"
    )
    return metrics


def start_beside(variant: str, parent_run_id: str):
    """This script for ``variant`` in a process of its own, logging as a child of the stage's run."""
    import subprocess

    cmd = [sys.executable, str(Path(__file__).resolve()), "--variant", variant, "--parent-run", parent_run_id]
    return subprocess.Popen(cmd)


def failures(started, wait: bool = False) -> list[str]:
    """The variants started beside this process that failed ("ar_tokens (exit code 1)"); with
    ``wait``, once every one has ended."""
    codes = [(v, proc.wait() if wait else proc.poll()) for v, proc in started]
    return [f"{v} (exit code {code})" for v, code in codes if code]


class BesideFailed(Exception):
    """A variant trained beside this process failed; this process's own training stops with it."""


def stop_when_beside_fails(started, own: str):
    """A Lightning callback that ends this process's own training at its next batch once a variant
    started beside it has failed, so the stage fails at once rather than when its own training ends
    (its last.ckpt still resumes it). It polls the variants' processes, with no signal: a stage run
    in the background (``nohup dvc repro &``) ignores SIGINT, and an interrupt can land where it is
    swallowed."""
    import lightning.pytorch as L

    class StopWhenBesideFails(L.Callback):
        def check(self, *_) -> None:
            failed = failures(started)
            if failed:
                print(f"finetune: {', '.join(failed)} failed beside {own}: stopping {own}", file=sys.stderr)
                raise BesideFailed(", ".join(failed))

        on_fit_start = on_train_batch_end = on_validation_batch_end = check

    return StopWhenBesideFails()


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", help="train only this vla.variant, as a stage of its own (finetune_<variant>)")
    ap.add_argument("--beside", nargs="*", default=[], help="also train these variants, beside the default")
    ap.add_argument("--parent-run", help=argparse.SUPPRESS)  # a variant the stage started side by side
    args = ap.parse_args(argv)
    if args.variant and args.beside:
        print("finetune: --variant trains one variant; --beside adds variants to the default's", file=sys.stderr)
        return 2
    try:
        base, extract, freeze, params = (load_section(s) for s in ("base", "extract", "freeze", "vla"))
        parts = [variant_params(params, args.variant)]
        for variant in args.beside:
            if any(p.variant == variant for p, _ in parts):
                raise ParamsError(f"--beside {variant}: trained already (vla.variant = {params.variant})")
            parts.append(variant_params(params, variant))
        from lapla.launch import resolve_device
        from lapla.vla.train import strategy_for

        device = resolve_device(base.device)
        for p, _ in parts:
            strategy_for(p, device)
    except (ParamsError, NotImplementedError) as e:  # bad params, or an unsupported combination
        print(f"finetune: {e}", file=sys.stderr)
        return 2

    from lapla.data.shards import read_layout
    from lapla.distributed.env import init_process_group, is_rank_zero
    from lapla.tracking import child_run, stage_run

    layout, lay = read_layout(params.data), extract.layout
    stale = layout_mismatch(layout, lay, params.data)
    if not stale and params.train.lateral_shift_m > 0 and params.train.lateral_shift_share > 0:
        from lapla.vla.data import lateral_shift_error

        stale = lateral_shift_error(layout)
    if stale:
        print(f"finetune: {stale}", file=sys.stderr)
        return 2
    seed = base.seed if params.seed is None else params.seed  # vla.seed: seeds of one setting (dvc exp run -S)

    def logged(p) -> dict:
        return {"base": base.model_dump(), "extract.layout": lay.model_dump(), "freeze.output": freeze.output, "vla": p}

    init_process_group(device)  # when launched externally: every rank, before rank 0 opens the run
    (own, stage), beside = parts[0], parts[1:]
    if args.parent_run:  # one variant, side by side with the stage's own
        with child_run(stage, base, logged(own.model_dump()), args.parent_run, f"finetune@{own.variant}") as run:
            train(own, stage, base, extract, freeze, layout, seed, device, run)
        return 0
    if not is_rank_zero():  # every rank trains every variant, in the same order as rank 0
        for p, name in parts:
            train(p, name, base, extract, freeze, layout, seed, device, None)
        return 0
    why = side_by_side(params, device, len(parts))
    if beside:
        how = "side by side, one process each" if not why else f"one after the other ({why})"
        print(f"finetune: {', '.join(p.variant for p, _ in parts)}: {how}")
    with stage_run(stage, base, logged(own.model_dump())) as run:
        started = [] if why else [(p.variant, start_beside(p.variant, run.info.run_id)) for p, _ in beside]
        stop = [stop_when_beside_fails(started, own.variant)] if started else []
        try:
            try:
                train(own, stage, base, extract, freeze, layout, seed, device, run, callbacks=stop)
            except BesideFailed:
                pass  # the stage fails below, naming the variants
            if why:
                for p, name in beside:
                    with child_run(
                        name, base, logged(p.model_dump()), run.info.run_id, f"finetune@{p.variant}"
                    ) as child:
                        train(p, name, base, extract, freeze, layout, seed, device, child)
            failed = failures(started, wait=True)
        finally:
            for _, proc in started:  # the stage failed: its side-by-side variants stop with it
                if proc.poll() is None:
                    proc.terminate()
                    proc.wait()
        if failed:  # the stage's run ends FAILED, and DVC records nothing
            raise SystemExit(f"finetune: the variants trained beside {own.variant} failed: {', '.join(failed)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
