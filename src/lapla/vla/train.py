"""The `finetune` job: train (or resume) a VLA policy with Lightning, and what it needs.

:func:`fit_vla` is the whole `finetune` stage minus the tracking: backbone (built and saved for
the tiny profile, or loaded from a local checkpoint), frames encoded once by the frozen image
tokenizer, the policy's model and LightningModule (:mod:`lapla.vla.module`) + DataModule, a
``last.ckpt`` in ``vla.checkpoints`` written at each epoch end and at the end of training, and a
resume from it when the run's config hash matches (a fresh start, said on stdout, when it does
not). It returns a :class:`FitResult`; :func:`camera_check` scores it with the views blanked.

A checkpoint's ``state_dict`` holds the trained tensors only (LoRA adapters, queries, phi_hist,
phi_fut, perturbations; the M2 decoder copy; ar_tokens' new token rows), plus the optimizer and
scheduler state, the typed config and its hash (``lapla_config``, ``lapla_config_hash``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import torch

from lapla.vla.module import config_hash, evaluate
from lapla.vla.policies import policy

LAST = "last.ckpt"
UNHASHED_TRAIN_KEYS = ("num_workers", "threads")  # do not change the result


def run_config(params, layout, seed: int, prior_sha256: str, dataset_digest: str) -> dict:
    vla = params.model_dump()
    for k in UNHASHED_TRAIN_KEYS:
        vla["train"].pop(k)
    return {
        "vla": vla,
        "seed": seed,
        "prior_sha256": prior_sha256,
        "dataset_digest": dataset_digest,
        "layout": {k: getattr(layout, k) for k in ("cameras", "history_frames", "history_steps", "future_steps", "dt")},
    }


class LastCheckpoint(L.Callback):
    """Writes ``last.ckpt`` at every epoch end (atomically: a kill mid-write leaves the previous one)."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def save(self, trainer) -> None:
        import os

        tmp = self.path.with_name(f".{self.path.name}.tmp")
        try:
            trainer.save_checkpoint(tmp, weights_only=False)  # the optimizer and loops too: a resume needs them
        except BaseException:  # a full disk, a kill: the previous last.ckpt stays, the partial file goes
            if tmp.is_file():
                tmp.unlink()
            raise
        if trainer.is_global_zero:
            os.replace(tmp, self.path)
            # a sidecar with the config hash: deciding to resume needs no unpickling of the checkpoint
            info = {"lapla_config_hash": trainer.lightning_module.config_hash, "global_step": int(trainer.global_step)}
            side = self.path.with_suffix(".json")
            side_tmp = side.with_name(f".{side.name}.tmp")
            side_tmp.write_text(json.dumps(info))
            os.replace(side_tmp, side)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self.save(trainer)


def strategy_for(params, accelerator: str = "cpu"):
    """The Lightning strategy of ``vla.strategy`` on ``accelerator`` (cpu | cuda | npu); the comm
    backend is the device's (gloo, NCCL, HCCL; see lapla.distributed.env.comm_backend)."""
    import os

    from lapla.distributed.env import comm_backend, processes

    devices, nodes = processes(params.devices)
    if params.strategy == "deepspeed":  # ZeRO-2/3: Lightning's own on CUDA, lapla's on CPU (gloo) and NPU (HCCL)
        if params.zero_stage == 3 and devices * nodes > 1:
            raise NotImplementedError(
                f"vla.zero_stage = 3 on {devices * nodes} processes: the planner export needs the full model on "
                "rank 0 and ZeRO-3 leaves it partitioned; use vla.zero_stage = 2 (see docs/memory-plan.md)"
            )
        if accelerator == "cuda":
            os.environ.setdefault("DS_ACCELERATOR", "cuda")  # DeepSpeed's auto-detection tries NPU first
            from lightning.pytorch.strategies import DeepSpeedStrategy

            return DeepSpeedStrategy(stage=params.zero_stage, process_group_backend=comm_backend("cuda"))
        if accelerator == "npu":
            from lapla.distributed.npu import DeepSpeedNPUStrategy

            return DeepSpeedNPUStrategy(stage=params.zero_stage, process_group_backend=comm_backend("npu"))
        from lapla.distributed import DeepSpeedCPUStrategy

        return DeepSpeedCPUStrategy(stage=params.zero_stage)
    if params.devices > 1 or params.strategy == "ddp" or devices * nodes > 1:
        from lightning.pytorch.strategies import DDPStrategy

        return DDPStrategy(process_group_backend=comm_backend(accelerator))
    return "auto"


