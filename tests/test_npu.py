"""lapla.distributed.npu with a mocked torch_npu: the Lightning accelerator, the DeepSpeed NPU
strategy (DS_ACCELERATOR=npu, HCCL), registration only when torch_npu imports, and the NPU memory
callback.

The mock does what ``import torch_npu`` does that matters here: it renames PyTorch's PrivateUse1
device to ``npu`` (so ``torch.device("npu", 1)`` exists) and installs a ``torch.npu`` module
(device count, set_device, memory statistics). Renaming is process-wide and permanent, so the
tests that need it run in one subprocess; the rest run here with ``torch.npu`` monkeypatched.
"""

from __future__ import annotations

import json
import subprocess
import sys
import types

import pytest
import torch
from conftest import venv_env

FAKE_TORCH_NPU = r'''
"""A stand-in for torch_npu: PrivateUse1 renamed to npu, and a torch.npu module with counters."""
import os, sys, types
import torch

torch.utils.rename_privateuse1_backend("npu")
npu = types.ModuleType("torch.npu")
npu.calls = []
npu._count = int(os.environ.get("FAKE_NPU_COUNT", "4"))
npu.is_available = lambda: npu._count > 0
npu.device_count = lambda: npu._count
npu.current_device = lambda: 0
npu.set_device = lambda d: npu.calls.append(("set_device", str(d)))
npu.empty_cache = lambda: npu.calls.append(("empty_cache",))
npu.memory_allocated = lambda device=None: 3 * 2**20
npu.max_memory_allocated = lambda device=None: 5 * 2**20
npu.memory_reserved = lambda device=None: 8 * 2**20
npu.max_memory_reserved = lambda device=None: 9 * 2**20
npu.memory_stats = lambda device=None: {"allocated_bytes.all.current": 3 * 2**20}


def _stub(name):  # DeepSpeed's NPU accelerator reads classes (Event, Stream, tensor types) at import
    if name[:1].isupper():
        return type(name, (), {})
    raise AttributeError(name)


npu.__getattr__ = _stub
torch.npu = npu
sys.modules["torch.npu"] = npu
__version__ = "2.13.0"
'''

