"""Per-GPU memory of LaPla's LoRA fine-tune of Emu3-8B under DeepSpeed ZeRO-2 and ZeRO-3, from a
profile (docs/memory-plan.md is this script's --markdown output for the 8-GPU profiles).

    .venv/bin/python scripts/memory_plan.py --profile configs/profiles/emu3-8b-cuda.yaml [--markdown]

Model states come from DeepSpeed's own estimators (``estimate_zero2_model_states_mem_needs`` and
``estimate_zero3_model_states_mem_needs``, the functions behind the ``*_all_cold`` tables, which
``--deepspeed-tables`` prints too) applied to the *trained* parameters (LoRA + LaPla's heads: bf16
weights, fp32 master weights, gradients, Adam moments), plus the frozen backbone's bf16 weights
(replicated under ZeRO-2, partitioned under ZeRO-3). The backbone is built on PyTorch's meta
device from ``vla.backbone.path``'s config.json when that checkpoint is here, else from Emu3-8B's
published architecture (below), so parameter counts are exact, not rounded.

Activations (bf16, per layer, per token of the sequence; SDPA attention keeps no s x s scores):
  no checkpointing: 12h + 4h*kv/heads + 8f bytes (the tensors a Llama-style decoder layer saves
  for backward: norm inputs, q/k/v, attention output, MLP input, gate/up/act/product), where h is
  the hidden size and f the MLP width; every layer back to the first LoRA layer is backpropagated.
  full activation checkpointing: 2h bytes per layer (its input) plus one layer's full set.
The VQA suffix's logits (bf16 logits, their float copy and its gradient: 10 bytes per vocabulary
entry per suffix token) come on top, and a fixed 3 GiB for the CUDA/CANN context, communication
buffers and allocator slack. Sequence length: (H+1) * cameras * r * (r + 1) visual tokens (r =
image_size / 8, Emu3's tokenizer downsamples 8x and adds one end-of-line token per row), P history
tokens, the instruction (counted with the checkpoint's tokenizer when present, else estimated at
4 characters a token), T action queries and vqa_max_tokens.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import re
import sys
from pathlib import Path

GiB = 2**30
OVERHEAD_GIB = 3.0
# Emu3-8B (BAAI Emu3-Gen / Emu3-Chat config.json): a Llama-style decoder with GQA, and the Emu3 VQ
# image tokenizer at transformers' defaults (codebook 32768, 8x spatial downsampling).
EMU3_8B_TEXT = {
    "vocab_size": 184622,
    "hidden_size": 4096,
    "intermediate_size": 14336,
    "num_hidden_layers": 32,
    "num_attention_heads": 32,
    "num_key_value_heads": 8,
    "max_position_embeddings": 9216,
}
VISUAL_TOKEN_OFFSET, EOL_ID = 151854, 151851  # Emu3's vocabulary map (only its size matters here)


def deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def emu3_config(path: str | None):
    from transformers import Emu3Config
    from transformers.models.emu3.configuration_emu3 import Emu3TextConfig, Emu3VQVAEConfig

    if path and (Path(path) / "config.json").is_file():
        return Emu3Config.from_pretrained(path, local_files_only=True), f"{path}/config.json"
    vq = Emu3VQVAEConfig()
    vocab = {f"<|visual token {i:06d}|>": VISUAL_TOKEN_OFFSET + i for i in range(vq.codebook_size)}
    vocab["<|extra_200|>"] = EOL_ID
    cfg = Emu3Config(text_config=Emu3TextConfig(**EMU3_8B_TEXT).to_dict(), vq_config=vq.to_dict(), vocabulary_map=vocab)
    return cfg, "Emu3-8B's published architecture"


def count(cfg, vla, prior_latent: int, future_steps: int) -> dict:
    """Parameter counts on the meta device: the backbone, its largest layer, LoRA, LaPla's heads."""
    import torch
    from transformers import Emu3ForConditionalGeneration

    from lapla.vla.heads import MLP

    with torch.device("meta"):
        model = Emu3ForConditionalGeneration(cfg)
        d = cfg.text_config.hidden_size
        wide = d * vla.hidden_mult
        n = vla.num_candidates
        heads = {
            "queries": future_steps * d,
            "phi_hist": sum(p.numel() for p in MLP(prior_latent if vla.variant != "M1" else 3, wide, d).parameters()),
        }
        if vla.variant == "M1":
            heads["head"] = sum(p.numel() for p in MLP(d, wide, 3).parameters())
        else:
            heads["phi_fut"] = sum(p.numel() for p in MLP(d, wide, prior_latent).parameters())
            if n > 1:
                heads["perturbation"] = n * prior_latent + n
                heads["phi_score"] = sum(p.numel() for p in MLP(d, wide, n).parameters())
    total = sum(p.numel() for p in model.parameters())
    largest = max(sum(p.numel() for p in m.parameters(recurse=False)) for m in model.modules())
    lora = sum(
        vla.lora.r * (m.in_features + m.out_features)
        for name, m in model.named_modules()
        if re.fullmatch(vla.lora.target_modules, name)
    )
    if not lora:
        raise SystemExit(f"vla.lora.target_modules = {vla.lora.target_modules!r} matches no module of the backbone")
    return {
        "backbone": total,
        "largest_layer": largest,
        "lora": lora,
        "heads": sum(heads.values()),
        "heads_detail": heads,
        "trainable": lora + sum(heads.values()),
    }


