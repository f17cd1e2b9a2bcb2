"""The route and the navigation command: one computation for extract, `lapla serve` and the closed loop.

A simulator (the closed-loop harness, AlpaSim) submits the route as waypoints in the rig frame
(x forward, y left). Everything the planner reads of it comes from those waypoints through
:func:`route_points` and :func:`command_from_route`, and the embedded simulator's extraction labels
its frames with the same two functions over the waypoints the harness would submit at that moment
(:func:`route_waypoints`), so training and serving cannot disagree about the command or the route.

* :func:`route_points`: ``ROUTE_POINTS`` points at arc lengths ``ROUTE_SPACING_M, 2 x ..`` ahead
  of the ego's projection onto the route polyline (the polyline starts at the ego when its first
  waypoint lies ahead), in the ego frame; past the route's end the last segment is extended. The
  first ``vla.route_tokens`` of them are the planner's route tokens (0 = the paper's command only).
* :func:`command_from_route`: the lateral offset of the route point ``COMMAND_AHEAD_M`` ahead:
  ``> COMMAND_LATERAL_M`` left, ``< -COMMAND_LATERAL_M`` right, else straight; ``None`` for a
  route with fewer than two finite points (the session keeps its previous command).
* :func:`route_waypoints`: what the harness submits: route points at ``HARNESS_AHEAD_M`` along a
  world polyline from the ego's progress, shifted sideways so that the route passes through the
  ego (its lane, not the route's lane: MetaDrive's route polyline follows one lane index).
"""

from __future__ import annotations

import numpy as np

ROUTE_SPACING_M = 5.0
ROUTE_POINTS = 12  # 5 .. 60 m ahead
COMMAND_AHEAD_M = 30.0  # about the 3 s horizon at urban speed
COMMAND_LATERAL_M = 2.5
COMMAND_INDEX = int(round(COMMAND_AHEAD_M / ROUTE_SPACING_M)) - 1  # the route point that sets the command
HARNESS_AHEAD_M = tuple(float(d) for d in range(5, 151, 5))
ROUTE_SEARCH_BACK_M, ROUTE_SEARCH_AHEAD_M = 2.0, 25.0


class Route:
    """A route polyline (N, 2) with its arc length; :meth:`project` tracks progress along it."""

    def __init__(self, points: np.ndarray):
        pts = np.asarray(points, np.float64).reshape(-1, 2)
        keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-6] if len(pts) else np.zeros(0, bool)
        self.points = pts[keep]
        if len(self.points) < 2:
            raise ValueError("a route needs at least two distinct points")
        seg = np.diff(self.points, axis=0)
        self._seg, self._len = seg, np.hypot(seg[:, 0], seg[:, 1])
        self.s = np.r_[0.0, np.cumsum(self._len)]
        self.length = float(self.s[-1])

    def project(self, xy, s_prev: float | None = None) -> tuple[float, float]:
        """(arc length, distance) of the closest route point to ``xy``: among the segments within
        [s_prev - ROUTE_SEARCH_BACK_M, s_prev + ROUTE_SEARCH_AHEAD_M], or all of them when
        ``s_prev`` is None."""
        if s_prev is None:
            lo, hi = 0, len(self._seg)
        else:
            lo = max(0, int(np.searchsorted(self.s, s_prev - ROUTE_SEARCH_BACK_M)) - 1)
            hi = min(len(self._seg), int(np.searchsorted(self.s, s_prev + ROUTE_SEARCH_AHEAD_M)) + 1)
        a, seg, ln = self.points[lo:hi], self._seg[lo:hi], self._len[lo:hi]
        t = np.clip(np.einsum("ij,ij->i", np.asarray(xy, np.float64) - a, seg) / ln**2, 0.0, 1.0)
        closest = a + t[:, None] * seg
        d = np.hypot(*(closest - np.asarray(xy)).T)
        i = int(np.argmin(d))
        return float(self.s[lo + i] + t[i] * ln[i]), float(d[i])

    def ahead(self, s: float, distances, extend: bool = False) -> np.ndarray:
        """Route points (K, 2) at arc lengths ``s + distances``: clamped to the route, or with
        ``extend`` continued along the last (first) segment beyond the end (start)."""
        q = s + np.asarray(distances, np.float64)
        if not extend:
            q = np.clip(q, 0.0, self.length)
        out = np.c_[np.interp(q, self.s, self.points[:, 0]), np.interp(q, self.s, self.points[:, 1])]
        if extend:
            for mask, base, seg, ref in (
                (q > self.length, self.points[-1], self._seg[-1] / self._len[-1], self.length),
                (q < 0.0, self.points[0], self._seg[0] / self._len[0], 0.0),
            ):
                out[mask] = base + (q[mask] - ref)[:, None] * seg
        return out


