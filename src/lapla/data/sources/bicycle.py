"""Kinematic-bicycle rollouts: a large, cheap trajectory corpus for pretraining the prior.

The model (rear-axle reference, wheelbase L), integrated with explicit Euler at ``substeps``
per output step::

    x' = v cos(theta)      y' = v sin(theta)      theta' = v tan(delta) / L      v' = a

with the speed clipped to [0, max_speed]. Each rollout draws one manoeuvre profile, which sets
the steering angle delta(t) and acceleration a(t):

- ``straight``: small steering noise, random acceleration
- ``turn``: a smooth steering bump to one side (an intersection turn)
- ``lane_change``: a steering doublet (left then right, or the opposite)
- ``stop``: braking to a standstill, possibly staying stopped
- ``spiral``: steering that ramps monotonically (a clothoid-like spiral)
- ``random``: a smoothed random steering and acceleration sequence
"""

from __future__ import annotations

import numpy as np

KINDS = ("straight", "turn", "lane_change", "stop", "spiral", "random")


def rollout(
    speed0: float,
    steer: np.ndarray,
    accel: np.ndarray,
    dt: float,
    wheelbase: float,
    max_speed: float,
    substeps: int = 5,
) -> np.ndarray:
    """Integrate the model from the origin heading +x; returns (len(steer) + 1, 3) poses."""
    x = y = theta = 0.0
    v = float(speed0)
    h = dt / substeps
    poses = [(x, y, theta)]
    for delta, a in zip(steer, accel):
        for _ in range(substeps):
            x += v * np.cos(theta) * h
            y += v * np.sin(theta) * h
            theta += v * np.tan(delta) / wheelbase * h
            v = min(max(v + a * h, 0.0), max_speed)
        poses.append((x, y, theta))
    return np.asarray(poses, np.float64)


def _smooth(noise: np.ndarray, width: int) -> np.ndarray:
    kernel = np.ones(width) / width
    return np.convolve(noise, kernel, mode="same")


def profile(
    kind: str,
    n: int,
    rng: np.random.Generator,
    max_steer: float,
    max_accel: float,
    speed0: float = 0.0,
    dt: float = 0.5,
):
    """Steering (rad) and acceleration (m/s^2) sequences of length n for one manoeuvre kind
    starting at ``speed0`` m/s, one value per ``dt`` seconds."""
    duration = n * dt
    t = np.linspace(0.0, 1.0, n)
    accel = rng.uniform(-0.3, 0.3) * max_accel * np.ones(n)
    side = rng.choice([-1.0, 1.0])
    if kind == "straight":
        steer = _smooth(rng.normal(0, 0.01, n), 5)
    elif kind == "turn":
        centre, width = rng.uniform(0.3, 0.7), rng.uniform(0.1, 0.25)
        steer = side * rng.uniform(0.3, 1.0) * max_steer * np.exp(-0.5 * ((t - centre) / width) ** 2)
        accel = -np.abs(accel) * 0.5
    elif kind == "lane_change":
        centre, width = rng.uniform(0.3, 0.7), rng.uniform(0.05, 0.12)
        steer = (
            side
            * rng.uniform(0.03, 0.1)
            * (
                np.exp(-0.5 * ((t - centre + width) / (width / 2)) ** 2)
                - np.exp(-0.5 * ((t - centre - width) / (width / 2)) ** 2)
            )
        )
    elif kind == "stop":
        # brake hard enough to stand still with time to spare, then stay stopped
        start = rng.uniform(0.0, 0.5)
        decel = max(rng.uniform(0.3, 1.0) * max_accel, speed0 / (0.8 * (1.0 - start) * duration))
        if decel > max_accel:  # too fast to stop in time at max braking: start braking earlier
            decel = max_accel
            start = max(0.0, 1.0 - speed0 / (0.8 * max_accel * duration))
        accel = np.where(t >= start, -decel, 0.0)
        steer = _smooth(rng.normal(0, 0.005, n), 5)
    elif kind == "spiral":
        steer = side * np.linspace(rng.uniform(0.0, 0.1), rng.uniform(0.3, 1.0), n) * max_steer
    elif kind == "random":
        steer = np.clip(_smooth(rng.normal(0, 0.5, n), 7) * max_steer, -max_steer, max_steer)
        accel = np.clip(_smooth(rng.normal(0, 1.0, n), 7) * max_accel, -max_accel, max_accel)
    else:
        raise ValueError(f"unknown manoeuvre kind {kind!r}, expected one of {KINDS}")
    return np.clip(steer, -max_steer, max_steer), accel


def iter_trajectories(
    count: int,
    steps: int,
    dt: float,
    seed: int,
    wheelbase: float = 2.8,
    max_speed: float = 20.0,
    max_accel: float = 3.0,
    max_steer_deg: float = 30.0,
    val_share: float = 0.1,
):
    """Yield ``count`` rows for ``TRAJECTORY_SCHEMA``; the same seed gives the same corpus."""
    rng = np.random.default_rng(seed)
    max_steer = np.deg2rad(max_steer_deg)
    for i in range(count):
        kind = KINDS[i % len(KINDS)]
        speed0 = rng.uniform(0.0, max_speed) if kind != "stop" else rng.uniform(3.0, max_speed)
        steer, accel = profile(kind, steps - 1, rng, max_steer, max_accel, speed0, dt)
        poses = rollout(speed0, steer, accel, dt, wheelbase, max_speed)
        yield {
            "trajectory_id": f"bicycle/{i:07d}",
            "source": "bicycle",
            "split": "val" if rng.random() < val_share else "train",
            "kind": kind,
            "dt": float(dt),
            "poses": poses.astype(np.float32).tolist(),
        }


def spiral_trajectory(
    steps: int = 40,
    dt: float = 0.5,
    speed: float = 8.0,
    wheelbase: float = 2.8,
    steer_start_deg: float = 2.0,
    steer_end_deg: float = 25.0,
) -> np.ndarray:
    """The deterministic test spiral (the paper's reconstruction figure): constant speed, steering
    ramping linearly from ``steer_start_deg`` to ``steer_end_deg``."""
    steer = np.deg2rad(np.linspace(steer_start_deg, steer_end_deg, steps - 1))
    return rollout(speed, steer, np.zeros(steps - 1), dt, wheelbase, max_speed=speed)