CHECKS = r"""
import json, os, sys
import torch
import lightning as L
from lightning.pytorch.accelerators import AcceleratorRegistry
from lightning.pytorch.strategies import DeepSpeedStrategy, StrategyRegistry

from lapla.distributed.npu import DeepSpeedNPUStrategy, NPUAccelerator, npu_available
from lapla.config import validate_section
from lapla.vla.train import strategy_for, trainer_accelerator

out = {"available": npu_available(), "registered": "npu" in AcceleratorRegistry,
       "strategy_registered": "deepspeed_npu" in StrategyRegistry}
acc = NPUAccelerator()
out["parse"] = [acc.parse_devices(2), acc.parse_devices("1,3"), acc.parse_devices(-1)]
out["devices"] = [str(d) for d in acc.get_parallel_devices([0, 2])]
try:
    acc.parse_devices(5)
except ValueError as e:
    out["too_many"] = str(e)
acc.setup_device(torch.device("npu", 1))
out["set_device"] = torch.npu.calls[-1]
try:
    acc.setup_device(torch.device("cpu"))
except ValueError as e:
    out["cpu_device"] = str(e)

# the Trainer takes accelerator="npu" from the registry, and lapla's instance
trainer = L.Trainer(accelerator="npu", devices=2, strategy="ddp", logger=False, enable_progress_bar=False)
out["trainer"] = [type(trainer.accelerator).__name__, [str(d) for d in trainer.strategy.parallel_devices]]

params = validate_section("vla", {"strategy": "deepspeed", "zero_stage": 2})
s = strategy_for(params, "npu")
out["ds_strategy"] = [type(s).__name__, s.process_group_backend, s.config["zero_optimization"]["stage"],
                      os.environ["DS_ACCELERATOR"]]
from deepspeed.accelerator import get_accelerator
out["ds_accelerator"] = [get_accelerator().device_name(), get_accelerator().communication_backend_name()]
trainer = L.Trainer(accelerator=trainer_accelerator("npu"), devices=1, strategy=s, logger=False,
                    enable_progress_bar=False)
out["ds_trainer"] = [type(trainer.accelerator).__name__, str(trainer.strategy.root_device)]
# the stock strategy refuses the NPU accelerator; lapla's refuses the CPU one
stock = DeepSpeedStrategy(stage=2, accelerator=NPUAccelerator(), parallel_devices=[torch.device("npu", 0)])
try:
    stock.setup_environment()
except RuntimeError as e:
    out["stock_refuses"] = str(e)
from lightning.pytorch.accelerators import CPUAccelerator
mine = DeepSpeedNPUStrategy(stage=2, accelerator=CPUAccelerator(), parallel_devices=[torch.device("cpu")])
try:
    mine.setup_environment()
except RuntimeError as e:
    out["npu_strategy_refuses_cpu"] = str(e)
ddp = strategy_for(validate_section("vla", {"strategy": "ddp"}), "npu")
out["ddp_backend"] = ddp.process_group_backend
from lapla.distributed.npu import mixed_precision_plugins
p, plugins = mixed_precision_plugins("bf16-mixed", ddp)
out["amp"] = [p, [type(x).__name__ for x in plugins], [x.device for x in plugins]]
print("RESULT " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def with_mock(tmp_path_factory):
    root = tmp_path_factory.mktemp("fake_npu")
    (root / "torch_npu").mkdir()
    (root / "torch_npu" / "__init__.py").write_text(FAKE_TORCH_NPU)
    (root / "checks.py").write_text(CHECKS)
    env = venv_env(PYTHONPATH=str(root), OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore", FAKE_NPU_COUNT="4")
    env.pop("DS_ACCELERATOR", None)
    proc = subprocess.run(
        [sys.executable, str(root / "checks.py")], cwd=root, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-5000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def test_accelerator_with_mocked_torch_npu(with_mock):
    r = with_mock
    assert r["available"] and r["registered"] and r["strategy_registered"]
    assert r["parse"] == [[0, 1], [1, 3], [0, 1, 2, 3]]
    assert r["devices"] == ["npu:0", "npu:2"]
    assert "this machine has 4 visible NPUs" in r["too_many"]
    assert r["set_device"] == ["set_device", "npu:1"] and "expected an npu device" in r["cpu_device"]
    assert r["trainer"] == ["NPUAccelerator", ["npu:0", "npu:1"]]
    assert r["ddp_backend"] == "hccl"  # strategy_for's DDP (a bare strategy="ddp" would pick gloo off CUDA)
    assert r["amp"] == [None, ["MixedPrecision"], ["npu"]]  # autocast on the NPU, not "cuda"


def test_deepspeed_npu_strategy_with_mocked_torch_npu(with_mock):
    r = with_mock
    assert r["ds_strategy"] == ["DeepSpeedNPUStrategy", "hccl", 2, "npu"]  # DS_ACCELERATOR set explicitly
    assert r["ds_accelerator"] == ["npu", "hccl"]  # DeepSpeed's own NPU accelerator
    assert r["ds_trainer"] == ["NPUAccelerator", "npu:0"]
    assert "only supported on CUDA GPUs" in r["stock_refuses"]
    assert "runs on NPUAccelerator, not CPUAccelerator" in r["npu_strategy_refuses_cpu"]


def test_not_registered_without_torch_npu():
    from lightning.pytorch.accelerators import AcceleratorRegistry

    from lapla.distributed import npu

    if "torch_npu" in sys.modules:
        pytest.skip("a real torch_npu is installed")
    assert npu.register_npu() is False and not npu.npu_available()
    assert "npu" not in AcceleratorRegistry
    assert npu.NPUMemoryMonitor.stats() == {}  # no torch.npu: nothing to log


def _fake_npu_module():
    m = types.SimpleNamespace(is_available=lambda: True, device_count=lambda: 1)
    m.memory_allocated = lambda device=None: 3 * 2**20
    m.max_memory_allocated = lambda device=None: 5 * 2**20
    m.memory_reserved = lambda device=None: 8 * 2**20
    m.max_memory_reserved = lambda device=None: 9 * 2**20
    return m


def test_memory_monitor_logs_npu_memory(monkeypatch):
    """The callback logs torch.npu's memory counters through the trainer's logger (a CPU run here)."""
    import lightning as L
    from lightning.pytorch.loggers import Logger
    from torch.utils.data import DataLoader, TensorDataset

    from lapla.distributed.npu import NPUMemoryMonitor

    monkeypatch.setattr(torch, "npu", _fake_npu_module(), raising=False)

    class Capture(Logger):
        def __init__(self):
            super().__init__()
            self.rows = []

        name, version = "capture", "0"

        def log_metrics(self, metrics, step=None):
            self.rows.append((step, dict(metrics)))

        def log_hyperparams(self, *args, **kwargs):
            pass

    class Tiny(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(2, 1)

        def training_step(self, batch, batch_idx):
            return self.lin(batch[0]).pow(2).mean()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    logger = Capture()
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=4,
        logger=logger,
        callbacks=[NPUMemoryMonitor(2)],
        enable_progress_bar=False,
        enable_checkpointing=False,
        enable_model_summary=False,
    )
    trainer.fit(Tiny(), DataLoader(TensorDataset(torch.randn(8, 2)), batch_size=2))
    npu_rows = [(s, m) for s, m in logger.rows if any(k.startswith("npu/") for k in m)]
    assert [s for s, _ in npu_rows] == [2, 4]
    assert npu_rows[0][1] == {
        "npu/0/memory_allocated_mb": 3.0,
        "npu/0/max_memory_allocated_mb": 5.0,
        "npu/0/memory_reserved_mb": 8.0,
        "npu/0/max_memory_reserved_mb": 9.0,
    }
