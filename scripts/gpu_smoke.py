"""The GPU smoke checks behind scripts/gpu_smoke.sh.

    python scripts/gpu_smoke.py finetune   --out DIR [--device cuda]     tiny fine-tune, DeepSpeed ZeRO-2
    python scripts/gpu_smoke.py throughput --out DIR [--device cuda] [--preset mid] [--steps 20]
    python scripts/gpu_smoke.py plan                                    what would run (no device)

``finetune`` trains the tiny LaPla VLA (the test suite's synthetic frames and tiny frozen prior) for
a few steps with ``vla.strategy: deepspeed`` and ``vla.train.precision: bf16-true`` on the device,
through ``fit_vla`` as the stage does, then runs the stage's evaluation (``camera_check``), and
checks that the DeepSpeed engine ran (ZeRO stage, bf16, finite losses, the step count); it reports
the peak device memory.

``throughput`` times training steps of a mid-size Emu3 language model (the ``mid`` preset: 1.2 B
parameters, 2,048 tokens a sequence) with LaPla's recipe: frozen bf16 backbone, LoRA on the
attention projections, AdamW on the adapters. It reports tokens/s and model FLOPs utilisation:
model FLOPs a token = 4 N + 8 L s h (forward 2 N + 4 L s h; backward through the frozen weights
only for activation gradients, another forward's worth; LoRA's own weight gradients are
negligible), where N counts the non-embedding parameters, L layers, s the sequence length, h the
width; MFU = tokens/s x FLOPs a token / the device's peak dense bf16 FLOP/s (a table of common
devices; ``PEAK_TFLOPS`` overrides).

Each command writes ``<out>/<command>.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PRESETS = {  # Emu3 text-model shapes (a Llama-style decoder)
    "tiny": {
        "hidden_size": 64,
        "intermediate_size": 128,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "vocab_size": 512,
        "seq": 64,
        "batch": 2,
    },
    "mid": {
        "hidden_size": 2048,
        "intermediate_size": 5632,
        "num_hidden_layers": 24,
        "num_attention_heads": 16,
        "num_key_value_heads": 4,
        "vocab_size": 32768,
        "seq": 2048,
        "batch": 4,
    },
}
PEAK_BF16_TFLOPS = {
    "H200": 989.0,
    "H100 SXM": 989.0,
    "H100 80GB HBM3": 989.0,
    "H100 NVL": 835.0,
    "H100 PCIe": 756.0,
    "H100": 756.0,
    "A100": 312.0,
    "L40S": 362.0,
    "L4": 121.0,
    "RTX 4090": 165.0,
    "B200": 2250.0,
    "A10": 125.0,
}


def peak_tflops(device_name: str) -> float | None:
    if os.environ.get("PEAK_TFLOPS"):
        return float(os.environ["PEAK_TFLOPS"])
    for key in sorted(PEAK_BF16_TFLOPS, key=len, reverse=True):  # the most specific name first
        if key in device_name:
            return PEAK_BF16_TFLOPS[key]
    return None


def matmul_parameters(model) -> int:
    """N of the FLOPs count: the decoder layers' frozen weights and the LM head (the embedding
    lookup is no matmul; LoRA's adapters are left out)."""
    layers = sum(p.numel() for n, p in model.named_parameters() if ".layers." in n and "lora_" not in n)
    return layers + model.lm_head.weight.numel()


def model_flops_per_token(n_params: int, layers: int, seq: int, hidden: int) -> float:
    return 4.0 * n_params + 8.0 * layers * seq * hidden


# --------------------------------------------------------------------------- tiny fine-tune
def finetune(out: Path, device: str, steps: int = 6) -> dict:
    sys.path.insert(0, str(REPO / "tests"))
    import lightning as L
    import torch
    from conftest import FrameFactory
    from test_vla_common import vla_params, write_dataset, write_prior

    from lapla.vla.train import camera_check, fit_vla

    factory = FrameFactory()
    data = write_dataset(out / "data", factory, n_train=16, n_val=4)
    prior = write_prior(out)
    params = vla_params(
        out, data, strategy="deepspeed", zero_stage=2, train={"steps": steps, "batch_size": 4, "precision": "bf16-true"}
    )

    class Probe(L.Callback):
        losses: list[float] = []

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            loss = outputs["loss"] if isinstance(outputs, dict) else outputs
            Probe.losses.append(float(loss))
            Probe.engine, Probe.strategy = trainer.strategy.deepspeed_engine, type(trainer.strategy).__name__

    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    result = fit_vla(params, factory.layout, str(prior), 0, callbacks=[Probe()], log=print, accelerator=device)
    seconds = time.perf_counter() - t0
    engine = Probe.engine
    check = camera_check(result, params, factory.layout)  # the stage's evaluation after training
    report = {
        "device": device,
        "device_name": torch.cuda.get_device_name() if device == "cuda" else "cpu",
        "strategy": Probe.strategy,
        "zero_stage": engine.zero_optimization_stage(),
        "bf16": bool(engine.bfloat16_enabled()),
        "global_step": result.global_step,
        "losses": Probe.losses,
        "seconds": seconds,
        "peak_memory_mb": torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None,
        "val": {k: v for k, v in result.callback_metrics.items() if k.startswith("val/")},
        "camera_check": check,
        "model_dtype_after": str(next(result.model.parameters()).dtype),
    }
    ok = (
        report["global_step"] == steps
        and report["zero_stage"] == 2
        and len(Probe.losses) == steps
        and report["bf16"]
        and all(math.isfinite(x) for x in [*Probe.losses, *check.values()])
    )
    report["ok"] = ok
    return report


