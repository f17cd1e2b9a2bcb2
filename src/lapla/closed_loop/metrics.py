"""Closed-loop metrics, from the boxes and the map (MetaDrive's crash flags do not say who was at
fault, so nothing here reads them).

* **FC, at-fault collision** (AlpaSim's collision scorer): at a step where another vehicle's box
  intersects the ego box, the contact is ``front`` when the other box touches the ego's front
  bumper (the box's front edge), else ``rear`` when it touches the rear bumper, else ``side``.
  ``front`` and ``side`` contacts are the ego's fault; being rear-ended is not.
* **OR, off-road**: the ego box is not inside the drivable area (the union of the map's lane
  polygons, the same polygons the dataset's drivable grid is drawn from, grown by
  ``DRIVABLE_TOLERANCE_M`` so the seams between adjacent lanes do not count).
* **RC, route completion**: progress along the route after the warm-up over the scenario's
  ``route_m``, in %, capped at 100. Progress is the arc length of the ego's projection onto the
  route polyline, searched near the last projection (so a loop of the route cannot jump ahead)
  and counted only while the ego is within ``ROUTE_CORRIDOR_M`` of the route; steps after the
  first incident (FC or OR) do not count.
* **SR, success**: the scenario ends (route finished or time out) with no at-fault collision and
  no off-road.
* **Comfort**: mean absolute longitudinal jerk (m/s^3) and mean absolute lateral acceleration
  (speed x yaw rate, m/s^2), from the 10 Hz ego states between the end of the warm-up and the
  first incident, with Savitzky-Golay derivatives (see :func:`derivatives`); their maxima are in
  the per-scenario rows.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from lapla.data.route import ROUTE_SEARCH_AHEAD_M, ROUTE_SEARCH_BACK_M, Route  # noqa: F401 (the route's one home)

DRIVABLE_TOLERANCE_M = 0.1
ROUTE_CORRIDOR_M = 6.0
SAVGOL_WINDOW = 5  # 0.5 s at 10 Hz
FINISH_TOLERANCE_M = 0.5  # the route counts as finished this close to its end


def box_corners(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners counter-clockwise from front-left."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]) * [length, width]
    return np.c_[x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]]


def box_polygon(x, y, yaw, length, width) -> Polygon:
    return Polygon(box_corners(x, y, yaw, length, width))


def contact(ego: tuple, others: np.ndarray) -> str | None:
    """The worst contact of the ego box ``(x, y, yaw, length, width)`` with the boxes ``others``
    (K, >=5: x, y, heading, length, width): ``front`` or ``side`` (at fault), ``rear`` (not at
    fault) or None. With several contacts at one step, an at-fault one wins."""
    others = np.asarray(others, np.float64).reshape(-1, np.shape(others)[-1] if np.size(others) else 5)
    if not len(others):
        return None
    x, y, yaw, length, width = ego
    near = np.hypot(others[:, 0] - x, others[:, 1] - y) < 0.5 * (length + others[:, 3]) + 0.5 * (width + others[:, 4])
    if not near.any():
        return None
    corners = box_corners(x, y, yaw, length, width)
    ego_poly = Polygon(corners)
    front, rear = LineString(corners[[0, 3]]), LineString(corners[[1, 2]])
    found = None
    for box in others[near]:
        other = box_polygon(*box[:5])
        if not other.intersects(ego_poly):
            continue
        if other.intersects(front):
            return "front"
        if other.intersects(rear):
            found = found or "rear"
        else:
            return "side"
    return found


class Drivable:
    """The drivable area of a map: the union of its lane polygons (prepared for fast tests)."""

    def __init__(self, polygons: list[np.ndarray], tolerance: float = DRIVABLE_TOLERANCE_M):
        parts = [shapely.make_valid(Polygon(p)) for p in polygons if len(p) >= 3]
        self.area = shapely.unary_union(parts).buffer(tolerance)
        shapely.prepare(self.area)

    def off_road(self, x, y, yaw, length, width) -> bool:
        return not self.area.contains(box_polygon(x, y, yaw, length, width))


def wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def derivatives(speed: np.ndarray, yaw: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Longitudinal acceleration, jerk and yaw rate of 10 Hz states, with Savitzky-Golay
    derivatives (window SAVGOL_WINDOW, quadratic), as nuPlan computes its comfort metrics: plain
    differences of the physics engine's speed at 10 Hz are dominated by noise."""
    from scipy.signal import savgol_filter

    n = len(speed)
    if n < SAVGOL_WINDOW:
        zeros = np.zeros(n)
        return zeros, zeros, zeros
    acc = savgol_filter(speed, SAVGOL_WINDOW, 2, deriv=1, delta=dt, mode="interp")
    jerk = savgol_filter(acc, SAVGOL_WINDOW, 2, deriv=1, delta=dt, mode="interp")
    yaw_rate = savgol_filter(yaw, SAVGOL_WINDOW, 2, deriv=1, delta=dt, mode="interp")
    return acc, jerk, yaw_rate


