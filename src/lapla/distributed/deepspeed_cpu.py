"""DeepSpeed ZeRO-2/3 on CPU over gloo, as a Lightning strategy.

Lightning's :class:`~lightning.pytorch.strategies.DeepSpeedStrategy` refuses any accelerator but
CUDA (``setup_environment``), checks that device indices equal local ranks (CPU devices have no
index) and hands ``deepspeed.initialize`` ``device_rank=root_device.index``, which is ``None`` on
CPU (DeepSpeed then fails on ``None >= 0``). :class:`DeepSpeedCPUStrategy` overrides those three
places (and, by default, writes one-file checkpoints, see the class), so ZeRO's gradient and
optimizer-state (stage 2) and parameter (stage 3) partitioning run as on GPUs, with gloo
collectives between CPU processes. It exists so that CI (no GPU) exercises the DeepSpeed code
path; on CUDA use the stock strategy.

Two DeepSpeed process-wide settings are made before DeepSpeed is first imported:

* ``DS_ACCELERATOR=cpu``: DeepSpeed's accelerator auto-detection tries XPU, NPU, SDAA, MPS before
  CUDA/CPU, importing their extensions on the way; the variable pins the CPU accelerator.
* the ``deepspeed_shm_comm`` op is marked incompatible (:func:`disable_shm_comm`). DeepSpeed's
  torch backend otherwise JIT-compiles this C++ shared-memory op at the first
  ``deepspeed.init_distributed`` (40-80 s on a fresh machine). There is no environment variable to
  skip it at run time (``DS_BUILD_SHM_COMM`` only acts at ``pip install`` time); ``build_shm_op``
  returns ``None`` when ``deepspeed.ops.__compatible_ops__["deepspeed_shm_comm"]`` is false, and
  the op is only used by ``inference_all_reduce`` (tensor-parallel inference), never by ZeRO
  training, so switching it off changes no training result.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

import torch
from lightning.fabric.utilities.seed import reset_seed
from lightning.pytorch.accelerators import CPUAccelerator
from lightning.pytorch.strategies import DeepSpeedStrategy
from lightning.pytorch.strategies.ddp import DDPStrategy

SHM_OP = "deepspeed_shm_comm"


def pin_accelerator(name: str, strategy: str) -> None:
    """Pin DeepSpeed's accelerator to ``name`` (cpu, npu, ...); call before ``import deepspeed``.

    If DeepSpeed was already imported and resolved another accelerator, raise: its modules cache
    the accelerator at import time, so switching afterwards is not safe."""
    os.environ["DS_ACCELERATOR"] = name
    if "deepspeed" in sys.modules:
        from deepspeed.accelerator import real_accelerator

        current = real_accelerator.ds_accelerator
        if current is not None and current.device_name() != name:
            raise RuntimeError(
                f"deepspeed was imported with the {current.device_name()!r} accelerator before "
                f"{strategy} was built; set DS_ACCELERATOR={name} before importing deepspeed"
            )


def use_cpu_accelerator() -> None:
    """Pin DeepSpeed's accelerator to CPU (see :func:`pin_accelerator`)."""
    pin_accelerator("cpu", "DeepSpeedCPUStrategy")


def deepspeed_globals_allowed(checkpoint_path):
    """A context in which a weights-only ``torch.load`` of ``checkpoint_path`` also accepts the
    DeepSpeed objects a ZeRO partition holds (a loss scaler), allow-listed by name; a file naming
    any other global is refused (ValueError) before anything is unpickled."""
    import importlib

    unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(checkpoint_path)
    foreign = [g for g in unsafe if not g.startswith("deepspeed.")]
    if foreign:
        raise ValueError(f"{checkpoint_path}: refusing to load objects that are not DeepSpeed's: {foreign}")
    allowed = [getattr(importlib.import_module(m), n) for m, n in (g.rsplit(".", 1) for g in unsafe)]
    return torch.serialization.safe_globals(allowed)


