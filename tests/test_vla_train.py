"""Training the VLA: frozen prior untouched, checkpoints hold only trained tensors, resume equals an
uninterrupted run, a changed config starts fresh, and the exported Planner plans."""

from __future__ import annotations

import json
import os
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from conftest import FrameFactory
from test_vla_common import vla_params, write_dataset, write_prior

os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)

STEPS = 6  # 8 train frames, batch 4: 2 steps an epoch, 3 epochs


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from lapla.data.schema import Layout

    tmp = tmp_path_factory.mktemp("vla_train")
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
    return tmp, layout, data, write_prior(tmp)


def _fit(setup, name, callbacks=(), log=None, **changes):
    from lapla.vla.train import fit_vla

    tmp, layout, data, prior = setup
    changes["train"] = {"steps": STEPS, **changes.get("train", {})}
    params = vla_params(tmp / name, data, **changes)
    messages = []
    result = fit_vla(params, layout, str(prior), 0, callbacks=callbacks, log=messages.append)
    return result, params, messages


@pytest.fixture(scope="module")
def trained(setup):
    return _fit(setup, "a")


class Kill(L.Callback):
    """Simulates a killed run: dies in the middle of the second epoch (last.ckpt is epoch 1's)."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == 3:
            raise RuntimeError("simulated kill")


def _state(result):
    return result.model.trainable_state_dict()


def test_frozen_decoder_bitwise_unchanged(setup, trained):
    from lapla.prior.frozen import load_frozen

    result, _, _ = trained
    fresh = load_frozen(setup[3]).state_dict()
    after = result.prior.state_dict()
    assert set(fresh) == set(after)
    for k in fresh:  # decoder, encoder, codebooks (EMA buffers) and feature scale, bitwise
        assert torch.equal(fresh[k], after[k]), k
    assert result.global_step == STEPS
    assert any("f_dec" in k for k in fresh)


def test_checkpoint_holds_only_trained_tensors(trained):
    from lapla.vla.train import LAST

    result, params, _ = trained
    ckpt = torch.load(f"{params.checkpoints}/{LAST}", map_location="cpu", weights_only=True)
    names = {f"model.{n}" for n in result.model.trainable_names()}
    assert set(ckpt["state_dict"]) == names
    assert ckpt["lapla_config_hash"] == result.config_hash
    assert ckpt["lapla_config"]["vla"]["variant"] == "M3"
    assert ckpt["optimizer_states"]
    trained_numel = sum(v.numel() for v in ckpt["state_dict"].values())
    assert trained_numel == result.counts["trainable"] < result.counts["backbone"] / 4


def test_resume_after_kill_equals_uninterrupted(setup, trained):
    with pytest.raises(RuntimeError, match="simulated kill"):
        _fit(setup, "b", callbacks=[Kill()])
    resumed, _, messages = _fit(setup, "b")
    assert any("resuming from" in m for m in messages), messages
    assert resumed.resumed and resumed.global_step == STEPS
    a, b = _state(trained[0]), _state(resumed)
    assert set(a) == set(b)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)
    # a changed config does not resume: it says so and starts fresh
    again, _, messages = _fit(setup, "b", smooth_l1_beta=0.25)
    assert any("starting fresh" in m for m in messages) and not again.resumed


class _Bomb:
    def __reduce__(self):
        return (os.system, ("touch EXECUTED",))


def test_a_planted_or_truncated_last_ckpt_is_set_aside(setup, trained, tmp_path, monkeypatch):
    """A last.ckpt of this very config that is a pickle (or a truncated file) is refused in one
    line naming it, moved to last.ckpt.rejected, and the run starts fresh; nothing of it runs."""
    import json

    from lapla.vla.train import LAST

    monkeypatch.chdir(tmp_path)
    result, params, _ = trained
    for name, payload in (("bomb", None), ("truncated", b"PK\x03\x04 not a zip")):
        again = _fit(setup, name)[1]  # a finished run of this config: last.ckpt + sidecar
        last = Path(again.checkpoints) / LAST
        if payload is None:
            torch.save({"state_dict": _Bomb()}, last)
        else:
            last.write_bytes(payload)
        fresh, _, messages = _fit(setup, name)
        lines = [m for m in messages if "rejected" in m]
        assert len(lines) == 1 and str(last) in lines[0] and "\n" not in lines[0], messages
        assert "weights_only=False" not in lines[0]
        assert not fresh.resumed and fresh.checkpoint_rejected == f"{last}.rejected"
        assert Path(f"{last}.rejected").is_file() and last.is_file()  # set aside; the fresh run wrote its own
        assert json.loads(last.with_suffix(".json").read_text())["global_step"] == STEPS
    assert not (tmp_path / "EXECUTED").exists()


def test_planner_export_load_and_plan(setup, trained):
    from lapla.data.shards import iter_frames
    from lapla.vla.planner import Planner, export_planner

    tmp, layout, data, _ = setup
    result, params, _ = trained
    export_planner(result, params, layout, params.output, {"x": 1.0})
    planner = Planner.load(params.output)
    frame = next(iter_frames(str(data), "val"))
    obs = {"images": frame.images, "ego_history": frame.ego_history, "command": frame.command, "speed": 3.0}
    out = planner.plan(obs)
    assert out["candidates"].shape == (params.candidates, layout.future_steps, 3)
    assert out["plan"].shape == (layout.future_steps, 3)
    assert np.isfinite(out["candidates"]).all()
    # the loaded planner reproduces the trained model's candidates
    batch = planner.batch(obs)
    with torch.no_grad():
        ref = result.model(batch)["candidates"][0].numpy()
    np.testing.assert_allclose(out["candidates"], ref, atol=1e-5)
    assert any(np.allclose(out["plan"], c) for c in out["candidates"])  # medoid: a real candidate
    with pytest.raises(ValueError, match="images"):
        planner.plan({**obs, "images": obs["images"][:1]})


def test_two_fits_from_scratch_write_the_same_backbone_and_weights(setup):
    """The same params and data give byte-identical planner files (the backbone, with its image
    tokenizer pretrained, and the trained weights): no timing or run state is stored in them, so the
    artifact digest is reproducible (config.json differs here only by the two runs' paths)."""
    from lapla.vla.planner import export_planner

    tmp, layout, _, _ = setup
    dirs = []
    for name in ("same-1", "same-2"):
        result, params, _ = _fit(setup, name, backbone={"vq_pretrain_steps": 2})
        export_planner(result, params, layout, params.output, {"val/l2_3s": 1.0, "stage_seconds": 1.0 + len(dirs)})
        dirs.append(Path(params.output))
    files = sorted(
        p.relative_to(dirs[0])
        for p in dirs[0].rglob("*")
        if p.is_file() and p.name != "config.json" or p.parent.name == "backbone"
    )
    assert "backbone/lapla_backbone.json" in {str(f) for f in files} and "trained.safetensors" in {
        str(f) for f in files
    }
    for f in files:
        assert (dirs[0] / f).read_bytes() == (dirs[1] / f).read_bytes(), f
    assert "seconds" not in json.loads((dirs[0] / "backbone" / "lapla_backbone.json").read_text())["vq_pretrain"]


def test_planner_tokenises_each_view_once(setup, trained, monkeypatch):
    """The visual-token cache: a frame's views seen again (as the history frame, or re-planned by an
    input check) are not tokenised again, and the ids (so the plans) equal uncached tokenising."""
    from lapla.data.images import decode_image
    from lapla.data.shards import iter_frames
    from lapla.vla.backbone import frame_images, visual_token_ids
    from lapla.vla.planner import Planner, export_planner

    tmp, layout, data, _ = setup
    result, params, _ = trained
    export_planner(result, params, layout, params.output, {"x": 1.0})
    planner = Planner.load(params.output)
    frames = list(iter_frames(str(data), "val"))[:3]
    size = params.backbone.image_size
    for frame in frames:
        obs = {"images": frame.images, "ego_history": frame.ego_history, "command": frame.command}
        uncached = visual_token_ids(planner.backbone, frame_images(frame.images, size)).view(1, -1)
        assert torch.equal(planner.batch(obs)["visual_ids"], uncached)
    n = len(frames[0].images)
    distinct = len({bytes(im) for fr in frames for im in fr.images})  # consecutive frames share a view
    assert planner.tokens.misses == distinct and planner.tokens.hits == 3 * n - distinct
    hits, misses = planner.tokens.hits, planner.tokens.misses
    obs = {"images": frames[0].images, "ego_history": frames[0].ego_history, "command": frames[0].command}
    first = planner.plan(obs)["plan"]
    planner.plan({**obs, "command": (int(frames[0].command) + 1) % 3})  # the command check's re-plan
    assert (planner.tokens.hits - hits, planner.tokens.misses - misses) == (2 * n, 0)
    np.testing.assert_array_equal(planner.plan(obs)["plan"], first)  # a cached plan is the same plan
    # decoded arrays are keyed by content: the same pixels as another array hit, a changed pixel misses
    arrays = [decode_image(im) for im in frames[1].images]
    planner.batch({**obs, "images": [a.copy() for a in arrays]})
    planner.batch({**obs, "images": [a.copy() for a in arrays]})
    hits, misses = planner.tokens.hits, planner.tokens.misses
    arrays[0][0, 0, 0] ^= 1
    planner.batch({**obs, "images": arrays})
    assert (planner.tokens.hits - hits, planner.tokens.misses - misses) == (n - 1, 1)
    # the blank check: every black view is the same view, tokenised once; the same ids as without
    # the cache; and the cache keeps at most its size
    import lapla.vla.backbone as backbone

    blank_ids = visual_token_ids(planner.backbone, frame_images(frames[0].images, size, blank=True)).view(1, -1)
    tokenised = []
    monkeypatch.setattr(
        backbone, "visual_token_ids", lambda m, px: tokenised.append(len(px)) or visual_token_ids(m, px)
    )
    assert torch.equal(planner.batch(obs, blank=True)["visual_ids"], blank_ids)
    planner.plan({**obs, "images": frames[1].images}, blank=True)
    assert tokenised == [1]  # one black view, tokenised once for both frames
    assert len(planner.tokens._ids) <= planner.tokens.size


@pytest.mark.parametrize("variant", ["M1", "M2", "M3_no_vqa"])
def test_variants_train(setup, variant):
    result, params, _ = _fit(setup, variant, variant=variant, train={"steps": 2})
    names = result.model.trainable_names()
    assert result.global_step == 2
    if variant == "M1":
        assert any(n.startswith("head.") for n in names) and result.model.prior is None
    if variant == "M2":
        assert any(n.startswith("decoder.") for n in names)
    if variant == "M3_no_vqa":
        assert not params.uses_vqa


def test_finetune_variant_stage_writes_beside_the_default():
    import importlib.util

    from lapla.config import ParamsError, validate_section

    spec = importlib.util.spec_from_file_location(
        "finetune_stage", Path(__file__).parents[1] / "pipeline" / "finetune.py"
    )
    stage = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stage)
    params = validate_section("vla", {"checkpoints": "models/finetune", "output": "models/planner"})
    same, name = stage.variant_params(params, None)
    assert same is params and name == "finetune"
    ar, name = stage.variant_params(params, "ar_tokens")
    assert (ar.variant, ar.checkpoints, ar.output, name) == (
        "ar_tokens",
        "models/finetune_ar_tokens",
        "models/planner_ar_tokens",
        "finetune_ar_tokens",
    )
    assert ar.lora == params.lora and ar.train == params.train
    with pytest.raises(ParamsError, match="vla.variant"):
        stage.variant_params(params, "M9")


def test_run_history_stays_out_of_the_planner_artifact(setup, trained, tmp_path):
    """Timings and the resume flag are the run's, not the model's: the same weights exported after a
    run that went through and after one that was killed and resumed have one digest."""
    from lapla.vla.planner import artifact_digest, export_planner

    _, layout, _, _ = setup
    result, params, _ = trained
    a, b = tmp_path / "a", tmp_path / "b"
    export_planner(result, params, layout, a, {"val/l2_3s": 1.5, "train_seconds": 12.0, "resumed": False})
    export_planner(
        result, params, layout, b, {"val/l2_3s": 1.5, "train_seconds": 99.0, "backbone_seconds": 3.0, "resumed": True}
    )
    assert artifact_digest(a) == artifact_digest(b)
    import json

    assert json.loads((a / "config.json").read_text())["metrics"] == {"val/l2_3s": 1.5}