def summarize(steps: dict, route_m: float, warmup_steps: int, dt: float) -> dict:
    """One scenario's metrics from its per-step arrays (see :class:`~lapla.closed_loop.runtime.Rollout`):
    ``t``, ``x``, ``y``, ``yaw``, ``speed``, ``progress`` (route arc length), ``on_route``,
    ``contact`` (None / front / side / rear), ``offroad``."""
    n = len(steps["t"])
    contacts = steps["contact"]
    fc = np.array([c in ("front", "side") for c in contacts], bool)
    rear = np.array([c == "rear" for c in contacts], bool)
    offroad = np.asarray(steps["offroad"], bool)
    incident = fc | offroad
    first = int(np.argmax(incident)) if incident.any() else n  # steps >= first do not count
    end = max(first, warmup_steps + 1)

    # progress: the running maximum of the on-route arc length, from the warm-up's end to the first incident
    prog = np.asarray(steps["progress"], np.float64)
    on = np.asarray(steps["on_route"], bool)
    start_s = prog[min(warmup_steps, n - 1)]
    counted = np.where(on[:end], prog[:end], -np.inf)
    reached = max(start_s, float(np.max(counted[warmup_steps:end], initial=start_s)))
    progress = max(0.0, reached - start_s)

    speed = np.asarray(steps["speed"], np.float64)
    yaw = np.unwrap(np.asarray(steps["yaw"], np.float64))
    acc, jerk, yaw_rate = derivatives(speed, yaw, dt)
    window = slice(warmup_steps, end)
    j, a_lat = np.abs(jerk[window]), np.abs(speed * yaw_rate)[window]
    time_of = lambda mask: float(steps["t"][int(np.argmax(mask))]) if mask.any() else None  # noqa: E731
    contact_kind = next((c for c in contacts if c in ("front", "side")), None)
    return {
        "fault_collision": bool(fc.any()),
        "fault_collision_t": time_of(fc),
        "contact": contact_kind,
        "rear_ended": bool(rear.any()),
        "offroad": bool(offroad.any()),
        "offroad_t": time_of(offroad),
        "progress_m": progress,
        "route_m": float(route_m),
        "route_completion": float(min(100.0, 100.0 * progress / route_m)),
        "finished": bool(progress >= route_m - FINISH_TOLERANCE_M),
        "success": bool(not fc.any() and not offroad.any()),
        "jerk": float(j.mean()) if j.size else 0.0,
        "jerk_max": float(j.max()) if j.size else 0.0,
        "lateral_acceleration": float(a_lat.mean()) if a_lat.size else 0.0,
        "lateral_acceleration_max": float(a_lat.max()) if a_lat.size else 0.0,
        "mean_speed": float(speed[window].mean()) if end > warmup_steps else 0.0,
    }


AGGREGATE_KEYS = (
    "success_rate",
    "fault_collision_rate",
    "offroad_rate",
    "route_completion",
    "planner_fps",
    "jerk",
    "lateral_acceleration",
)


def aggregate(rows: list[dict], planner_fps: float | None) -> dict:
    """The aggregate of per-scenario rows: rates in % of scenarios, RC the mean %, comfort the
    mean over scenarios, FPS as measured by the runtime (None for the expert)."""
    if not rows:
        raise ValueError("no scenario rows to aggregate")
    mean = lambda key: float(np.mean([float(r[key]) for r in rows]))  # noqa: E731
    return {
        "success_rate": 100.0 * mean("success"),
        "fault_collision_rate": 100.0 * mean("fault_collision"),
        "offroad_rate": 100.0 * mean("offroad"),
        "route_completion": mean("route_completion"),
        "planner_fps": planner_fps,
        "jerk": mean("jerk"),
        "lateral_acceleration": mean("lateral_acceleration"),
    }