def disable_shm_comm() -> None:
    """Keep DeepSpeed from JIT-building its CPU shared-memory comm op at ``init_distributed``."""
    import deepspeed.ops

    deepspeed.ops.__compatible_ops__[SHM_OP] = False  # one dict per process, edits persist


def forget_process_groups() -> None:
    """Destroy this process's default process group and the groups DeepSpeed caches at module level
    (its data-parallel and world groups), so a second DeepSpeed fit in the same process (a notebook,
    a test session) forms fresh ones instead of broadcasting over a destroyed group."""
    import torch.distributed as dist
    from deepspeed.utils import groups

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
    for name in (
        "_WORLD_GROUP",
        "_ZERO_PARAM_INTRA_PARALLEL_GROUP",
        "_DATA_PARALLEL_GROUP",
        "_MODEL_PARALLEL_GROUP",
        "_TENSOR_MODEL_PARALLEL_GROUP",
        "mpu",
    ):
        if hasattr(groups, name):
            setattr(groups, name, None)
    for name in (
        "_EXPERT_PARALLEL_GROUP",
        "_EXPERT_PARALLEL_GROUP_RANKS",
        "_EXPERT_DATA_PARALLEL_GROUP",
        "_EXPERT_DATA_PARALLEL_GROUP_RANKS",
        "_ALL_TO_ALL_GROUP",
    ):
        if isinstance(getattr(groups, name, None), dict):
            getattr(groups, name).clear()


