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

import functools
from collections.abc import Callable
from dataclasses import dataclass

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


@dataclass(frozen=True)
class Metric:
    """One closed-loop metric: its per-scenario value ``of(episode)`` (a column of scenarios.csv,
    of type ``kind``) and, when ``aggregate`` names it, its aggregate over a row's scenarios:
    ``rate`` (100 x the mean of a flag, %) or ``mean``. ``of = None``: an aggregate the runtime
    measures itself (planner FPS)."""

    name: str
    of: Callable[[Episode], object] | None
    kind: type = float
    aggregate: str | None = None
    over: str = "mean"  # rate | mean


METRICS: list[Metric] = []  # in scenarios.csv's column order


def metric(kind: type = float, aggregate: str | None = None, over: str = "mean", name: str | None = None):
    """Register a per-scenario metric: a function of an :class:`Episode`, its column named
    ``name`` or, by default, as the function.
    Adding a closed-loop metric is one such function: :func:`summarize` computes it, the shard's
    CSV gets its column, :func:`aggregate` (so metrics.json and MLflow) its aggregate."""

    def register(fn):
        METRICS.append(Metric(name or fn.__name__, fn, kind, aggregate, over))
        return fn

    return register


class Episode:
    """One scenario's per-step arrays (see :class:`~lapla.closed_loop.runtime.Rollout`: ``t``,
    ``x``, ``y``, ``yaw``, ``speed``, ``progress`` (route arc length), ``on_route``, ``contact``
    (None / front / side / rear), ``offroad``) and what the metrics share: the at-fault contact
    and off-road masks, and the scored window, from the warm-up's end to the first incident
    (steps at and after it do not count)."""

    def __init__(self, steps: dict, route_m: float, warmup_steps: int, dt: float):
        self.steps, self.route_m, self.warmup_steps = steps, float(route_m), warmup_steps
        self.n = len(steps["t"])
        self.contacts = steps["contact"]
        self.fault = np.array([c in ("front", "side") for c in self.contacts], bool)
        self.rear = np.array([c == "rear" for c in self.contacts], bool)
        self.off = np.asarray(steps["offroad"], bool)
        incident = self.fault | self.off
        first = int(np.argmax(incident)) if incident.any() else self.n
        self.end = max(first, warmup_steps + 1)
        self.window = slice(warmup_steps, self.end)
        self.speed = np.asarray(steps["speed"], np.float64)
        yaw = np.unwrap(np.asarray(steps["yaw"], np.float64))
        _, jerk, yaw_rate = derivatives(self.speed, yaw, dt)
        self.jerk = np.abs(jerk[self.window])
        self.lateral_acceleration = np.abs(self.speed * yaw_rate)[self.window]

    def time_of(self, mask: np.ndarray) -> float | None:
        return float(self.steps["t"][int(np.argmax(mask))]) if mask.any() else None

    @functools.cached_property
    def progress_m(self) -> float:
        """The running maximum of the on-route arc length over the scored window."""
        prog = np.asarray(self.steps["progress"], np.float64)
        on = np.asarray(self.steps["on_route"], bool)
        end, warmup = self.end, self.warmup_steps
        start_s = prog[min(warmup, self.n - 1)]
        counted = np.where(on[:end], prog[:end], -np.inf)
        reached = max(start_s, float(np.max(counted[warmup:end], initial=start_s)))
        return max(0.0, reached - start_s)


@metric(bool, "success_rate", "rate")
def success(e: Episode) -> bool:
    """SR: no at-fault collision and no off-road."""
    return bool(not e.fault.any() and not e.off.any())


@metric(bool, "fault_collision_rate", "rate")
def fault_collision(e: Episode) -> bool:
    return bool(e.fault.any())


@metric(str, name="contact")  # (contact() is the box test)
def contact_kind(e: Episode) -> str | None:
    """The first at-fault contact: front or side."""
    return next((c for c in e.contacts if c in ("front", "side")), None)


@metric()
def fault_collision_t(e: Episode) -> float | None:
    return e.time_of(e.fault)


@metric(bool)
def rear_ended(e: Episode) -> bool:
    return bool(e.rear.any())


@metric(bool, "offroad_rate", "rate")
def offroad(e: Episode) -> bool:
    return bool(e.off.any())


@metric()
def offroad_t(e: Episode) -> float | None:
    return e.time_of(e.off)


@metric()
def progress_m(e: Episode) -> float:
    return e.progress_m


@metric(float, "route_completion", "mean")
def route_completion(e: Episode) -> float:
    """RC: progress over the route's length, %, capped at 100."""
    return float(min(100.0, 100.0 * e.progress_m / e.route_m))


METRICS.append(Metric("planner_fps", None, float, "planner_fps"))  # measured by the runtime (aggregate's argument)


@metric(bool)
def finished(e: Episode) -> bool:
    return bool(e.progress_m >= e.route_m - FINISH_TOLERANCE_M)


@metric(float, "jerk", "mean")
def jerk(e: Episode) -> float:
    """Mean absolute longitudinal jerk over the scored window, m/s^3."""
    return float(e.jerk.mean()) if e.jerk.size else 0.0


@metric()
def jerk_max(e: Episode) -> float:
    return float(e.jerk.max()) if e.jerk.size else 0.0


@metric(float, "lateral_acceleration", "mean")
def lateral_acceleration(e: Episode) -> float:
    """Mean absolute lateral acceleration (speed x yaw rate) over the scored window, m/s^2."""
    a = e.lateral_acceleration
    return float(a.mean()) if a.size else 0.0


@metric()
def lateral_acceleration_max(e: Episode) -> float:
    a = e.lateral_acceleration
    return float(a.max()) if a.size else 0.0


@metric()
def mean_speed(e: Episode) -> float:
    return float(e.speed[e.window].mean()) if e.end > e.warmup_steps else 0.0


COLUMNS = tuple(m.name for m in METRICS if m.of is not None)  # the per-scenario metric columns
AGGREGATE_KEYS = tuple(m.aggregate for m in METRICS if m.aggregate)


def summarize(steps: dict, route_m: float, warmup_steps: int, dt: float) -> dict:
    """One scenario's row of metrics (every registered :class:`Metric`) from its per-step arrays."""
    episode = Episode(steps, route_m, warmup_steps, dt)
    return {"route_m": float(route_m)} | {m.name: m.of(episode) for m in METRICS if m.of is not None}


def aggregate(rows: list[dict], planner_fps: float | None) -> dict:
    """The aggregate of per-scenario rows: rates in % of scenarios, means over scenarios (RC,
    comfort), FPS as measured by the runtime (None for the expert)."""
    if not rows:
        raise ValueError("no scenario rows to aggregate")
    out = {}
    for m in METRICS:
        if m.aggregate is None:
            continue
        if m.of is None:
            out[m.aggregate] = planner_fps
            continue
        mean = float(np.mean([float(r[m.name]) for r in rows]))
        out[m.aggregate] = 100.0 * mean if m.over == "rate" else mean
    return out
