"""The trajectory-tracking controller: unit checks, then on MetaDrive's default car, tracking a
perfect plan (along the route at 8 m/s, replanned at 2 Hz as the runtime does) on a curve and a
roundabout, and stopping for a standing plan; tracking the full pose (``track = pose``) as closely,
and drifting off a path whose yaws are wrong, which path tracking does not notice."""

from __future__ import annotations

import numpy as np
import pytest

from lapla.closed_loop.controller import Controller, Gains


def straight_plan(t0_us=0, speed=8.0, heading=0.0, y=0.0):
    t = t0_us + 500_000 * np.arange(7)
    d = speed * 0.5 * np.arange(7)
    return np.c_[t, d * np.cos(heading), y + d * np.sin(heading), np.full(7, heading)]


def test_target_speed_and_steering_sign():
    c = Controller(Gains(speed_preview_s=0.0))
    c.set_plan(straight_plan(speed=8.0))
    assert c.target_speed(250_000) == pytest.approx(8.0)
    assert c.steering((0.0, 0.0, 0.0), 8.0) == pytest.approx(0.0, abs=1e-9)
    assert c.steering((0.0, -1.0, 0.0), 8.0) > 0  # the path is to our left: steer left
    assert c.steering((0.0, 1.0, 0.0), 8.0) < 0
    steer, throttle = c.act(0, (0.0, 0.0, 0.0), 2.0)
    assert throttle > 0 and abs(steer) < 1e-9  # too slow: accelerate
    steer, throttle = c.act(0, (0.0, 0.0, 0.0), 14.0)
    assert throttle < 0  # too fast: brake


def test_standing_plan_holds_the_brake():
    c = Controller()
    c.set_plan(straight_plan(speed=0.0))
    assert c.act(0, (0.0, 0.0, 0.0), 0.2) == [0.0, -1.0]


def test_bad_plans_are_refused():
    c = Controller()
    with pytest.raises(RuntimeError, match="no plan"):
        c.act(0, (0.0, 0.0, 0.0), 1.0)
    with pytest.raises(ValueError, match="K >= 2"):
        c.set_plan(np.zeros((1, 4)))
    bad = straight_plan()
    bad[3, 0] = bad[2, 0]
    with pytest.raises(ValueError, match="increase"):
        c.set_plan(bad)


def test_pose_tracking_steers_towards_the_plan_yaw():
    path, pose = Controller(Gains(speed_preview_s=0.0)), Controller(Gains(speed_preview_s=0.0, track="pose"))
    for c in (path, pose):
        c.set_plan(straight_plan(heading=0.2))
    assert pose.heading_error(0, 0.0) == pytest.approx(0.2)
    assert pose.heading_error(0, 0.2 - 2 * np.pi) == pytest.approx(0.0, abs=1e-9)  # wrapped
    pose_on = (0.0, 0.0, 0.2)  # on the path, along it: the term adds nothing
    assert pose.act(0, pose_on, 8.0)[0] == pytest.approx(path.act(0, pose_on, 8.0)[0], abs=1e-9)
    wrong = straight_plan(heading=0.2)
    wrong[:, 3] += 0.6  # yaws 0.6 rad left of the path: path tracking does not notice, pose steers left
    for c in (path, pose):
        c.set_plan(wrong)
    assert path.act(0, pose_on, 8.0)[0] == pytest.approx(0.0, abs=1e-9)
    assert pose.act(0, pose_on, 8.0)[0] == pytest.approx(np.degrees(pose.g.heading_gain * 0.6) / pose.g.max_steer_deg)
    with pytest.raises(ValueError, match="track"):
        Gains(track="yaw")
    with pytest.raises(ValueError, match="heading_gain"):
        Gains(heading_gain=-0.1)


def track(
    map_blocks: str, seed: int, speed: float, steps: int = 150, gains: Gains | None = None, yaw_error: float = 0.0
):
    """Warm up 2 s with IDM, then track perfect plans (their yaws ``yaw_error`` off their path's
    direction); returns (|lateral error|, speeds) after it."""
    from lapla.closed_loop import metrics, runtime
    from lapla.closed_loop.scenarios import Scenario

    scn = Scenario(id="t", map=map_blocks, map_seed=seed, traffic_density=0.0, duration_s=steps / 10, route_m=1.0)
    env = runtime.make_env(scn, steps)
    try:
        env.reset(seed=seed)
        policy = env.engine.get_policy(env.agent.id)
        route = metrics.Route(runtime.route_polyline(env))
        ctl, s, lat, speeds = Controller(gains or Gains()), 0.0, [], []
        for k in range(steps):
            (x, y), yaw, v = env.agent.position, env.agent.heading_theta, env.agent.speed
            s, d = route.project((x, y), s)
            if k >= 20:
                lat.append(d), speeds.append(v)
                if k % 5 == 0:
                    pts = route.ahead(s, speed * 0.5 * np.arange(7))
                    pts[0] = (x, y)
                    heading = np.r_[yaw, np.arctan2(*np.diff(pts, axis=0).T[::-1]) + yaw_error]
                    ctl.set_plan(np.c_[k * 100_000 + 500_000 * np.arange(7), pts, heading])
                policy.override = ctl.act(k * 100_000, (x, y, yaw), v)
            env.step([0.0, 0.0])
    finally:
        env.close()
    return np.array(lat), np.array(speeds)


@pytest.mark.slow
def test_tracks_a_roundabout_and_stops():
    lat, speeds = track("OC", 5001, 8.0)
    assert lat.mean() < 0.25 and lat.max() < 0.6, (lat.mean(), lat.max())
    assert abs(speeds[-50:].mean() - 8.0) < 0.5
    lat, speeds = track("S", 5002, 0.0, steps=80)  # a standing plan: the car brakes to a stop
    assert speeds[-10:].max() < 0.3


@pytest.mark.slow
@pytest.mark.parametrize("map_blocks", ["C", "OC"])  # a curve, a roundabout
def test_pose_tracking_follows_good_headings_and_exposes_wrong_ones(map_blocks):
    pose = Gains(track="pose")
    lat_path, _ = track(map_blocks, 5001, 8.0)
    lat, speeds = track(map_blocks, 5001, 8.0, gains=pose)  # yaws along the path: tracked as well
    assert lat.mean() < 0.25 and lat.max() < 0.6 and lat.mean() < lat_path.mean() + 0.05, (lat.mean(), lat.max())
    assert abs(speeds[-50:].mean() - 8.0) < 0.5
    wrong_path, _ = track(map_blocks, 5001, 8.0, yaw_error=0.6)
    wrong_pose, _ = track(map_blocks, 5001, 8.0, gains=pose, yaw_error=0.6)
    np.testing.assert_allclose(wrong_path, lat_path, atol=0.01)  # path tracking does not notice
    assert wrong_pose.mean() > 0.4 and wrong_pose.mean() > 3 * lat_path.mean(), wrong_pose.mean()