class DeepSpeedCPUStrategy(DeepSpeedStrategy):
    """``DeepSpeedStrategy`` for ``Trainer(accelerator="cpu")``: ZeRO stage 2 or 3 over gloo.

    Takes DeepSpeedStrategy's arguments (``stage``, ``config``, ...). ``overlap_comm`` defaults to
    False here: on CPU there are no streams to overlap with, and DeepSpeed's overlapping path only
    adds buffer copies. ``skip_shm_comm=False`` lets DeepSpeed build its shared-memory op.

    ``single_file=True`` (the default) writes ordinary one-file Lightning checkpoints instead of
    DeepSpeed's checkpoint directory, so code that reads a ``.ckpt`` with ``torch.load`` (lapla's
    ``last.ckpt`` resume) works unchanged: ``state_dict`` is the full module state (gathered under
    ZeRO-3), and ``optimizer_states`` holds every rank's ZeRO optimizer partition
    (``{"zero_partitions": [rank 0, rank 1, ...]}``), restored on resume with the same world size.
    ``single_file=False`` keeps the stock DeepSpeed directory format."""

    strategy_name = "deepspeed_cpu"

    def __init__(
        self,
        *args: Any,
        stage: int = 2,
        overlap_comm: bool = False,
        skip_shm_comm: bool = True,
        single_file: bool = True,
        process_group_backend: str = "gloo",
        **kwargs: Any,
    ) -> None:
        if stage not in (2, 3):
            raise ValueError(f"DeepSpeedCPUStrategy supports ZeRO stage 2 or 3, not {stage}")
        use_cpu_accelerator()
        super().__init__(
            *args, stage=stage, overlap_comm=overlap_comm, process_group_backend=process_group_backend, **kwargs
        )
        self.skip_shm_comm = skip_shm_comm
        self.single_file = single_file

    # ---- environment: DeepSpeedStrategy.setup_environment would refuse a non-CUDA accelerator
    def setup_environment(self) -> None:
        if not isinstance(self.accelerator, CPUAccelerator):
            raise RuntimeError(
                f"{type(self).__name__} runs on the CPU accelerator, not "
                f"{type(self.accelerator).__name__}; use DeepSpeedStrategy on CUDA"
            )
        DDPStrategy.setup_environment(self)  # the accelerator's device setup, then setup_distributed()

    # ---- distributed: no device-index check (CPU devices have none), gloo process group
    def setup_distributed(self) -> None:
        reset_seed()
        self.set_world_ranks()
        if self.skip_shm_comm:
            disable_shm_comm()
        self._init_deepspeed_distributed()

    # ---- engine: the local rank (not root_device.index, None on CPU) as DeepSpeed's device rank
    def _setup_model_and_optimizer(self, model, optimizer, lr_scheduler=None):
        import deepspeed

        model_parameters = filter(lambda p: p.requires_grad, model.parameters())
        engine, ds_optimizer, _, _ = deepspeed.initialize(
            args=argparse.Namespace(device_rank=self.local_rank),
            config=self.config,
            model=model,
            model_parameters=model_parameters,
            optimizer=optimizer,
            lr_scheduler=lr_scheduler,
            dist_init_required=False,
        )
        return engine, ds_optimizer

    # ---- single-file checkpoints (single_file=True)
    def lightning_module_state_dict(self) -> dict[str, Any]:
        if not (self.single_file and self.zero_stage_3):
            return super().lightning_module_state_dict()
        import deepspeed

        module = self.lightning_module
        with deepspeed.zero.GatheredParameters(list(module.parameters()), modifier_rank=None):
            return {k: v.detach().clone() for k, v in module.state_dict().items()}

    def optimizer_state(self, optimizer) -> dict[str, Any]:
        if not self.single_file:
            return super().optimizer_state(optimizer)
        import torch.distributed as dist

        local = self.deepspeed_engine.optimizer.state_dict()
        if self.world_size == 1:
            return {"zero_partitions": [local]}
        parts: list = [None] * self.world_size
        dist.all_gather_object(parts, local)
        return {"zero_partitions": parts}

    def save_checkpoint(self, checkpoint: dict, filepath, storage_options: Any | None = None) -> None:
        if not self.single_file:
            return super().save_checkpoint(checkpoint, filepath, storage_options)
        filepath = self.broadcast(filepath)
        if self.is_global_zero:
            self.checkpoint_io.save_checkpoint(checkpoint, filepath, storage_options=storage_options)

    def load_checkpoint(self, checkpoint_path, weights_only: bool | None = None) -> dict[str, Any]:
        if not self.single_file:
            return super().load_checkpoint(checkpoint_path, weights_only)
        checkpoint_path = self.broadcast(checkpoint_path)
        with deepspeed_globals_allowed(checkpoint_path):
            return self.checkpoint_io.load_checkpoint(checkpoint_path, weights_only=True)

    @property
    def lightning_restore_optimizer(self) -> bool:
        return True if self.single_file else super().lightning_restore_optimizer

    def load_model_state_dict(self, checkpoint, strict: bool = True) -> None:
        if not self.single_file:
            return super().load_model_state_dict(checkpoint, strict)
        if self.zero_stage_3:  # gather each layer's partitions, load on rank 0, re-partition
            self._restore_zero_state(checkpoint, strict=strict)
        else:
            self.lightning_module.load_state_dict(checkpoint["state_dict"], strict=strict)

    def load_optimizer_state_dict(self, checkpoint) -> None:
        if not self.single_file:
            return super().load_optimizer_state_dict(checkpoint)
        engine = self.deepspeed_engine
        (state,) = checkpoint["optimizer_states"]
        if "zero_partitions" not in state:
            raise RuntimeError(
                "the checkpoint's optimizer state is not DeepSpeedCPUStrategy's (no "
                "'zero_partitions'): it was written by another strategy"
            )
        parts = state["zero_partitions"]
        if len(parts) != self.world_size:
            raise RuntimeError(
                f"the checkpoint holds {len(parts)} ZeRO partitions, this run has "
                f"{self.world_size} processes: resume with the same number"
            )
        engine.optimizer.load_state_dict(
            parts, load_optimizer_states=True, load_from_fp32_weights=engine.zero_load_from_fp32_weights()
        )
