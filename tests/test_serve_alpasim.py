"""``lapla serve`` driven the way AlpaSim's runtime drives it, through real ``lapla serve``
processes: the NVIDIA rig's camera ids (the default camera map, ``--camera-map``,
``--allow-missing-cameras``), f-theta and pinhole cameras of another resolution and field of view
resampled to the planner's views, AlpaSim's extra camera-spec fields, NaN-padded routes, many
concurrent out-of-order frame uploads per camera, headings that agree with the returned path, and
``get_version``'s protocol release. Plus the view adapter's geometry in-process."""

from __future__ import annotations

import math
import random
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
from conftest import FrameFactory
from test_vla_common import tiny_planner

from lapla.data.camera_rig import CameraSpec
from lapla.data.images import encode_png
from lapla.data.schema import Layout
from lapla.serve.cameras import ALPASIM_CAMERAS, ViewAdapter, parse_camera_map, resolve_camera_map
from lapla.serve.client import DriverClient, ServerProcess
from lapla.serve.proto import common_pb2, egodriver_pb2, egodriver_pb2_grpc
from lapla.serve.session import CameraInfo, cameras_from_layout

T0 = 5_000_000
DT_US = 500_000
ROLES = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK")
# AlpaSim's rig (ids, horizontal fov, yaw of the optical axis), at a test-sized 192 x 120 px.
NVIDIA_RIG = {
    "camera_front_wide_120fov": (120, 0),
    "camera_cross_left_120fov": (120, 60),
    "camera_cross_right_120fov": (120, -60),
    "camera_rear_left_70fov": (70, 160),
    "camera_rear_right_70fov": (70, -160),
    "camera_front_tele_30fov": (30, 0),
}
W, H = 192, 120


def rig_layout() -> Layout:
    specs = [
        CameraSpec(name, 16, 16, fov, 0.0, 0.0, 1.5, yaw, 12.0)
        for name, fov, yaw in (
            ("CAM_FRONT", 70, 0),
            ("CAM_FRONT_LEFT", 70, 55),
            ("CAM_FRONT_RIGHT", 70, -55),
            ("CAM_BACK", 90, 180),
        )
    ]
    return Layout(
        cameras=ROLES,
        history_frames=1,
        history_steps=4,
        future_steps=6,
        dt=0.5,
        image_width=16,
        image_height=16,
        rig={s.name: s.to_dict() for s in specs},
    )


@pytest.fixture(scope="module")
def planner_dir(tmp_path_factory):
    return tiny_planner(tmp_path_factory.mktemp("alpasim"), FrameFactory(rig_layout()))


