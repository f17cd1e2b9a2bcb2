"""The trajectory-tracking controller: unit checks, then on MetaDrive's default car, tracking a
perfect plan (along the route at 8 m/s, replanned at 2 Hz as the runtime does) on a curve and a
roundabout, and stopping for a standing plan."""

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


def track(map_blocks: str, seed: int, speed: float, steps: int = 150):
    """Warm up 2 s with IDM, then track perfect plans; returns (|lateral error|, speeds) after it."""
    from lapla.closed_loop import metrics, runtime
    from lapla.closed_loop.scenarios import Scenario

    scn = Scenario(id="t", map=map_blocks, map_seed=seed, traffic_density=0.0, duration_s=steps / 10, route_m=1.0)
    env = runtime.make_env(scn, steps)
    try:
        env.reset(seed=seed)
        policy = env.engine.get_policy(env.agent.id)
        route = metrics.Route(runtime.route_polyline(env))
        ctl, s, lat, speeds = Controller(), 0.0, [], []
        for k in range(steps):
            (x, y), yaw, v = env.agent.position, env.agent.heading_theta, env.agent.speed
            s, d = route.project((x, y), s)
            if k >= 20:
                lat.append(d), speeds.append(v)
                if k % 5 == 0:
                    pts = route.ahead(s, speed * 0.5 * np.arange(7))
                    pts[0] = (x, y)
                    heading = np.r_[yaw, np.arctan2(*np.diff(pts, axis=0).T[::-1])]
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
