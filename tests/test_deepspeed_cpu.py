"""lapla.distributed.DeepSpeedCPUStrategy: DeepSpeed ZeRO-2/3 on 2 CPU processes over gloo.

The same seeded 2-layer MLP regression is trained for a few steps with DDP (gloo) and with the
ZeRO strategies, each on 2 processes started by ``torch.distributed.run``, same global batch:
the per-step losses of every rank and the final weights must match, and so must 2 more steps
after a resume from the strategy's one-file checkpoint. DeepSpeed's shared-memory
comm op is never built (it would cost 40-80 s at the first ``init_distributed``): the runs get
an empty ``TORCH_EXTENSIONS_DIR`` that must stay empty.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

STEPS, PER_RANK, WORLD = 6, 4, 2

WORKER = r"""
import contextlib, json, os, sys
import torch
import lightning as L
from lightning.pytorch.strategies import DDPStrategy
from torch.utils.data import DataLoader, TensorDataset

torch.set_num_threads(1)
STEPS, PER_RANK, WORLD = (int(v) for v in os.environ["WORKER_SHAPE"].split(","))
out = sys.argv[1]


class MLP(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))

    def training_step(self, batch, batch_idx):
        x, y = batch
        return torch.nn.functional.mse_loss(self.net(x), y)

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=1e-2)


class Record(L.Callback):
    def __init__(self):
        self.losses = []

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        self.losses.append(float(outputs["loss"]))


def make_strategy(mode):
    if mode == "ddp":
        return DDPStrategy(process_group_backend="gloo")
    from lapla.distributed import DeepSpeedCPUStrategy
    return DeepSpeedCPUStrategy(stage=int(mode[-1]))


def fit(mode, model, loader, steps, ckpt_path=None):
    rec = Record()
    trainer = L.Trainer(accelerator="cpu", devices=WORLD, strategy=make_strategy(mode), max_steps=steps,
                        logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, deterministic=True, callbacks=[rec])
    trainer.fit(model, loader, ckpt_path=ckpt_path)
    return trainer, rec.losses


def run(mode):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(STEPS * PER_RANK * WORLD, 8, generator=g)
    y = x[:, :1] - 0.5 * x[:, 1:2] ** 2 + 0.1 * torch.randn(len(x), 1, generator=g)
    loader = DataLoader(TensorDataset(x, y), batch_size=PER_RANK)  # + DistributedSampler: the rank's half
    L.seed_everything(0, verbose=False)
    model = MLP()
    init = {k: v.detach().clone() for k, v in model.state_dict().items()}
    trainer, losses = fit(mode, model, loader, STEPS)
    info = {"losses": losses, "world_size": trainer.world_size, "global_step": trainer.global_step}
    gather = contextlib.nullcontext()
    if mode != "ddp":
        import deepspeed
        engine = trainer.strategy.deepspeed_engine
        info.update(optimizer=type(engine.optimizer).__name__, zero_stage=engine.zero_optimization_stage(),
                    accelerator=deepspeed.accelerator.get_accelerator().device_name(),
                    backend=torch.distributed.get_backend(),
                    shm_op=getattr(deepspeed.comm.comm.cdb, "shm_comm_op", None) is not None)
        gather = deepspeed.zero.GatheredParameters(list(model.parameters()), enabled=mode == "zero3")
    with gather:
        final = {k: v.detach().clone() for k, v in model.state_dict().items()}
    # resume: a fresh model continues from the strategy's one-file checkpoint for 2 more steps
    ckpt = os.path.join(out, mode + ".ckpt")
    trainer.save_checkpoint(ckpt)
    L.seed_everything(1, verbose=False)
    more = DataLoader(TensorDataset(torch.cat([x, x]), torch.cat([y, y])), batch_size=PER_RANK)
    trainer, info["resumed_losses"] = fit(mode, MLP(), more, STEPS + 2, ckpt_path=ckpt)
    info["checkpoint_is_file"] = os.path.isfile(ckpt)
    rank = trainer.global_rank
    if rank == 0:
        torch.save({"init": init, "final": final}, os.path.join(out, mode + "_weights.pt"))
    with open(os.path.join(out, f"{mode}_rank{rank}.json"), "w") as f:
        json.dump(info, f)


