"""The route and the command: one computation (lapla.data.route) for extract, serving and the harness."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from lapla.data.route import (
    COMMAND_AHEAD_M,
    COMMAND_LATERAL_M,
    HARNESS_AHEAD_M,
    ROUTE_POINTS,
    ROUTE_SPACING_M,
    Route,
    command_from_route,
    route_points,
    route_waypoints,
)


def arc(radius: float, length: float, left: bool = True, step: float = 1.0) -> np.ndarray:
    """A route that goes 10 m straight, then turns with ``radius`` (rig frame)."""
    s = np.arange(0.0, length, step)
    straight = s[s <= 10.0]
    a = (s[s > 10.0] - 10.0) / radius
    sign = 1.0 if left else -1.0
    turn = np.c_[10.0 + radius * np.sin(a), sign * radius * (1 - np.cos(a))]
    return np.vstack([np.c_[straight, np.zeros_like(straight)], turn])


def test_straight_route_points_and_command():
    wp = np.c_[np.arange(5.0, 151.0, 5.0), np.zeros(30), np.zeros(30)]
    pts, ok = route_points(wp)
    assert ok and pts.shape == (ROUTE_POINTS, 2) and pts.dtype == np.float32
    np.testing.assert_allclose(pts[:, 0], ROUTE_SPACING_M * np.arange(1, ROUTE_POINTS + 1), atol=1e-5)
    np.testing.assert_allclose(pts[:, 1], 0.0, atol=1e-6)
    assert command_from_route(wp) == "straight"


@pytest.mark.parametrize("left, expected", [(True, "left"), (False, "right")])
def test_turn_gives_its_command_and_bends_the_points(left, expected):
    wp = arc(15.0, 80.0, left)
    assert command_from_route(wp) == expected
    pts, _ = route_points(wp)
    sign = 1 if left else -1
    assert sign * pts[-1, 1] > 10.0 and abs(pts[0, 1]) < 0.5
    # arc lengths 5 m apart along the route
    np.testing.assert_allclose(np.hypot(*np.diff(pts, axis=0).T), ROUTE_SPACING_M, rtol=0.02)


def test_lateral_threshold_at_the_command_distance():
    k = int(round(COMMAND_AHEAD_M / ROUTE_SPACING_M))
    for lateral, expected in (
        (COMMAND_LATERAL_M * 0.9, "straight"),
        (COMMAND_LATERAL_M * 1.2, "left"),
        (-COMMAND_LATERAL_M * 1.2, "right"),
    ):
        # a straight line from the ego whose point COMMAND_AHEAD_M ahead sits at `lateral`
        x = np.linspace(1.0, 100.0, 100)
        slope = lateral / COMMAND_AHEAD_M
        wp = np.c_[x / np.sqrt(1 + slope**2), x * slope / np.sqrt(1 + slope**2)]
        assert command_from_route(wp) == expected, (lateral, route_points(wp)[0][k - 1])


def test_nan_padding_is_dropped_and_no_route_is_invalid():
    wp = np.c_[np.arange(5.0, 51.0, 5.0), np.linspace(0, 3, 10), np.zeros(10)]
    padded = np.vstack([wp, np.full((20, 3), np.nan)])
    a, ok_a = route_points(wp)
    b, ok_b = route_points(padded)
    assert ok_a and ok_b and np.array_equal(a, b)
    assert command_from_route(padded) == command_from_route(wp)
    pts, ok = route_points(np.full((5, 3), np.nan))
    assert not ok and not pts.any() and command_from_route(np.full((5, 3), np.nan)) is None
    assert route_points(np.zeros((0, 3)))[1] is False


def test_route_behind_and_beside_the_ego_is_projected():
    wp = np.c_[np.arange(-20.0, 100.0, 2.0), np.full(60, 1.5)]  # a parallel route 1.5 m to the left
    pts, ok = route_points(wp)
    assert ok
    np.testing.assert_allclose(pts[:, 0], ROUTE_SPACING_M * np.arange(1, ROUTE_POINTS + 1), atol=1e-4)
    np.testing.assert_allclose(pts[:, 1], 1.5, atol=1e-5)


def test_short_route_is_extended_along_its_last_segment():
    pts, ok = route_points([(5.0, 0.0), (10.0, 5.0)])
    assert ok
    d = np.diff(pts, axis=0)
    np.testing.assert_allclose(np.hypot(*d.T), ROUTE_SPACING_M, rtol=1e-4)
    assert np.allclose(d[-3:, 0], d[-3:, 1])  # 45 degrees beyond the end


def test_harness_waypoints_pass_through_the_ego():
    route = Route(np.c_[np.arange(0.0, 300.0, 1.0), np.zeros(300)])
    s, _ = route.project((50.0, -3.0), None)
    wp = route_waypoints(route, s, (50.0, -3.0, 0.0))
    assert wp.shape == (len(HARNESS_AHEAD_M), 3)
    np.testing.assert_allclose(wp[:, 0], HARNESS_AHEAD_M, atol=1e-6)
    np.testing.assert_allclose(wp[:, 1], 0.0, atol=1e-6)  # shifted into the ego's lane


def test_lane_anchored_waypoints_start_at_the_lane_centre():
    """route_anchor: lane: an ego 0.4 m left of its lane's centre sees the route 0.4 m to its right,
    however far it is from the route's own lane (3.5 m here)."""
    route = Route(np.c_[np.arange(0.0, 300.0, 1.0), np.zeros(300)])
    s, _ = route.project((50.0, -3.1), None)
    wp = route_waypoints(route, s, (50.0, -3.1, 0.0), anchor=(50.0, -3.5))
    np.testing.assert_allclose(wp[:, 0], HARNESS_AHEAD_M, atol=1e-6)
    np.testing.assert_allclose(wp[:, 1], -0.4, atol=1e-6)
    yawed = route_waypoints(route, s, (50.0, -3.1, 0.1), anchor=(50.0, -3.5))  # the anchor in the rig frame
    assert yawed[0, 1] < -0.39