def sequence(cfg, vla, layout: dict, n_cameras: int, backbone_path: str | None) -> dict:
    down = 2 ** (len(cfg.vq_config.channel_multiplier) - 1)
    r = vla.backbone.image_size // down
    visual = (layout["history_frames"] + 1) * n_cameras * r * (r + 1)
    from lapla.vla.sequence import COMMAND_TEXT, instruction_text

    seconds = layout["future_steps"] * layout["dt"]
    texts = [instruction_text(vla.instruction, c, seconds) for c in range(len(COMMAND_TEXT))]
    tok_dir = Path(backbone_path) if backbone_path else None
    if tok_dir and (tok_dir / "tokenizer_config.json").is_file():
        from transformers import AutoTokenizer

        tok = AutoTokenizer.from_pretrained(tok_dir, local_files_only=True, trust_remote_code=False)
        instr, how = max(len(tok(t)["input_ids"]) for t in texts), "the checkpoint's tokenizer"
    else:
        instr, how = max(math.ceil(len(t) / 4) for t in texts), "estimated at 4 characters a token"
    parts = {
        "visual": visual,
        "history": layout["history_steps"],
        "instruction": instr,
        "queries": layout["future_steps"],
        "vqa": vla.vqa_max_tokens,
    }
    return {"parts": parts, "length": sum(parts.values()), "rows": r, "instruction_count": how}


def activation_bytes_per_token(cfg, checkpointing: bool) -> float:
    t = cfg.text_config
    h, f, layers = t.hidden_size, t.intermediate_size, t.num_hidden_layers
    kv = t.num_key_value_heads / t.num_attention_heads
    per_layer = 12 * h + 4 * h * kv + 8 * f
    if checkpointing:
        return layers * 2 * h + per_layer
    return layers * per_layer


def plan(
    cfg, counts: dict, seq: dict, micro_batch: int, gpus_per_node: int, nodes: int, stage: int, checkpointing: bool
) -> dict:
    from deepspeed.runtime.zero.stage3 import estimate_zero3_model_states_mem_needs
    from deepspeed.runtime.zero.stage_1_and_2 import estimate_zero2_model_states_mem_needs

    world = gpus_per_node * nodes
    train, frozen = counts["trainable"], counts["backbone"]
    if stage == 2:
        _, trained = estimate_zero2_model_states_mem_needs(train, gpus_per_node, nodes, cpu_offload=False)
        weights = 2 * frozen
    else:
        _, trained, _ = estimate_zero3_model_states_mem_needs(
            train, counts["largest_layer"], gpus_per_node, nodes, cpu_offload=False, cpu_offload_params=False
        )
        weights = 2 * frozen / world
    acts = micro_batch * seq["length"] * activation_bytes_per_token(cfg, checkpointing)
    logits = micro_batch * seq["parts"]["vqa"] * cfg.text_config.vocab_size * 10
    total = weights + trained + acts + logits + OVERHEAD_GIB * GiB
    return {
        "stage": stage,
        "checkpointing": checkpointing,
        "micro_batch": micro_batch,
        "frozen_weights": weights,
        "trained_states": trained,
        "activations": acts,
        "logits": logits,
        "total": total,
    }


def load(params_path: str, profile_path: str | None):
    import yaml

    from lapla.config import validate_section

    raw = yaml.safe_load(Path(params_path).read_text())
    if profile_path:
        raw = deep_merge(raw, yaml.safe_load(Path(profile_path).read_text()))
    vla = validate_section("vla", raw["vla"])
    layout = raw["extract"]["layout"]
    return raw, vla, layout, len(raw["extract"]["cameras"]), int(raw["prior"]["latent_dim"])


