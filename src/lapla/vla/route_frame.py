"""The plan in the route's frame (``vla.plan_frame: route``, beyond the paper).

With ``plan_frame: ego`` (the paper) the decoded waypoints are positions in the ego frame. With
``route`` they are read as route coordinates: x is the arc length along the route, y the signed
offset to its left, so a plan that decodes to a straight line follows the route however sharply it
bends, and the network learns speed and offsets rather than the shape of every curve (Frenet-frame
planning). The route is the one the planner reads (:func:`lapla.data.route.route_points`: points
every 5 m ahead, in the ego frame) with the ego's origin in front; the polyline is smoothed
(uniform Catmull-Rom through its points, ``SUBDIVISIONS`` dense points per 5 m segment) and
continued along its end tangents. A sample without a valid route keeps the ego frame.

The warp is differentiable in the plan (its tangent and normal carry the gradient), not in the
route, so the plan loss stays the paper's L2/Smooth-L1 on ego-frame waypoints."""

from __future__ import annotations

import torch

SUBDIVISIONS = 10  # dense points per route segment (0.5 m apart for 5 m route spacing)


def route_polyline(route: torch.Tensor) -> torch.Tensor:
    """(B, K, 2) route points ahead -> (B, K * SUBDIVISIONS + 1, 2) a dense, smooth polyline
    from the ego's origin through every route point (uniform Catmull-Rom; the ghost points
    beyond both ends extrapolate quadratically)."""
    origin = torch.zeros_like(route[:, :1])
    p = torch.cat([origin, route], dim=1)  # B, K+1, 2
    before = 3 * p[:, :1] - 3 * p[:, 1:2] + p[:, 2:3]
    after = 3 * p[:, -1:] - 3 * p[:, -2:-1] + p[:, -3:-2]
    q = torch.cat([before, p, after], dim=1)  # B, K+3, 2
    p0, p1, p2, p3 = q[:, :-3], q[:, 1:-2], q[:, 2:-1], q[:, 3:]  # each segment p1 -> p2: B, K, 2
    u = torch.arange(SUBDIVISIONS, dtype=route.dtype, device=route.device) / SUBDIVISIONS
    u = u[None, None, :, None]
    u2, u3 = u * u, u * u * u
    pts = 0.5 * (
        2 * p1[:, :, None]
        + (p2 - p0)[:, :, None] * u
        + (2 * p0 - 5 * p1 + 4 * p2 - p3)[:, :, None] * u2
        + (3 * p1 - p0 - 3 * p2 + p3)[:, :, None] * u3
    )  # B, K, S, 2
    return torch.cat([pts.flatten(1, 2), p[:, -1:]], dim=1)


def route_to_ego(xy: torch.Tensor, route: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B, ..., 2) route-frame positions (arc length, left offset) -> (B, ..., 2) ego-frame
    positions along the (B, K, 2) route; samples whose ``valid`` (B,) is False are returned as
    they are (the ego frame)."""
    line = route_polyline(route.to(xy.dtype))  # B, M, 2
    seg = line[:, 1:] - line[:, :-1]  # B, M-1, 2
    length = torch.linalg.norm(seg, dim=-1).clamp(min=1e-6)
    tangent = seg / length[..., None]
    normal = torch.stack([-tangent[..., 1], tangent[..., 0]], dim=-1)  # to the left
    station = torch.cat([torch.zeros_like(length[:, :1]), torch.cumsum(length, dim=-1)], dim=-1)  # B, M
    b = xy.shape[0]
    flat = xy.reshape(b, -1, 2)
    s, offset = flat[..., 0], flat[..., 1]
    k = torch.searchsorted(station[:, 1:-1].contiguous(), s.detach().contiguous())  # B, Q: segment index
    gather = lambda t: t.gather(1, k[..., None].expand(-1, -1, t.shape[-1]))  # noqa: E731
    start = gather(line[:, :-1])
    along = (s - station.gather(1, k))[..., None]  # beyond either end: extended along the end segment
    out = start + along * gather(tangent) + offset[..., None] * gather(normal)
    out = torch.where(valid.reshape(b, 1, 1), out, flat)
    return out.reshape(xy.shape)


SEARCH_BACK_M, SEARCH_AHEAD_M = 2.0, 25.0  # the window of arc length searched from the previous waypoint's


def ego_to_route(xy: torch.Tensor, route: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`route_to_ego` for a trajectory: (B, T, 2) ego-frame waypoints in
    driving order -> (B, T, 2) (arc length, left offset) of each one's closest point on the same
    smoothed, extended route polyline (the first and last segments unbounded, as the forward warp
    extends them). Each waypoint is searched within [s - SEARCH_BACK_M, s + SEARCH_AHEAD_M] of the
    previous one's arc length s (0 for the first), as :meth:`lapla.data.route.Route.project` tracks
    progress, so a route that loops back near itself is not cut short. For waypoints closer to the
    route than its curvature radius the two warps are each other's inverse. Used for targets (the
    ``ar_tokens`` baseline's action tokens), so it carries no gradient."""
    with torch.no_grad():
        line = route_polyline(route.to(xy.dtype))  # B, M, 2
        seg = line[:, 1:] - line[:, :-1]  # B, S, 2
        length = torch.linalg.norm(seg, dim=-1).clamp(min=1e-6)  # B, S
        station = torch.cat([torch.zeros_like(length[:, :1]), torch.cumsum(length, dim=-1)], dim=-1)
        tangent = seg / length[..., None]
        normal = torch.stack([-tangent[..., 1], tangent[..., 0]], dim=-1)
        lo = torch.zeros_like(length)
        lo[:, 0] = -torch.inf  # before the start: along the first segment
        hi = torch.ones_like(length)
        hi[:, -1] = torch.inf  # past the end: along the last segment
        rows = torch.arange(xy.shape[0], device=xy.device)
        s_prev = torch.zeros_like(length[:, 0])
        out = []
        for p in xy.unbind(1):  # B, 2
            rel = p[:, None] - line[:, :-1]  # B, S, 2
            t = torch.minimum(torch.maximum((rel * seg).sum(-1) / length**2, lo), hi)
            dist = torch.linalg.norm(rel - t[..., None] * seg, dim=-1)
            s_seg = station[:, :-1] + t * length
            window = (s_seg >= s_prev[:, None] - SEARCH_BACK_M) & (s_seg <= s_prev[:, None] + SEARCH_AHEAD_M)
            window[:, 0] |= ~window.any(1)  # nothing in the window (a waypoint far off): the first segment
            k = dist.masked_fill(~window, torch.inf).argmin(1)
            s = s_seg[rows, k]
            offset = (rel[rows, k] * normal[rows, k]).sum(-1)
            out.append(torch.stack([s, offset], dim=-1))
            s_prev = s
        return torch.where(valid.reshape(-1, 1, 1), torch.stack(out, dim=1), xy)
