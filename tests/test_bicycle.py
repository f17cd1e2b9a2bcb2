"""Kinematic-bicycle rollouts for the prior's trajectory corpus."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from conftest import sections, tiny_params

from lapla.data.schema import TRAJECTORY_SCHEMA
from lapla.data.sources import bicycle

DT = 0.5


def corpus(count=300, seed=0, **kwargs):
    bp = sections(tiny_params())[1].bicycle
    defaults = dict(
        wheelbase=bp.wheelbase,
        max_speed=bp.max_speed,
        max_accel=bp.max_accel,
        max_steer_deg=bp.max_steer_deg,
        val_share=bp.val_share,
    )
    return list(bicycle.iter_trajectories(count, bp.steps, DT, seed=seed, **{**defaults, **kwargs}))


@pytest.fixture(scope="module")
def rows():
    return corpus(600, seed=0)


def poses_of(row) -> np.ndarray:
    return np.asarray(row["poses"], np.float64)


def step_lengths(poses) -> np.ndarray:
    return np.hypot(*np.diff(poses[:, :2], axis=0).T)


def test_same_seed_same_corpus_other_seed_differs():
    a, b, c = corpus(60, seed=3), corpus(60, seed=3), corpus(60, seed=4)
    assert a == b
    assert [r["poses"] for r in a] != [r["poses"] for r in c]
    assert [r["kind"] for r in a] == [r["kind"] for r in c]  # kinds cycle, only the draws differ


def test_rows_fit_the_schema_and_every_kind_appears(rows):
    table = pa.Table.from_pylist(rows, schema=TRAJECTORY_SCHEMA)
    assert table.num_rows == 600
    kinds = table.column("kind").to_pylist()
    assert {k: kinds.count(k) for k in bicycle.KINDS} == {k: 100 for k in bicycle.KINDS}
    assert len(set(table.column("trajectory_id").to_pylist())) == 600
    assert set(table.column("source").to_pylist()) == {"bicycle"}
    assert set(table.column("dt").to_pylist()) == {DT}


def test_poses_finite_start_at_origin_and_respect_max_speed(rows):
    max_speed = sections(tiny_params())[1].bicycle.max_speed
    for row in rows:
        poses = poses_of(row)
        assert poses.shape == (40, 3)
        assert np.isfinite(poses).all()
        np.testing.assert_array_equal(poses[0], 0)
        assert step_lengths(poses).max() <= max_speed * DT + 1e-3


def test_straight_rollout_moves_v_dt_per_step():
    n, v = 12, 7.5
    poses = bicycle.rollout(v, np.zeros(n), np.zeros(n), DT, wheelbase=2.8, max_speed=20.0)
    assert poses.shape == (n + 1, 3)
    np.testing.assert_allclose(poses[:, 0], v * DT * np.arange(n + 1), atol=1e-9)
    np.testing.assert_allclose(poses[:, 1:], 0, atol=1e-12)


def test_constant_steer_is_a_circle():
    n, v, wheelbase, delta = 200, 5.0, 2.8, 0.2
    poses = bicycle.rollout(v, np.full(n, delta), np.zeros(n), 0.1, wheelbase, max_speed=20.0, substeps=50)
    radius = wheelbase / np.tan(delta)
    # centre of the turn is at (0, R) for a left turn starting at the origin heading +x
    np.testing.assert_allclose(np.hypot(poses[:, 0], poses[:, 1] - radius), radius, rtol=2e-3)
    np.testing.assert_allclose(np.diff(poses[:, 2]), v * np.tan(delta) / wheelbase * 0.1, rtol=1e-9)


def test_speed_is_clipped_to_zero_and_max():
    n = 20
    stopping = bicycle.rollout(2.0, np.zeros(n), np.full(n, -3.0), DT, 2.8, max_speed=20.0)
    assert np.ptp(stopping[-5:, 0]) == 0  # stopped, never reversing
    assert np.all(np.diff(stopping[:, 0]) >= 0)
    fast = bicycle.rollout(19.0, np.zeros(n), np.full(n, 3.0), DT, 2.8, max_speed=20.0)
    assert step_lengths(fast)[-1] == pytest.approx(20.0 * DT)


def test_deterministic_spiral_heading_change_grows():
    poses = bicycle.spiral_trajectory(steps=40)
    turn = np.diff(poses[:, 2])
    assert turn[0] > 0 and np.all(np.diff(turn) > 0)
    np.testing.assert_allclose(step_lengths(poses), 8.0 * DT, rtol=0.02)  # constant speed


def test_corpus_spirals_curvature_grows(rows):
    checked = 0
    for row in (r for r in rows if r["kind"] == "spiral"):
        poses = poses_of(row)
        turn, length = np.diff(poses[:, 2]), step_lengths(poses)
        moving = length > 0.5
        if moving.sum() < 3:  # a spiral that starts (almost) at rest and brakes has no shape to check
            continue
        checked += 1
        curvature = np.abs(turn[moving]) / length[moving]
        assert np.all(np.diff(curvature) > -1e-3), row["trajectory_id"]
        assert np.all(np.sign(turn[moving]) == np.sign(turn[moving][0]))  # one side only
    assert checked >= 80


def test_spiral_profile_steer_ramps_monotonically():
    rng = np.random.default_rng(0)
    for _ in range(20):
        steer, _ = bicycle.profile("spiral", 39, rng, np.deg2rad(30), 3.0)
        mag = np.abs(steer)
        assert np.all(np.diff(mag) >= 0) and mag[-1] > mag[0]
        assert mag.max() <= np.deg2rad(30) + 1e-12


def test_unknown_kind():
    with pytest.raises(ValueError, match="unknown manoeuvre kind 'drift'"):
        bicycle.profile("drift", 10, np.random.default_rng(0), 0.5, 3.0)


def final_speeds(rows, kind):
    return np.array([step_lengths(poses_of(r))[-1] / DT for r in rows if r["kind"] == kind])


def test_stop_rollouts_slow_down(rows):
    for row in (r for r in rows if r["kind"] == "stop"):
        length = step_lengths(poses_of(row))
        assert np.all(np.diff(length) <= 1e-4), row["trajectory_id"]  # braking only, never speeding up
        assert length[-1] < length[0]
    assert np.median(final_speeds(rows, "stop")) < 0.1


def test_stop_rollouts_end_at_standstill(rows):
    speeds = final_speeds(rows, "stop")
    assert speeds.max() < 0.5, np.sort(speeds)[-10:]


@pytest.mark.parametrize("share", [0.0, 0.1, 0.5])
def test_val_share_respected_roughly(rows, share):
    data = rows if share == 0.1 else corpus(240, seed=0, val_share=share)
    val = sum(r["split"] == "val" for r in data)
    assert set(r["split"] for r in data) <= {"train", "val"}
    n = len(data)
    assert abs(val - n * share) <= 4 * np.sqrt(n * share * (1 - share)) + 1e-9
