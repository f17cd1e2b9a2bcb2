"""Ascend NPUs (torch_npu) in Lightning: an accelerator, a DeepSpeed strategy, a memory monitor.

Lightning has no NPU accelerator upstream; DeepSpeed supports NPUs natively (its ``npu``
accelerator, HCCL collectives). This module adds the small missing pieces:

* :class:`NPUAccelerator`: Lightning's accelerator interface over ``torch.npu`` (the module
  ``import torch_npu`` installs; it also renames PyTorch's PrivateUse1 device to ``npu``).
* :class:`DeepSpeedNPUStrategy`: Lightning's ``DeepSpeedStrategy`` on that accelerator over HCCL
  (the stock one refuses any accelerator but CUDA), with ``DS_ACCELERATOR=npu`` set explicitly
  before DeepSpeed is imported (DeepSpeed's auto-detection would find the NPU too, but only after
  probing XPU; the explicit value makes the choice the launcher's, never the import order's).
* :class:`NPUMemoryMonitor`: logs ``torch.npu`` memory statistics (MLflow's system metrics know
  no NPU) to the trainer's logger.

:func:`register_npu` registers ``accelerator="npu"`` and ``strategy="deepspeed_npu"`` in
Lightning's registries, only when ``torch_npu`` imports; it runs when this module is imported.
Nothing here imports ``torch_npu`` on a machine that lacks it.
"""

from __future__ import annotations

import importlib
from typing import Any

import torch
from lightning.pytorch.accelerators import Accelerator
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.strategies import DeepSpeedStrategy
from lightning.pytorch.strategies.ddp import DDPStrategy

MB = 2**20


def npu_available() -> bool:
    """``torch_npu`` imports and reports at least one NPU."""
    try:
        importlib.import_module("torch_npu")
    except ImportError:
        return False
    npu = getattr(torch, "npu", None)
    return bool(npu is not None and npu.is_available() and npu.device_count() > 0)


def _npu():
    npu = getattr(torch, "npu", None)
    if npu is None:
        importlib.import_module("torch_npu")  # installs torch.npu
        npu = torch.npu
    return npu


class NPUAccelerator(Accelerator):
    """Lightning accelerator for Ascend NPUs (``torch.npu`` from torch_npu)."""

    def setup_device(self, device: torch.device) -> None:
        if device.type != "npu":
            raise ValueError(f"NPUAccelerator got device {device}: expected an npu device")
        _npu().set_device(device)

    def get_device_stats(self, device) -> dict[str, Any]:
        return dict(_npu().memory_stats(device))

    def teardown(self) -> None:
        _npu().empty_cache()

    @staticmethod
    def parse_devices(devices: Any) -> list[int]:
        """``devices`` as NPU indices: an int n (the first n; -1 all), "0,1" / "2", or a list."""
        count = NPUAccelerator.auto_device_count()
        if isinstance(devices, str):
            devices = devices.strip()
            if devices in ("-1", "auto"):
                devices = -1
            elif "," in devices:
                devices = [int(d) for d in devices.split(",") if d.strip()]
            else:
                devices = int(devices)
        if isinstance(devices, int):
            if devices == -1:
                devices = count
            if devices < 1:
                raise ValueError(f"devices = {devices}: ask for at least one NPU")
            devices = list(range(devices))
        devices = [int(d) for d in devices]
        bad = [d for d in devices if not 0 <= d < count]
        if bad or len(set(devices)) != len(devices):
            raise ValueError(f"devices = {devices}: this machine has {count} visible NPUs (0..{count - 1})")
        return devices

    @staticmethod
    def get_parallel_devices(devices: Any) -> list[torch.device]:
        return [torch.device("npu", i) for i in devices]

    @staticmethod
    def auto_device_count() -> int:
        return int(_npu().device_count())

    @staticmethod
    def is_available() -> bool:
        return npu_available()

    @staticmethod
    def name() -> str:
        return "npu"

    @classmethod
    def register_accelerators(cls, accelerator_registry) -> None:
        accelerator_registry.register("npu", cls, description=cls.__name__)