def trainer_accelerator(accelerator: str):
    """``Trainer(accelerator=...)``: "cpu" / "cuda", or lapla's NPUAccelerator (Lightning has none)."""
    if accelerator == "npu":
        from lapla.distributed.npu import NPUAccelerator

        return NPUAccelerator()
    return accelerator


def prepare_checkpoints(directory: str | Path, expected_hash: str, log=print, notes: dict | None = None) -> Path | None:
    """The ``last.ckpt`` to resume from, or None after clearing a folder of another config. A
    ``last.ckpt`` of this config that the weights-only load would refuse (a planted pickle naming
    other globals, a truncated or unreadable file: its pickle's globals are read, nothing is
    unpickled or loaded) is set aside as ``last.ckpt.rejected`` with one line naming it, and
    the run starts fresh; ``notes["checkpoint_rejected"]`` then names the file."""
    directory = Path(directory)
    last = directory / LAST
    if not last.is_file():
        return None
    try:  # the sidecar written with last.ckpt (see LastCheckpoint.save)
        info = json.loads(last.with_suffix(".json").read_text())
        found, step = info.get("lapla_config_hash"), info.get("global_step")
    except (OSError, ValueError) as e:  # missing or truncated: the checkpoint cannot be trusted
        found, step = f"unreadable sidecar ({type(e).__name__})", None
    if found == expected_hash:
        try:  # what the resume's weights-only load allows (DeepSpeed's objects by name), read without loading
            from lapla.distributed.deepspeed_cpu import deepspeed_globals_allowed

            deepspeed_globals_allowed(last)
        except Exception as e:  # noqa: BLE001 - whatever it is, it will not be resumed from
            import os

            rejected = last.with_name(f"{LAST}.rejected")
            os.replace(last, rejected)
            last.with_suffix(".json").unlink(missing_ok=True)
            log(
                f"finetune: {last} is not a loadable weights-only checkpoint ({type(e).__name__}): set aside as "
                f"{rejected.name}, starting fresh"
            )
            if notes is not None:
                notes["checkpoint_rejected"] = str(rejected)
            return None
        log(f"finetune: resuming from {last} (step {step}, config {expected_hash})")
        return last
    log(f"finetune: {last} is from another config ({found} != {expected_hash}): starting fresh")
    for p in [*directory.glob("*.ckpt"), last.with_suffix(".json")]:
        p.unlink(missing_ok=True)
    return None


def backbone_spec(params, dataset_digest: str) -> dict:
    if params.backbone.path:
        return {"kind": "checkpoint", "path": params.backbone.path}
    return {
        "kind": "tiny",
        "params": params.backbone.model_dump(),
        "dataset_digest": dataset_digest,
        "weights": "saved (the image tokenizer is pretrained on the dataset)",
    }