for mode in sys.argv[2:]:  # several DeepSpeed modes share one launch: imports cost more than training
    run(mode)
# Every result is on disk. Leave without the interpreter's teardown: gloo's and DeepSpeed's C++
# threads, destroyed unjoined at exit, abort the process now and then ("terminate called without
# an active exception", SIGABRT) after a run that succeeded.
if torch.distributed.is_initialized():
    torch.distributed.destroy_process_group()
sys.stdout.flush(); sys.stderr.flush()
os._exit(0)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(root: Path, *modes: str) -> dict:
    """Train each of ``modes`` (ddp | zero2 | zero3) on 2 CPU processes, one ``torch.distributed.run``
    launch for all; per mode: the per-rank infos and rank 0's weights."""
    import torch

    script = root / "worker.py"
    script.write_text(WORKER)
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "TORCH_EXTENSIONS_DIR": str(root / "torch_extensions"),
        "WORKER_SHAPE": f"{STEPS},{PER_RANK},{WORLD}",
        "MLFLOW_DISABLE_TELEMETRY": "true",
        "PYTHONWARNINGS": "ignore",
    }
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes=1",
        f"--nproc_per_node={WORLD}",
        "--master_addr=127.0.0.1",
        f"--master_port={_free_port()}",
        str(script),
        str(root),
        *modes,
    ]
    proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{modes} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return {
        mode: {
            "ranks": [json.loads((root / f"{mode}_rank{r}.json").read_text()) for r in range(WORLD)],
            "weights": torch.load(root / f"{mode}_weights.pt", weights_only=True),
        }
        for mode in modes
    }


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """DDP, ZeRO-2 and ZeRO-3 one after the other in one launch (on first use): each worker's
    imports (torch, Lightning, DeepSpeed) cost more than its three trainings. DDP goes first, so it
    runs before DeepSpeed has touched the process group."""
    root = tmp_path_factory.mktemp("deepspeed_cpu")
    cache: dict[str, dict] = {}

    def get(mode: str) -> dict:
        if not cache:
            cache.update(_torchrun(root, "ddp", "zero2", "zero3"))
        return cache[mode]

    get.extensions = [root / "torch_extensions"]
    return get


def _assert_matches_ddp(ddp: dict, ds: dict, stage: int) -> float:
    import torch

    worst = 0.0
    for r in range(WORLD):
        a, b = ddp["ranks"][r], ds["ranks"][r]
        assert b["world_size"] == a["world_size"] == WORLD
        assert b["global_step"] == a["global_step"] == STEPS
        assert b["zero_stage"] == stage
        assert b["optimizer"] == ("DeepSpeedZeroOptimizer" if stage == 2 else "DeepSpeedZeroOptimizer_Stage3")
        assert b["accelerator"] == "cpu" and b["backend"] == "gloo" and not b["shm_op"]
        assert len(a["losses"]) == len(b["losses"]) == STEPS
        diff = max(abs(x - y) for x, y in zip(a["losses"], b["losses"]))
        worst = max(worst, diff)
        assert diff < 1e-5, (r, a["losses"], b["losses"])
        # resumed from a one-file checkpoint (module, ZeRO optimizer partitions): 2 more steps like DDP's
        assert b["checkpoint_is_file"] and len(b["resumed_losses"]) == len(a["resumed_losses"]) == 2
        diff = max(abs(x - y) for x, y in zip(a["resumed_losses"], b["resumed_losses"]))
        worst = max(worst, diff)
        assert diff < 1e-5, (r, a["resumed_losses"], b["resumed_losses"])
    wa, wb = ddp["weights"], ds["weights"]
    assert wa["init"].keys() == wb["final"].keys()
    for k in wa["final"]:
        torch.testing.assert_close(wb["init"][k], wa["init"][k], rtol=0, atol=0)  # same seed, same start
        assert (wa["final"][k] - wa["init"][k]).abs().max() > 1e-3, f"{k} did not train"
        torch.testing.assert_close(wb["final"][k], wa["final"][k], rtol=1e-5, atol=1e-6)
    print(
        f"max |w(DDP) - w(ZeRO-{stage})| after {STEPS} steps: "
        f"{max(float((wa['final'][k] - wb['final'][k]).abs().max()) for k in wa['final']):.3g}"
    )
    return worst


