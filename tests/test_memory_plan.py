"""scripts/memory_plan.py: exact parameter counts on the meta device, DeepSpeed's estimators for
the trained parameters, and docs/memory-plan.md equal to the script's output for each profile."""

from __future__ import annotations

import importlib.util
import re

import pytest
from conftest import PARAMS_PATH, REPO

GiB = 2**30


@pytest.fixture(scope="module")
def mp():
    spec = importlib.util.spec_from_file_location("memory_plan", REPO / "scripts" / "memory_plan.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("profile", ["emu3-8b-cuda.yaml", "emu3-8b-ascend.yaml"])
def test_docs_hold_the_current_plan(mp, profile, monkeypatch):
    monkeypatch.setenv("DS_ACCELERATOR", "cpu")
    rel = f"configs/profiles/{profile}"
    monkeypatch.chdir(REPO)
    budget = 64.0 if "ascend" in profile else 80.0
    text = mp.report(str(PARAMS_PATH.relative_to(REPO)), rel, budget, markdown=True)
    doc = (REPO / "docs" / "memory-plan.md").read_text()
    block = re.search(rf"<!-- memory-plan: {re.escape(rel)} -->\n(.*?)<!-- /memory-plan -->", doc, flags=re.S)
    assert block, f"docs/memory-plan.md has no block for {rel}"
    assert block.group(1) == text, "docs/memory-plan.md is stale: regenerate it with scripts/memory_plan.py"
    # the chosen settings fit: the profile's own ZeRO stage, no activation checkpointing
    row = re.search(r"\| 2 \| no \| .*?\*\*([\d.]+)\*\* \| (yes|no) \|", text)
    assert row.group(2) == "yes" and float(row.group(1)) <= budget


def test_counts_and_estimators(mp, monkeypatch):
    monkeypatch.setenv("DS_ACCELERATOR", "cpu")
    raw, vla, layout, n_cameras, latent = mp.load(str(PARAMS_PATH), str(REPO / "configs/profiles/emu3-8b-cuda.yaml"))
    cfg, source = mp.emu3_config(None)
    counts = mp.count(cfg, vla, latent, layout["future_steps"])
    t = cfg.text_config
    # LoRA on q/k/v/o of 32 layers: r * (in + out), GQA k/v are 4096 -> 1024
    per_layer = 2 * (4096 + 4096) + 2 * (4096 + 1024)
    assert counts["lora"] == vla.lora.r * t.num_hidden_layers * per_layer
    assert counts["largest_layer"] == t.vocab_size * t.hidden_size  # the embedding (and the LM head)
    assert 8.0e9 < counts["backbone"] < 9.5e9
    p = mp.plan(cfg, counts, mp.sequence(cfg, vla, layout, n_cameras, None), 1, 8, 1, 2, False)
    n = counts["trainable"]
    assert p["trained_states"] == 2 * n + int(18 * n / 8)  # DeepSpeed's ZeRO-2 formula, no offload
    assert p["frozen_weights"] == 2 * counts["backbone"]
    p3 = mp.plan(cfg, counts, mp.sequence(cfg, vla, layout, n_cameras, None), 1, 8, 1, 3, True)
    assert p3["frozen_weights"] == 2 * counts["backbone"] / 8 and p3["activations"] < p["activations"] / 5
