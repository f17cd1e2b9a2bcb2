"""The LightningModules of the VLA policies (L_vla = L_plan + lambda L_vqa; ar_tokens' cross-entropy)
and their validation metrics; :mod:`lapla.vla.train` runs them (fit, checkpoints, resume).

A checkpoint's ``state_dict`` holds the trained tensors only (:meth:`VLAModule.on_save_checkpoint`).
"""

from __future__ import annotations

import hashlib
import json
import math
import time

import lightning as L
import torch
import torch.nn.functional as F

from lapla.vla.heads import bon_loss, select, select_loss
from lapla.vla.sequence import IGNORE

HORIZONS = (1.0, 2.0, 3.0)


def config_hash(config: dict) -> str:
    """The hash a checkpoint carries of the run config it was trained with (resume only when it matches)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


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


# ---------------------------------------------------------------------- the stage's logic