def quat_of_axis_yaw(yaw_deg: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of an OpenCV camera (z forward, x right, y down) looking along ``yaw_deg``."""
    from scipy.spatial.transform import Rotation

    yaw = math.radians(yaw_deg)
    fwd, right = np.array([math.cos(yaw), math.sin(yaw), 0.0]), np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    rot = np.stack([right, np.cross(fwd, right), fwd], 1)
    x, y, z, w = Rotation.from_matrix(rot).as_quat()
    return w, x, y, z


def alpasim_camera(logical_id: str, ftheta: bool = False):
    fov, yaw = NVIDIA_RIG[logical_id]
    f = (W / 2) / math.tan(math.radians(fov) / 2)
    spec = egodriver_pb2.CameraSpec(
        logical_id=logical_id,
        resolution_w=W,
        resolution_h=H,
        shutter_type=egodriver_pb2.ROLLING_TOP_TO_BOTTOM,
        temporary_camera_spec="deprecated text AlpaSim still fills",
    )
    if ftheta:  # equidistant f-theta: angle = r / f_eq, with the same edge angle
        f_eq = (W / 2) / math.radians(fov / 2)
        spec.ftheta_param.CopyFrom(
            egodriver_pb2.FthetaCameraParam(
                principal_point_x=W / 2,
                principal_point_y=H / 2,
                reference_poly=1,
                pixeldist_to_angle_poly=[0.0, 1.0 / f_eq],
                angle_to_pixeldist_poly=[0.0, f_eq],
            )
        )
    else:
        spec.opencv_pinhole_param.CopyFrom(
            egodriver_pb2.OpenCVPinholeCameraParam(
                focal_length_x=f, focal_length_y=f, principal_point_x=W / 2, principal_point_y=H / 2
            )
        )
    spec.bivariate_windshield_model_param.horizontal_poly.extend([0.0, 1.0])
    w, x, y, z = quat_of_axis_yaw(yaw)
    pose = common_pb2.Pose(vec=common_pb2.Vec3(x=1.5, z=1.4), quat=common_pb2.Quat(w=w, x=x, y=y, z=z))
    return egodriver_pb2.AvailableCamera(intrinsics=spec, rig_to_camera=pose, logical_id=logical_id)


def start(stub, uuid: str, ids, ftheta_front: bool = False):
    req = egodriver_pb2.DriveSessionRequest(session_uuid=uuid, random_seed=3)
    req.rollout_spec.vehicle.available_cameras.extend(
        alpasim_camera(i, ftheta=ftheta_front and i == "camera_front_wide_120fov") for i in ids
    )
    return stub.start_session(req)


def image(k: int, i: int) -> bytes:
    rng = np.random.default_rng(1000 * k + i)
    return encode_png(rng.integers(0, 255, (H, W, 3), dtype=np.uint8))


def upload(client, uuid, ids, k):
    t = T0 + k * DT_US
    for i, cam in enumerate(ids):
        client.submit_image(uuid, cam, image(k, i), t - 30_000, t)


def motion(client, uuid, ks, route=None):
    for k in ks:
        t = T0 + k * DT_US
        client.submit_egomotion(uuid, [(t, 3.0 * k, 0.0, 0.0, 0.0)], linear_velocity=(6.0, 0.0, 0.0))
    route = np.array([[5.0, 0.0, 0.0], [20.0, 0.0, 0.0], [40.0, 1.0, 0.0]]) if route is None else route
    client.submit_route(uuid, route, T0 + ks[-1] * DT_US)


@pytest.fixture(scope="module")
def server(planner_dir):
    with ServerProcess(planner_dir, port=0) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    with DriverClient(server, timeout_s=30.0) as c:
        yield c


# ---------------------------------------------------------------- the camera map and resampling


def test_the_nvidia_rig_is_mapped_and_resampled(client):
    ids = list(NVIDIA_RIG)  # no camera_rear_wide_120fov: the back view comes from a 70-degree corner camera
    start(client.stub, "nv", ids, ftheta_front=True)
    for k in (0, 1):
        upload(client, "nv", ids, k)
    motion(client, "nv", [0, 1])
    r = client.drive("nv", T0 + DT_US)
    assert r.ready, r.reason
    cams = r.debug["cameras"]
    assert {role: cams[role]["camera"] for role in ROLES} == {
        "CAM_FRONT": "camera_front_wide_120fov",
        "CAM_FRONT_LEFT": "camera_cross_left_120fov",
        "CAM_FRONT_RIGHT": "camera_cross_right_120fov",
        "CAM_BACK": "camera_rear_left_70fov",
    }
    front, back = cams["CAM_FRONT"], cams["CAM_BACK"]
    assert front["projection"] == "ftheta" and front["resample"] == "crop+resize" and "not rectified" in front["note"]
    assert back["resample"] == "crop+pad+resize" and back["covered"] < 0.85  # 70 of the planner's 90 degrees
    assert cams["CAM_FRONT_LEFT"]["resample"] == "crop+resize" and cams["CAM_FRONT_LEFT"]["yaw_offset_deg"] == 5.0
    assert r.debug["frame_times_us"]["CAM_FRONT"] == [T0, T0 + DT_US]
    client.close_session("nv")


def test_a_missing_view_is_refused_by_name_or_black_when_allowed(client, planner_dir):
    three = ["camera_front_wide_120fov", "camera_cross_left_120fov", "camera_cross_right_120fov"]
    with pytest.raises(grpc.RpcError) as e:
        start(client.stub, "three", three)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "CAM_BACK" in e.value.details() and "camera_cross_right_120fov" in e.value.details()
    with (
        ServerProcess(
            planner_dir,
            port=0,
            extra_args=["--allow-missing-cameras", "--camera-map", "CAM_FRONT=camera_front_tele_30fov"],
        ) as srv,
        DriverClient(srv, timeout_s=30.0) as c,
    ):
        start(c.stub, "three", three + ["camera_front_tele_30fov"])
        for k in (0, 1):
            upload(c, "three", three + ["camera_front_tele_30fov"], k)
        motion(c, "three", [0, 1])
        r = c.drive("three", T0 + DT_US)
        assert r.ready and r.debug["missing_cameras"] == ["CAM_BACK"]
        assert r.debug["cameras"]["CAM_FRONT"]["camera"] == "camera_front_tele_30fov"  # the map wins
        assert r.debug["cameras"]["CAM_FRONT"]["covered"] < 0.2  # a 30-degree camera for a 70-degree view
        assert r.debug["frame_times_us"]["CAM_BACK"] == []


def test_a_bad_camera_map_stops_the_server_with_a_message(planner_dir):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "lapla.cli",
            "serve",
            "--planner",
            str(planner_dir),
            "--port",
            "0",
            "--camera-map",
            "CAM_SIDE=camera_x",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "CAM_SIDE" in out.stderr and "CAM_FRONT" in out.stderr
    with pytest.raises(ValueError, match="expected ROLE=ID"):
        parse_camera_map("CAM_FRONT")
    with pytest.raises(ValueError, match="twice"):
        parse_camera_map("CAM_FRONT=a,CAM_FRONT=b")


def test_the_view_adapter_crops_the_planner_field_of_view():
    """A 120-degree pinhole camera whose pixels hold their column's angle, resampled to a
    70-degree view: the view's edge columns hold +-35 degrees; a narrower camera is padded."""
    target = cameras_from_layout(rig_layout())[0]
    f = (W / 2) / math.tan(math.radians(60))
    src = CameraInfo("wide", W, H, f, f, W / 2, H / 2)
    angles = np.degrees(np.arctan((np.arange(W) + 0.5 - W / 2) / f))
    img = np.repeat(np.clip(angles + 128, 0, 255).astype(np.uint8)[None, :, None], H, 0).repeat(3, 2)
    view = ViewAdapter("CAM_FRONT", target, src).apply(img)
    assert view.shape == (16, 16, 3)
    edge = np.degrees(np.arctan((np.array([0.5, 15.5]) - 8) / target.fx))
    np.testing.assert_allclose(view[8, [0, 15], 0].astype(float) - 128, edge, atol=2.0)
    f50 = (W / 2) / math.tan(math.radians(25))
    narrow = ViewAdapter("CAM_FRONT", target, CameraInfo("narrow", W, H, f50, f50, W / 2, H / 2))
    assert narrow.info["resample"] == "crop+pad+resize" and narrow.info["covered"] < 0.7
    assert narrow.apply(np.full((H, W, 3), 200, np.uint8))[8, 0].tolist() == [0, 0, 0]  # outside its view: black
    same = ViewAdapter("CAM_FRONT", target, target)
    assert same.info["resample"] == "none" and same.apply(view) is view


def test_camera_map_resolution_order():
    offered = ["CAM_FRONT", "camera_front_wide_120fov", "camera_rear_left_70fov"]
    got = resolve_camera_map(["CAM_FRONT", "CAM_BACK"], offered)
    assert got == {"CAM_FRONT": "CAM_FRONT", "CAM_BACK": "camera_rear_left_70fov"}
    got = resolve_camera_map(["CAM_FRONT"], offered, {"CAM_FRONT": "camera_front_wide_120fov"})
    assert got == {"CAM_FRONT": "camera_front_wide_120fov"}
    assert resolve_camera_map(["CAM_FRONT_LEFT"], offered, allow_missing=True) == {"CAM_FRONT_LEFT": None}
    assert all(role in ALPASIM_CAMERAS for role in ROLES)


# ---------------------------------------------------------------- routes, uploads, headings, version


def test_nan_padded_routes_are_accepted(client):
    ids = list(NVIDIA_RIG)
    start(client.stub, "nan", ids)
    for k in (0, 1):
        upload(client, "nan", ids, k)
    padded = np.vstack([[[5.0, 0.0, 0.0], [20.0, -1.0, 0.0], [40.0, -8.0, 0.0]], np.full((17, 3), np.nan)])
    motion(client, "nan", [0, 1], route=padded)
    r = client.drive("nan", T0 + DT_US)
    assert r.ready and r.command == "right" and "17 trailing non-finite" in r.debug["route"]
    client.submit_route("nan", np.full((20, 3), np.nan), T0 + DT_US)
    r = client.drive("nan", T0 + DT_US)
    assert r.ready and r.command == "straight" and "no finite waypoint" in r.debug["route"]
    client.close_session("nan")


def test_concurrent_out_of_order_uploads_lose_no_frame(client):
    """AlpaSim fires uploads without waiting: 10 Hz frames of 2 s for 6 cameras, sent from 16
    threads in shuffled order; every one is accepted and the drive picks the frames it would
    have picked from an in-order upload."""
    ids = list(NVIDIA_RIG)
    times = [T0 + k * 100_000 for k in range(21)]
    jobs = [(cam, i, t) for t in times for i, cam in enumerate(ids)]
    random.Random(7).shuffle(jobs)
    payload = {(i, t): image(t // 100_000, i) for _, i, t in jobs}
    for uuid, order in (("shuffled", jobs), ("ordered", sorted(jobs, key=lambda j: j[2]))):
        start(client.stub, uuid, ids)
        with ThreadPoolExecutor(16 if uuid == "shuffled" else 1) as pool:
            list(
                pool.map(
                    lambda j, u=uuid: client.submit_image(u, j[0], payload[(j[1], j[2])], j[2] - 30_000, j[2]), order
                )
            )
        motion(client, uuid, [0, 1, 2, 3, 4])
    a, b = client.drive("shuffled", times[-1]), client.drive("ordered", times[-1])
    assert a.ready and b.ready
    assert a.debug["frame_times_us"] == b.debug["frame_times_us"] == {r: [times[-6], times[-1]] for r in ROLES}
    np.testing.assert_array_equal(a.poses, b.poses)
    with pytest.raises(grpc.RpcError) as e:  # older than the last drive: too late
        client.submit_image("shuffled", ids[0], payload[(0, times[0])], times[-2] - 30_000, times[-2] - 1)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "older than the last drive" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:  # the same time twice
        client.submit_image("shuffled", ids[0], payload[(0, times[0])], times[-1] - 30_000, times[-1])
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "already submitted" in e.value.details()
    client.close_session("shuffled"), client.close_session("ordered")


def test_returned_headings_follow_the_returned_path(client):
    ids = list(NVIDIA_RIG)
    start(client.stub, "yaw", ids)
    for k in (0, 1):
        upload(client, "yaw", ids, k)
    motion(client, "yaw", [0, 1])
    r = client.drive("yaw", T0 + DT_US)
    xy, yaw = r.poses[:, 1:3], r.poses[:, 3]
    seg = np.diff(xy, axis=0)
    moving = np.hypot(*seg.T) > 0.05
    travel = np.arctan2(seg[:, 1], seg[:, 0])
    err = np.abs((yaw[1:] - travel + np.pi) % (2 * np.pi) - np.pi)
    assert moving.any() and err[moving].max() < 0.05, err
    client.close_session("yaw")


def test_get_version_names_the_alpasim_protocol_release(client):
    v = client.get_version()
    assert v["grpc_api_version"] == (0, 54, 0) and "alpasim_grpc 0.54.0" in v["version_id"]


def test_unknown_camera_spec_fields_are_ignored(server):
    """A CameraSpec carrying AlpaSim fields this proto does not declare (written as raw unknown
    fields on the wire) is accepted."""
    cam = alpasim_camera("camera_front_wide_120fov")
    raw = cam.intrinsics.SerializeToString() + bytes([0x9A, 0x01, 0x02, 0x08, 0x01])  # field 19, a message
    cam.intrinsics.Clear()
    cam.intrinsics.MergeFromString(raw)
    req = egodriver_pb2.DriveSessionRequest(session_uuid="unknown-fields")
    req.rollout_spec.vehicle.available_cameras.extend([cam] + [alpasim_camera(i) for i in list(NVIDIA_RIG)[1:]])
    with grpc.insecure_channel(server.target) as ch:
        stub = egodriver_pb2_grpc.EgodriverServiceStub(ch)
        stub.start_session(req)
        stub.close_session(egodriver_pb2.DriveSessionCloseRequest(session_uuid="unknown-fields"))