def test_route_anchor_point_of_a_metadrive_vehicle():
    """route_anchor_point: with "lane" the point of the vehicle's lane centre abreast of it, None
    off the lane; with "ego" None (the route starts at the vehicle)."""
    from types import SimpleNamespace

    from lapla.data.route import route_anchor_point

    class Lane:  # a straight lane along x, centre y = 0, 3.5 m wide; lateral positive to the right
        width = 3.5

        def local_coordinates(self, p):
            return float(p[0]), -float(p[1])

        def position(self, longitudinal, lateral):
            return np.array([longitudinal, -lateral])

    assert route_anchor_point(SimpleNamespace(lane=Lane(), position=(12.0, 0.6)), "lane") == (12.0, 0.0)
    assert route_anchor_point(SimpleNamespace(lane=Lane(), position=(12.0, 5.0)), "lane") is None
    assert route_anchor_point(SimpleNamespace(lane=Lane(), position=(12.0, 0.6)), "ego") is None


def test_extract_labels_equal_what_the_server_derives():
    """The embedded simulator's labels and `lapla serve` see the same waypoints through the same
    functions: the command and route points a session derives equal the frame's."""
    from lapla.data.schema import COMMANDS
    from lapla.data.sources.metadrive import route_at
    from lapla.serve.session import DriveSession

    class P:  # the session only needs the planner's layout and params for this
        from lapla.data.schema import Layout

        layout = Layout(
            cameras=("CAM_A",),
            history_frames=1,
            history_steps=4,
            future_steps=6,
            dt=0.5,
            image_width=16,
            image_height=16,
        )

        class params:  # noqa: N801
            variant = "M3"

    world = arc(20.0, 200.0, left=False)
    route = Route(world)
    session = DriveSession("route", P())
    poses = [(0.0, 0.0, 0.0), (8.0, 0.3, 0.05), (20.0, -4.0, -0.6), (30.0, -14.0, -1.2)]
    for i, ((x, y, yaw), anchor) in enumerate(itertools.product(poses, [None, (1.0, -0.5)])):
        s, _ = route.project((x, y), None)
        command, points, valid = route_at(route, s, (x, y, yaw), anchor)
        session.set_route(route_waypoints(route, s, (x, y, yaw), anchor=anchor), 1_000_000 * i)
        assert valid and session.route_valid
        assert COMMANDS[command] == session.command
        np.testing.assert_array_equal(points, session.route_points)


def test_input_checks_see_a_planner_that_follows_the_route_and_one_that_ignores_it():
    """eval_open's conditioning checks (lapla.eval.run_open.input_checks) move with the planner's
    use of the route and the command, and stay at zero for a planner that reads neither."""
    from types import SimpleNamespace

    from lapla.eval.run_open import input_checks

    class Follows:  # plans along its route; the command shifts the plan sideways
        params = SimpleNamespace(route_tokens=8)

        def plan(self, obs):
            xy = np.asarray(obs["route"], np.float32)[:6] + np.float32([0, [0.5, 0.0, -0.5][int(obs["command"])]])
            return {"plan": np.c_[xy, np.zeros(6, np.float32)]}

    class Ignores(Follows):
        def plan(self, obs):
            return {"plan": np.zeros((6, 3), np.float32)}

    frames = []
    for lateral in (-8.0, 0.0, 8.0):
        route = np.c_[5.0 * np.arange(1, 13), lateral * (np.arange(1, 13) / 6.0) ** 2].astype(np.float32)
        frames.append(
            SimpleNamespace(
                images=[],
                ego_history=np.zeros((5, 3)),
                history_valid=np.ones(5, bool),
                command=1,
                route=route,
                route_valid=True,
                speed=8.0,
            )
        )
    for planner, moves in ((Follows(), True), (Ignores(), False)):
        plan = np.stack([planner.plan({"route": f.route, "command": f.command})["plan"][:, :2] for f in frames])
        out = input_checks(planner, frames, plan, dt=0.5)
        assert (out["command_swap_plan_change_m"] > 0.4) == moves
        offsets = [out[f"route_offset_response_{t}s"] for t in (1, 2, 3)]  # 6 waypoints at 0.5 s
        assert offsets == pytest.approx([1.0] * 3 if moves else [0.0] * 3)
        assert "route_offset_response_1s" not in input_checks(planner, frames, plan)  # no dt: not asked
        assert (out["route_mirror_plan_change_m"] > 1.0) == moves
        assert out["route_mirror_follows_share"] == (1.0 if moves else 0.0)
