"""vla.plan_frame: route: the warp from route coordinates (arc length, left offset) into the ego frame."""

from __future__ import annotations

import os

import pytest
import torch

from lapla.data.route import ROUTE_POINTS, ROUTE_SPACING_M

os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)


def circle_route(radius: float) -> torch.Tensor:
    """(1, ROUTE_POINTS, 2): a left turn of ``radius`` from the ego, points every 5 m of arc."""
    angle = torch.arange(1, ROUTE_POINTS + 1, dtype=torch.float64) * ROUTE_SPACING_M / radius
    return torch.stack([radius * torch.sin(angle), radius * (1 - torch.cos(angle))], -1)[None]


@pytest.mark.parametrize("offset", [0.0, 0.8, -1.5])
def test_a_straight_route_frame_plan_follows_a_roundabout_sized_circle(offset):
    from lapla.vla.route_frame import route_to_ego

    radius = 12.0
    s = torch.linspace(0.0, 55.0, 23, dtype=torch.float64)
    plan = torch.stack([s, torch.full_like(s, offset)], -1)[None]
    out = route_to_ego(plan, circle_route(radius), torch.tensor([True]))[0]
    angle = s / radius
    expected = torch.stack([(radius - offset) * torch.sin(angle), radius - (radius - offset) * torch.cos(angle)], -1)
    error = torch.linalg.norm(out - expected, dim=-1)
    assert error.max() < 0.08, error  # the 5 m chords of a 12 m circle sag 0.26 m: the smoothing takes that out


def test_a_straight_route_is_the_identity_and_an_invalid_route_is_ignored():
    from lapla.vla.route_frame import route_to_ego

    straight = torch.stack([torch.arange(1, ROUTE_POINTS + 1) * ROUTE_SPACING_M, torch.zeros(ROUTE_POINTS)], -1)
    plan = torch.tensor([[[3.0, 0.5], [25.0, -1.0], [80.0, 1.0], [-1.0, 0.2]]])  # past both ends: extended
    torch.testing.assert_close(route_to_ego(plan, straight[None], torch.tensor([True])), plan)
    bent = circle_route(10.0).float()
    torch.testing.assert_close(route_to_ego(plan, bent, torch.tensor([False])), plan)
    assert not torch.allclose(route_to_ego(plan, bent, torch.tensor([True])), plan)


def test_the_warp_is_differentiable_along_the_tangent_and_the_normal():
    from lapla.vla.route_frame import route_to_ego

    plan = torch.tensor([[[5.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    route = circle_route(20.0)
    out = route_to_ego(plan, route, torch.tensor([True]))
    (jac_x,) = torch.autograd.grad(out[0, 0, 0], plan, retain_graph=True)
    (jac_y,) = torch.autograd.grad(out[0, 0, 1], plan)
    angle = 5.0 / 20.0  # d(ego)/ds is the route's tangent there, d(ego)/dl its left normal
    torch.testing.assert_close(
        jac_x[0, 0],
        torch.tensor([torch.cos(torch.tensor(angle)), -torch.sin(torch.tensor(angle))], dtype=torch.float64),
        atol=0.03,
        rtol=0,
    )
    torch.testing.assert_close(
        jac_y[0, 0],
        torch.tensor([torch.sin(torch.tensor(angle)), torch.cos(torch.tensor(angle))], dtype=torch.float64),
        atol=0.03,
        rtol=0,
    )


@pytest.mark.parametrize("radius", [8.0, 12.0, 25.0, 1e4])
@pytest.mark.parametrize("offset", [0.0, 1.0, -2.0])
def test_ego_to_route_inverts_the_warp_even_on_a_route_that_loops(radius, offset):
    """An 8 m circle closes within the 60 m of route points: the progress window keeps each
    waypoint on its own lap."""
    from lapla.vla.route_frame import ego_to_route, route_to_ego

    s = torch.linspace(-2.0, 60.0, 12, dtype=torch.float64)
    plan = torch.stack([s, torch.full_like(s, offset)], -1)[None]
    route, valid = circle_route(radius), torch.tensor([True])
    torch.testing.assert_close(ego_to_route(route_to_ego(plan, route, valid), route, valid), plan)


def test_ego_to_route_of_a_batch_leaves_samples_without_a_route_in_the_ego_frame():
    from lapla.vla.route_frame import ego_to_route

    route = torch.cat([circle_route(15.0), circle_route(-15.0)]).float()  # a left and a right turn
    xy = torch.tensor([[[4.0, 0.5], [9.0, 2.0]]]).expand(2, -1, -1)
    out = ego_to_route(xy, route, torch.tensor([True, False]))
    torch.testing.assert_close(out[1], xy[1])
    assert out[0, 1, 1] < 1.0  # left of the ego's heading, but right of the left-turning route
    assert abs(out[0, 1, 0] - 9.2) < 0.2  # arc length about the distance
