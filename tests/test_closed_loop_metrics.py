"""Closed-loop metrics on hand-made geometry: who is at fault, off-road, route progress, the
per-scenario summary and the aggregate."""

from __future__ import annotations

import numpy as np
import pytest

from lapla.closed_loop import metrics

EGO = (0.0, 0.0, 0.0, 4.5, 1.9)  # at the origin, heading +x


def box(x, y, heading=0.0, length=4.5, width=1.9):
    return np.array([[x, y, heading, length, width]])


def test_contact_front_side_rear_none():
    assert metrics.contact(EGO, box(4.4, 0.0)) == "front"  # our front bumper into its back
    assert metrics.contact(EGO, box(0.0, 1.8, length=3.0)) == "side"  # overlapping our left flank only
    assert metrics.contact(EGO, box(0.0, 1.8)) == "front"  # as long as we are: it touches our front corner too
    assert metrics.contact(EGO, box(-4.4, 0.0)) == "rear"  # rear-ended: not our fault
    assert metrics.contact(EGO, box(10.0, 0.0)) is None
    assert metrics.contact(EGO, np.zeros((0, 5))) is None
    # rotated ego: the front is along its heading
    assert metrics.contact((0.0, 0.0, np.pi / 2, 4.5, 1.9), box(0.0, 4.4, np.pi / 2)) == "front"
    assert metrics.contact((0.0, 0.0, np.pi / 2, 4.5, 1.9), box(0.0, -4.4, np.pi / 2)) == "rear"


def test_contact_at_fault_wins_over_rear():
    both = np.vstack([box(-4.4, 0.0), box(0.0, 1.8, length=3.0)])
    assert metrics.contact(EGO, both) == "side"


def test_drivable_off_road():
    road = [
        np.array([[-50, -3.5], [50, -3.5], [50, 0.0], [-50, 0.0]]),  # two lanes side by side
        np.array([[-50, 0.0], [50, 0.0], [50, 3.5], [-50, 3.5]]),
    ]
    d = metrics.Drivable(road)
    assert not d.off_road(0.0, 0.0, 0.0, 4.5, 1.9)  # straddling the seam between the lanes
    assert not d.off_road(0.0, 2.4, 0.0, 4.5, 1.9)  # touching the edge within the tolerance
    assert d.off_road(0.0, 3.0, 0.0, 4.5, 1.9)  # a wheel over the edge
    assert d.off_road(0.0, 1.5, np.pi / 2, 4.5, 1.9)  # turned across the road, its nose past the edge


def test_route_projection_is_local_and_ahead():
    # a loop that passes near its start: the search window must not jump to the end
    t = np.linspace(0, 2 * np.pi * 0.95, 400)
    route = metrics.Route(np.c_[20 * np.sin(t), 20 - 20 * np.cos(t)])
    s, d = route.project((0.5, 0.3), 0.0)
    assert s < 2.0 and d < 0.5
    s2, _ = route.project((20.0, 20.0), s + 24.0)
    assert abs(s2 - 20 * np.pi / 2) < 1.0
    pts = route.ahead(0.0, [0.0, 1e6])
    np.testing.assert_allclose(pts[0], route.points[0])
    np.testing.assert_allclose(pts[1], route.points[-1])
    with pytest.raises(ValueError, match="two distinct points"):
        metrics.Route(np.zeros((3, 2)))


def steps_of(n, speed=8.0, contact_at=None, kind="front", offroad_at=None, stall_after=None):
    t = 0.1 * np.arange(n)
    v = np.full(n, speed)
    if stall_after is not None:
        v[stall_after:] = 0.0
    x = np.r_[0.0, np.cumsum(v[:-1] * 0.1)]
    contact = [None] * n
    offroad = [False] * n
    if contact_at is not None:
        contact[contact_at] = kind
    if offroad_at is not None:
        offroad[offroad_at:] = [True] * (n - offroad_at)
    return {
        "t": t,
        "x": x,
        "y": np.zeros(n),
        "yaw": np.zeros(n),
        "speed": v,
        "progress": x,
        "on_route": np.ones(n, bool),
        "contact": contact,
        "offroad": offroad,
    }


def test_summary_clean_run_and_route_completion():
    s = metrics.summarize(steps_of(101), route_m=64.0, warmup_steps=20, dt=0.1)
    assert s["success"] and not s["fault_collision"] and not s["offroad"] and s["finished"]
    assert s["progress_m"] == pytest.approx(64.0)  # 80 steps x 0.8 m after the warm-up
    assert s["route_completion"] == pytest.approx(100.0)
    assert s["jerk"] == pytest.approx(0.0, abs=1e-9) and s["lateral_acceleration"] == pytest.approx(0.0, abs=1e-9)
    half = metrics.summarize(steps_of(101), route_m=128.0, warmup_steps=20, dt=0.1)
    assert half["route_completion"] == pytest.approx(50.0) and not half["finished"] and half["success"]