def route_points(waypoints_rig) -> tuple[np.ndarray, bool]:
    """(ROUTE_POINTS, 2) float32 route points ahead in the ego frame, and whether the route had
    two or more finite waypoints (else zeros, False). Non-finite rows (a simulator's padding) are
    dropped."""
    wp = np.asarray(waypoints_rig, np.float64)
    wp = wp.reshape(-1, wp.shape[-1] if wp.ndim >= 2 and wp.shape[-1] in (2, 3) else 2)[:, :2]
    wp = wp[np.isfinite(wp).all(axis=1)]
    if len(wp) and wp[0, 0] > 0.0:  # a route that starts ahead of the ego: it starts at the ego
        wp = np.vstack([[0.0, 0.0], wp])
    try:
        route = Route(wp)
    except ValueError:  # fewer than two distinct points
        return np.zeros((ROUTE_POINTS, 2), np.float32), False
    s, _ = route.project((0.0, 0.0))
    stations = ROUTE_SPACING_M * np.arange(1, ROUTE_POINTS + 1)
    return route.ahead(s, stations, extend=True).astype(np.float32), True


def command_from_points(points: np.ndarray, valid: bool) -> str | None:
    """left / straight / right from :func:`route_points`' lateral offset ``COMMAND_AHEAD_M`` ahead
    (see the module docstring), or None for an invalid route."""
    if not valid:
        return None
    lateral = float(points[COMMAND_INDEX, 1])
    return "left" if lateral > COMMAND_LATERAL_M else "right" if lateral < -COMMAND_LATERAL_M else "straight"


def command_from_route(waypoints_rig) -> str | None:
    """:func:`command_from_points` of a route's waypoints."""
    return command_from_points(*route_points(waypoints_rig))


def route_waypoints(route: Route, s: float, pose, ahead_m=HARNESS_AHEAD_M, anchor=None) -> np.ndarray:
    """(K, 3) rig-frame waypoints a harness submits at progress ``s`` along a world ``route`` for
    the ego at world ``pose`` (x, y, yaw): the points ``ahead_m`` along the route, shifted sideways
    so that the route starts at the world point ``anchor`` (the centre of the ego's lane: an ego
    off its lane's centre sees the route beside it, as a map route would), or, with ``anchor``
    None, at the ego itself."""
    x, y, yaw = pose
    pts = route.ahead(s, (0.0, *ahead_m))
    c, sn = np.cos(yaw), np.sin(yaw)
    dx, dy = pts[:, 0] - x, pts[:, 1] - y
    rig = np.c_[c * dx + sn * dy, -sn * dx + c * dy, np.zeros(len(pts))]
    target = 0.0 if anchor is None else -sn * (anchor[0] - x) + c * (anchor[1] - y)
    rig[:, 1] += target - rig[0, 1]
    return rig[1:]


def route_anchor_point(vehicle, route_anchor: str) -> tuple[float, float] | None:
    """The ``anchor`` of :func:`route_waypoints` for a MetaDrive vehicle, the one choice extract and
    the closed-loop harness share: with ``route_anchor`` "lane" the world (x, y) of the centre line
    of its current lane abreast of it (None when it is further than a lane width from it, off its
    lane); with "ego" None (the route starts at the vehicle)."""
    if route_anchor != "lane":
        return None
    lane = vehicle.lane
    longitudinal, lateral = lane.local_coordinates(vehicle.position)
    if abs(lateral) > lane.width:
        return None
    cx, cy = lane.position(longitudinal, 0.0)[:2]
    return float(cx), float(cy)
