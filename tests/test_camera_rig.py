"""Tests for the semantic camera rig (lapla.data.camera_rig)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from lapla.data.camera_rig import (
    DEFAULT_RIG,
    GROUND,
    LANE_LINE,
    PALETTE,
    ROAD,
    SEMANTIC_CLASSES,
    SKY,
    VEHICLE,
    CameraRig,
    CameraSpec,
    GroundMap,
    default_rig,
)

CAR = (4.5, 1.9, 1.5)  # length, width, height


def rectangle(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """An axis-aligned world rectangle as a counter-clockwise (4, 2) polygon."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


@pytest.fixture(scope="module")
def rig() -> CameraRig:
    return CameraRig(default_rig(128, 128))


@pytest.fixture(scope="module")
def straight_road() -> GroundMap:
    """A 10.5 m wide road along the world x axis, lane lines 1.75 m either side of y = 0."""
    road = [rectangle(-100.0, -5.25, 100.0, 5.25)]
    lines = [np.array([[-100.0, y], [100.0, y]]) for y in (-1.75, 1.75)]
    return GroundMap(road, lines)


def views(rig: CameraRig, labels: np.ndarray) -> dict[str, np.ndarray]:
    return {cam.name: view for cam, view in zip(rig.cameras, labels)}


def vehicle_pixels(rig, ground, pose, boxes) -> dict[str, int]:
    return {name: int((v == VEHICLE).sum()) for name, v in views(rig, rig.render(ground, pose, boxes)).items()}


def project(cam: CameraSpec, point_ego) -> np.ndarray:
    """Continuous pixel coordinates (u, v) of an ego-frame point, through to_dict's matrices."""
    d = cam.to_dict()
    p_cam = np.array(d["ego_to_camera"]) @ np.append(point_ego, 1.0)
    uvw = np.array(d["intrinsics"]) @ p_cam[:3]
    return uvw[:2] / uvw[2]


def raycast_box_mask(cam: CameraSpec, box, offset=(0.5, 0.5), near: float = 0.1) -> np.ndarray:
    """Reference vehicle mask by brute force: intersect the ray through ``(col, row) + offset``
    of every pixel with the cuboid (slab method in the box frame), keeping hits at camera depth
    >= near. The offset (0.5, 0.5) is the pixel centre. Ego frame = world."""
    h, w = cam.height, cam.width
    k_inv = np.linalg.inv(cam.intrinsics())
    rows, cols = np.mgrid[0:h, 0:w]
    pix = np.stack([cols + offset[0], rows + offset[1], np.ones_like(cols)], axis=-1).reshape(-1, 3).astype(float)
    rays = (pix @ k_inv.T) @ cam.rotation()  # ego-frame directions whose camera depth is 1
    x, y, heading, length, width, height = box
    c, s = np.cos(heading), np.sin(heading)
    to_box = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    origin = to_box @ (cam.position() - np.array([x, y, 0.0]))
    dirs = rays @ to_box.T
    lo = np.array([-length / 2, -width / 2, 0.0])
    hi = np.array([length / 2, width / 2, height])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - origin) / dirs, (hi - origin) / dirs
    t_enter = np.nanmax(np.minimum(t1, t2), axis=1)
    t_exit = np.nanmin(np.maximum(t1, t2), axis=1)
    return (np.maximum(t_enter, near) <= t_exit).reshape(h, w)


# ----------------------------------------------------------------------------- camera specs


def test_intrinsics_follow_the_fov_formula():
    cam = CameraSpec("c", 160, 90, 70.0, 0.0, 0.0, 1.5, 0.0)
    k = cam.intrinsics()
    f = 80 / np.tan(np.radians(35))
    np.testing.assert_allclose(k, [[f, 0, 80], [0, f, 45], [0, 0, 1]])
    # A point on the left edge of the horizontal field of view lands on the image's left border.
    u, v = project(cam, [np.cos(np.radians(35)), np.sin(np.radians(35)), 1.5])
    assert u == pytest.approx(0.0, abs=1e-9) and v == pytest.approx(45.0, abs=1e-9)


