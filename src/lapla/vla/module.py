"""Lightning training of the LaPla VLA, resumable, with checkpoints that hold only what is trained.

:func:`fit_vla` is the whole `finetune` stage minus the tracking: backbone (built and saved for
the tiny profile, or loaded from a local checkpoint), frames encoded once by the frozen image
tokenizer, the LightningModule + DataModule, a ``last.ckpt`` in ``vla.checkpoints`` written at each
epoch end and at the end of training, and a resume from it when the run's config hash matches
(a fresh start, said on stdout, when it does not).

A checkpoint's ``state_dict`` holds the trained tensors only (LoRA adapters, queries, phi_hist,
phi_fut, perturbations; the M2 decoder copy; ar_tokens' new token rows), plus the optimizer and
scheduler state, the typed config and its hash (``lapla_config``, ``lapla_config_hash``).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F

from lapla.vla.heads import bon_loss, select, select_loss
from lapla.vla.policies import policy
from lapla.vla.sequence import IGNORE

LAST = "last.ckpt"
HORIZONS = (1.0, 2.0, 3.0)
UNHASHED_TRAIN_KEYS = ("num_workers", "threads")  # do not change the result


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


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


def vqa_loss(out: dict, batch: dict) -> torch.Tensor:
    """L_vqa (paper Eq. "vqa_loss"): the answers' next-token cross-entropy, averaged over the
    answer tokens (questions and padding are IGNORE in ``vqa_labels``)."""
    return F.cross_entropy(out["vqa_logits"].flatten(0, 1).float(), batch["vqa_labels"].flatten(), ignore_index=IGNORE)


class VLAModule(L.LightningModule):
    def __init__(self, model, params, dt: float, config: dict | None = None):
        super().__init__()
        self.model, self.params, self.dt = model, params, dt
        self.config = config or {}
        self.config_hash = config_hash(self.config)
        self.strict_loading = False  # checkpoints hold only the trained tensors
        self._tick = None
        self._val: list[torch.Tensor] = []

    # ------------------------------------------------------------------ steps
    def losses(self, batch: dict) -> dict:
        out = self.model(batch, with_vqa=self.params.uses_vqa)
        plan, best = bon_loss(out["candidates"], batch["future"], batch["future_valid"], self.params.smooth_l1_beta)
        res = {"loss_plan": plan, "loss": plan}
        if "scores" in out:  # the selector's input is detached: this term trains phi_score alone
            res["loss_select"] = select_loss(out["scores"], best, batch["future_valid"])
            res["loss"] = res["loss"] + res["loss_select"]
        if "vqa_logits" in out:
            vqa = vqa_loss(out, batch)
            res["loss_vqa"] = vqa
            res["loss"] = res["loss"] + self.params.vqa_weight * vqa
        return res

    def training_step(self, batch, batch_idx):
        res = self.losses(batch)
        b = len(batch["future"])
        self.log("train/loss_plan", res["loss_plan"], batch_size=b, prog_bar=True)
        if "loss_vqa" in res:
            self.log("train/loss_vqa", res["loss_vqa"], batch_size=b)
        if "loss_select" in res:
            self.log("train/loss_select", res["loss_select"], batch_size=b)
        self.log("train/loss", res["loss"], batch_size=b)
        self.log("lr", self.optimizers().param_groups[0]["lr"], batch_size=b)
        now = time.perf_counter()
        if self._tick is not None:
            self.log("samples/s", b * self.trainer.world_size / (now - self._tick), batch_size=b)
        self._tick = now
        return res["loss"]

    def validation_step(self, batch, batch_idx):
        out = self.model(batch)
        self._val.append(
            horizon_errors(
                out["candidates"],
                batch["future"],
                batch["future_valid"],
                self.dt,
                self.params.select,
                out.get("scores"),
            ).detach()
        )

    def on_validation_epoch_end(self):
        if not self._val:
            return
        stats = torch.cat(self._val).sum(0)  # sums and counts per horizon
        self._val.clear()
        stats = self.all_gather(stats).reshape(-1, *stats.shape).sum(0)
        for k, s in enumerate(HORIZONS):
            if stats[1, k] > 0:
                self.log(f"val/l2_{s:g}s", stats[0, k] / stats[1, k], rank_zero_only=True, sync_dist=False)
        self._tick = None

    def configure_optimizers(self):
        t = self.params.train
        # the tuned backbone weights (LoRA adapters, or the language model's own weights) get the
        # backbone rate; the new parts (heads, queries, ar_tokens' new token rows) get train.lr
        is_tuned = lambda n: n.startswith("emu.") and "new_rows" not in n  # noqa: E731
        tuned = [p for n, p in self.model.named_parameters() if p.requires_grad and is_tuned(n)]
        rest = [p for n, p in self.model.named_parameters() if p.requires_grad and not is_tuned(n)]
        backbone_lr = t.lora_lr if self.params.tune == "lora" else t.backbone_lr
        groups = [g for g in ({"params": tuned, "lr": backbone_lr}, {"params": rest, "lr": t.lr}) if g["params"]]
        opt = torch.optim.AdamW(groups, weight_decay=t.weight_decay)
        total, warm = t.steps, t.warmup_steps

        def factor(step: int) -> float:
            if step < warm:
                return (step + 1) / (warm + 1)
            return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm)))) * 0.95 + 0.05

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def on_train_epoch_start(self):
        # the epoch's order follows trainer.current_epoch (Lightning's own sampler epoch is off by
        # one after a resume from an end-of-epoch checkpoint)
        from lapla.vla.data import EpochSampler

        loader = self.trainer.train_dataloader
        found = [getattr(loader, "sampler", None), getattr(getattr(loader, "batch_sampler", None), "sampler", None)]
        found += [getattr(getattr(s, "dataset", None), "_sampler", None) for s in found]  # DistributedSamplerWrapper
        for s in found:
            if isinstance(s, EpochSampler):
                s.epoch = self.current_epoch

    # ------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        keep = {f"model.{n}" for n in self.model.trainable_names()}
        checkpoint["state_dict"] = {k: v for k, v in checkpoint["state_dict"].items() if k in keep}
        checkpoint["lapla_config"] = self.config
        checkpoint["lapla_config_hash"] = self.config_hash

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        keep = {f"model.{n}" for n in self.model.trainable_names()}
        if set(checkpoint["state_dict"]) != keep:
            raise ValueError("checkpoint does not hold this model's trained tensors")

    def train(self, mode: bool = True):
        super().train(mode)
        self.model.train(mode)  # keeps the frozen parts in eval mode
        return self


class ARModule(VLAModule):
    """Cross-entropy on the action tokens (+ ``vqa_weight`` x the VQA answers' cross-entropy);
    validation decodes greedily (the inherited ``validation_step`` calls the model's forward)."""

    def losses(self, batch: dict) -> dict:
        out = self.model.teacher_forced(batch, with_vqa=self.params.uses_vqa)
        logits, labels = out["action_logits"], out["action_labels"]
        ce = F.cross_entropy(logits.flatten(0, 1).float(), labels.flatten(), ignore_index=IGNORE)
        res = {"loss_plan": ce, "loss": ce}
        with torch.no_grad():
            keep = labels != IGNORE
            res["token_accuracy"] = (logits.argmax(-1)[keep] == labels[keep]).float().mean()
        if "vqa_logits" in out:
            vqa = vqa_loss(out, batch)
            res["loss_vqa"] = vqa
            res["loss"] = ce + self.params.vqa_weight * vqa
        return res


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


def horizon_errors(candidates, future, valid, dt: float, how: str, scores=None) -> torch.Tensor:
    """(B, 2, len(HORIZONS)): per sample, the L2 (m) of the selected plan at 1/2/3 s (UniAD-style,
    at that step) and whether that step is valid."""
    plan = select(candidates, how, scores)
    err = torch.linalg.norm(plan[..., :2] - future[..., :2], dim=-1)  # B T
    cols = []
    for s in HORIZONS:
        t = int(round(s / dt)) - 1
        if t < err.shape[1]:
            v = valid[:, t].float()
            cols.append(torch.stack([err[:, t] * v, v], dim=1))
        else:
            cols.append(torch.zeros(len(err), 2, device=err.device))
    return torch.stack(cols, dim=2)


@torch.no_grad()
def evaluate(model, loader, dt: float) -> tuple[dict, torch.Tensor]:
    """val/l2_{1,2,3}s of the selected plan over a loader (no VQA suffix)."""
    model.eval()
    device = next(model.parameters()).device  # where training left it (a GPU/NPU after a device run)
    stats, preds = [], []
    for batch in loader:
        batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
        out = model(batch)
        stats.append(
            horizon_errors(
                out["candidates"], batch["future"], batch["future_valid"], dt, model.params.select, out.get("scores")
            ).cpu()
        )
        preds.append(select(out["candidates"], model.params.select, out.get("scores")).cpu())
    s = torch.cat(stats).sum(0)
    res = {f"l2_{h:g}s": float(s[0, k] / s[1, k]) for k, h in enumerate(HORIZONS) if s[1, k] > 0}
    res["l2_avg"] = sum(res.values()) / max(1, len(res))
    return res, torch.cat(preds)


def check_supported(params) -> None:
    """Every variant (M3, M3_no_vqa, M2, M1, ar_tokens) is implemented; kept as the hook that
    refuses an unsupported variant before any compute."""


def strategy_for(params, accelerator: str = "cpu"):
    """The Lightning strategy of ``vla.strategy`` on ``accelerator`` (cpu | cuda | npu); the comm
    backend is the device's (gloo, NCCL, HCCL; see lapla.distributed.env.comm_backend)."""
    import os

    from lapla.distributed.env import comm_backend, processes

    check_supported(params)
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


# ---------------------------------------------------------------------- the stage's logic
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
    from lapla.distributed.env import broadcast_object, init_process_group, is_rank_zero, processes, rank_zero_first
    from lapla.prior.frozen import load_frozen
    from lapla.vla.data import VLADataModule, encode_rows, read_rows

    if params.train.threads:
        torch.set_num_threads(params.train.threads)
    strategy = strategy_for(params, accelerator)  # refuse unsupported strategies before any compute
    devices, num_nodes = processes(params.devices)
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
    if grouped:  # rank 0 decides (and clears another config's checkpoints), the others follow
        resume = broadcast_object(
            prepare_checkpoints(ckpt_dir, chash, log=log, notes=notes) if is_rank_zero() else None
        )
    else:
        resume = prepare_checkpoints(ckpt_dir, chash, log=log, notes=notes)
    if resume is None:
        log(f"finetune: training from scratch (config {chash})")
    t0 = time.perf_counter()
    with rank_zero_first():  # rank 0 builds and saves the tiny backbone, the others then load it
        backbone, tok, bdir, bspec = prepare_backbone(
            params, params.data, layout.history_steps, layout.future_steps, layout.dt, digest, log=log
        )
    t_backbone = time.perf_counter() - t0
    args = (backbone, params.backbone.image_size, layout.history_steps, layout.future_steps)
    train_rows = read_rows(params.data, "train", params.train.max_train_frames)
    val_rows = read_rows(params.data, "val", params.train.max_val_frames)
    train_enc, val_enc = encode_rows(train_rows, *args), encode_rows(val_rows, *args)
    del train_rows
    codebook = None
    if policy(params.variant).action_vocabulary:  # K-Disk on the train split's local motions
        from lapla.vla.ar_tokens import fit_vocabulary, vocabulary_ade

        codebook = fit_vocabulary(
            train_enc, params.kdisk_size, seed, params.kdisk_corpus, str(Path(params.data) / "trajectories"), layout
        )
        log(
            f"finetune: ar_tokens vocabulary: {len(codebook)} K-Disk tokens fitted on the {params.kdisk_corpus} "
            f"corpus; reconstruction ADE on val {vocabulary_ade(codebook, val_enc):.3f} m"
        )
    model, module = build_module(
        params, layout, backbone, tok, prior, train_enc.visual_ids.shape[1], seed, config, codebook=codebook
    )
    counts = model.parameter_counts()
    log(
        f"finetune: {params.variant}: backbone {counts['backbone']:,} parameters (tune: {params.tune}), trainable "
        f"{counts['trainable']:,} (LoRA {counts['lora']:,}); sequence {model.seq.to_dict()}"
    )
    dm = VLADataModule(train_enc, val_enc, tok, params, seed)
    ckpt = LastCheckpoint(ckpt_dir / LAST)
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
        callbacks=[ckpt, *callbacks],
        deterministic=params.train.deterministic,
        check_val_every_n_epoch=params.train.val_every_epochs,
        num_sanity_val_steps=0,
        enable_model_summary=False,
        enable_progress_bar=False,
        log_every_n_steps=5,
        default_root_dir=str(ckpt_dir),
        enable_checkpointing=False,
        use_distributed_sampler=False,
    )  # VLADataModule shards the epoch (EpochSampler)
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
    dm_blank = type(dm)(dm.train_enc, blank, dm.tok, params, dm.seed)
    res_b, pred_b = evaluate(model, dm_blank.val_dataloader(), layout.dt)
    out = {f"val/{k}": v for k, v in res.items()}
    out.update({f"val_blank/{k}": v for k, v in res_b.items()})
    out["val_blank/plan_change_m"] = float(torch.linalg.norm(pred[..., :2] - pred_b[..., :2], dim=-1).mean())
    return out
