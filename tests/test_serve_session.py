"""The gRPC-free session logic of ``lapla serve``: frame selection by timestamp, the local <-> ego
frame conversions (observation history and returned plan), the command from the route and its
boundaries, readiness, out-of-order input. A recording planner stands in for the model (its
layout is the synthetic one of ``conftest.FrameFactory``); the real tiny planner is exercised in
test_serve_grpc.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import FrameFactory

from lapla.data.bev import to_ego_frame, wrap_angle
from lapla.data.images import encode_png
from lapla.serve.session import (
    CameraInfo,
    DriveSession,
    InvalidRequest,
    LimitExceeded,
    SessionExists,
    SessionRegistry,
    SessionSettings,
    UnknownSession,
    cameras_from_layout,
    quat_from_yaw,
    resample_plan,
    yaw_from_quat,
)

DT_US = 500_000
T0 = 10_000_000


class RecordingPlanner:
    """Records each observation; plans ``self.plan_ego`` (T, 3) and two shifted candidates."""

    def __init__(self, layout):
        self.layout = layout
        self.observations = []
        t = np.arange(1, layout.future_steps + 1)
        self.plan_ego = np.stack([2.0 * t, 0.1 * t**2, 0.05 * t], 1).astype(np.float32)

    def plan(self, observation):
        self.observations.append(observation)
        cands = np.stack([self.plan_ego, self.plan_ego + [0.0, 1.0, 0.0]])
        return {"candidates": cands, "plan": self.plan_ego}


def arc(t_s):
    """A world trajectory: 8 m/s on a circle of radius 40 m, starting at (100, -20) heading 1 rad."""
    r, v, h0 = 40.0, 8.0, 1.0
    h = h0 + v / r * t_s
    x = 100.0 + r * (np.sin(h) - np.sin(h0))
    y = -20.0 - r * (np.cos(h) - np.cos(h0))
    return np.stack([x, y, h], -1)


def frame(value: int) -> np.ndarray:
    """A 16x16 image whose pixels hold ``value`` (identifies the frame the session picked)."""
    return np.full((16, 16, 3), value % 256, np.uint8)


@pytest.fixture
def planner():
    return RecordingPlanner(FrameFactory().layout)


def feed(session, times_us, poses=True, cameras=None):
    for t in times_us:
        for cam in cameras or session.required:
            session.add_image(cam, frame(t // 100_000), t - 5_000, t)
        if poses:
            x, y, h = arc((t - T0) / 1e6)
            session.add_egomotion([(t, x, y, 1.7, h)])


def test_frames_at_t_minus_dt_and_t_picked_by_timestamp(planner):
    s = DriveSession("s", planner)
    feed(s, [T0 + k * 100_000 for k in range(12)])  # 10 Hz frames over 1.1 s
    now = T0 + 1_000_000
    result = s.drive(now)
    assert result.ready, result.reason
    obs = planner.observations[-1]
    cams = planner.layout.cameras
    assert len(obs["images"]) == 2 * len(cams)  # (H + 1) x C, time-major
    # oldest frame first, cameras in layout order: t - 0.5 s = T0 + 0.5 s (value 105), then t (110)
    assert [int(im[0, 0, 0]) for im in obs["images"]] == [105 % 256] * len(cams) + [110 % 256] * len(cams)
    assert result.frame_times_us == {c: [now - DT_US, now] for c in cams}
    # frames later than time_now are never used; the nearest earlier one stands in within tolerance
    s.drive(now + 40_000)
    assert [int(im[0, 0, 0]) for im in planner.observations[-1]["images"]][-1] == 110 % 256


def test_frame_tolerance_boundary(planner):
    s = DriveSession("s", planner)
    feed(s, [T0])  # at t = T0 + 0.75 s this frame is 250 ms from t - 0.5 s ...
    x, y, h = arc(0.75)
    s.add_egomotion([(T0 + 750_000, x, y, 0.0, h)])
    for cam in s.required:
        s.add_image(cam, frame(1), T0 + 740_000, T0 + 750_000)
    assert s.drive(T0 + 750_000).ready  # ... exactly the tolerance (dt / 2): accepted
    late = s.drive(T0 + 750_001)  # 1 us later: too far (the newest frame is fine for t itself)
    assert not late.ready and "within 250 ms of t-0.5 s" in late.reason
    tight = DriveSession("t", planner, settings=SessionSettings(frame_tolerance_s=0.1))
    feed(tight, [T0, T0 + 750_000])
    result = tight.drive(T0 + 750_000)
    assert not result.ready and "within 100 ms of t-0.5 s" in result.reason


def test_not_ready_returns_empty_until_frames_and_pose(planner):
    s = DriveSession("s", planner)
    r = s.drive(T0)
    assert not r.ready and r.poses.shape == (0, 4) and "ego pose" in r.reason
    feed(s, [T0], poses=False)
    assert not s.drive(T0).ready  # frames but no pose
    x, y, h = arc(0.0)
    s.add_egomotion([(T0, x, y, 0.0, h)])
    r = s.drive(T0)
    assert not r.ready and "t-0.5 s" in r.reason  # one frame per camera: t - 0.5 s is missing
    feed(s, [T0 + DT_US], cameras=s.required[:1])
    r = s.drive(T0 + DT_US)
    assert not r.ready and s.required[1] in r.reason  # the second camera lags behind
    feed(s, [T0 + DT_US], poses=False, cameras=s.required[1:])
    r = s.drive(T0 + DT_US)
    assert r.ready and r.poses.shape == (1 + planner.layout.future_steps, 4)
    assert not planner.observations[-1]["history_valid"][:-2].any()  # poses only from T0 on
    assert planner.observations[-1]["history_valid"][-2:].all()


def test_history_and_plan_round_trip_through_the_local_frame(planner):
    s = DriveSession("s", planner)
    times = [T0 + k * 100_000 for k in range(31)]  # 3 s of poses at 10 Hz
    feed(s, times)
    now = times[-1]
    result = s.drive(now, now)
    assert result.ready
    obs = planner.observations[-1]
    t_s = (now - T0) / 1e6
    past = arc(t_s - 0.5 * np.arange(4, -1, -1))
    current = arc(t_s)
    expected = to_ego_frame(past, current)
    np.testing.assert_allclose(obs["ego_history"], expected, atol=2e-3)  # linear interpolation of a 10 Hz arc
    np.testing.assert_array_equal(obs["ego_history"][-1], 0.0)
    assert obs["history_valid"].all() and obs["command"] == "straight"

    # the returned poses: the current pose at now, then the plan's waypoints in the local frame
    poses = result.poses
    assert poses.shape == (7, 4)
    np.testing.assert_array_equal(poses[:, 0], now + DT_US * np.arange(7))
    np.testing.assert_allclose(poses[0, 1:], current, atol=1e-9)
    assert result.z == pytest.approx(1.7)
    back = to_ego_frame(poses[1:, 1:], current)  # inverse transform gives the planner's own output
    np.testing.assert_allclose(back, planner.plan_ego, atol=1e-5)
    assert len(result.candidates) == 2 and all(c.shape == (6, 4) for c in result.candidates)
    np.testing.assert_allclose(
        to_ego_frame(result.candidates[1][:, 1:], current)[:, 1], planner.plan_ego[:, 1] + 1, atol=1e-5
    )


def test_output_rate_resamples_the_plan(planner):
    s = DriveSession("s", planner, settings=SessionSettings(output_rate_hz=4.0))
    feed(s, [T0 + k * 250_000 for k in range(5)])
    r = s.drive(T0 + 1_000_000)
    assert r.poses.shape == (13, 4)  # the current pose + 12 at 0.25 s over the 3 s horizon
    np.testing.assert_array_equal(np.diff(r.poses[:, 0]), 250_000)
    cur = r.poses[0, 1:]
    ego = to_ego_frame(r.poses[1:, 1:], cur)
    np.testing.assert_allclose(ego[1::2, :2], planner.plan_ego[:, :2], atol=1e-5)  # every other one is a plan step
    np.testing.assert_allclose(ego[0, :2], planner.plan_ego[0, :2] / 2, atol=1e-5)  # halfway to the first
    step = np.diff(np.vstack([[0.0, 0.0], ego[:, :2]]), axis=0)  # resampled headings: the resampled path's
    np.testing.assert_allclose(ego[:, 2], np.arctan2(step[:, 1], step[:, 0]), atol=1e-5)
    assert [c.shape for c in r.candidates] == [(12, 4)] * 2
    np.testing.assert_array_equal(r.candidates[0], r.poses[1:])  # candidate 0 is the plan itself here
    np.testing.assert_allclose(
        to_ego_frame(r.candidates[1][1::2, 1:], cur)[:, 1], planner.plan_ego[:, 1] + 1, atol=1e-5
    )
    t, p = resample_plan(planner.plan_ego, 0.5, 2.0)
    np.testing.assert_array_equal(p, planner.plan_ego)
    np.testing.assert_array_equal(t, 0.5 * np.arange(1, 7))


def test_session_command_follows_the_route(planner):
    s = DriveSession("s", planner)
    assert s.command == "straight"
    s.set_route([(3, 0, 0), (8, -6, 0)], T0)
    assert s.command == "right" and s.route_valid
    right = s.route_points.copy()
    s.set_route([(-2, 0, 0)], T0 + 1)  # one waypoint, behind: no route, the previous command and route stay
    assert s.command == "right" and s.route_valid and np.array_equal(s.route_points, right)
    s.set_route(np.zeros((0, 3)), T0 + 2)  # no finite waypoint: straight, no route points, a note
    assert s.command == "straight" and not s.route_valid and "no finite waypoint" in s.notes["route"]
    s.set_route([(6, 3, 0)], T0 + 3)
    feed(s, [T0, T0 + DT_US])
    assert s.drive(T0 + DT_US).command == "left" and planner.observations[-1]["command"] == "left"
    obs = planner.observations[-1]
    assert obs["route_valid"] and obs["route"][0, 1] > 0 and obs["route"].shape == (12, 2)
    with pytest.raises(InvalidRequest, match="out-of-order route"):
        s.set_route([(6, 3, 0)], T0)


def test_bad_input_is_refused_with_a_reason(planner):
    s = DriveSession("s", planner)
    png = encode_png(frame(3))
    s.add_image("CAM_A", png, T0 - 10, T0)
    with pytest.raises(InvalidRequest, match="already submitted"):
        s.add_image("CAM_A", png, T0 - 10, T0)
    with pytest.raises(InvalidRequest, match="not one of the session's cameras"):
        s.add_image("CAM_X", png, T0, T0 + 1)
    with pytest.raises(InvalidRequest, match="undecodable"):
        s.add_image("CAM_B", b"not an image", T0, T0 + 1)
    with pytest.raises(InvalidRequest, match="undecodable"):
        s.add_image("CAM_B", png[:40], T0, T0 + 1)  # a truncated PNG
    with pytest.raises(InvalidRequest, match="before frame_start_us"):
        s.add_image("CAM_B", png, T0 + 5, T0 + 1)
    with pytest.raises(LimitExceeded, match="exceeds the limit"):
        DriveSession("t", planner, settings=SessionSettings(max_image_pixels=100)).add_image("CAM_A", png, 0, 1)
    s.add_egomotion([(T0, 0, 0, 0, 0), (T0 + 100, 1, 0, 0, 0)])
    s.add_egomotion([(T0 + 100, 1.1, 0, 0, 0)])  # repeats the latest time: replaces it
    assert s._poses[-1][0] == pytest.approx(1.1) and len(s._times) == 2
    with pytest.raises(InvalidRequest, match="before the latest"):
        s.add_egomotion([(T0 + 50, 0, 0, 0, 0)])
    with pytest.raises(InvalidRequest, match="not strictly increasing"):
        s.add_egomotion([(T0 + 300, 0, 0, 0, 0), (T0 + 200, 0, 0, 0, 0)])
    with pytest.raises(InvalidRequest, match="non-finite"):
        s.add_egomotion([(T0 + 400, math.nan, 0, 0, 0)])
    with pytest.raises(InvalidRequest, match="no poses"):
        s.add_egomotion([])
    s.drive(T0 + 100)
    with pytest.raises(InvalidRequest, match="out-of-order drive"):
        s.drive(T0 + 99)
    with pytest.raises(InvalidRequest, match="no session camera for the planner.s CAM_B"):
        DriveSession("u", planner, cameras=[CameraInfo("CAM_A")])
    with pytest.raises(InvalidRequest, match="duplicate"):
        DriveSession("u", planner, cameras=[CameraInfo("CAM_A"), CameraInfo("CAM_B"), CameraInfo("CAM_A")])
    with pytest.raises(InvalidRequest, match="zero"):
        yaw_from_quat(0, 0, 0, 0)


def test_extra_rollout_cameras_are_accepted_and_ignored(planner):
    s = DriveSession("s", planner, cameras=[CameraInfo("CAM_A"), CameraInfo("CAM_B"), CameraInfo("CAM_SIDE")])
    s.add_image("CAM_SIDE", frame(1), 0, 1)
    assert set(s._frames) == {"CAM_A", "CAM_B"}


def test_caches_are_bounded(planner):
    s = DriveSession("s", planner)
    feed(s, [T0 + k * 50_000 for k in range(200)])  # 10 s at 20 Hz
    assert max(len(c) for c in s._frames.values()) <= s.settings.max_frames_per_camera
    span = (s._times[-1] - s._times[0]) / 1e6
    assert span <= planner.layout.history_steps * 0.5 + s.settings.keep_margin_s + 0.05
    assert s.drive(s._times[-1]).ready


def test_quaternion_yaw_round_trip():
    for yaw in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert wrap_angle(yaw_from_quat(*quat_from_yaw(yaw)) - yaw) == pytest.approx(0.0, abs=1e-12)
    assert yaw_from_quat(2.0, 0, 0, 0) == 0.0  # normalised


def test_cameras_from_layout_reads_the_training_rig():
    from lapla.data.camera_rig import CameraSpec
    from lapla.data.schema import Layout

    spec = CameraSpec("CAM_L", 128, 96, 90.0, 1.0, 0.5, 1.5, 90.0, 0.0)
    layout = Layout(
        cameras=("CAM_L", "CAM_Q"),
        history_frames=1,
        history_steps=4,
        future_steps=6,
        dt=0.5,
        image_width=128,
        image_height=96,
        rig={"CAM_L": spec.to_dict()},
    )
    left, other = cameras_from_layout(layout)
    assert (left.width, left.height, left.fx, left.cx, left.cy) == (128, 96, pytest.approx(64.0), 64.0, 48.0)
    from scipy.spatial.transform import Rotation

    x, y, z, qw, qx, qy, qz = left.rig_to_camera
    assert (x, y, z) == (1.0, 0.5, 1.5)
    optical_axis = Rotation.from_quat([qx, qy, qz, qw]).apply([0.0, 0.0, 1.0])  # camera z in the rig frame
    np.testing.assert_allclose(optical_axis, [0.0, 1.0, 0.0], atol=1e-9)  # looks left
    assert other == CameraInfo("CAM_Q", 128, 96)


def test_registry(planner):
    reg = SessionRegistry(planner, max_sessions=2)
    reg.open("a", None)
    with pytest.raises(SessionExists):
        reg.open("a", None)
    reg.open("b", None)
    with pytest.raises(LimitExceeded):
        reg.open("c", None)
    assert reg.close("a").uuid == "a" and len(reg) == 1
    with pytest.raises(UnknownSession):
        reg.get("a")
    with pytest.raises(InvalidRequest, match="empty"):
        reg.open("", None)


def test_session_drops_the_nan_padding_of_a_route(planner):
    """AlpaSim pads every route to a fixed number of waypoints with NaN: trailing NaN rows are
    padding, an all-NaN route means straight with no route points; NaN before a finite row is bad."""
    s = DriveSession("s", planner)
    route = np.array([(3, 0, 0), (8, -6, 0)] + [(np.nan, np.nan, np.nan)] * 18)
    s.set_route(route, T0)
    assert s.command == "right" and s.route_valid and "2 trailing" not in s.notes["route"]
    assert "18 trailing non-finite waypoints" in s.notes["route"]
    clean = DriveSession("c", planner)
    clean.set_route(route[:2], T0)
    np.testing.assert_array_equal(s.route_points, clean.route_points)
    s.set_route(np.full((20, 3), np.nan), T0 + 1)
    assert s.command == "straight" and not s.route_valid and "no finite waypoint (20 submitted)" in s.notes["route"]
    feed(s, [T0, T0 + DT_US])
    plan = s.drive(T0 + DT_US)
    assert plan.ready and "no finite waypoint" in plan.debug_info()["route"]
    with pytest.raises(InvalidRequest, match="waypoint 1 is non-finite but a later one is finite"):
        s.set_route([(3, 0, 0), (np.nan, 0, 0), (8, -6, 0)], T0 + 2)
    assert s.command == "straight"  # the refused route changed nothing