def test_zero2_matches_ddp(runs):
    diff = _assert_matches_ddp(runs("ddp"), runs("zero2"), stage=2)
    print(f"max |loss(DDP) - loss(ZeRO-2)| over {WORLD} ranks x {STEPS}+2 steps: {diff:.3g}")
    assert not any(f for d in runs.extensions for f in d.glob("*")), "DeepSpeed built an op (shm comm?)"


def test_zero3_matches_ddp(runs):
    diff = _assert_matches_ddp(runs("ddp"), runs("zero3"), stage=3)
    print(f"max |loss(DDP) - loss(ZeRO-3)| over {WORLD} ranks x {STEPS}+2 steps: {diff:.3g}")
    assert not any(f for d in runs.extensions for f in d.glob("*")), "DeepSpeed built an op (shm comm?)"


# ------------------------------------------------------------------ in-process unit tests


def test_strategy_constructs_on_cpu_and_stock_refuses(monkeypatch):
    monkeypatch.setenv("DS_ACCELERATOR", "cpu")  # before deepspeed is imported (the strategy sets it too)
    import lightning as L
    import torch
    from lightning.pytorch.accelerators import CPUAccelerator
    from lightning.pytorch.strategies import DeepSpeedStrategy

    from lapla.distributed import DeepSpeedCPUStrategy

    strategy = DeepSpeedCPUStrategy(stage=3)
    assert os.environ["DS_ACCELERATOR"] == "cpu"
    from deepspeed.accelerator import get_accelerator

    assert get_accelerator().device_name() == "cpu" and get_accelerator().communication_backend_name() == "gloo"
    assert strategy.config["zero_optimization"]["stage"] == 3 and strategy.zero_stage_3
    assert strategy.process_group_backend == "gloo"
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        strategy=strategy,
        logger=False,
        max_steps=1,
        enable_checkpointing=False,
        enable_progress_bar=False,
    )
    assert trainer.strategy is strategy and isinstance(strategy.accelerator, CPUAccelerator)
    assert strategy.root_device == torch.device("cpu")

    # Lightning's own strategy refuses the CPU accelerator before any distributed setup ...
    stock = DeepSpeedStrategy(stage=2, accelerator=CPUAccelerator(), parallel_devices=[torch.device("cpu")])
    with pytest.raises(RuntimeError, match="only supported on CUDA GPUs"):
        stock.setup_environment()
    # ... and would hand deepspeed.initialize device_rank=None (a CPU device has no index)
    assert stock.root_device.index is None

    with pytest.raises(ValueError, match="stage 2 or 3"):
        DeepSpeedCPUStrategy(stage=1)


def test_strategy_for_deepspeed():
    from lightning.pytorch.strategies import DeepSpeedStrategy

    from lapla.config import ParamsError, validate_section
    from lapla.distributed import DeepSpeedCPUStrategy
    from lapla.vla.train import strategy_for

    params = validate_section("vla", {"strategy": "deepspeed"})
    assert params.zero_stage == 2
    s = strategy_for(params)
    assert isinstance(s, DeepSpeedCPUStrategy) and s.config["zero_optimization"]["stage"] == 2
    s = strategy_for(validate_section("vla", {"strategy": "deepspeed", "zero_stage": 3}))
    assert isinstance(s, DeepSpeedCPUStrategy) and s.zero_stage_3
    s = strategy_for(validate_section("vla", {"strategy": "deepspeed", "zero_stage": 3}), accelerator="cuda")
    assert type(s) is DeepSpeedStrategy and s.zero_stage_3
    with pytest.raises(ParamsError, match="zero_stage"):
        validate_section("vla", {"strategy": "deepspeed", "zero_stage": 1})


# ------------------------------------------------------------------ the finetune path, 1 CPU process


@pytest.fixture
def one_process_group(monkeypatch):
    """Leave no process group nor rendezvous variables behind (DeepSpeed inits one in this process)."""
    for var in ("MASTER_ADDR", "MASTER_PORT", "RANK", "WORLD_SIZE", "LOCAL_RANK", "DS_ACCELERATOR"):
        monkeypatch.setenv(var, "unset")
        monkeypatch.delenv(var)
    yield
    from lapla.distributed.deepspeed_cpu import forget_process_groups

    forget_process_groups()