def use_npu_accelerator() -> None:
    """Pin DeepSpeed's accelerator to the NPU (see ``deepspeed_cpu.pin_accelerator``)."""
    from lapla.distributed.deepspeed_cpu import pin_accelerator

    pin_accelerator("npu", "DeepSpeedNPUStrategy")


class DeepSpeedNPUStrategy(DeepSpeedStrategy):
    """Lightning's ``DeepSpeedStrategy`` (ZeRO-2/3) on :class:`NPUAccelerator`, over HCCL."""

    strategy_name = "deepspeed_npu"

    def __init__(self, *args: Any, process_group_backend: str = "hccl", **kwargs: Any) -> None:
        use_npu_accelerator()
        super().__init__(*args, process_group_backend=process_group_backend, **kwargs)

    def setup_environment(self) -> None:
        # DeepSpeedStrategy.setup_environment refuses any accelerator but CUDAAccelerator
        if not isinstance(self.accelerator, NPUAccelerator):
            raise RuntimeError(f"{type(self).__name__} runs on NPUAccelerator, not {type(self.accelerator).__name__}")
        DDPStrategy.setup_environment(self)

    @classmethod
    def register_strategies(cls, strategy_registry) -> None:
        strategy_registry.register(cls.strategy_name, cls, description=cls.__name__)


class NPUMemoryMonitor(Callback):
    """Every ``every_n_steps`` training steps, this rank's NPU memory (MB): allocated, peak
    allocated, reserved, peak reserved, logged as ``npu/<rank>/...`` through the trainer's logger
    (the MLflow run when MLFlowLogger is used). Does nothing when ``torch.npu`` is absent."""

    KEYS = ("memory_allocated", "max_memory_allocated", "memory_reserved", "max_memory_reserved")

    def __init__(self, every_n_steps: int = 10):
        self.every_n_steps = every_n_steps

    @staticmethod
    def stats(device=None) -> dict[str, float]:
        npu = getattr(torch, "npu", None)
        if npu is None or not npu.is_available():
            return {}
        return {f"{k}_mb": float(getattr(npu, k)(device)) / MB for k in NPUMemoryMonitor.KEYS if hasattr(npu, k)}

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if step % self.every_n_steps or trainer.logger is None:
            return
        device = trainer.strategy.root_device
        stats = self.stats(device if device.type == "npu" else None)
        if stats:
            rank = trainer.global_rank
            trainer.logger.log_metrics({f"npu/{rank}/{k}": v for k, v in stats.items()}, step=step)


def mixed_precision_plugins(precision: str, strategy) -> tuple[str | None, list]:
    """(precision, plugins) for ``Trainer`` on NPUs: Lightning's AMP plugin autocasts on "cuda" for
    any non-CPU accelerator, so NPU AMP gets its own ``MixedPrecision(..., device="npu")``.
    DeepSpeed handles precision itself."""
    if precision.endswith("-mixed") and not isinstance(strategy, DeepSpeedStrategy):
        from lightning.pytorch.plugins.precision import MixedPrecision

        return None, [MixedPrecision(precision, device="npu")]
    return precision, []


def register_npu() -> bool:
    """Register ``accelerator="npu"`` and ``strategy="deepspeed_npu"`` when torch_npu imports."""
    try:
        importlib.import_module("torch_npu")
    except ImportError:
        return False
    from lightning.pytorch.accelerators import AcceleratorRegistry
    from lightning.pytorch.strategies import StrategyRegistry

    if "npu" not in AcceleratorRegistry:
        NPUAccelerator.register_accelerators(AcceleratorRegistry)
    if DeepSpeedNPUStrategy.strategy_name not in StrategyRegistry:
        DeepSpeedNPUStrategy.register_strategies(StrategyRegistry)
    return True


register_npu()
