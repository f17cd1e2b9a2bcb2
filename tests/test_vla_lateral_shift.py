"""vla.train.lateral_shift_m: training samples moved sideways (route shifted, future bent back to the
lane), drawn per sample and epoch from the seed; refused on a dataset whose route starts at the ego."""

from __future__ import annotations

import os
from types import SimpleNamespace

import pytest
import torch
from test_vla_common import vla_params

os.environ.setdefault("OMP_NUM_THREADS", "1")

F, P, R = 6, 4, 12


def layout(anchor: str):
    from lapla.data.schema import Layout

    return Layout(
        cameras=("CAM_A",),
        history_frames=1,
        history_steps=P,
        future_steps=F,
        dt=0.5,
        image_width=16,
        image_height=16,
        route_anchor=anchor,
    )


def encoded(n: int = 12):
    from lapla.vla.data import Encoded

    g = torch.Generator().manual_seed(0)
    route = torch.stack([torch.arange(1, R + 1) * 5.0, torch.zeros(R)], -1)[None].repeat(n, 1, 1)
    future = torch.stack([torch.arange(1, F + 1) * 4.0, torch.randn(F, generator=g), torch.zeros(F)], -1)
    valid = torch.ones(n, dtype=torch.bool)
    valid[-2:] = False  # two samples without a route
    return Encoded(
        sample_id=[f"s{i}" for i in range(n)],
        visual_ids=torch.zeros(n, 4, dtype=torch.long),
        hist_feat=torch.zeros(n, P, 3),
        future=future[None].repeat(n, 1, 1),
        future_valid=torch.ones(n, F, dtype=torch.bool),
        command=torch.zeros(n, dtype=torch.long),
        vqa=[[] for _ in range(n)],
        route=route,
        route_valid=valid,
    )


def params(tmp_path, **train):
    return vla_params(tmp_path, tmp_path / "data", vqa_weight=0.0, train={"batch_size": 4, **train})


def test_recovery_profile_is_a_smoothstep_to_the_recovery_time():
    from lapla.vla.data import recovery_profile

    s = recovery_profile(F, 0.5, 2.0)  # t = 0.5 .. 3.0 s
    assert s.shape == (F,) and float(s[0]) == pytest.approx(0.15625)  # u = 0.25: 3u^2 - 2u^3
    assert torch.all(s[1:] >= s[:-1]) and torch.all(s[3:] == 1.0)  # reached at 2.0 s, kept after


def test_lateral_shift_moves_the_route_and_bends_the_future_back():
    from lapla.vla.data import lateral_shift, recovery_profile

    e = encoded()
    route0, future0 = e.route[0].clone(), e.future[0].clone()
    s = recovery_profile(F, 0.5, 2.5)
    route, future = lateral_shift(e.route[0], e.future[0], 0.8, s)
    assert torch.allclose(route[:, 1], route0[:, 1] - 0.8) and torch.equal(route[:, 0], route0[:, 0])
    assert torch.allclose(future[:, 1], future0[:, 1] - 0.8 * s)
    assert torch.allclose(future[-1, 1], future0[-1, 1] - 0.8)  # back on the recorded path (the lane)
    assert abs(float(future[0, 1] - future0[0, 1])) < 0.8 * 0.2  # 0.5 s in: most of the offset still there
    assert torch.equal(future[:, [0, 2]], future0[:, [0, 2]])
    assert torch.equal(e.route[0], route0) and torch.equal(e.future[0], future0)  # the encoded data untouched


def test_training_samples_are_shifted_per_sample_and_epoch_and_val_is_not(tmp_path):
    from lapla.vla.data import VLADataModule

    e = encoded()
    p = params(tmp_path, lateral_shift_m=1.0, lateral_shift_share=1.0)
    dm = VLADataModule(e, e, SimpleNamespace(pad_token_id=0), p, seed=3, layout=layout("lane"))
    ds = dm.train_dataloader().dataset
    offsets = []
    for key in range(len(e)):
        item = ds[key]
        offset = float(e.route[key, 0, 1] - item["route"][0, 1])
        if not bool(e.route_valid[key]):
            assert offset == 0.0 and torch.equal(item["future"], e.future[key])  # no route: left as recorded
            continue
        assert 0 < abs(offset) <= 1.0
        assert torch.allclose(item["future"][-1, 1], e.future[key, -1, 1] - offset, atol=1e-6)
        offsets.append(offset)
    assert min(offsets) < 0 < max(offsets)  # both sides
    again = ds[0]["route"][0, 1]
    assert float(again) == pytest.approx(float(e.route[0, 0, 1]) - offsets[0])  # the same draw for the same key
    next_epoch = float(e.route[0, 0, 1] - ds[len(e)]["route"][0, 1])
    assert next_epoch != pytest.approx(offsets[0])  # another draw in the next epoch
    val = next(iter(dm.val_dataloader()))
    assert torch.equal(val["route"], e.route[:4]) and torch.equal(val["future"], e.future[:4])


def test_share_zero_or_no_shift_leaves_every_sample(tmp_path):
    from lapla.vla.data import VLADataModule

    e = encoded()
    for train in ({"lateral_shift_m": 0.0}, {"lateral_shift_m": 1.0, "lateral_shift_share": 0.0}):
        dm = VLADataModule(e, e, SimpleNamespace(pad_token_id=0), params(tmp_path, **train), 0, layout("ego"))
        ds = dm.train_dataloader().dataset
        assert all(torch.equal(ds[k]["route"], e.route[k]) for k in range(len(e)))


def test_refused_on_a_dataset_whose_route_starts_at_the_ego(tmp_path):
    from lapla.vla.data import VLADataModule, lateral_shift_error

    e = encoded()
    p = params(tmp_path, lateral_shift_m=1.0)
    with pytest.raises(ValueError, match="route_anchor: lane.*route_anchor = ego"):
        VLADataModule(e, e, SimpleNamespace(pad_token_id=0), p, 0, layout("ego"))
    assert lateral_shift_error(layout("lane")) == ""
    from lapla.config import ParamsError

    with pytest.raises((ParamsError, ValueError), match="lateral_shift_m"):
        params(tmp_path, lateral_shift_m=-0.5)