def test_to_dict_is_json_and_the_extrinsic_points_the_camera():
    cam = CameraSpec("side", 128, 128, 70.0, 0.3, 0.5, 1.5, 55.0, 5.0)
    d = json.loads(json.dumps(cam.to_dict()))
    assert d["name"] == "side" and d["width"] == 128 and d["yaw_deg"] == 55.0
    np.testing.assert_allclose(d["intrinsics"], cam.intrinsics())
    extrinsic = np.array(d["ego_to_camera"])
    assert extrinsic.shape == (4, 4)
    np.testing.assert_allclose(extrinsic[:3, :3] @ extrinsic[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(extrinsic[:3, :3]) == pytest.approx(1.0)  # a rotation, not a mirror
    # The camera centre maps to the camera origin; 10 m along the viewing direction to (0, 0, 10).
    yaw, pitch = np.radians(55.0), np.radians(5.0)
    ahead = cam.position() + 10 * np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    np.testing.assert_allclose((extrinsic @ np.append(cam.position(), 1))[:3], 0.0, atol=1e-12)
    np.testing.assert_allclose((extrinsic @ np.append(ahead, 1))[:3], [0.0, 0.0, 10.0], atol=1e-12)


def test_default_rig_layout():
    names = [c.name for c in DEFAULT_RIG]
    assert names == ["front", "front_left", "front_right", "back"]
    assert [c.yaw_deg for c in DEFAULT_RIG] == [0.0, 55.0, -55.0, 180.0]
    assert all(c.width == 128 and c.height == 128 and c.z == 1.5 for c in DEFAULT_RIG)
    assert {(c.width, c.height) for c in default_rig(64, 32)} == {(64, 32)}


# ----------------------------------------------------------------------------- vehicles


def test_vehicle_ahead_is_in_the_front_view_only(rig):
    empty = GroundMap([], [])
    counts = vehicle_pixels(rig, empty, (0.0, 0.0, 0.0), np.array([[15.0, 0.0, 0.0, *CAR]]))
    assert counts["front"] > 50 and counts["back"] == 0
    front = rig.render(empty, (0.0, 0.0, 0.0), np.array([[15.0, 0.0, 0.0, *CAR]]))[0]
    cols = np.nonzero(front == VEHICLE)[1]
    assert abs(cols.mean() + 0.5 - rig.width / 2) < 0.05 * rig.width


def test_image_left_is_ego_left(rig):
    """A car ahead and to the left (y > 0) lands in the left half of the front view; seen by
    the back camera, a car behind and to the left lands in its right half."""
    empty = GroundMap([], [])
    labels = rig.render(empty, (0.0, 0.0, 0.0), np.array([[20.0, 4.0, 0.0, *CAR], [-20.0, 4.0, 0.0, *CAR]]))
    front, back = views(rig, labels)["front"], views(rig, labels)["back"]
    assert np.nonzero(front == VEHICLE)[1].max() < rig.width / 2
    assert np.nonzero(back == VEHICLE)[1].min() > rig.width / 2


def test_vehicle_behind_is_in_the_back_view_only(rig):
    counts = vehicle_pixels(rig, GroundMap([], []), (0.0, 0.0, 0.0), np.array([[-15.0, 0.0, 0.0, *CAR]]))
    assert counts["back"] > 50
    assert counts["front"] == counts["front_left"] == counts["front_right"] == 0


def test_vehicle_front_left_is_in_the_left_view_not_the_right(rig):
    counts = vehicle_pixels(rig, GroundMap([], []), (0.0, 0.0, 0.0), np.array([[8.0, 10.0, 0.0, *CAR]]))
    assert counts["front_left"] > 50 and counts["front_right"] == 0


def test_ego_heading_turns_the_views(rig):
    """With the ego facing world +y, a car 15 m along +y is ahead of it."""
    counts = vehicle_pixels(rig, GroundMap([], []), (3.0, -2.0, np.pi / 2), np.array([[3.0, 13.0, 0.3, *CAR]]))
    assert counts["front"] > 50 and counts["back"] == 0


def test_vehicle_beyond_max_range_is_not_drawn():
    short = CameraRig(default_rig(64, 64), max_range=30.0)
    counts = vehicle_pixels(short, GroundMap([], []), (0.0, 0.0, 0.0), np.array([[40.0, 0.0, 0.0, *CAR]]))
    assert sum(counts.values()) == 0


def random_boxes(n: int, seed: int = 1) -> list[tuple]:
    """Seeded boxes of assorted sizes and headings around the ego, none overlapping it."""
    rng = np.random.default_rng(seed)
    boxes = []
    while len(boxes) < n:
        box = (*rng.uniform(-20, 20, 2), rng.uniform(-3, 3), rng.uniform(1, 12), rng.uniform(1, 3), rng.uniform(0.5, 4))
        if np.hypot(box[0], box[1]) > np.hypot(box[3], box[4]) / 2 + 1.5:
            boxes.append(box)
    return boxes


@pytest.mark.parametrize(
    "box",
    [
        (15.0, 0.0, 0.0, *CAR),  # plain, ahead of the front camera
        (12.0, 3.0, 0.6, 4.8, 2.0, 1.8),  # turned, off-axis, taller than the camera
        (0.5, 2.2, 0.0, *CAR),  # right beside the ego: straddles the side camera's near plane
        (2.0, 5.0, 1.2, 12.0, 2.5, 3.5),  # a long truck crossing the side camera's near plane
        *random_boxes(20),
    ],
)
def test_vehicle_silhouette_matches_a_ray_caster(box):
    """The clipped-hull fill agrees with brute-force ray casting, near-plane crossings included.

    cv2 fills a pixel when its centre is within about half a pixel (per axis) of the polygon, so
    the drawn mask must contain every pixel whose centre ray hits the box, and lie within the
    pixels that the box touches (a ray through a corner, edge midpoint or centre of the slightly
    enlarged pixel square hits it) or that neighbour a centre hit."""
    rig = CameraRig(default_rig(96, 96))
    labels = rig.render(GroundMap([], []), (0.0, 0.0, 0.0), np.array([box]))
    assert labels.dtype == np.uint8 and labels.max() <= VEHICLE
    samples = [(du, dv) for du in (-0.01, 0.5, 1.01) for dv in (-0.01, 0.5, 1.01)]
    for cam, view in zip(rig.cameras, labels):
        drawn = view == VEHICLE
        centre_hit = raycast_box_mask(cam, box)
        touched = np.any([raycast_box_mask(cam, box, offset) for offset in samples], axis=0)
        touched |= cv2.dilate(centre_hit.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        assert not (centre_hit & ~drawn).any(), cam.name
        assert not (drawn & ~touched).any(), cam.name


def test_box_straddling_the_near_plane_renders_cleanly(rig):
    """A car alongside the ego crosses the side camera's near plane: no warnings or NaN, and it
    fills much of that view."""
    with np.errstate(all="raise"):
        labels = rig.render(GroundMap([], []), (0.0, 0.0, 0.0), np.array([[0.5, 2.2, 0.0, *CAR]]))
    assert np.isin(labels, range(len(SEMANTIC_CLASSES))).all()
    assert (views(rig, labels)["front_left"] == VEHICLE).mean() > 0.3


def test_boxes_without_height_use_the_default_and_empty_boxes_work(rig):
    empty = GroundMap([], [])
    five = rig.render(empty, (0.0, 0.0, 0.0), np.array([[15.0, 0.0, 0.0, 4.5, 1.9]]))
    six = rig.render(empty, (0.0, 0.0, 0.0), np.array([[15.0, 0.0, 0.0, 4.5, 1.9, 1.5]]))
    np.testing.assert_array_equal(five, six)
    none = rig.render(empty, (0.0, 0.0, 0.0), np.zeros((0, 6)))
    assert none.shape == (4, 128, 128) and not (none == VEHICLE).any()


# ----------------------------------------------------------------------------- ground


def test_straight_road_sky_road_and_lane_lines(rig, straight_road):
    labels = rig.render(straight_road, (0.0, 0.0, 0.0), np.zeros((0, 6)))
    front = views(rig, labels)["front"]
    h, w = front.shape
    assert (front[: h // 4] == SKY).all()
    lower_middle = front[int(0.8 * h) :, w // 2 - 6 : w // 2 + 6]
    assert (lower_middle == ROAD).mean() > 0.9
    # Both lane lines show, the left one (y = +1.75) left of the image centre.
    rows, cols = np.nonzero(front == LANE_LINE)
    cam = rig.cameras[0]
    horizon_row = cam.height / 2 - cam.intrinsics()[1, 1] * np.tan(np.radians(cam.pitch_deg))
    assert rows.min() > horizon_row
    assert (cols < w / 2).any() and (cols >= w / 2).any()
    # Lane lines sit where the pinhole model projects them.
    for x, y in ((8.0, 1.75), (12.0, -1.75)):
        u, v = project(cam, [x, y, 0.0])
        window = front[int(v) - 1 : int(v) + 2, int(u) - 1 : int(u) + 2]
        assert (window == LANE_LINE).any(), (x, y, u, v)
    # Beyond the road there is plain ground.
    assert (labels == GROUND).any()


def test_ground_beyond_the_map_is_ground_and_rays_above_the_horizon_are_sky(rig):
    tiny_map = GroundMap([np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])], [])
    labels = rig.render(tiny_map, (500.0, 500.0, 0.0), np.zeros((0, 6)))
    assert set(np.unique(labels)) == {SKY, GROUND}


def test_ground_map_raster_and_lookup():
    road = [rectangle(0.0, 0.0, 10.0, 4.0), rectangle(5.0, 2.0, 15.0, 6.0)]
    ground = GroundMap(road, [np.array([[0.0, 8.0], [15.0, 8.0]])], resolution=0.1, margin=2.0)
    assert ground.origin == (-2.0, -2.0) and ground.labels.dtype == np.uint8
    points = np.array([[1.0, 1.0], [7.0, 3.0], [12.0, 5.0], [7.0, 8.0], [12.0, 1.0], [-100.0, 3.0]])
    # The overlap of the two road polygons stays road (each polygon is filled on its own).
    np.testing.assert_array_equal(ground.lookup(points), [ROAD, ROAD, ROAD, LANE_LINE, GROUND, GROUND])


def test_pose_invariance(rig):
    """Moving the whole world and the ego together by one rigid motion leaves the views alone."""
    road = [rectangle(-60.0, -5.0, 90.0, 5.0), rectangle(20.0, -60.0, 30.0, 60.0)]
    lines = [np.array([[-60.0, 0.0], [90.0, 0.0]]), np.array([[25.0, -60.0], [25.0, 60.0]])]
    boxes = np.array(
        [[15.0, 2.0, 0.1, *CAR], [25.0, 20.0, 1.6, 5.0, 2.0, 1.7], [-12.0, -2.5, 0.0, *CAR], [4.0, 6.0, 0.4, *CAR]]
    )
    ego = np.array([2.0, -1.0, 0.2])

    angle, shift = 0.7, np.array([123.4, -56.7])
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])

    def move(xy):
        return np.asarray(xy) @ rot.T + shift

    moved_boxes = boxes.copy()
    moved_boxes[:, :2] = move(boxes[:, :2])
    moved_boxes[:, 2] += angle
    moved_ego = (*move(ego[:2]), ego[2] + angle)

    before = rig.render(GroundMap(road, lines), tuple(ego), boxes)
    after = rig.render(GroundMap([move(p) for p in road], [move(p) for p in lines]), moved_ego, moved_boxes)
    # The world raster is axis-aligned, so edges re-rasterised at another angle may move a cell.
    assert (before == after).mean() > 0.99
    for k in range(len(SEMANTIC_CLASSES)):
        assert abs(int((before == k).sum()) - int((after == k).sum())) <= 0.01 * before.size
    np.testing.assert_array_equal(before == VEHICLE, after == VEHICLE)


# ----------------------------------------------------------------------------- colour


def test_colorize_and_palette(rig, straight_road):
    assert PALETTE.shape == (len(SEMANTIC_CLASSES), 3) and PALETTE.dtype == np.uint8
    assert len({tuple(c) for c in PALETTE}) == len(SEMANTIC_CLASSES)
    labels = rig.render(straight_road, (0.0, 0.0, 0.0), np.array([[15.0, 0.0, 0.0, *CAR]]))
    rgb = rig.colorize(labels)
    assert rgb.shape == (*labels.shape, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0], PALETTE[labels[0]])
    assert rig.colorize(labels[0]).shape == (128, 128, 3)


def test_rig_rejects_mixed_image_sizes():
    with pytest.raises(ValueError):
        CameraRig([CameraSpec("a", 64, 64, 70.0, 0, 0, 1.5, 0), CameraSpec("b", 32, 32, 70.0, 0, 0, 1.5, 0)])
