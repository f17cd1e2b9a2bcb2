"""scripts/gpu_smoke.sh without a GPU: the shell script parses, its --dry-run runs (the DeepSpeed
strategy it would use on CUDA, the mid preset's size and FLOPs), and the throughput code runs a
few steps of the tiny preset on CPU with the FLOPs count checked by hand."""

from __future__ import annotations

import importlib.util
import subprocess

import pytest
from conftest import REPO, venv_env

SCRIPT = REPO / "scripts" / "gpu_smoke.sh"


@pytest.fixture(scope="module")
def smoke():
    spec = importlib.util.spec_from_file_location("gpu_smoke", REPO / "scripts" / "gpu_smoke.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_shell_script_parses_and_dry_runs(smoke, tmp_path, monkeypatch):
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)
    # the shell part with a stand-in interpreter (echo): its arguments and the commands it prints
    proc = subprocess.run(
        ["bash", str(SCRIPT), "--dry-run", "--steps", "5", "out-x"],
        capture_output=True,
        text=True,
        env=venv_env(PYTHON="/bin/echo"),
        timeout=60,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[0] == "scripts/gpu_smoke.py plan"
    assert lines[-1] == (
        "would run: /bin/echo scripts/gpu_smoke.py throughput --device cuda --preset mid --steps 5 --out out-x"
    )
    assert not (REPO / "out-x").exists()
    # the Python part of --dry-run: the DeepSpeed strategy on CUDA and the mid preset, no device
    monkeypatch.setenv("DS_ACCELERATOR", "cpu")  # restored after the test (plan() only sets a default)
    plan = smoke.plan()
    assert plan["finetune_strategy"] == "DeepSpeedStrategy" and plan["zero_stage"] == 2
    assert 1.1e9 < plan["mid_parameters"] < 1.4e9


def test_peak_table(smoke, monkeypatch):
    monkeypatch.delenv("PEAK_TFLOPS", raising=False)
    assert smoke.peak_tflops("NVIDIA H100 80GB HBM3") == 989.0
    assert smoke.peak_tflops("NVIDIA H100 PCIe") == 756.0
    assert smoke.peak_tflops("NVIDIA A100-SXM4-80GB") == 312.0
    assert smoke.peak_tflops("Some Future GPU") is None
    monkeypatch.setenv("PEAK_TFLOPS", "123")
    assert smoke.peak_tflops("Some Future GPU") == 123.0


def test_throughput_runs_on_cpu(smoke, tmp_path):
    r = smoke.throughput(tmp_path, "cpu", "tiny", steps=2, warmup=1)
    assert r["ok"] and r["tokens_per_s"] > 0 and r["mfu"] is None
    p = smoke.PRESETS["tiny"]
    h, f, L, v, kv = p["hidden_size"], p["intermediate_size"], p["num_hidden_layers"], p["vocab_size"], 2
    head_dim = h // p["num_attention_heads"]
    # per layer: q, o (h x h), k, v (h x kv*head_dim), gate/up/down (h x f), two RMSNorm weights
    layer = 2 * h * h + 2 * h * kv * head_dim + 3 * h * f + 2 * h
    n = L * layer + v * h  # + the LM head
    assert r["model_flops_per_token"] == 4 * n + 8 * L * p["seq"] * h
    assert r["parameters_trained"] == 16 * L * (2 * (h + h) + 2 * (h + kv * head_dim))  # LoRA r = 16


@pytest.fixture
def one_process_group(monkeypatch):
    """DeepSpeed forms a process group in this process: no rendezvous variables or group left behind."""
    for var in ("MASTER_ADDR", "MASTER_PORT", "RANK", "WORLD_SIZE", "LOCAL_RANK", "NODE_RANK", "LAPLA_LAUNCHER"):
        monkeypatch.setenv(var, "unset")
        monkeypatch.delenv(var)
    monkeypatch.setenv("DS_ACCELERATOR", "cpu")
    yield
    from lapla.distributed.deepspeed_cpu import forget_process_groups

    forget_process_groups()


def test_finetune_deepspeed_bf16_on_cpu(smoke, tmp_path, one_process_group):
    """The smoke fine-tune's code path on CPU: DeepSpeed ZeRO-2 in bf16-true through fit_vla, then
    the stage's evaluation on the float32 model."""
    r = smoke.finetune(tmp_path, "cpu", steps=2)
    assert r["ok"], r
    assert r["strategy"] == "DeepSpeedCPUStrategy" and r["zero_stage"] == 2 and r["bf16"]
    assert r["model_dtype_after"] == "torch.float32"
    assert {"val/l2_3s", "val_blank/l2_3s", "val_blank/plan_change_m"} <= set(r["camera_check"])
