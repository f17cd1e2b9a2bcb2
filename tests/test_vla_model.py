"""The LaPla VLA model: trainable set, LoRA, causal ordering, BoN loss, headings, backbone loading, params."""

from __future__ import annotations

import math
import os

import pytest
import torch
from conftest import FrameFactory
from test_vla_common import assert_headed_along_travel, vla_params, write_dataset, write_prior

os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from lapla.data.schema import Layout
    from lapla.prior.frozen import load_frozen
    from lapla.vla.data import VLADataModule, encode_rows, read_rows
    from lapla.vla.train import build_module, prepare_backbone

    tmp = tmp_path_factory.mktemp("vla_model")
    layout = Layout(
        cameras=("CAM_A", "CAM_B"),
        history_frames=1,
        history_steps=4,
        future_steps=6,
        dt=0.5,
        image_width=16,
        image_height=16,
    )
    data = write_dataset(tmp / "data", FrameFactory(layout))
    prior_path = write_prior(tmp)
    params = vla_params(tmp, data, backbone={"vq_pretrain_steps": 2, "vq_pretrain_batch": 2})
    backbone, tok, bdir, spec = prepare_backbone(params, str(data), 4, 6, 0.5, "digest", log=lambda *a: None)
    rows = read_rows(str(data), "train")
    enc = encode_rows(rows, backbone, params.backbone.image_size, 4, 6)
    prior = load_frozen(prior_path)
    model, module = build_module(params, layout, backbone, tok, prior, enc.visual_ids.shape[1], 0)
    dm = VLADataModule(enc, enc, tok, params, 0)
    batch = next(iter(dm.train_dataloader()))
    return dict(
        tmp=tmp,
        layout=layout,
        data=data,
        prior_path=prior_path,
        params=params,
        backbone=backbone,
        tok=tok,
        bdir=bdir,
        prior=prior,
        model=model,
        module=module,
        batch=batch,
        enc=enc,
    )


EXPECTED_TRAINABLE = (
    "lora_A",
    "lora_B",
    "queries",
    "phi_hist.",
    "phi_route.",
    "phi_fut.",
    "perturb.bases",
    "perturb.scales",
    "phi_score.",
)


def test_exact_trainable_set_gets_gradients(env):
    model, batch = env["model"], env["batch"]
    assert "vqa_ids" in batch and (batch["vqa_labels"] != -100).any()
    model.zero_grad(set_to_none=True)
    saved = {n: p.detach().clone() for n, p in model.named_parameters() if "lora_B" in n}
    with torch.no_grad():  # B starts at zero, which zeroes A's gradient: move B off zero for this check
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.01)
    loss = env["module"].losses(batch)["loss"]
    loss.backward()
    with torch.no_grad():
        for n, p in model.named_parameters():
            if n in saved:
                p.copy_(saved[n])
    trainable = model.trainable_names()
    assert trainable, "nothing is trainable"
    for name, p in model.named_parameters():
        expected = any(k in name for k in EXPECTED_TRAINABLE)
        assert p.requires_grad == expected, name
        if expected:
            assert p.grad is not None and p.grad.abs().sum() > 0, f"{name} got no gradient"
        else:
            assert p.grad is None, f"frozen {name} got a gradient"
    lora = [n for n in trainable if "lora_" in n]
    assert lora and all("text_model.layers." in n and ".self_attn." in n for n in lora), lora
    assert not any("vqmodel" in n for n in trainable)
    # 4 projections x 2 layers x (A, B)
    assert len(lora) == 4 * env["params"].backbone.num_layers * 2
    model.zero_grad(set_to_none=True)


def test_lora_weights_change_after_one_step(env):
    model, module = env["model"], env["module"]
    opt = module.configure_optimizers()["optimizer"]
    before = {n: p.detach().clone() for n, p in model.named_parameters() if "lora_B" in n}
    frozen = {n: p.detach().clone() for n, p in model.named_parameters() if not p.requires_grad}
    assert all(torch.all(v == 0) for v in before.values())  # peft initialises B at zero
    opt.zero_grad()
    module.losses(env["batch"])["loss"].backward()
    opt.step()
    after = dict(model.named_parameters())
    assert all(not torch.equal(before[n], after[n]) for n in before)
    assert all(torch.equal(frozen[n], after[n]) for n in frozen)