def report(params_path: str, profile_path: str | None, budget_gib: float, markdown: bool) -> str:
    raw, vla, layout, n_cameras, latent = load(params_path, profile_path)
    cfg, source = emu3_config(vla.backbone.path)
    counts = count(cfg, vla, latent, layout["future_steps"])
    seq = sequence(cfg, vla, layout, n_cameras, vla.backbone.path)
    gpus, nodes = vla.devices, int(raw.get("base", {}).get("launch", {}).get("nnodes", 1))
    b = vla.train.batch_size
    rows = [plan(cfg, counts, seq, b, gpus, nodes, s, c) for s in (2, 3) for c in (False, True)]
    sweep = [plan(cfg, counts, seq, mb, gpus, nodes, vla.zero_stage, False) for mb in (1, 2, 4, 8)]
    if not markdown:
        return json.dumps(
            {
                "source": source,
                "counts": counts,
                "sequence": seq,
                "budget_gib": budget_gib,
                "plans": rows,
                "micro_batch_sweep": sweep,
            },
            indent=2,
        )
    g = lambda x: f"{x / GiB:.1f}"  # noqa: E731
    lines = [
        f"Profile `{profile_path or params_path}`: backbone from {source}; {gpus} devices x {nodes} node(s); "
        f"micro-batch {b} per device (global batch {b * gpus * nodes}); image size {vla.backbone.image_size} px "
        f"({seq['rows']} x {seq['rows'] + 1} tokens a view); variant {vla.variant}, N = {vla.num_candidates}, "
        f"LoRA r = {vla.lora.r}; precision {vla.train.precision}; budget {budget_gib:g} GiB a device.",
        "",
        f"Parameters: backbone {counts['backbone']:,} (frozen, largest layer {counts['largest_layer']:,}); trained "
        f"{counts['trainable']:,} = LoRA {counts['lora']:,} + heads {counts['heads']:,} "
        f"({', '.join(f'{k} {v:,}' for k, v in counts['heads_detail'].items())}).",
        "",
        f"Sequence: {seq['length']:,} tokens = "
        + " + ".join(f"{k} {v:,}" for k, v in seq["parts"].items())
        + f" (instruction {seq['instruction_count']}).",
        "",
        "| ZeRO | activation checkpointing | frozen weights | trained states (DeepSpeed) | activations | "
        "VQA logits | total (GiB) | fits |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in rows:
        lines.append(
            f"| {p['stage']} | {'yes' if p['checkpointing'] else 'no'} | {g(p['frozen_weights'])} | "
            f"{g(p['trained_states'])} | {g(p['activations'])} | {g(p['logits'])} | **{g(p['total'])}** | "
            f"{'yes' if p['total'] <= budget_gib * GiB else 'no'} |"
        )
    lines += [
        "",
        f"Micro-batch sweep (ZeRO-{vla.zero_stage}, no activation checkpointing):",
        "",
        "| micro-batch | activations | total (GiB) | fits |",
        "|---|---|---|---|",
    ]
    for p in sweep:
        lines.append(
            f"| {p['micro_batch']} | {g(p['activations'])} | {g(p['total'])} | "
            f"{'yes' if p['total'] <= budget_gib * GiB else 'no'} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--profile", default=None, help="a configs/profiles/*.yaml applied over params")
    ap.add_argument("--budget-gib", type=float, default=None, help="device memory (default: 80 CUDA, 64 NPU)")
    ap.add_argument("--markdown", action="store_true", help="tables as in docs/memory-plan.md (default JSON)")
    ap.add_argument("--deepspeed-tables", action="store_true", help="also print DeepSpeed's *_all_cold tables")
    a = ap.parse_args(argv)
    import os

    os.environ.setdefault("DS_ACCELERATOR", "cpu")  # the estimators are arithmetic: no device needed
    budget = a.budget_gib
    if budget is None:
        raw = load(a.params, a.profile)[0]
        budget = 64.0 if raw.get("base", {}).get("device") == "npu" else 80.0
    print(report(a.params, a.profile, budget, a.markdown), end="")
    if a.deepspeed_tables:
        from deepspeed.runtime.zero.stage3 import estimate_zero3_model_states_mem_needs_all_cold
        from deepspeed.runtime.zero.stage_1_and_2 import estimate_zero2_model_states_mem_needs_all_cold

        raw, vla, layout, _, latent = load(a.params, a.profile)
        cfg, _ = emu3_config(vla.backbone.path)
        counts = count(cfg, vla, latent, layout["future_steps"])
        nodes = int(raw.get("base", {}).get("launch", {}).get("nnodes", 1))
        print("\nDeepSpeed's tables for the trained parameters:")
        estimate_zero2_model_states_mem_needs_all_cold(counts["trainable"], vla.devices, nodes)
        estimate_zero3_model_states_mem_needs_all_cold(counts["trainable"], counts["largest_layer"], vla.devices, nodes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
