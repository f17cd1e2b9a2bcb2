"""The policy registry: every vla.variant is one registered policy, built from its entry alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import FrameFactory
from test_vla_common import vla_params, write_dataset, write_prior

from lapla.config.vla import Params
from lapla.vla.policies import POLICIES, VARIANTS, policy


def test_the_config_accepts_exactly_the_registered_variants():
    assert set(VARIANTS) == {"M3", "M3_no_vqa", "M2", "M1", "ar_tokens"}
    for name in VARIANTS:
        assert Params(variant=name).variant == name
    with pytest.raises(ValueError, match="variant"):
        Params(variant="M4")
    with pytest.raises(ValueError, match="unknown vla.variant 'M4': one of M3, M3_no_vqa, M2, M1, ar_tokens"):
        policy("M4")


def test_the_facts_the_pipeline_reads_come_from_the_policy():
    many = {v: Params(variant=v, deterministic=False, candidates=6) for v in VARIANTS}
    assert {v: p.num_candidates for v, p in many.items()} == {"M3": 6, "M3_no_vqa": 6, "M2": 6, "M1": 1, "ar_tokens": 1}
    assert {v: p.uses_vqa for v, p in many.items()} == {
        "M3": True, "M3_no_vqa": False, "M2": True, "M1": True, "ar_tokens": True,
    }  # fmt: skip
    assert Params(variant="M3", vqa_weight=0).uses_vqa is False
    assert [p.label() for p in POLICIES.values()] == [
        "LaPla M3",
        "LaPla M3_no_vqa",
        "LaPla M2",
        "LaPla M1",
        "ar_tokens",
    ]
    assert policy("M3").open_loop_row() == "LaPla M3 (N=1 plan)"
    assert policy("M3").open_loop_row(blanked=True) == "LaPla M3 (N=1 plan, cameras blanked)"


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    from lapla.prior.frozen import load_frozen
    from lapla.vla.backbone import load_backbone
    from lapla.vla.data import encode_rows, read_rows
    from lapla.vla.train import prepare_backbone

    tmp = tmp_path_factory.mktemp("policies")
    factory = FrameFactory()
    data = write_dataset(tmp / "data", factory)
    params = vla_params(tmp, data)
    lay = factory.layout
    backbone_dir = prepare_backbone(params, str(data), lay.history_steps, lay.future_steps, lay.dt, "d", log=print)[2]
    # the visual tokens come from the frozen image tokenizer, which no policy changes: encoded once
    rows = read_rows(str(data), "train")
    enc = encode_rows(
        rows, load_backbone(backbone_dir)[0], params.backbone.image_size, lay.history_steps, lay.future_steps
    )
    return {
        "layout": lay,
        "prior": load_frozen(write_prior(tmp)),
        "params": params,
        "backbone_dir": backbone_dir,
        "enc": enc,
    }


@pytest.mark.parametrize("variant", VARIANTS)
def test_each_policy_builds_its_own_classes_and_plans(parts, variant):
    from lapla.vla.backbone import load_backbone
    from lapla.vla.build import build_model, seed_all
    from lapla.vla.data import VLADataModule
    from lapla.vla.train import build_module

    layout, prior = parts["layout"], parts["prior"]
    params = parts["params"].model_copy(update={"variant": variant, "deterministic": False})
    pol = policy(variant)
    backbone, tok = load_backbone(parts["backbone_dir"])  # fresh: building a policy adapts it in place
    enc = parts["enc"]
    n_visual = enc.visual_ids.shape[1]
    codebook = np.array([[0.5, 0.0, 0.0], [1.0, 0.0, 0.0], [0.9, 0.1, 0.1]], np.float32)
    book = codebook if pol.action_vocabulary else None
    model, module = build_module(params, layout, backbone, tok, prior, n_visual, 0, codebook=book)
    assert type(model) is pol.model_class() and type(module) is pol.module_class()
    assert hasattr(model, "queries") == (variant != "ar_tokens")
    assert (model.prior is None) == (variant == "M1")
    batch = next(iter(VLADataModule(enc, enc, tok, params, 0).val_dataloader()))
    model.eval()
    with torch.no_grad():
        out = model(batch)
    assert out["candidates"].shape[1:] == (params.num_candidates, layout.future_steps, 3)
    assert torch.isfinite(out["candidates"]).all()
    seed_all(0)
    wrong = None if pol.action_vocabulary else codebook  # the codebook goes with the policy that has one
    with pytest.raises(ValueError, match="codebook"):
        build_model(params, layout, *load_backbone(parts["backbone_dir"]), prior, n_visual, codebook=wrong)


def test_only_the_adapter_knows_the_backbones_attribute_paths():
    """Every Emu3 attribute path lives in lapla.vla.emu3: the rest of the package calls the
    adapter, so another backbone is one more adapter module (docstrings and comments may name
    Emu3's parts; code may not)."""
    import io
    import re
    import tokenize
    from pathlib import Path

    import lapla.vla

    paths = re.compile(
        r"\.model\.text_model|\.vqmodel|\.lm_head\s*=|get_image_tokens\(|[gs]et_input_embeddings\(|\.text_config\b"
    )
    text = {tokenize.STRING, tokenize.COMMENT, getattr(tokenize, "FSTRING_MIDDLE", tokenize.STRING)}  # 3.12+: f-strings
    offenders = []
    for f in sorted(Path(lapla.vla.__file__).parent.glob("*.py")):
        if f.name == "emu3.py":
            continue
        code: dict[int, str] = {}
        for tok in tokenize.generate_tokens(io.StringIO(f.read_text()).readline):
            if tok.type not in text:
                code[tok.start[0]] = code.get(tok.start[0], "") + tok.string
        offenders += [f"{f.name}:{n}: {line}" for n, line in sorted(code.items()) if paths.search(line)]
    assert not offenders, "backbone attribute paths outside the adapter:\n" + "\n".join(offenders)


def test_the_adapter_is_found_from_the_model_or_the_checkpoint(tmp_path):
    from lapla.vla import emu3
    from lapla.vla.backbone import adapter, load_backbone

    assert adapter("Emu3ForConditionalGeneration") is emu3
    with pytest.raises(ValueError, match="no backbone adapter for 'LlavaForConditionalGeneration'.*ADAPTERS"):
        adapter("LlavaForConditionalGeneration")
    (tmp_path / "config.json").write_text('{"architectures": ["LlavaForConditionalGeneration"]}')
    with pytest.raises(ValueError, match="no backbone adapter for 'LlavaForConditionalGeneration'"):
        load_backbone(tmp_path)
