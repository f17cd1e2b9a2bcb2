"""Tracking the planner's trajectory: pure pursuit for steering, a PID on speed for throttle/brake.

The plan is the server's ``drive`` answer turned into the world frame: poses ``(t_us, x, y, yaw)``
at 0.5 s spacing, the first the ego pose when it was planned. Between two replans the controller
keeps tracking the last plan at the simulator's 10 Hz.

* Steering (pure pursuit): the target point lies on the plan's path (extended along its last
  heading) ``L = max(lookahead_min_m, lookahead_s * v)`` metres beyond the ego's projection onto
  the path; the wheel angle is ``atan(2 wheelbase sin(alpha) / L)`` (alpha: the target's bearing
  in the ego frame), sent to MetaDrive as ``angle / max_steer_deg`` clipped to [-1, 1]
  (MetaDrive turns the wheels by ``action * max_steering``, 40 degrees for its default car).
* Heading (``track``): ``path`` (the default) follows the plan's positions only, as above;
  ``pose`` follows the full pose, as AlpaSim's controllers do, with a Stanley-like term added to
  the wheel angle: ``heading_gain * wrap(yaw_plan - yaw)``, ``yaw_plan`` the plan's yaw (linear in
  time) ``speed_preview_s`` ahead of now. A plan whose yaws disagree with its own path then pulls
  the car off that path, so wrong headings show in the closed-loop metrics.
* Speed: the target is the plan's speed (segment length over its duration, linear in time)
  ``speed_preview_s`` ahead of now, and ``u = kp e + ki integral(e) + kd de/dt`` (integral
  clamped to ``integral_limit``) is MetaDrive's throttle (u > 0) / brake (u < 0) in [-1, 1]. A
  plan that (almost) stops - target below ``stop_speed`` - holds the brake once the car is slow.

The gains are params (``eval_closed.controller``); the defaults were tuned on MetaDrive's default
vehicle (wheelbase 2.47 m): tracking a perfect plan (along the route at 8 m/s, replanned at 2 Hz)
the car stays within 0.07 m (mean) / 0.1 m (worst) of a curve and 0.1 m / 0.4 m of a roundabout, at
8.0 m/s; a standing plan brings it to a stop. With ``track = pose`` (``heading_gain`` 0.5) it tracks
the same plans as closely (0.08 m / 0.14 m of the curve, 0.14 m / 0.4 m of the roundabout), and
plans whose yaws are 0.6 rad off their path pull it about 0.75 m off, which ``path`` does not notice
(tests/test_closed_loop_controller.py checks these).
"""

from __future__ import annotations

import numpy as np

from lapla.config.eval_closed import ControllerParams
from lapla.data.bev import wrap_angle

# The gains are the eval_closed.controller params themselves (one set of defaults and bounds).
Gains = ControllerParams


class Controller:
    def __init__(self, gains: Gains | None = None, dt: float = 0.1):
        self.g, self.dt = gains if gains is not None else Gains(), dt
        self.plan = None  # (K, 4) t_us, x, y, yaw in the world frame
        self._integral, self._last_error = 0.0, None

    def set_plan(self, poses: np.ndarray) -> None:
        poses = np.asarray(poses, np.float64)
        if poses.ndim != 2 or poses.shape[1] != 4 or len(poses) < 2:
            raise ValueError(f"a plan needs (K >= 2, 4) poses t_us, x, y, yaw, got {poses.shape}")
        if np.any(np.diff(poses[:, 0]) <= 0):
            raise ValueError("plan timestamps must increase")
        self.plan = poses

    def target_speed(self, t_us: float) -> float:
        p = self.plan
        seg = np.hypot(*np.diff(p[:, 1:3], axis=0).T) / (np.diff(p[:, 0]) * 1e-6)
        mid = 0.5 * (p[1:, 0] + p[:-1, 0])
        return float(np.interp(t_us + self.g.speed_preview_s * 1e6, mid, seg))

    def heading_error(self, t_us: float, yaw: float) -> float:
        """wrap(plan yaw ``speed_preview_s`` ahead of now - ``yaw``), radians."""
        p = self.plan
        return float(wrap_angle(np.interp(t_us + self.g.speed_preview_s * 1e6, p[:, 0], np.unwrap(p[:, 3])) - yaw))

    def steering(self, pose: tuple[float, float, float], speed: float) -> float:
        """Pure-pursuit wheel angle (radians, positive left) towards the plan's path."""
        x, y, yaw = pose
        path = self.plan[:, 1:3]
        seg = np.diff(path, axis=0)
        length = np.hypot(seg[:, 0], seg[:, 1])
        if length.sum() < 0.5:  # a standing plan: keep the wheels straight
            return 0.0
        keep = length > 1e-6
        a, seg, length = path[:-1][keep], seg[keep], length[keep]
        t = np.clip(np.einsum("ij,ij->i", np.array([x, y]) - a, seg) / length**2, 0.0, 1.0)
        d = np.hypot(*(a + t[:, None] * seg - [x, y]).T)
        i = int(np.argmin(d))
        s_cum = np.r_[0.0, np.cumsum(length)]
        look = max(self.g.lookahead_min_m, self.g.lookahead_s * max(speed, 0.0))
        s_target = s_cum[i] + t[i] * length[i] + look
        if s_target <= s_cum[-1]:
            tx = np.interp(s_target, s_cum, np.r_[a[:, 0], a[-1, 0] + seg[-1, 0]])
            ty = np.interp(s_target, s_cum, np.r_[a[:, 1], a[-1, 1] + seg[-1, 1]])
        else:  # beyond the plan: along its last heading
            h = self.plan[-1, 3]
            extra = s_target - s_cum[-1]
            tx, ty = path[-1, 0] + extra * np.cos(h), path[-1, 1] + extra * np.sin(h)
        dx, dy = tx - x, ty - y
        alpha = np.arctan2(-np.sin(yaw) * dx + np.cos(yaw) * dy, np.cos(yaw) * dx + np.sin(yaw) * dy)
        dist = max(np.hypot(dx, dy), 1e-3)
        return float(np.arctan2(2.0 * self.g.wheelbase_m * np.sin(alpha), dist))

    def act(self, t_us: float, pose: tuple[float, float, float], speed: float) -> list[float]:
        """MetaDrive action ``[steering, throttle_brake]`` in [-1, 1]."""
        if self.plan is None:
            raise RuntimeError("no plan to track")
        g = self.g
        wheel = self.steering(pose, speed)
        if g.track == "pose":
            wheel += g.heading_gain * self.heading_error(t_us, pose[2])
        steer = np.degrees(wheel) / g.max_steer_deg
        target = self.target_speed(t_us)
        if target < g.stop_speed and speed < 1.0:
            self._integral, self._last_error = 0.0, None
            return [float(np.clip(steer, -1, 1)), -1.0]
        error = target - speed
        self._integral = float(np.clip(self._integral + error * self.dt, -g.integral_limit, g.integral_limit))
        deriv = 0.0 if self._last_error is None else (error - self._last_error) / self.dt
        self._last_error = error
        u = g.kp * error + g.ki * self._integral + g.kd * deriv
        return [float(np.clip(steer, -1, 1)), float(np.clip(u, -1, 1))]