def test_summary_progress_stops_at_first_incident():
    fc = metrics.summarize(steps_of(101, contact_at=60, kind="side"), route_m=64.0, warmup_steps=20, dt=0.1)
    assert fc["fault_collision"] and not fc["success"] and fc["contact"] == "side"
    assert fc["fault_collision_t"] == pytest.approx(6.0)
    assert fc["progress_m"] == pytest.approx(0.8 * 39)  # steps 20..59 count
    rear = metrics.summarize(steps_of(101, contact_at=60, kind="rear"), route_m=64.0, warmup_steps=20, dt=0.1)
    assert rear["success"] and rear["rear_ended"] and not rear["fault_collision"]
    assert rear["route_completion"] == pytest.approx(100.0)
    off = metrics.summarize(steps_of(101, offroad_at=30), route_m=64.0, warmup_steps=20, dt=0.1)
    assert off["offroad"] and not off["success"] and off["offroad_t"] == pytest.approx(3.0)
    assert off["progress_m"] == pytest.approx(0.8 * 9)


def test_summary_comfort_sees_a_hard_stop():
    s = metrics.summarize(steps_of(101, stall_after=60), route_m=200.0, warmup_steps=20, dt=0.1)
    assert s["jerk_max"] > 50 and s["jerk"] > 1.0  # 8 m/s to 0 in one step
    assert s["success"] and s["progress_m"] < 64.0


def test_aggregate():
    rows = [
        {
            "success": True,
            "fault_collision": False,
            "offroad": False,
            "route_completion": 100.0,
            "jerk": 1.0,
            "lateral_acceleration": 0.5,
        },
        {
            "success": False,
            "fault_collision": True,
            "offroad": True,
            "route_completion": 50.0,
            "jerk": 3.0,
            "lateral_acceleration": 1.5,
        },
    ]
    agg = metrics.aggregate(rows, 2.5)
    assert agg == {
        "success_rate": 50.0,
        "fault_collision_rate": 50.0,
        "offroad_rate": 50.0,
        "route_completion": 75.0,
        "planner_fps": 2.5,
        "jerk": 2.0,
        "lateral_acceleration": 1.0,
    }
    assert tuple(agg) == metrics.AGGREGATE_KEYS
    with pytest.raises(ValueError, match="no scenario rows"):
        metrics.aggregate([], None)


def test_every_metric_round_trips_through_the_shard_csv(tmp_path):
    """summarize's row is every registered metric; the shard's CSV keeps their columns in
    registration order and read_rows gives the values back with their types."""
    from lapla.closed_loop import shard

    rows = [
        metrics.summarize(steps_of(101, contact_at=60, kind="side"), route_m=64.0, warmup_steps=20, dt=0.1),
        metrics.summarize(steps_of(101), route_m=64.0, warmup_steps=20, dt=0.1),
    ]
    assert list(rows[0]) == ["route_m", *metrics.COLUMNS]
    cols = list(shard.COLUMNS)
    assert cols[cols.index("route_m") + 1 : cols.index("route_m") + 1 + len(metrics.COLUMNS)] == list(metrics.COLUMNS)
    shard.write_rows(
        [{"planner": "p", "scenario": f"s{i}", "map": "S", **r} for i, r in enumerate(rows)], tmp_path / "s.csv"
    )
    back = shard.read_rows(tmp_path / "s.csv")
    for r, b in zip(rows, back, strict=True):
        assert {k: b[k] for k in metrics.COLUMNS} == pytest.approx({k: r[k] for k in metrics.COLUMNS})
        assert all(type(b[m.name]) is m.kind for m in metrics.METRICS if m.of is not None and r[m.name] is not None)
    assert metrics.aggregate(back, None) == pytest.approx(metrics.aggregate(rows, None))


def test_a_registered_metric_reaches_the_row_and_the_aggregate(monkeypatch):
    """Adding a closed-loop metric is one decorated function."""
    monkeypatch.setattr(metrics, "METRICS", list(metrics.METRICS))

    @metrics.metric(bool, "hard_stop_rate", "rate")
    def hard_stop(e: metrics.Episode) -> bool:
        return bool((e.jerk > 50).any())

    stop = metrics.summarize(steps_of(101, stall_after=60), route_m=200.0, warmup_steps=20, dt=0.1)
    clean = metrics.summarize(steps_of(101), route_m=200.0, warmup_steps=20, dt=0.1)
    assert stop["hard_stop"] and not clean["hard_stop"]
    assert metrics.aggregate([stop, clean], None)["hard_stop_rate"] == 50.0