def test_causal_ordering_vqa_leaves_plan_unchanged(env):
    model, batch = env["model"], dict(env["batch"])
    model.eval()
    with torch.no_grad():
        a = model(batch, with_vqa=True)
        altered = dict(batch, vqa_ids=torch.randint(10, len(env["tok"]), batch["vqa_ids"].shape))
        b = model(altered, with_vqa=True)
        c = model(batch, with_vqa=False)
        other = dict(batch, command=(batch["command"] + 1) % 3)
        d = model(other, with_vqa=True)
    assert torch.equal(a["candidates"], b["candidates"])
    torch.testing.assert_close(a["candidates"], c["candidates"], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(a["vqa_logits"], b["vqa_logits"])
    assert not torch.allclose(a["candidates"], d["candidates"])  # the instruction is seen (precedes P)


def test_candidates_shape_and_perturbation(env):
    model, params = env["model"], env["params"]
    with torch.no_grad():
        out = model(env["batch"])
    b = env["batch"]["future"].shape[0]
    assert out["candidates"].shape == (b, params.candidates, 6, 3)
    assert not torch.allclose(out["candidates"][:, 0], out["candidates"][:, 1])


def test_bon_loss_picks_min_candidate():
    import torch.nn.functional as F

    from lapla.vla.heads import bon_loss

    g = torch.Generator().manual_seed(0)
    target = torch.randn(3, 6, 3, generator=g)
    cands = target[:, None].repeat(1, 5, 1, 1) + torch.randn(3, 5, 6, 3, generator=g) * 2
    cands[0, 3] = target[0] + 0.01
    cands[1, 1] = target[1] - 0.02
    valid = torch.ones(3, 6, dtype=torch.bool)
    valid[2, 4:] = False
    loss, idx = bon_loss(cands, target, valid, beta=0.5)
    manual = []
    for i in range(3):
        v = valid[i]
        per = [F.smooth_l1_loss(cands[i, n, v, :2], target[i, v, :2], beta=0.5) for n in range(5)]
        manual.append(min(per))
        assert idx[i] == int(torch.stack(per).argmin())
    assert idx[0] == 3 and idx[1] == 1
    torch.testing.assert_close(loss, torch.stack(manual).mean())


def test_heading_from_positions_on_an_arc_and_a_stop():
    from lapla.vla.heads import heading_from_positions, with_heading

    # a left arc of radius 20 m from the origin (heading 0), 0.1 rad per step: each step's chord
    # points half-way between its ends' tangents
    r, th = 20.0, 0.1 * torch.arange(1, 7, dtype=torch.float64)
    arc = torch.stack([r * torch.sin(th), r * (1 - torch.cos(th))], -1)
    torch.testing.assert_close(heading_from_positions(arc), th - 0.05)
    assert assert_headed_along_travel(with_heading(arc)) == 6
    # a plan that moves, stops (exactly, then by less than 5 cm), and moves again; one that stands
    # from the start keeps the current heading 0; one that reverses points backwards
    plans = torch.tensor(
        [
            [[1.0, 0.0], [2.0, 1.0], [2.0, 1.0], [2.0, 1.03], [2.0, 3.0]],
            [[0.0, 0.0], [0.01, 0.0], [0.02, 0.01], [0.02, 0.01], [1.0, 1.0]],
            [[-1.0, 0.0], [-2.0, 0.0], [-2.0, 0.0], [-2.0, 0.0], [-2.0, 0.0]],
        ]
    )
    want = torch.tensor(
        [
            [0.0, math.pi / 4, math.pi / 4, math.pi / 4, math.pi / 2],
            [0.0, 0.0, 0.0, 0.0, math.atan2(0.99, 0.98)],
            [math.pi, math.pi, math.pi, math.pi, math.pi],
        ]
    )
    torch.testing.assert_close(heading_from_positions(plans), want)
    assert assert_headed_along_travel(with_heading(plans)) == 3 + 1 + 2
    assert heading_from_positions(plans.bfloat16()).dtype == torch.bfloat16


def test_heading_carries_no_gradient_and_leaves_the_loss_alone():
    """The decoded theta channel is replaced, the new heading is detached (no NaN from a standing
    step's atan2 either): the Best-of-N loss and its gradients are those of the decoded x, y."""
    from lapla.vla.heads import bon_loss, waypoints

    g = torch.Generator().manual_seed(0)
    feats = torch.randn(2, 3, 6, 3, generator=g)
    feats[0, 0, 2:, :2] = 0.0  # a candidate that stops
    feats.requires_grad_(True)
    target, valid = torch.randn(2, 6, 3, generator=g), torch.ones(2, 6, dtype=torch.bool)
    loss, _ = bon_loss(waypoints(feats), target, valid, 0.5)
    loss.backward()
    new = feats.grad.clone()
    feats.grad = None
    decoded = torch.cat([torch.cumsum(feats[..., :2], dim=-2), feats[..., 2:3]], dim=-1)  # the decoded theta
    old_loss, _ = bon_loss(decoded, target, valid, 0.5)
    old_loss.backward()
    assert torch.equal(loss, old_loss) and torch.equal(new, feats.grad)
    feats.grad = None
    waypoints(feats)[..., 2].sum().backward()
    assert torch.equal(feats.grad, torch.zeros_like(feats))


def _variant(env, variant: str):
    """A fresh model of ``variant`` on a freshly loaded backbone (the fixture's prior and params)."""
    from lapla.vla.backbone import load_backbone
    from lapla.vla.train import build_module

    if variant == "M3":
        return env["model"]
    backbone, tok = load_backbone(env["bdir"])
    model, _ = build_module(
        env["params"].model_copy(update={"variant": variant}),
        env["layout"],
        backbone,
        tok,
        env["prior"],
        env["enc"].visual_ids.shape[1],
        0,
    )
    return model


@pytest.mark.parametrize("variant", ["M3", "M2", "M1"])
def test_decoded_plans_head_along_their_path(env, variant):
    """Every candidate and every selected plan: yaw within 0.05 rad of each moving step's direction,
    the previous yaw where the plan stands."""
    from lapla.vla.heads import select

    model = _variant(env, variant)
    model.eval()
    with torch.no_grad():
        out = model(env["batch"])
    cands = out["candidates"]
    assert assert_headed_along_travel(cands) > cands.shape[:3].numel() // 2  # the plans do move
    for how in ("first", "score", "mean", "medoid"):
        assert_headed_along_travel(select(cands, how, out.get("scores")))
    if variant == "M1":  # a head that puts every waypoint at one spot: one move, then standing
        with torch.no_grad():
            last = model.head.net[-1]
            saved = last.weight.clone(), last.bias.clone()
            last.weight.zero_()
            last.bias.copy_(torch.tensor([3.0, 1.0, 2.5]))
            plan = model.decode(torch.randn(2, model.T, model.head.net[0].in_features))
            last.weight.copy_(saved[0]), last.bias.copy_(saved[1])
        torch.testing.assert_close(plan[..., 2], torch.full_like(plan[..., 2], math.atan2(1.0, 3.0)))
        assert assert_headed_along_travel(plan) == 2


def test_selector_trains_alone_and_picks_its_top_candidate(env):
    from lapla.vla.heads import bon_loss, select, select_loss

    model, batch = env["model"], env["batch"]
    model.zero_grad(set_to_none=True)
    out = model(batch)
    assert out["scores"].shape == (len(batch["future"]), env["params"].num_candidates)
    _, best = bon_loss(out["candidates"], batch["future"], batch["future_valid"], 0.5)
    select_loss(out["scores"], best, batch["future_valid"]).backward()
    grads = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert grads and all(n.startswith("phi_score.") for n in grads), sorted(grads)[:5]
    model.zero_grad(set_to_none=True)
    # selection: the argmax of the scores, a real candidate
    cands = torch.arange(2 * 3 * 6 * 3, dtype=torch.float32).reshape(2, 3, 6, 3)
    scores = torch.tensor([[0.0, 2.0, 1.0], [5.0, 0.0, 1.0]])
    picked = select(cands, "score", scores)
    assert torch.equal(picked[0], cands[0, 1]) and torch.equal(picked[1], cands[1, 0])
    assert torch.equal(select(cands, "score", None), cands[:, 0])


def test_tiny_checkpoint_round_trip_local_files_only(env, tmp_path):
    """The tiny backbone was saved with save_pretrained by prepare_backbone and loaded through the
    "real checkpoint" path (from_pretrained, local_files_only=True); again, from a second folder."""
    from lapla.vla.backbone import load_backbone, save_backbone

    original, tok = load_backbone(env["bdir"])
    assert (env["bdir"] / "config.json").is_file() and (env["bdir"] / "model.safetensors").is_file()
    save_backbone(original, tok, tmp_path / "b", {"kind": "tiny"})
    loaded, tok2 = load_backbone(tmp_path / "b")
    a, b = original.state_dict(), loaded.state_dict()
    assert set(a) == set(b)
    assert all(torch.equal(a[k], b[k]) for k in b)
    assert tok2.get_vocab() == tok.get_vocab()
    ids = torch.tensor([[tok.bos_token_id, 20, 30, 40]])
    with torch.no_grad():
        ha = original.model.text_model(input_ids=ids).last_hidden_state
        hb = loaded.model.text_model(input_ids=ids).last_hidden_state
    assert torch.equal(ha, hb)
    with pytest.raises(OSError):
        load_backbone(tmp_path / "no-such-checkpoint")  # never downloads


def test_visual_tokens_are_backbone_vocabulary(env):
    from lapla.vla.tokenizer import EOL

    ids = env["enc"].visual_ids
    vocab = env["tok"].get_vocab()
    visual = {v for k, v in vocab.items() if k.startswith("<|visual token")}
    eol = vocab[EOL]
    assert set(ids.unique().tolist()) <= visual | {eol}
    side = env["params"].backbone.image_size // 2 ** (env["params"].backbone.vq_levels - 1)
    assert ids.shape[1] == 4 * side * (side + 1)


def test_encode_rows_tokenises_each_distinct_view_once(env, monkeypatch):
    """encode_rows runs the image tokenizer once per distinct view (a frame's current views come
    back as the next frame's history views; every blank view is the same black image), and gives
    the ids of tokenising every frame on its own."""
    import lapla.vla.data as data
    from lapla.vla.backbone import frame_images, visual_token_ids
    from lapla.vla.data import encode_rows, read_rows

    rows = read_rows(str(env["data"]), "train")[:6]
    half = len(rows[0]["images"]) // 2  # history views first, then the current ones
    for prev, row in zip(rows, rows[1:]):  # as extracted: the history frame is the previous frame
        row["images"] = list(prev["images"][half:]) + list(row["images"][half:])
    size, backbone = env["params"].backbone.image_size, env["backbone"]
    tokenised = []

    def counting(model, pixels):
        tokenised.append(len(pixels))
        return visual_token_ids(model, pixels)

    monkeypatch.setattr(data, "visual_token_ids", counting)
    for blank in (False, True):
        tokenised.clear()
        got = encode_rows(rows, backbone, size, 4, 6, blank=blank, chunk=4).visual_ids
        one_by_one = torch.cat(
            [visual_token_ids(backbone, frame_images(r["images"], size, blank)).view(1, -1) for r in rows]
        )
        assert torch.equal(got, one_by_one)
        distinct = 1 if blank else len({bytes(im) for r in rows for im in r["images"]})
        assert sum(tokenised) == distinct < sum(len(r["images"]) for r in rows)


def test_params_validation_names_key_and_value():
    from lapla.config import ParamsError, validate_section

    with pytest.raises(ParamsError, match=r"vla\.variant = 'M4'"):
        validate_section("vla", {"variant": "M4"})
    with pytest.raises(ParamsError, match=r"vla\.train\.batch_size = 0"):
        validate_section("vla", {"train": {"batch_size": 0}})
    with pytest.raises(ParamsError, match=r"vla\.backbone\.vq_base_channels = 48"):
        validate_section("vla", {"backbone": {"vq_base_channels": 48}})
    with pytest.raises(ParamsError, match=r"vla\.nope: unknown key"):
        validate_section("vla", {"nope": 1})
    from lapla.config import load_section

    assert load_section("vla").variant == "M3"  # the repo's params.yaml validates


# ---------------------------------------------------------------------- the default recipe
@pytest.fixture(scope="module")
def env_default(env):
    """The embedded default's recipe: the whole language model tuned, N = 1, 8 route tokens."""
    from lapla.vla.backbone import load_backbone
    from lapla.vla.train import build_module

    params = env["params"].model_copy(update={"tune": "full", "deterministic": True, "route_tokens": 8})
    backbone, tok = load_backbone(env["bdir"])  # a fresh copy: LoRA injection changes a backbone in place
    model, module = build_module(params, env["layout"], backbone, tok, env["prior"], env["enc"].visual_ids.shape[1], 0)
    return dict(env, params=params, model=model, module=module)


def test_full_tune_trains_the_language_model_not_the_image_tokenizer(env_default):
    model, batch = env_default["model"], dict(env_default["batch"])
    batch["route_valid"] = torch.ones_like(batch["route_valid"])
    model.zero_grad(set_to_none=True)
    env_default["module"].losses(batch)["loss"].backward()
    trainable = model.trainable_names()
    assert not any("lora_" in n or "perturb" in n or "phi_score" in n for n in trainable)
    assert not any("vqmodel" in n for n in trainable)
    assert any(n.startswith("emu.model.text_model.layers.") for n in trainable)
    assert "emu.lm_head.weight" in trainable and any(n.startswith("phi_route.") for n in trainable)
    for name, p in model.named_parameters():
        if p.requires_grad and "embed_tokens" not in name:  # embedding rows of unused tokens get none
            assert p.grad is not None and p.grad.abs().sum() > 0, f"{name} got no gradient"
        if "vqmodel" in name:
            assert not p.requires_grad and p.grad is None
    # one optimizer group at vla.train.backbone_lr, the new parts at vla.train.lr
    opt = env_default["module"].configure_optimizers()["optimizer"]
    t = env_default["params"].train
    assert sorted(g["initial_lr"] if "initial_lr" in g else g["lr"] for g in opt.param_groups) == sorted(
        [t.backbone_lr, t.lr]
    )
    model.zero_grad(set_to_none=True)


def test_plan_follows_the_route_tokens_and_ignores_an_invalid_route(env_default):
    model, batch = env_default["model"], dict(env_default["batch"])
    model.eval()
    valid = dict(batch, route_valid=torch.ones_like(batch["route_valid"]))
    bent = dict(valid, route=valid["route"] + torch.tensor([0.0, 8.0]))
    invalid = dict(batch, route_valid=torch.zeros_like(batch["route_valid"]))
    invalid_bent = dict(invalid, route=invalid["route"] + torch.tensor([0.0, 8.0]))
    with torch.no_grad():
        a, b = model(valid)["candidates"], model(bent)["candidates"]
        c, d = model(invalid)["candidates"], model(invalid_bent)["candidates"]
    assert a.shape[1] == 1  # deterministic: one candidate
    assert not torch.allclose(a, b)
    torch.testing.assert_close(c, d)  # a masked-out route is not seen
    assert model.seq.n_route == 8 and model.seq.query_start == (
        model.seq.n_visual + model.seq.n_history + 8 + model.seq.n_instruction
    )


def test_route_tokens_zero_is_the_papers_sequence(env):
    from lapla.vla.backbone import load_backbone
    from lapla.vla.train import build_module

    params = env["params"].model_copy(update={"route_tokens": 0})
    backbone, tok = load_backbone(env["bdir"])
    model, _ = build_module(params, env["layout"], backbone, tok, env["prior"], env["enc"].visual_ids.shape[1], 0)
    model.eval()
    batch = dict(env["batch"], route_valid=torch.ones_like(env["batch"]["route_valid"]))
    with torch.no_grad():
        a = model(batch)["candidates"]
        b = model(dict(batch, route=batch["route"] * 3))["candidates"]
    torch.testing.assert_close(a, b)
    assert model.seq.n_route == 0 and not hasattr(model, "phi_route")


def test_visual_token_dropout_masks_tokens_in_training_only(env_default):
    model, batch = env_default["model"], dict(env_default["batch"])
    train = env_default["params"].train.model_copy(update={"visual_token_dropout": 0.5})
    model.params = env_default["params"].model_copy(update={"train": train})
    try:
        vis = model.embed(batch["visual_ids"])
        model.train()
        torch.manual_seed(0)
        mask = model.visual_mask(vis)
        assert mask.shape == batch["visual_ids"].shape and 0.3 < mask.float().mean() < 0.7
        with torch.no_grad():  # a different draw masks other tokens: the plan moves
            a, b = model(batch)["candidates"], model(batch)["candidates"]
        assert not torch.allclose(a, b)
        model.eval()
        assert bool(model.visual_mask(vis).all())
        with torch.no_grad():
            c, d = model(batch)["candidates"], model(batch)["candidates"]
        torch.testing.assert_close(c, d)
    finally:
        model.params = env_default["params"]
        model.eval()


def test_plan_frame_route_warps_the_decoded_plan_along_the_route(env_default):
    from lapla.vla.heads import with_heading
    from lapla.vla.route_frame import route_to_ego

    model, batch = env_default["model"], dict(env_default["batch"])
    model.eval()
    valid = batch["route_valid"].clone()
    valid[0] = True
    valid[1:] = False  # one sample with a route, the rest without
    batch = dict(
        batch, route_valid=valid, route=batch["route"] + torch.tensor([0.0, 3.0]) * torch.arange(12)[:, None] / 11
    )
    route_params = env_default["params"].model_copy(update={"plan_frame": "route"})
    try:
        with torch.no_grad():
            ego = model(batch)["candidates"]
            model.params = route_params
            warped = model(batch)["candidates"]
    finally:
        model.params = env_default["params"]
    torch.testing.assert_close(warped, with_heading(route_to_ego(ego[..., :2], batch["route"], valid)))
    torch.testing.assert_close(warped[1:], ego[1:])  # no route: the ego frame
    assert not torch.allclose(warped[:1], ego[:1])
    assert_headed_along_travel(warped)