# --------------------------------------------------------------------------- throughput
def text_config(preset: dict):
    from transformers.models.emu3.configuration_emu3 import Emu3TextConfig

    shape = {k: v for k, v in preset.items() if k not in ("seq", "batch")}
    v = shape["vocab_size"]  # Emu3's default special ids lie beyond a small vocabulary
    return Emu3TextConfig(
        **shape,
        max_position_embeddings=max(4096, preset["seq"]),
        attention_dropout=0.0,
        pad_token_id=v - 1,
        bos_token_id=v - 2,
        eos_token_id=v - 3,
    )


def build_lm(preset: dict, device: str, dtype):
    import torch
    from peft import LoraConfig, inject_adapter_in_model
    from transformers import Emu3ForCausalLM

    cfg = text_config(preset)
    cfg._attn_implementation = "sdpa"
    torch.manual_seed(0)
    with torch.device(device):
        model = Emu3ForCausalLM(cfg).to(dtype)
    for p in model.parameters():
        p.requires_grad_(False)
    lora = LoraConfig(r=16, lora_alpha=32, target_modules=r".*layers\.\d+\.self_attn\.(q_proj|k_proj|v_proj|o_proj)")
    model = inject_adapter_in_model(lora, model)
    for n, p in model.named_parameters():
        if "lora_" in n:
            p.data = p.data.float()  # fp32 adapters (master weights), bf16 frozen base
            p.requires_grad_(True)
    return model, cfg


def throughput(out: Path, device: str, preset_name: str, steps: int, warmup: int = 3) -> dict:
    import torch

    preset = PRESETS[preset_name]
    dtype = torch.bfloat16 if device != "cpu" else torch.float32
    model, cfg = build_lm(preset, device, dtype)
    model.train()
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=1e-4)
    b, s = preset["batch"], preset["seq"]
    g = torch.Generator(device=device).manual_seed(0)
    ids = torch.randint(0, cfg.vocab_size, (b, s), device=device, generator=g)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def step():
        with torch.autocast(device_type=device, dtype=dtype, enabled=device != "cpu"):
            loss = model(input_ids=ids, labels=ids).loss
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        return float(loss.detach())

    for _ in range(warmup):
        step()
    sync()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    losses = [step() for _ in range(steps)]
    sync()
    seconds = time.perf_counter() - t0
    n = matmul_parameters(model)
    per_token = model_flops_per_token(n, cfg.num_hidden_layers, s, cfg.hidden_size)
    tokens_s = b * s * steps / seconds
    name = torch.cuda.get_device_name() if device == "cuda" else "cpu"
    peak = peak_tflops(name) if device == "cuda" else None
    return {
        "device": device,
        "device_name": name,
        "preset": preset_name,
        "shape": preset,
        "parameters_frozen": sum(p.numel() for n_, p in model.named_parameters() if "lora_" not in n_),
        "parameters_trained": sum(p.numel() for p in trainable),
        "steps": steps,
        "seconds": seconds,
        "tokens_per_s": tokens_s,
        "model_flops_per_token": per_token,
        "achieved_tflops": tokens_s * per_token / 1e12,
        "peak_tflops": peak,
        "mfu": tokens_s * per_token / (peak * 1e12) if peak else None,
        "peak_memory_mb": torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None,
        "loss_first_last": [losses[0], losses[-1]],
        "ok": all(math.isfinite(x) for x in losses),
    }


def plan() -> dict:
    """What the smoke run does, checked without a device: the DeepSpeed strategy for CUDA, and the
    mid preset's shape and FLOPs (on the meta device)."""
    os.environ.setdefault("DS_ACCELERATOR", "cpu")
    import torch
    from transformers import Emu3ForCausalLM

    from lapla.config import validate_section
    from lapla.vla.train import strategy_for

    strategy = strategy_for(validate_section("vla", {"strategy": "deepspeed", "zero_stage": 2}), "cuda")
    mid = PRESETS["mid"]
    with torch.device("meta"):
        model = Emu3ForCausalLM(text_config(mid))
    total = sum(p.numel() for p in model.parameters())
    n = matmul_parameters(model)
    return {
        "finetune_strategy": type(strategy).__name__,
        "zero_stage": strategy.config["zero_optimization"]["stage"],
        "mid_parameters": total,
        "mid_flops_per_token": model_flops_per_token(n, mid["num_hidden_layers"], mid["seq"], mid["hidden_size"]),
        "peak_tflops_h100_sxm": peak_tflops("NVIDIA H100 80GB HBM3"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["finetune", "throughput", "plan"])
    ap.add_argument("--out", default=None)
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--preset", default="mid", choices=sorted(PRESETS))
    ap.add_argument("--steps", type=int, default=20)
    a = ap.parse_args(argv)
    if a.command == "plan":
        result = plan()
    else:
        out = Path(a.out or "smoke-out")
        out.mkdir(parents=True, exist_ok=True)
        os.environ.setdefault("DS_ACCELERATOR", a.device)
        result = finetune(out, a.device) if a.command == "finetune" else throughput(out, a.device, a.preset, a.steps)
        (out / f"{a.command}.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0 if result.get("ok", True) else 1


if __name__ == "__main__":
    sys.exit(main())
