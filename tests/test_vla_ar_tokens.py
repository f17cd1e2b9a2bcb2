"""The ar_tokens baseline: K-Disk action tokens in a resized vocabulary, cross-entropy training,
greedy KV-cached decoding, and the exported Planner."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from conftest import FrameFactory
from test_vla_common import assert_headed_along_travel, vla_params, write_dataset, write_prior

os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)

NEW_ROWS = ("emu.model.text_model.embed_tokens.new_rows", "emu.lm_head.new_rows")


def _futures(n=64, f=6, seed=0):
    g = np.random.default_rng(seed)
    speed = g.uniform(2, 12, n)
    yaw_rate = g.uniform(-0.2, 0.2, n)
    poses = np.zeros((n, f, 3))
    x = y = h = np.zeros(n)
    for t in range(f):
        h = h + yaw_rate * 0.5
        x = x + speed * 0.5 * np.cos(h)
        y = y + speed * 0.5 * np.sin(h)
        poses[:, t] = np.stack([x, y, h], -1)
    return poses


def test_ar_tokens_round_trip():
    from lapla.vla.ar_tokens import add_action_tokens, decode_tokens, encode_trajectory, fit_codebook
    from lapla.vla.tokenizer import train_tokenizer

    futures = _futures()
    codebook = fit_codebook(futures, 32)
    assert codebook.shape == (32, 3)
    tok = train_tokenizer(["go straight", "turn left"], 300, 4)
    before = len(tok)
    ids = add_action_tokens(tok, len(codebook))
    assert len(tok) == before + 32 and ids == list(range(before, before + 32))
    enc = encode_trajectory(futures, codebook, ids)
    assert enc.shape == futures.shape[:2] and set(np.unique(enc)) <= set(ids)
    dec = decode_tokens(enc, codebook, ids)
    # the codebook's own motions round-trip exactly; real ones within the quantization error
    exact = decode_tokens(encode_trajectory(decode_tokens(enc, codebook, ids), codebook, ids), codebook, ids)
    np.testing.assert_allclose(exact, dec, atol=1e-6)
    err = np.linalg.norm(dec[..., :2] - futures[..., :2], axis=-1)
    assert err[:, 0].mean() < 1.0 and err.mean() < 5.0


def test_ar_tokens_variant_is_supported():
    from lapla.config import validate_section

    params = validate_section("vla", {"variant": "ar_tokens"})
    assert params.num_candidates == 1 and params.uses_vqa


# ---------------------------------------------------------------------- a trained tiny ar_tokens
@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from lapla.data.schema import Layout
    from lapla.vla.train import fit_vla

    tmp = tmp_path_factory.mktemp("vla_ar")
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
    prior = write_prior(tmp)
    params = vla_params(tmp, data, variant="ar_tokens", kdisk_size=16, train={"steps": 4})
    result = fit_vla(params, layout, str(prior), 0, log=lambda *a: None)
    batch = next(iter(result.datamodule.train_dataloader()))
    return dict(tmp=tmp, layout=layout, data=data, params=params, result=result, batch=batch)


def _fresh(env):
    """An untrained ar_tokens model + module on a freshly loaded backbone (the fixture's codebook)."""
    from lapla.vla.backbone import load_backbone
    from lapla.vla.train import build_module

    result = env["result"]
    backbone, tok = load_backbone(result.backbone_dir)
    return build_module(
        env["params"],
        env["layout"],
        backbone,
        tok,
        result.prior,
        result.model.seq.n_visual,
        0,
        codebook=result.model.codebook.numpy(),
    )


def test_fit_trains_the_action_vocabulary(env):
    result = env["result"]
    model = result.model
    assert result.global_step == 4
    assert model.K == len(model.codebook) <= 16 and model.codebook.shape[1] == 3
    assert model.action_ids == list(range(model.base_vocab, model.base_vocab + model.K))
    emb = model.emu.get_input_embeddings()
    assert emb.num_embeddings == model.base_vocab + model.K == len(model.tokenizer)
    assert result.counts["action_rows"] == 2 * model.K * model.emu.config.text_config.hidden_size
    assert "val/l2_1s" in result.callback_metrics  # validation decodes greedily


def test_loss_decreases_on_a_tiny_batch(env):
    model, module = _fresh(env)
    batch = env["batch"]
    assert "vqa_ids" in batch  # the VQA suffix as in M3
    opt = module.configure_optimizers()["optimizer"]
    for g in opt.param_groups:
        g["lr"] = 0.02
    losses = []
    for _ in range(12):
        res = module.losses(batch)
        opt.zero_grad()
        res["loss"].backward()
        opt.step()
        losses.append(res["loss_plan"].item())
    assert "loss_vqa" in res
    assert losses[-1] < 0.7 * losses[0], losses


def test_new_rows_get_gradients_original_rows_do_not(env):
    model, module = _fresh(env)
    names = set(model.trainable_names())
    assert set(NEW_ROWS) <= names
    assert all("lora_" in n or n.startswith(("phi_hist.", "phi_route.")) or n in NEW_ROWS for n in names), names
    emb, head = model.emu.get_input_embeddings(), model.emu.lm_head
    assert not emb.base.weight.requires_grad and not head.base.weight.requires_grad
    base = {n: p.detach().clone() for n, p in model.named_parameters() if not p.requires_grad}
    new = {n: p.detach().clone() for n, p in model.named_parameters() if n in NEW_ROWS}
    opt = module.configure_optimizers()["optimizer"]
    opt.zero_grad()
    module.losses(env["batch"])["loss"].backward()
    assert emb.base.weight.grad is None and head.base.weight.grad is None
    assert emb.new_rows.grad is not None and emb.new_rows.grad.abs().sum() > 0
    assert head.new_rows.grad is not None and (head.new_rows.grad.abs().sum(1) > 0).all()
    # only the rows of the tokens in the batch's targets get an embedding gradient
    used = torch.unique(model.action_targets(env["batch"])[0])
    hit = emb.new_rows.grad.abs().sum(1) > 0
    assert hit[used].all() and hit.sum() <= len(used)
    opt.step()
    after = dict(model.named_parameters())
    assert all(torch.equal(base[n], after[n]) for n in base)  # the original vocabulary is bitwise unchanged
    assert all(not torch.equal(new[n], after[n]) for n in new)
    state = model.trainable_state_dict()
    assert set(NEW_ROWS) <= set(state) and state[NEW_ROWS[0]].shape == (model.K, emb.embedding_dim)


def test_kv_cached_greedy_equals_uncached(env):
    model, batch = env["result"].model, env["batch"]
    model.eval()
    lengths = []
    hook = model.text_model.register_forward_pre_hook(
        lambda m, a, kw: lengths.append(
            (kw.get("inputs_embeds") if kw.get("input_ids") is None else kw["input_ids"]).shape[1]
        ),
        with_kwargs=True,
    )
    try:
        cached = model.generate(batch, use_cache=True)
    finally:
        hook.remove()
    plain = model.generate(batch, use_cache=False)
    qs, t = model.seq.query_start, model.T
    assert lengths == [qs] + [1] * (t - 1)  # one prefill, then T-1 single-token steps on the cache
    assert torch.equal(cached["codes"], plain["codes"])
    torch.testing.assert_close(cached["logits"], plain["logits"], atol=1e-4, rtol=1e-4)
    # teacher forcing on the greedy tokens gives the decoding's logits (same positions, same inputs)
    from lapla.vla.ar_tokens import decode_codes

    forced = dict(
        batch,
        future=torch.from_numpy(decode_codes(cached["codes"].numpy(), model.codebook.numpy())).float(),
        future_valid=torch.ones_like(batch["future_valid"]),
    )
    with torch.no_grad():
        tf = model.teacher_forced(forced)
    assert torch.equal(tf["action_codes"], cached["codes"])
    torch.testing.assert_close(tf["action_logits"][..., model.base_vocab :], cached["logits"], atol=1e-4, rtol=1e-4)


def test_planner_load_and_plan(env):
    from safetensors.torch import load_file

    from lapla.data.shards import iter_frames
    from lapla.vla.ar_tokens import decode_codes
    from lapla.vla.planner import CONFIG, TRAINED, Planner, export_planner

    result, params, layout = env["result"], env["params"], env["layout"]
    export_planner(result, params, layout, params.output, {"x": 1.0})
    trained = load_file(f"{params.output}/{TRAINED}")
    assert set(NEW_ROWS) <= set(trained)
    config = json.loads((env["tmp"] / "planner" / CONFIG).read_text())
    assert np.allclose(config["extra"]["kdisk_codebook"], result.model.codebook.numpy())
    planner = Planner.load(params.output)
    for n in NEW_ROWS:
        assert torch.equal(dict(planner.model.named_parameters())[n], trained[n])
    frame = next(iter_frames(str(env["data"]), "val"))
    obs = {"images": frame.images, "ego_history": frame.ego_history, "command": frame.command, "speed": 3.0}
    out = planner.plan(obs)
    assert out["candidates"].shape == (1, layout.future_steps, 3)
    assert out["plan"].shape == (layout.future_steps, 3)
    assert np.isfinite(out["candidates"]).all()
    np.testing.assert_array_equal(out["plan"], out["candidates"][0])
    batch = planner.batch(obs)
    with torch.no_grad():
        ref = result.model(batch)
    tokens = ref["tokens"][0].numpy()
    assert set(tokens) <= set(result.model.action_ids)
    np.testing.assert_allclose(out["candidates"], ref["candidates"][0].numpy(), atol=1e-5)
    codes = tokens - result.model.base_vocab
    chain = decode_codes(codes[None], planner.model.codebook.numpy())[0]
    np.testing.assert_allclose(out["plan"][:, :2], chain[:, :2], atol=1e-5)  # the tokens' chain ...
    assert assert_headed_along_travel(out["plan"]) > 0  # ... headed along its direction of travel


def test_decoded_tokens_head_along_their_path(env):
    """The chain's heading (which places the next token) is not the plan's: a token that turns
    0.3 rad while moving straight ahead, then a standing one, give yaws along the path."""
    from types import SimpleNamespace

    from lapla.vla.ar_tokens import ARTokensModel

    model = env["result"].model
    model.eval()
    with torch.no_grad():
        cands = model(env["batch"])["candidates"]
    assert assert_headed_along_travel(cands) > 0
    stub = SimpleNamespace(codebook=torch.tensor([[2.0, 0.0, 0.3], [0.0, 0.0, 0.0]]))
    plan = ARTokensModel.decode_codes(stub, torch.tensor([[0, 0, 0, 1, 1, 0]]))[0, 0]
    torch.testing.assert_close(plan[:, 2], torch.tensor([0.0, 0.3, 0.6, 0.6, 0.6, 0.9]))  # the chain: 0.3 .. 1.2
    assert assert_headed_along_travel(plan) == 4


def test_route_tokens_precede_the_instruction_and_steer_decoding(env):
    """ar_tokens reads LaPla's conditioning [V, A, R, N]: a_0 is predicted from the last real
    instruction token, after the route tokens, so the route changes the first action's logits."""
    model, _ = _fresh(env)
    model.eval()
    batch = {k: v for k, v in env["batch"].items()}
    batch["route_valid"] = torch.ones_like(batch["route_valid"])
    emb, mask, last = model.context(batch)
    seq = model.seq
    assert seq.n_route == env["params"].route_tokens == 8
    assert emb.shape[1] == seq.query_start and int(last.max()) < seq.query_start
    n_real = model.instr_mask[batch["command"].long()].sum(1)
    assert torch.equal(last, seq.query_start - seq.n_instruction + n_real - 1)
    with torch.no_grad():
        a = model.generate(batch)["logits"][:, 0]
        b = model.generate(dict(batch, route=batch["route"] + torch.tensor([0.0, 10.0])))["logits"][:, 0]
    assert not torch.allclose(a, b)


def test_vocabularies_of_both_corpora_and_their_reconstruction_ade(env):
    from lapla.vla.ar_tokens import fit_vocabulary, vocabulary_ade

    result = env["result"]
    corpus = str(env["data"] / "trajectories")
    ades = {}
    for name in ("prior", "frames"):
        for size in (2, 16):
            book = fit_vocabulary(result.train_enc, size, 0, name, corpus, env["layout"])
            assert book.ndim == 2 and book.shape[1] == 3 and 1 <= len(book) <= size
            ades[name, size] = vocabulary_ade(book, result.val_enc)
            assert np.isfinite(ades[name, size]) and ades[name, size] >= 0
    assert ades["frames", 16] < ades["frames", 2] and ades["prior", 16] < ades["prior", 2]
    # the trained model's vocabulary is the configured corpus's (vla.kdisk_corpus, default prior)
    assert env["params"].kdisk_corpus == "prior"
    book = fit_vocabulary(result.train_enc, env["params"].kdisk_size, 0, "prior", corpus, env["layout"])
    np.testing.assert_allclose(result.model.codebook.numpy(), book, atol=1e-6)


def test_plan_frame_route_tokenises_the_route_frame_future_and_warps_the_decoded_plan(env):
    """vla.plan_frame: route on the baseline, as on LaPla: its targets are the tokens of the
    future read along the route, and its greedy plan is warped back into the ego frame."""
    from lapla.vla.ar_tokens import encode_codes
    from lapla.vla.heads import with_heading
    from lapla.vla.route_frame import ego_to_route, route_to_ego

    model, _ = _fresh(env)
    model.eval()
    batch = dict(env["batch"])
    bend = torch.tensor([0.0, 4.0]) * (torch.arange(12, dtype=torch.float32)[:, None] / 11) ** 2
    batch["route"] = batch["route"] + bend  # a left curve
    batch["route_valid"] = torch.ones_like(batch["route_valid"])
    ego_codes, _ = model.action_targets(batch)
    with torch.no_grad():
        ego = model(batch)
    model.params = env["params"].model_copy(update={"plan_frame": "route"})
    try:
        codes, _ = model.action_targets(batch)
        with torch.no_grad():
            warped = model(batch)
    finally:
        model.params = env["params"]
    fut = batch["future"].double()
    route_future = with_heading(ego_to_route(fut[..., :2], batch["route"].double(), batch["route_valid"]))
    expected = encode_codes(route_future.numpy(), model.codebook.numpy())
    assert torch.equal(codes, torch.from_numpy(expected).to(codes.dtype))
    assert not torch.equal(codes, ego_codes)
    assert torch.equal(warped["tokens"], ego["tokens"])  # the same greedy tokens, read in another frame
    torch.testing.assert_close(
        warped["candidates"],
        with_heading(route_to_ego(ego["candidates"][..., :2], batch["route"], batch["route_valid"])),
    )
    assert_headed_along_travel(warped["candidates"])