def test_finetune_deepspeed_one_process(tmp_path, one_process_group):
    """fit_vla with vla.strategy=deepspeed (ZeRO-2, 1 CPU process) trains step for step like
    vla.strategy=ddp, writes a one-file last.ckpt of the trained tensors only, and a run killed
    mid-epoch then resumed from it ends where the same kill + resume under DDP ends.

    (Resume under either strategy does not reproduce the *uninterrupted* run exactly, as it does
    with strategy=auto: that gap is the same for DDP and DeepSpeed, so it is not DeepSpeed's.)"""
    import lightning as L
    import torch
    from conftest import FrameFactory
    from test_vla_common import vla_params, write_dataset, write_prior

    from lapla.data.schema import Layout
    from lapla.distributed import DeepSpeedCPUStrategy
    from lapla.vla.train import LAST, fit_vla

    layout = Layout(
        cameras=("CAM_A", "CAM_B"),
        history_frames=1,
        history_steps=4,
        future_steps=6,
        dt=0.5,
        image_width=16,
        image_height=16,
    )
    data, prior = write_dataset(tmp_path / "data", FrameFactory(layout)), write_prior(tmp_path)
    steps = 4  # 8 train frames, batch 4: 2 steps an epoch

    class Record(L.Callback):
        def __init__(self, kill_at=None):
            self.kill_at, self.losses, self.strategy = kill_at, [], None

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            self.strategy = trainer.strategy
            if trainer.global_step == self.kill_at:
                raise RuntimeError("simulated kill")

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.losses.append(float(outputs["loss"] if isinstance(outputs, dict) else outputs))

    def fit(strategy, rec):
        params = vla_params(tmp_path / strategy, data, strategy=strategy, train={"steps": steps})
        messages = []
        return fit_vla(params, layout, str(prior), 0, callbacks=[rec], log=messages.append), params, messages

    runs = {}
    for strategy in ("deepspeed", "ddp"):
        killed = Record(kill_at=3)
        with pytest.raises(RuntimeError, match="simulated kill"):
            fit(strategy, killed)
        resumed = Record()
        result, params, messages = fit(strategy, resumed)
        assert any("resuming from" in m for m in messages), messages
        assert result.resumed and result.global_step == steps
        runs[strategy] = (killed, resumed, result, params)

    ds_killed, ds_resumed, ds, ds_params = runs["deepspeed"]
    assert isinstance(ds_killed.strategy, DeepSpeedCPUStrategy) and ds_killed.strategy.world_size == 1
    assert ds_killed.strategy.deepspeed_engine.zero_optimization_stage() == 2
    import importlib

    path = f"{ds_params.checkpoints}/{LAST}"
    unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(path)
    assert all(g.startswith("deepspeed.") for g in unsafe), unsafe  # only DeepSpeed's own objects
    allowed = [getattr(importlib.import_module(m), n) for m, n in (g.rsplit(".", 1) for g in unsafe)]
    with torch.serialization.safe_globals(allowed):  # allow-listed by name, then a weights-only load
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    assert set(ckpt["state_dict"]) == {f"model.{n}" for n in ds.model.trainable_names()}
    assert ckpt["lapla_config_hash"] == ds.config_hash and ckpt["global_step"] == steps
    (opt,) = ckpt["optimizer_states"]
    assert len(opt["zero_partitions"]) == 1

    ddp_killed, ddp_resumed, ddp, _ = runs["ddp"]
    assert len(ds_killed.losses) == len(ddp_killed.losses) == 3 and len(ds_resumed.losses) == steps - 2
    for a, b in ((ds_killed, ddp_killed), (ds_resumed, ddp_resumed)):
        assert max(abs(x - y) for x, y in zip(a.losses, b.losses)) < 1e-5, (a.losses, b.losses)
    sa, sb = ds.model.trainable_state_dict(), ddp.model.trainable_state_dict()
    assert set(sa) == set(sb)
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=1e-5, atol=1e-6, msg=k)
