"""Open-loop planning metrics: hand-computed cases against the official UniAD / ST-P3 / AutoVLA
behaviour (see the docstring of lapla.eval.open_loop for the sources)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lapla.eval import metrics_cli
from lapla.eval import open_loop as ol

G = 200
T = 6
FAR_GT = (-40.0, 0.0)  # a GT waypoint whose footprint is far from every test cell


def empty_occ(s: int = 1) -> np.ndarray:
    return np.zeros((s, T, G, G), np.uint8)


def const_traj(xy, s: int = 1) -> np.ndarray:
    return np.broadcast_to(np.asarray(xy, np.float64), (s, T, 2)).copy()


def hits(waypoint, cells) -> bool:
    """Does a predicted waypoint (canonical) at step 1 collide with the given occupied cells?"""
    occ = empty_occ()
    for r, c in cells:
        occ[0, :, r, c] = 1
    steps = ol.per_step(const_traj(waypoint), const_traj(FAR_GT), np.ones((1, T)), occ)
    assert not steps["gt_collision"].any()
    return bool(steps["collision"][0, 0])


# --- footprint and its rasterisation ---------------------------------------------------------


def test_ego_footprint_cells_count_and_extent():
    fp = ol.ego_footprint_cells()
    assert fp.shape == (32, 2)
    # corners (-1.542..2.542 m forward, +-0.925 m lateral) - (-49.75) over 0.5 m:
    # rows 96.416..104.584 -> 97..104, cols 97.65..101.35 -> 98..101; row-major like skimage
    expected = [(r, c) for r in range(97, 105) for c in range(98, 102)]
    assert [tuple(x) for x in fp] == expected
    fp[0, 0] = -1  # a copy: the cached footprint is untouched
    assert ol.ego_footprint_cells()[0, 0] == 97


def test_point_in_polygon_codes():
    xp, yp = np.array([0.0, 2.0, 2.0, 0.0]), np.array([0.0, 0.0, 2.0, 2.0])
    assert ol._point_in_polygon(xp, yp, 1.0, 1.0) == 1  # inside
    assert ol._point_in_polygon(xp, yp, 2.0, 2.0) == 2  # vertex
    assert ol._point_in_polygon(xp, yp, 2.0, 1.0) == 3  # edge
    assert ol._point_in_polygon(xp, yp, 3.0, 1.0) == 0  # outside


def test_polygon_fallback_hand_cases():
    # square with integer vertices: boundary points are kept (skimage keeps vertices and edges)
    rr, cc = ol._polygon_fallback([0, 0, 2, 2], [0, 2, 2, 0])
    assert list(zip(rr, cc)) == [(r, c) for r in range(3) for c in range(3)]
    # right triangle: r + c <= 4
    rr, cc = ol._polygon_fallback([0, 0, 4], [0, 4, 0])
    assert sorted(zip(rr, cc)) == sorted((r, c) for r in range(5) for c in range(5) if r + c <= 4)
    assert len(rr) == 15
    # half-integer rectangle: rows 1..2, cols 1..3
    rr, cc = ol._polygon_fallback([0.5, 0.5, 2.5, 2.5], [0.5, 3.5, 3.5, 0.5])
    assert list(zip(rr, cc)) == [(r, c) for r in (1, 2) for c in (1, 2, 3)]
    # negative rows are never scanned (the scan starts at max(0, min))
    rr, cc = ol._polygon_fallback([-1.5, -1.5, 1.5, 1.5], [0.2, 1.8, 1.8, 0.2])
    assert list(zip(rr, cc)) == [(0, 1), (1, 1)]


def test_fallback_rasterises_the_ego_box_like_the_footprint():
    back, front, w = -4.084 / 2 + 0.5, 4.084 / 2 + 0.5, 1.85 / 2
    corners = (np.array([[back, w], [front, w], [front, -w], [back, -w]]) + 49.75) / 0.5
    rr, cc = ol._polygon_fallback(corners[:, 0], corners[:, 1])
    assert np.array_equal(np.stack([rr, cc], -1), ol.ego_footprint_cells())


def test_fallback_matches_skimage_when_installed():
    draw = pytest.importorskip("skimage.draw")
    rng = np.random.default_rng(0)
    for _ in range(20):
        r, c = rng.uniform(0, 12, 5), rng.uniform(0, 12, 5)
        a, b = ol._polygon_fallback(r, c), draw.polygon(r, c)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


# --- frames and grid layout -------------------------------------------------------------------


def test_frame_conversion_point_10m_ahead_2m_left():
    assert np.array_equal(ol.to_uniad_frame([10.0, 2.0]), [-2.0, 10.0])  # x right, y forward
    assert ol.to_uniad_frame(np.zeros((3, 6, 2))).shape == (3, 6, 2)
    # official lookup: row = trunc((10 + 49.75) / 0.5) = 119, col = trunc((-2 + 49.75) / 0.5) = 95
    assert tuple(ol.point_cell([10.0, 2.0])) == (119, 95)
    # the project's grid (lapla.data.bev) is the official layout: its cell (119, 95) holds the point
    from lapla.data.bev import rasterize_boxes

    grid = rasterize_boxes(np.array([[9.75, 2.25, 0.0, 0.5, 0.5]]))
    assert grid[119, 95] and grid.sum() == 1


def test_footprint_edges():
    # waypoint at the origin: rows 97..104 (the row grows forward), columns 98..101
    assert hits((0, 0), [(104, 98)])  # front-left corner cell
    assert hits((0, 0), [(97, 101)])  # rear-right corner cell
    assert not hits((0, 0), [(105, 98)])  # one row further ahead
    assert not hits((0, 0), [(96, 101)])  # one row further behind
    assert not hits((0, 0), [(104, 97)])  # one column further left
    assert not hits((0, 0), [(104, 102)])  # one column further right
    assert not hits((0, 0), [(95, 98)])


def test_truncation_at_cell_boundaries():
    # forward: +0.04 m -> +0.08 cells -> no shift; -0.04 m -> -0.08 cells -> one row back
    front_row, behind_row = 104, 96  # the footprint's front row, and the row behind its rear
    assert hits((0.04, 0), [(front_row, 99)]) and not hits((-0.04, 0), [(front_row, 99)])
    assert hits((-0.04, 0), [(behind_row, 99)]) and not hits((0.04, 0), [(behind_row, 99)])
    # lateral: 0.04 m left = -0.04 m right -> one column left; 0.04 m right -> no shift
    assert hits((0, 0.04), [(101, 97)]) and not hits((0, -0.04), [(101, 97)])
    assert hits((0, -0.04), [(101, 101)]) and not hits((0, 0.04), [(101, 101)])
    # not rounding: +0.26 m = 0.52 cells stays (rounding would shift), +0.5 m shifts exactly one
    assert hits((0.26, 0), [(front_row, 99)]) and not hits((0.26, 0), [(105, 99)])
    assert hits((0.5, 0), [(105, 99)]) and not hits((0.5, 0), [(97, 99)])


def test_footprint_is_clipped_to_the_grid():
    # 60 m ahead: every footprint row clamps to the last row
    assert hits((60.0, 0), [(199, 99)])
    assert not hits((60.0, 0), [(198, 99)])
    # 60 m to the right: every column clamps to 199
    assert hits((0, -60.0), [(101, 199)])


# --- the per-step core --------------------------------------------------------------------


def test_gt_collision_is_excluded_from_the_numerator_only():
    occ = empty_occ(2)
    occ[:, :, 104, 98] = 1  # in front of a footprint at the origin, every step
    pred = const_traj((0, 0), 2)
    gt = np.stack([const_traj((0, 0))[0], const_traj((10, 0))[0]])  # sample 0's GT also collides
    steps = ol.per_step(pred, gt, np.ones((2, T)), occ)
    assert steps["gt_collision"][0].all() and not steps["gt_collision"][1].any()
    assert not steps["collision"][0].any() and steps["collision"][1].all()
    out = ol.summarize(steps)
    assert out["per_step"]["collision"] == [50.0] * T  # 1 of 2 samples, not 1 of 1
    assert out["per_step"]["gt_collision"] == [50.0] * T
    assert out["uniad"]["collision_1s"] == 50.0


def test_masked_steps_count_zero_but_divide_by_all_samples():
    gt = np.zeros((2, T, 2))
    pred = gt.copy()
    pred[0, :, 0] += 1.0  # 1 m error everywhere
    pred[1, :, 1] += 3.0  # 3 m error everywhere ...
    mask = np.ones((2, T))
    mask[1, 4:] = 0  # ... but its steps 5 and 6 do not exist
    steps = ol.per_step(pred, gt, mask, empty_occ(2))
    assert steps["l2"][1, 4:].tolist() == [0.0, 0.0]
    out = ol.summarize(steps)
    assert out["per_step"]["l2"] == pytest.approx([2, 2, 2, 2, 0.5, 0.5])  # (1 + 0) / 2, not 1 / 1
    assert out["per_step"]["valid_fraction"] == [1, 1, 1, 1, 0.5, 0.5]
    assert out["uniad"]["l2_1s"] == pytest.approx(2.0)
    assert out["uniad"]["l2_3s"] == pytest.approx(0.5)


def test_missing_frame_255_is_fully_occupied_and_excluded():
    occ = empty_occ(2)
    occ[0, 5] = 255  # sample 0 has no step-6 frame
    occ[1, 5, 104, 98] = 1
    pred = const_traj((0, 0), 2)
    gt = const_traj((25, 0), 2)  # far ahead, in an unoccupied part of sample 1's grid
    mask = np.ones((2, T))
    mask[0, 5] = 0
    steps = ol.per_step(pred, gt, mask, occ)
    assert steps["gt_collision"][0, 5] and not steps["collision"][0, 5]  # both collide: excluded
    assert steps["collision"][1, 5] and not steps["gt_collision"][1, 5]
    assert not steps["collision"][:, :5].any()
    out = ol.summarize(steps)
    assert out["per_step"]["collision"][5] == 50.0  # 1 of both samples
    assert out["per_step"]["gt_collision"][5] == 50.0


# --- reductions ---------------------------------------------------------------------------------


def hand_steps() -> dict:
    l2 = np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [0.3, 0.4, 0.5, 0.6, 0.7, 0.8]] * 2)  # S = 4
    coll = np.zeros((4, T), bool)
    coll[0, 1] = coll[0, 3] = True  # sample A: steps 2 and 4
    coll[1, 3] = True  # sample B: step 4
    coll[2, 4] = True  # sample C: step 5
    return {"l2": l2, "collision": coll, "gt_collision": np.zeros((4, T), bool), "valid": np.ones((4, T), bool)}


def test_both_conventions_on_the_same_per_step_values():
    out = ol.summarize(hand_steps())
    assert out["num_samples"] == 4
    assert out["per_step"]["l2"] == pytest.approx([0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    assert out["per_step"]["collision"] == pytest.approx([0, 25, 0, 50, 25, 0])
    u, s = out["uniad"], out["stp3"]
    # UniAD: the values at steps 2, 4, 6
    assert [u["l2_1s"], u["l2_2s"], u["l2_3s"], u["l2_avg"]] == pytest.approx([0.3, 0.5, 0.7, 0.5])
    assert [u["collision_1s"], u["collision_2s"], u["collision_3s"], u["collision_avg"]] == pytest.approx(
        [25, 50, 0, 25]
    )
    # ST-P3: the means over steps 1..2, 1..4, 1..6
    assert [s["l2_1s"], s["l2_2s"], s["l2_3s"], s["l2_avg"]] == pytest.approx([0.25, 0.35, 0.45, 0.35])
    assert [s["collision_1s"], s["collision_2s"], s["collision_3s"]] == pytest.approx([12.5, 18.75, 100 / 6])
    assert s["collision_avg"] == pytest.approx((12.5 + 18.75 + 100 / 6) / 3)
    assert set(u) == set(s) == {f"{m}_{h}" for m in ("l2", "collision") for h in ("1s", "2s", "3s", "avg")}


def test_any_collision_option_is_its_own_reduction():
    a = ol.summarize(hand_steps())["any_collision"]
    # samples with a collision within 1 s: A; 2 s: A, B; 3 s: A, B, C (of 4)
    assert [a["collision_1s"], a["collision_2s"], a["collision_3s"], a["collision_avg"]] == pytest.approx(
        [25, 50, 75, 50]
    )
    assert set(a) == {"collision_1s", "collision_2s", "collision_3s", "collision_avg"}


def test_summarize_rejects_bad_steps():
    steps = hand_steps()
    steps["collision"] = steps["collision"][:, :5]
    with pytest.raises(ValueError, match="collision"):
        ol.summarize(steps)


# --- best-of-N ------------------------------------------------------------------------------


def test_oracle_selects_lowest_mean_l2_over_valid_steps():
    gt = np.zeros((1, T, 2))
    mask = np.ones((1, T))
    mask[0, 5] = 0
    cand = np.zeros((1, 3, T, 2))
    cand[0, 0, :, 0] = 1.0  # mean 1.0
    cand[0, 1, :, 0] = 0.5
    cand[0, 1, 5, 0] = 10.0  # mean 0.5 over valid steps (2.08 over all six)
    cand[0, 2, :, 0] = 0.7  # mean 0.7
    assert ol.oracle_index(cand, gt, mask).tolist() == [1]
    assert np.array_equal(ol.oracle_select(cand, gt, mask), cand[:, 1])
    # ties go to the first candidate; a sample with no valid step takes candidate 0
    tie = np.stack([cand[0, 2], cand[0, 2]])[None]
    assert ol.oracle_index(tie, gt, mask).tolist() == [0]
    assert ol.oracle_index(cand, gt, np.zeros((1, T))).tolist() == [0]


def test_evaluate_with_candidates_adds_an_oracle_block():
    gt = np.zeros((2, T, 2))
    pred = gt + np.array([2.0, 0.0])
    cand = np.zeros((2, 4, T, 2))
    cand += np.array([3.0, 2.0, 1.0, 4.0])[None, :, None, None] * np.array([0.0, 1.0])
    mask = np.ones((2, T))
    res = ol.evaluate(pred, gt, mask, empty_occ(2), candidates=cand)
    assert res["uniad"]["l2_1s"] == pytest.approx(2.0)
    assert res["oracle"]["uniad"]["l2_1s"] == pytest.approx(1.0)  # candidate 2, 1 m off
    assert res["oracle"]["num_candidates"] == 4
    assert "oracle" not in res["oracle"]


# --- evaluate, ST-P3 occupancy variant, flattening ------------------------------------------------


def test_evaluate_equals_summarize_of_per_step():
    rng = np.random.default_rng(1)
    pred, gt = rng.normal(0, 3, (3, T, 2)), rng.normal(0, 3, (3, T, 2))
    occ = (rng.random((3, T, G, G)) < 0.02).astype(np.uint8)
    mask = np.ones((3, T))
    assert ol.evaluate(pred, gt, mask, occ) == ol.summarize(ol.per_step(pred, gt, mask, occ))


def test_stp3_occupancy_variant_includes_pedestrians():
    channels = np.zeros((1, T, 2, G, G), bool)
    channels[0, :, 1, 104, 98] = True  # a pedestrian in front of the ego, no vehicle
    vehicles, both = ol.split_occupancy(channels)
    assert vehicles.shape == (1, T, G, G) and not vehicles.any() and both[0, 0, 104, 98]
    res = ol.evaluate(const_traj((0, 0)), const_traj(FAR_GT), np.ones((1, T)), vehicles, occupancy_stp3=both)
    assert res["uniad"]["collision_1s"] == 0.0
    assert res["stp3"]["collision_1s"] == 100.0
    assert res["per_step"]["collision_stp3"] == [100.0] * T


def test_flatten_metrics_keys_are_stable_and_namespaced():
    gt = np.zeros((1, T, 2))
    res = ol.evaluate(gt + 1.0, gt, np.ones((1, T)), empty_occ(), candidates=np.zeros((1, 2, T, 2)))
    flat = ol.flatten_metrics(res)
    for key in (
        "open_loop/uniad/l2_1s",
        "open_loop/uniad/collision_avg",
        "open_loop/stp3/collision_avg",
        "open_loop/stp3/l2_3s",
        "open_loop/any_collision/collision_3s",
        "open_loop/per_step/l2_t6",
        "open_loop/num_samples",
        "open_loop/oracle/uniad/l2_1s",
        "open_loop/oracle/num_candidates",
    ):
        assert key in flat, key
    assert all(isinstance(v, float) for v in flat.values())
    assert flat["open_loop/uniad/l2_1s"] == pytest.approx(np.sqrt(2))
    assert flat["open_loop/oracle/uniad/l2_1s"] == 0.0
    assert "x/uniad/l2_1s" in ol.flatten_metrics(res, prefix="x")


def test_matches_a_literal_transcription_of_the_official_steps():
    """Random waypoints on and near cell boundaries, checked against the official sequence of
    operations in float32 torch (negate x in update, *[-1, 1] in evaluate_coll, swap, / dx,
    + rc in numpy, astype(int32), clip, np.any)."""
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(7)
    s = 30
    base = rng.integers(-30, 30, (s, T, 2)) * 0.25
    jitter = rng.choice([0.0, 0.04, -0.04, 0.249, -0.251], (s, T, 2))
    pred = base + jitter
    gt = pred + rng.choice([0.0, 0.5, 3.0], (s, 1, 1)) * rng.normal(size=(s, T, 2))
    occ = (rng.random((s, T, G, G)) < 0.03).astype(np.uint8)
    occ[rng.random((s, T)) < 0.1] = 255
    official_occ = occ
    rc = ol.ego_footprint_cells()
    dx = torch.tensor([0.5, 0.5])

    def single(traj, seg):  # traj (6, 2) float32 tensor in evaluate_coll's frame
        t = traj.clone()[:, [1, 0]]
        cells = (t / dx).numpy()[:, None, :] + rc
        r = np.clip(cells[..., 0].astype(np.int32), 0, G - 1)
        c = np.clip(cells[..., 1].astype(np.int32), 0, G - 1)
        return np.array([np.any(seg[k, r[k], c[k]]) for k in range(T)])

    def autovla_frame(xy):  # AutoVLA: swap, then negate the new x
        t = torch.tensor(xy, dtype=torch.float32)[:, [1, 0]]
        t[:, 0] = -t[:, 0]
        return t

    counts = np.zeros(T)
    for i in range(s):
        p, g = autovla_frame(pred[i]), autovla_frame(gt[i])
        p[:, 0], g[:, 0] = -p[:, 0], -g[:, 0]  # update
        p, g = p * torch.tensor([-1.0, 1.0]), g * torch.tensor([-1.0, 1.0])  # evaluate_coll
        gt_coll = single(g, official_occ[i])
        counts += single(p, official_occ[i]) & ~gt_coll
    steps = ol.per_step(pred, gt, np.ones((s, T)), occ)
    assert np.array_equal(steps["collision"].sum(axis=0), counts)
    assert counts.sum() > 0  # the case is not vacuous


# --- the file front end ---------------------------------------------------------------------------


def write_npz(path, **arrays):
    np.savez(path, **arrays)
    return str(path)


def good_arrays(s: int = 2) -> dict:
    gt = np.zeros((s, T, 2))
    gt[..., 0] = np.arange(1, T + 1) * 2.0
    pred = gt + np.array([0.0, 0.5])
    occ = np.zeros((s, T, G, G), np.uint8)
    for t in range(1, T + 1):  # sample 0: a cell only the prediction's footprint covers
        # pred at x = 2t, 0.5 m left: official rows 97+4t..104+4t, columns 97..100 (GT: 98..101)
        occ[0, t - 1, 100 + 4 * t, 97] = 1
    occ[1, 5] = 255
    mask = np.ones((s, T), bool)
    mask[1, 5] = False
    return {"pred_xy": pred, "gt_xy": gt, "gt_mask": mask, "occupancy": occ}


def test_cli_round_trip(tmp_path):
    arrays = good_arrays()
    arrays["candidates"] = np.stack([arrays["pred_xy"], arrays["gt_xy"]], axis=1)
    src = write_npz(tmp_path / "in.npz", **arrays)
    out = tmp_path / "sub" / "metrics.json"
    assert metrics_cli.run(src, str(out)) == 0
    result = json.loads(out.read_text())
    expected = ol.evaluate(
        arrays["pred_xy"], arrays["gt_xy"], arrays["gt_mask"], arrays["occupancy"], candidates=arrays["candidates"]
    )
    assert result == json.loads(json.dumps(expected))
    assert result["uniad"]["l2_1s"] == pytest.approx(0.5)
    assert result["per_step"]["l2"][5] == pytest.approx(0.25)  # sample 1's step 6 is masked
    assert result["oracle"]["uniad"]["l2_avg"] == 0.0
    assert result["per_step"]["collision"][:5] == [50.0] * 5
    assert result["per_step"]["gt_collision"][5] == 50.0  # the 255 frame
    assert metrics_cli.main(["--input", src, "--output", str(tmp_path / "m2.json")]) == 0
    assert [p.name for p in out.parent.iterdir()] == ["metrics.json"]  # no temporary left behind


def _bad(name):
    a = good_arrays()
    if name == "grid":
        a["occupancy"] = np.zeros((2, T, 100, 100), np.uint8)
    elif name == "nan":
        a["pred_xy"][1, 3, 0] = np.nan
    elif name == "gt_shape":
        a["gt_xy"] = a["gt_xy"][:, :5]
    elif name == "samples":
        a["gt_mask"] = a["gt_mask"][:1]
    elif name == "missing":
        del a["gt_mask"]
    elif name == "unknown":
        a["candidate"] = a["pred_xy"][:, None]
    elif name == "candidates":
        a["candidates"] = np.zeros((2, 3, T, 3))
    elif name == "mixed255":
        a["occupancy"][0, 2, 10, 10] = 255
    elif name == "dtype":
        a["occupancy"] = a["occupancy"].astype(np.float32)
    elif name == "mask_values":
        a["gt_mask"] = a["gt_mask"].astype(np.int64) * 2
    return a


@pytest.mark.parametrize(
    "case, words",
    [
        ("grid", ["occupancy", "(2, 6, 100, 100)"]),
        ("nan", ["pred_xy", "NaN", "(2, 6, 2)"]),
        ("gt_shape", ["gt_xy", "(2, 5, 2)"]),
        ("samples", ["gt_mask", "(1, 6)"]),
        ("missing", ["missing", "gt_mask"]),
        ("unknown", ["unknown", "candidate"]),
        ("candidates", ["candidates", "(2, 3, 6, 3)"]),
        ("mixed255", ["occupancy", "255", "[0, 2]"]),
        ("dtype", ["occupancy", "float32"]),
        ("mask_values", ["gt_mask", "0/1"]),
    ],
)
def test_cli_rejects_bad_input(tmp_path, capsys, case, words):
    src = write_npz(tmp_path / "in.npz", **_bad(case))
    out = tmp_path / "metrics.json"
    out.write_text("previous\n")
    assert metrics_cli.run(src, str(out)) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)
    assert out.read_text() == "previous\n"  # nothing written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.npz", "metrics.json"]


def test_cli_rejects_unreadable_files(tmp_path, capsys):
    out = tmp_path / "metrics.json"
    assert metrics_cli.run(str(tmp_path / "nope.npz"), str(out)) == 2
    assert "not found" in capsys.readouterr().err
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    assert metrics_cli.run(str(junk), str(out)) == 2
    assert "junk.npz" in capsys.readouterr().err
    assert not out.exists()