def prepare_backbone(
    params, data_root: str, history_steps: int, future_steps: int, dt: float, dataset_digest: str, log=print
):
    """(backbone, tokenizer, directory): the tiny one built once per spec and saved under
    ``<checkpoints>/backbone``, or the local checkpoint; both loaded by ``load_backbone``."""
    from lapla.io import atomic_directory
    from lapla.vla.backbone import SPEC, build_tiny, frame_images, load_backbone, save_backbone
    from lapla.vla.data import read_rows
    from lapla.vla.sequence import COMMAND_TEXT, instruction_text

    spec = backbone_spec(params, dataset_digest)
    if params.backbone.path:
        model, tok = load_backbone(params.backbone.path)
        return model, tok, Path(params.backbone.path), spec
    directory = Path(params.checkpoints) / "backbone"
    spec["hash"] = config_hash(spec)
    saved = directory / SPEC
    if not (saved.is_file() and json.loads(saved.read_text()).get("hash") == spec["hash"]):
        rows = read_rows(data_root, "train", params.train.max_train_frames)
        texts = [instruction_text(params.instruction, c, future_steps * dt) for c in range(len(COMMAND_TEXT))]
        texts += [
            f" Question: {q} Answer: {a}" for r in rows for q, a in ((x["question"], x["answer"]) for x in r["vqa"])
        ]
        n = max(1, len(rows) // 128)
        pixels = torch.cat([frame_images(r["images"], params.backbone.image_size) for r in rows[::n]])
        model, tok = build_tiny(params.backbone, texts, pixels, log=log)
        stats = getattr(model, "lapla_vq_stats", None)  # what the tokenizer learned, not how long it took:
        spec["vq_pretrain"] = stats and {
            k: v for k, v in stats.items() if k != "seconds"
        }  # the same run, the same bytes
        with atomic_directory(directory) as tmp:
            save_backbone(model, tok, tmp, spec)
    model, tok = load_backbone(directory)
    return model, tok, directory, json.loads(saved.read_text())


@dataclass
class FitResult:
    """What :func:`fit_vla` trained, and what export (:func:`lapla.vla.planner.export_planner`),
    the camera check and the stage's report read of it."""

    model: torch.nn.Module  # the policy's model (lapla.vla.policies), trained
    module: L.LightningModule
    tokenizer: object  # the backbone's text tokenizer
    backbone_dir: str  # the saved (tiny) backbone or the checkpoint it loaded
    backbone_spec: dict
    prior_path: str  # the frozen prior artifact
    prior: object  # the loaded FrozenPrior
    config: dict  # run_config: what a resumable checkpoint must match
    config_hash: str
    train_enc: object  # the encoded splits (lapla.vla.data.Encoded)
    val_enc: object
    val_rows: list  # the val frames as read (the camera check re-encodes them blanked)
    datamodule: L.LightningDataModule
    counts: dict  # parameter counts: backbone, trainable, lora, ...
    train_seconds: float
    backbone_seconds: float
    resumed: bool  # a matching last.ckpt was resumed
    checkpoint_rejected: str  # where a last.ckpt that did not load safely was set aside, or ""
    global_step: int
    world_size: int
    callback_metrics: dict[str, float]


def resume_point(ckpt_dir: Path, chash: str, grouped: bool, log, notes: dict) -> Path | None:
    """The ``last.ckpt`` to resume (None: from scratch); in a process group rank 0 decides (and
    clears another config's checkpoints) and the others follow."""
    from lapla.distributed.env import broadcast_object, is_rank_zero

    if grouped:
        resume = broadcast_object(
            prepare_checkpoints(ckpt_dir, chash, log=log, notes=notes) if is_rank_zero() else None
        )
    else:
        resume = prepare_checkpoints(ckpt_dir, chash, log=log, notes=notes)
    if resume is None:
        log(f"finetune: training from scratch (config {chash})")
    return resume


def encode_splits(params, layout, backbone):
    """(train, val, val rows): the splits' frames tokenised once by the frozen image tokenizer (the
    val rows are kept: the camera check re-encodes them blanked)."""
    from lapla.vla.data import encode_rows, read_rows

    args = (backbone, params.backbone.image_size, layout.history_steps, layout.future_steps)
    train_rows = read_rows(params.data, "train", params.train.max_train_frames)
    val_rows = read_rows(params.data, "val", params.train.max_val_frames)
    return encode_rows(train_rows, *args), encode_rows(val_rows, *args), val_rows


def action_vocabulary(params, layout, train_enc, val_enc, seed: int, log) -> np.ndarray | None:
    """The K-Disk action vocabulary of a policy that has one (ar_tokens), else None."""
    if not policy(params.variant).action_vocabulary:
        return None
    from lapla.vla.ar_tokens import fit_vocabulary, vocabulary_ade

    codebook = fit_vocabulary(
        train_enc, params.kdisk_size, seed, params.kdisk_corpus, str(Path(params.data) / "trajectories"), layout
    )
    log(
        f"finetune: ar_tokens vocabulary: {len(codebook)} K-Disk tokens fitted on the {params.kdisk_corpus} "
        f"corpus; reconstruction ADE on val {vocabulary_ade(codebook, val_enc):.3f} m"
    )
    return codebook


def make_trainer(params, accelerator: str, strategy, logger, callbacks: list, max_steps: int | None) -> L.Trainer:
    """The Lightning Trainer of ``vla.train`` on ``accelerator`` (processes and nodes: the launcher's)."""
    from lapla.distributed.env import processes

    devices, num_nodes = processes(params.devices)
    precision, plugins = params.train.precision, []
    if accelerator == "npu":  # MLflow's system metrics know no NPU; AMP autocasts on the NPU
        from lapla.distributed.npu import NPUMemoryMonitor, mixed_precision_plugins

        callbacks = [*callbacks, NPUMemoryMonitor()]
        precision, plugins = mixed_precision_plugins(precision, strategy)
    trainer = L.Trainer(
        max_steps=max_steps or params.train.steps,
        accelerator=trainer_accelerator(accelerator),
        devices=devices,
        num_nodes=num_nodes,
        precision=precision,
        plugins=plugins or None,
        strategy=strategy,
        logger=logger or False,
        callbacks=callbacks,
        deterministic=params.train.deterministic,
        check_val_every_n_epoch=params.train.val_every_epochs,
        num_sanity_val_steps=0,
        enable_model_summary=False,
        enable_progress_bar=False,
        log_every_n_steps=5,
        default_root_dir=str(params.checkpoints),
        enable_checkpointing=False,
        use_distributed_sampler=False,
    )  # VLADataModule shards the epoch (EpochSampler)
    return trainer


def fit_vla(
    params,
    layout,
    prior_path: str,
    seed: int,
    logger=None,
    callbacks=(),
    log=print,
    max_steps: int | None = None,
    accelerator: str = "cpu",
) -> FitResult:
    """Train (or resume) and return everything export and reporting need.

    ``accelerator``: cpu | cuda | npu. Launched externally (torchrun, DeepSpeed's launcher, SLURM;
    see lapla.launch), the processes per node and nodes are the launcher's, the process group is
    formed up front, rank 0 alone decides the resume and builds the tiny backbone (the others
    wait, then load it), and only rank 0 writes checkpoint files."""
    from lapla.distributed.env import init_process_group, is_rank_zero, rank_zero_first
    from lapla.prior.frozen import load_frozen
    from lapla.vla.data import VLADataModule

    if params.train.threads:
        torch.set_num_threads(params.train.threads)
    strategy = strategy_for(params, accelerator)  # refuse unsupported strategies before any compute
    grouped = init_process_group(accelerator)
    if not is_rank_zero():
        log = _quiet
    manifest = json.loads((Path(params.data) / "manifest.json").read_text())
    digest = manifest.get("dataset_digest", "")
    prior = load_frozen(prior_path)
    config = run_config(params, layout, seed, prior.artifact_sha256, digest)
    chash = config_hash(config)
    ckpt_dir = Path(params.checkpoints)
    notes: dict = {}
    resume = resume_point(ckpt_dir, chash, grouped, log, notes)
    t0 = time.perf_counter()
    with rank_zero_first():  # rank 0 builds and saves the tiny backbone, the others then load it
        backbone, tok, bdir, bspec = prepare_backbone(
            params, params.data, layout.history_steps, layout.future_steps, layout.dt, digest, log=log
        )
    t_backbone = time.perf_counter() - t0
    train_enc, val_enc, val_rows = encode_splits(params, layout, backbone)
    codebook = action_vocabulary(params, layout, train_enc, val_enc, seed, log)
    model, module = build_module(
        params, layout, backbone, tok, prior, train_enc.visual_ids.shape[1], seed, config, codebook=codebook
    )
    counts = model.parameter_counts()
    log(
        f"finetune: {params.variant}: backbone {counts['backbone']:,} parameters (tune: {params.tune}), trainable "
        f"{counts['trainable']:,} (LoRA {counts['lora']:,}); sequence {model.seq.to_dict()}"
    )
    dm = VLADataModule(train_enc, val_enc, tok, params, seed, layout)
    ckpt = LastCheckpoint(ckpt_dir / LAST)
    trainer = make_trainer(params, accelerator, strategy, logger, [ckpt, *callbacks], max_steps)
    t1 = time.perf_counter()
    trainer.fit(module, datamodule=dm, ckpt_path=str(resume) if resume else None)
    train_seconds = time.perf_counter() - t1
    ckpt.save(trainer)
    if params.train.precision != "32-true":  # evaluation and export after training run in float32
        model.float()
    return FitResult(
        model=model,
        module=module,
        tokenizer=tok,
        backbone_dir=bdir,
        backbone_spec=bspec,
        prior_path=prior_path,
        prior=prior,
        config=config,
        config_hash=chash,
        train_enc=train_enc,
        val_enc=val_enc,
        val_rows=val_rows,
        datamodule=dm,
        counts=counts,
        train_seconds=train_seconds,
        backbone_seconds=t_backbone,
        resumed=resume is not None,
        checkpoint_rejected=notes.get("checkpoint_rejected", ""),
        global_step=trainer.global_step,
        world_size=trainer.world_size,
        callback_metrics={k: float(v) for k, v in trainer.callback_metrics.items()},
    )


def _quiet(*_args, **_kwargs) -> None:
    """The log of ranks other than 0."""


def build_module(
    params,
    layout,
    backbone,
    tok,
    prior,
    n_visual: int,
    seed: int,
    config: dict | None = None,
    codebook: np.ndarray | None = None,
):
    """Seeded construction of the policy's model (LoRA + heads) and its LightningModule
    (:mod:`lapla.vla.policies`); ``codebook``: the action vocabulary of a policy that has one."""
    from lapla.vla.build import build_model

    L.seed_everything(seed, workers=True, verbose=False)
    model = build_model(params, layout, backbone, tok, prior, n_visual, codebook=codebook)
    return model, policy(params.variant).module_class()(model, params, layout.dt, config)


def camera_check(result: dict, params, layout) -> dict:
    """Val L2 of the trained model, and with every camera view blanked (black images): the plan
    must change and get worse if the model uses its cameras."""
    from lapla.vla.data import encode_rows

    dm, model = result.datamodule, result.model
    res, pred = evaluate(model, dm.val_dataloader(), layout.dt)
    blank = encode_rows(
        result.val_rows, model.emu, params.backbone.image_size, layout.history_steps, layout.future_steps, blank=True
    )
    dm_blank = type(dm)(dm.train_enc, blank, dm.tok, params, dm.seed, layout)
    res_b, pred_b = evaluate(model, dm_blank.val_dataloader(), layout.dt)
    out = {f"val/{k}": v for k, v in res.items()}
    out.update({f"val_blank/{k}": v for k, v in res_b.items()})
    out["val_blank/plan_change_m"] = float(torch.linalg.norm(pred[..., :2] - pred_b[..., :2], dim=-1).mean())
    return out
