"""``lapla serve`` over gRPC: an in-process server on port 0 with the tiny planner, driven by the
stubs generated from the repo's protos (and by DriverClient): every RPC, the status code of each
bad request (the server keeps answering), 32 concurrent isolated sessions, health checking,
get_version, graceful stop with a call in flight; and one slow test through a real
``lapla serve`` process (ServerProcess) ending with SIGTERM."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from conftest import FrameFactory
from grpc_health.v1 import health_pb2, health_pb2_grpc
from test_vla_common import tiny_planner

from lapla.data.bev import to_ego_frame
from lapla.data.images import encode_png
from lapla.serve.client import DriverClient, ServerProcess
from lapla.serve.proto import API_VERSION, common_pb2, egodriver_pb2, egodriver_pb2_grpc
from lapla.serve.server import SERVICE_NAME, serve, stop
from lapla.serve.session import CameraInfo, DriveSession, SessionSettings, quat_from_yaw

T0 = 5_000_000
DT_US = 500_000
MAX_MESSAGE = 256 * 1024


@pytest.fixture(scope="module")
def planner_dir(tmp_path_factory):
    return tiny_planner(tmp_path_factory.mktemp("serve"), FrameFactory())


@pytest.fixture(scope="module")
def planner(planner_dir):
    from lapla.vla.planner import Planner

    return Planner.load(planner_dir)


@pytest.fixture(scope="module")
def server(planner):
    srv, port = serve(
        planner,
        "127.0.0.1",
        0,
        max_workers=8,
        max_message_bytes=MAX_MESSAGE,
        max_sessions=64,
        settings=SessionSettings(max_image_pixels=64 * 64),
    )
    yield f"127.0.0.1:{port}"
    stop(srv, 1.0)


@pytest.fixture
def stub(server):
    channel = grpc.insecure_channel(server, options=[("grpc.max_send_message_length", 4 * MAX_MESSAGE)])
    yield egodriver_pb2_grpc.EgodriverServiceStub(channel)
    channel.close()


@pytest.fixture
def client(server):
    c = DriverClient(server, timeout_s=20.0, max_message_bytes=4 * MAX_MESSAGE)
    yield c
    c.close()


def cameras(planner):
    return [
        CameraInfo(c, 16, 16, 11.4, 11.4, 8.0, 8.0, (1.0, 0.0, 1.5, 1.0, 0.0, 0.0, 0.0)) for c in planner.layout.cameras
    ]


def pngs(planner, value: int) -> dict:
    return {
        c: encode_png(np.full((16, 16, 3), (value * 37 + 11 * i) % 256, np.uint8))
        for i, c in enumerate(planner.layout.cameras)
    }


def pose(k: int, offset=(0.0, 0.0), yaw0=0.0):
    """Pose k (at T0 + k dt) of a straight 6 m/s drive heading yaw0 from ``offset``."""
    d = 3.0 * k
    return (T0 + k * DT_US, offset[0] + d * np.cos(yaw0), offset[1] + d * np.sin(yaw0), 0.5, yaw0)


def ready_session(client, planner, uuid, offset=(0.0, 0.0), yaw0=0.0, route_y=0.0, steps=2):
    client.start_session(uuid, random_seed=1, scene_id="scene", cameras=cameras(planner))
    for k in range(steps):
        t = T0 + k * DT_US
        client.submit_images(uuid, pngs(planner, k), t - 1000, t)
        client.submit_egomotion(uuid, [pose(k, offset, yaw0)], linear_velocity=(6.0, 0.0, 0.0))
        client.submit_route(uuid, np.array([[2.0, 0.0, 0.0], [10.0, route_y, 0.0]]), t)
    return T0 + (steps - 1) * DT_US


def png_header(width: int, height: int) -> bytes:
    """A PNG whose header declares ``width`` x ``height`` pixels (and holds no pixel data)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


def code_of(call) -> grpc.StatusCode:
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value.code()


def test_every_rpc_with_the_generated_stub(stub, planner):
    cams = [
        egodriver_pb2.AvailableCamera(
            logical_id=c,
            rig_to_camera=common_pb2.Pose(vec=common_pb2.Vec3(x=1.0), quat=common_pb2.Quat(w=1.0)),
            intrinsics=egodriver_pb2.CameraSpec(
                logical_id=c,
                resolution_h=16,
                resolution_w=16,
                opencv_pinhole_param=egodriver_pb2.OpenCVPinholeCameraParam(
                    focal_length_x=11.4, focal_length_y=11.4, principal_point_x=8, principal_point_y=8
                ),
            ),
        )
        for c in planner.layout.cameras
    ]
    req = egodriver_pb2.DriveSessionRequest(session_uuid="rpc-1", random_seed=7)
    req.debug_info.scene_id = "s0"
    req.rollout_spec.vehicle.available_cameras.extend(cams)
    assert isinstance(stub.start_session(req), common_pb2.SessionRequestStatus)

    def drive(t):
        return stub.drive(egodriver_pb2.DriveRequest(session_uuid="rpc-1", time_now_us=t, time_query_us=t + 100_000))

    empty = drive(T0)
    assert len(empty.trajectory.poses) == 0 and not empty.terminate_session
    assert json.loads(empty.debug_info.unstructured_debug_info)["ready"] is False

    yaw = 0.4
    for k in range(2):
        t = T0 + k * DT_US
        for cam, data in pngs(planner, k).items():
            stub.submit_image_observation(
                egodriver_pb2.RolloutCameraImage(
                    session_uuid="rpc-1",
                    camera_image=egodriver_pb2.RolloutCameraImage.CameraImage(
                        frame_start_us=t - 1000, frame_end_us=t, image_bytes=data, logical_id=cam
                    ),
                )
            )
        w, qx, qy, qz = quat_from_yaw(yaw)
        traj = common_pb2.Trajectory(
            poses=[
                common_pb2.PoseAtTime(
                    timestamp_us=t,
                    pose=common_pb2.Pose(
                        vec=common_pb2.Vec3(x=50.0 + 3 * k * np.cos(yaw), y=-7.0 + 3 * k * np.sin(yaw), z=0.3),
                        quat=common_pb2.Quat(w=w, x=qx, y=qy, z=qz),
                    ),
                )
            ]
        )
        stub.submit_egomotion_observation(
            egodriver_pb2.RolloutEgoTrajectory(
                session_uuid="rpc-1",
                trajectory=traj,
                dynamic_states=[common_pb2.DynamicState(linear_velocity=common_pb2.Vec3(x=6.0))],
            )
        )
        stub.submit_route(
            egodriver_pb2.RouteRequest(
                session_uuid="rpc-1",
                route=egodriver_pb2.Route(
                    timestamp_us=t, waypoints=[common_pb2.Vec3(x=3.0), common_pb2.Vec3(x=8.0, y=4.0)]
                ),
            )
        )
        stub.submit_recording_ground_truth(
            egodriver_pb2.GroundTruthRequest(
                session_uuid="rpc-1", ground_truth=egodriver_pb2.GroundTruth(timestamp_us=t, trajectory=traj)
            )
        )

    now = T0 + DT_US
    resp = drive(now)
    poses = resp.trajectory.poses
    steps = planner.layout.future_steps
    assert len(poses) == 1 + steps
    assert [p.timestamp_us for p in poses] == [now + k * DT_US for k in range(steps + 1)]
    first = poses[0].pose
    assert (first.vec.x, first.vec.y, first.vec.z) == pytest.approx(
        (50.0 + 3 * np.cos(yaw), -7.0 + 3 * np.sin(yaw), 0.3), abs=1e-4
    )
    for p in poses:
        q = p.pose.quat
        assert q.w**2 + q.z**2 == pytest.approx(1.0, abs=1e-6) and q.x == q.y == 0.0
    info = json.loads(resp.debug_info.unstructured_debug_info)
    assert info["ready"] and info["command"] == "left" and info["plan_s"] > 0 and info["time_query_us"] == now + 100_000
    assert len(resp.debug_info.sampled_trajectories) == planner.params.candidates
    assert all(len(t.poses) == steps for t in resp.debug_info.sampled_trajectories)

    # the same inputs in-process give the same plan (protobuf carries float32 coordinates)
    local = DriveSession("same", planner)
    for k in range(2):
        t = T0 + k * DT_US
        for cam, data in pngs(planner, k).items():
            local.add_image(cam, data, t - 1000, t)
        local.add_egomotion([(t, 50.0 + 3 * k * np.cos(yaw), -7.0 + 3 * k * np.sin(yaw), 0.3, yaw)])
        local.set_route([(3.0, 0, 0), (8.0, 4.0, 0)], t)
    expected = local.drive(now).poses
    got = np.array(
        [(p.timestamp_us, p.pose.vec.x, p.pose.vec.y, 2 * np.arctan2(p.pose.quat.z, p.pose.quat.w)) for p in poses]
    )
    np.testing.assert_allclose(got, expected, atol=1e-3)

    version = stub.get_version(common_pb2.Empty())
    assert version.version_id.startswith("lapla ") and "planner M3" in version.version_id
    assert (
        version.grpc_api_version.major,
        version.grpc_api_version.minor,
        version.grpc_api_version.patch,
    ) == API_VERSION
    assert isinstance(
        stub.close_session(egodriver_pb2.DriveSessionCloseRequest(session_uuid="rpc-1")), common_pb2.Empty
    )
    assert code_of(lambda: drive(now)) == grpc.StatusCode.NOT_FOUND
    assert code_of(lambda: stub.shut_down(common_pb2.Empty())) == grpc.StatusCode.PERMISSION_DENIED


def test_client_drive_result(client, planner):
    now = ready_session(client, planner, "client-1", offset=(20.0, 5.0), yaw0=-0.3, route_y=-4.0)
    r = client.drive("client-1", now, now)
    assert r.ready and r.command == "right" and r.poses.shape == (1 + planner.layout.future_steps, 4)
    np.testing.assert_allclose(r.poses[0, 1:], pose(1, (20.0, 5.0), -0.3)[1:3] + (-0.3,), atol=1e-4)
    assert len(r.candidates) == planner.params.candidates and r.candidates[0].shape == (planner.layout.future_steps, 4)
    assert 0 < r.plan_s < r.latency_s
    ego = to_ego_frame(r.poses[1:, 1:], r.poses[0, 1:])
    assert np.isfinite(ego).all()
    client.submit_ground_truth("client-1", np.array([[now, 0.0, 0.0, 0.0], [now + DT_US, 3.0, 0.0, 0.0]]), now)
    client.close_session("client-1")


def test_bad_requests_get_status_codes_and_the_server_stays_up(client, stub, planner):
    good_now = ready_session(client, planner, "good")
    client.start_session("bad", cameras=cameras(planner))
    png = pngs(planner, 0)["CAM_A"]
    client.submit_images("bad", {"CAM_A": png}, T0, T0 + 10)
    client.submit_egomotion("bad", [(T0 + 10, 0, 0, 0, 0)])
    client.submit_route("bad", np.zeros((0, 3)), T0)
    client.drive("bad", T0 + 10)
    big = np.random.default_rng(0).integers(0, 256, (100, 100, 3), dtype=np.uint8)
    huge = np.random.default_rng(1).integers(0, 256, (300, 300, 3), dtype=np.uint8)  # ~270 KB PNG
    zero_quat = egodriver_pb2.RolloutEgoTrajectory(
        session_uuid="bad",
        trajectory=common_pb2.Trajectory(poses=[common_pb2.PoseAtTime(timestamp_us=T0 + 20, pose=common_pb2.Pose())]),
    )
    cases = {
        "unknown session: image": (
            lambda: client.submit_images("nope", {"CAM_A": png}, 0, 1),
            grpc.StatusCode.NOT_FOUND,
        ),
        "unknown session: egomotion": (
            lambda: client.submit_egomotion("nope", [(0, 0, 0, 0, 0)]),
            grpc.StatusCode.NOT_FOUND,
        ),
        "unknown session: route": (lambda: client.submit_route("nope", np.zeros((1, 3)), 0), grpc.StatusCode.NOT_FOUND),
        "unknown session: ground truth": (
            lambda: client.submit_ground_truth("nope", np.zeros((1, 4)), 0),
            grpc.StatusCode.NOT_FOUND,
        ),
        "unknown session: drive": (lambda: client.drive("nope", 0), grpc.StatusCode.NOT_FOUND),
        "unknown session: close": (lambda: client.close_session("nope"), grpc.StatusCode.NOT_FOUND),
        "session already open": (
            lambda: client.start_session("bad", cameras=cameras(planner)),
            grpc.StatusCode.ALREADY_EXISTS,
        ),
        "missing planner camera": (
            lambda: client.start_session("x", cameras=cameras(planner)[:1]),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "empty session id": (
            lambda: client.start_session("", cameras=cameras(planner)),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "out-of-order frame": (
            lambda: client.submit_images("bad", {"CAM_A": png}, T0, T0 + 5),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "out-of-order poses": (
            lambda: client.submit_egomotion("bad", [(T0 + 5, 0, 0, 0, 0)]),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "poses not increasing": (
            lambda: client.submit_egomotion("bad", [(T0 + 30, 0, 0, 0, 0), (T0 + 29, 0, 0, 0, 0)]),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "out-of-order route": (
            lambda: client.submit_route("bad", np.zeros((1, 3)), T0 - 1),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "out-of-order drive": (lambda: client.drive("bad", T0), grpc.StatusCode.INVALID_ARGUMENT),
        "undecodable image": (
            lambda: client.submit_images("bad", {"CAM_A": b"\x89PNG garbage"}, T0 + 20, T0 + 30),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "empty image": (
            lambda: client.submit_images("bad", {"CAM_A": b""}, T0 + 20, T0 + 30),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "wrong camera id": (
            lambda: client.submit_images("bad", {"CAM_Z": png}, T0 + 20, T0 + 30),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "zero quaternion": (lambda: stub.submit_egomotion_observation(zero_quat), grpc.StatusCode.INVALID_ARGUMENT),
        "dynamic states not 1:1": (
            lambda: stub.submit_egomotion_observation(
                egodriver_pb2.RolloutEgoTrajectory(
                    session_uuid="bad",
                    trajectory=common_pb2.Trajectory(),
                    dynamic_states=[common_pb2.DynamicState()] * 2,
                )
            ),
            grpc.StatusCode.INVALID_ARGUMENT,
        ),
        "image over the pixel limit": (
            lambda: client.submit_images("bad", {"CAM_A": big}, T0 + 20, T0 + 30),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
        ),
        "oversized message": (
            lambda: client.submit_images("bad", {"CAM_A": huge}, T0 + 20, T0 + 30),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
        ),
    }
    beyond = 2**64 - 1  # fixed64 on the wire, beyond int64 inside
    vast = CameraInfo("CAM_A", 4294967295, 4294967295, 1.0, 1.0, 0.0, 0.0)
    cases.update(
        {
            "frame time beyond int64": (
                lambda: client.submit_images("bad", {"CAM_A": png}, 0, beyond),
                grpc.StatusCode.INVALID_ARGUMENT,
            ),
            "pose time beyond int64": (
                lambda: client.submit_egomotion("bad", [(beyond, 0, 0, 0, 0)]),
                grpc.StatusCode.INVALID_ARGUMENT,
            ),
            "route time beyond int64": (
                lambda: client.submit_route("bad", np.zeros((1, 3)), beyond),
                grpc.StatusCode.INVALID_ARGUMENT,
            ),
            "drive time beyond int64": (lambda: client.drive("bad", beyond), grpc.StatusCode.INVALID_ARGUMENT),
            "camera of 2^32 - 1 px a side": (
                lambda: client.start_session("vast", cameras=[vast] + cameras(planner)[1:]),
                grpc.StatusCode.INVALID_ARGUMENT,
            ),
            "decompression bomb header": (
                lambda: client.submit_images("bad", {"CAM_A": png_header(20_000, 20_000)}, T0 + 20, T0 + 30),
                grpc.StatusCode.RESOURCE_EXHAUSTED,
            ),
            "non-finite velocity": (
                lambda: client.submit_egomotion("bad", [(T0 + 40, 0, 0, 0, 0)], linear_velocity=(np.nan, 0, 0)),
                grpc.StatusCode.INVALID_ARGUMENT,
            ),
        }
    )
    assert len(encode_png(huge)) > MAX_MESSAGE
    for name, (call, expected) in cases.items():
        assert code_of(call) == expected, name
        assert client.health() == "SERVING", name
    r = client.drive("good", good_now)  # still serving real plans, the good session untouched
    assert r.ready and r.poses.shape[0] == 1 + planner.layout.future_steps
    client.submit_images("bad", {"CAM_A": png}, T0 + 20, T0 + 30)  # the bad session still accepts valid input
    client.submit_egomotion("bad", [(T0 + 35, 0, 0, 0, 0)])  # the refused NaN-velocity poses (T0 + 40) were not stored
    for uuid in ("good", "bad"):
        client.close_session(uuid)


def test_32_concurrent_sessions_are_isolated(server, planner):
    n, errors, results = 32, [], {}

    def one(i):
        try:
            with DriverClient(server, timeout_s=60.0) as c:
                uuid = f"conc-{i}"
                offset, yaw0, route_y = (100.0 * i, -50.0 * i), 0.1 * i - 1.5, (-6.0, 0.0, 6.0)[i % 3]
                now = ready_session(c, planner, uuid, offset, yaw0, route_y, steps=3)
                results[i] = (c.drive(uuid, now), offset, yaw0, route_y)
                c.close_session(uuid)
        except Exception as e:  # noqa: BLE001 - collected and reported below
            errors.append(f"{i}: {e!r}")

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(240)
    assert not errors, errors
    assert len(results) == n
    for i, (r, offset, yaw0, route_y) in results.items():
        assert r.ready, (i, r.reason)
        np.testing.assert_allclose(r.poses[0, 1:], pose(2, offset, yaw0)[1:3] + (yaw0,), atol=1e-3, err_msg=str(i))
        assert r.command == {-6.0: "right", 0.0: "straight", 6.0: "left"}[route_y], i
        assert r.poses[0, 0] == T0 + 2 * DT_US


def test_health_checking(server):
    with grpc.insecure_channel(server) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        for name in ("", SERVICE_NAME):
            assert (
                health.Check(health_pb2.HealthCheckRequest(service=name)).status
                == health_pb2.HealthCheckResponse.SERVING
            )
        assert (
            code_of(lambda: health.Check(health_pb2.HealthCheckRequest(service="no.Such"))) == grpc.StatusCode.NOT_FOUND
        )


class SlowPlanner:
    """The tiny planner, slowed down to keep a drive call in flight."""

    def __init__(self, planner, delay_s):
        self.planner, self.delay_s = planner, delay_s
        self.layout, self.params = planner.layout, planner.params
        self.started = threading.Event()

    def plan(self, observation):
        self.started.set()
        time.sleep(self.delay_s)
        return self.planner.plan(observation)


def test_graceful_stop_finishes_in_flight_calls_and_shut_down(planner):
    slow = SlowPlanner(planner, 1.0)
    asked = threading.Event()
    srv, port = serve(slow, "127.0.0.1", 0, max_workers=4, on_shutdown=asked.set)
    c = DriverClient(f"127.0.0.1:{port}", timeout_s=20.0)
    now = ready_session(c, planner, "slow")
    result = {}
    t = threading.Thread(target=lambda: result.update(r=c.drive("slow", now)))
    t.start()
    assert slow.started.wait(10)
    stopper = threading.Thread(target=stop, args=(srv, 10.0))
    stopper.start()
    t.join(20)
    stopper.join(20)
    assert result["r"].ready and result["r"].poses.shape[0] == 1 + planner.layout.future_steps  # finished, not cut off
    assert code_of(lambda: c.drive("slow", now)) == grpc.StatusCode.UNAVAILABLE  # no new calls after stop
    c.close()
    srv2, port2 = serve(planner, "127.0.0.1", 0, on_shutdown=asked.set)
    with DriverClient(f"127.0.0.1:{port2}") as c2:
        c2.shut_down()
    assert asked.is_set()
    stop(srv2, 1.0)


def test_session_limit(planner):
    srv, port = serve(planner, "127.0.0.1", 0, max_sessions=1)
    with DriverClient(f"127.0.0.1:{port}") as c:
        c.start_session("one", cameras=cameras(planner))
        assert code_of(lambda: c.start_session("two", cameras=cameras(planner))) == grpc.StatusCode.RESOURCE_EXHAUSTED
        c.close_session("one")
        c.start_session("two", cameras=cameras(planner))
    stop(srv, 1.0)


@pytest.mark.slow
def test_real_process_serves_and_stops_gracefully_on_sigterm(planner_dir, planner):
    from conftest import venv_env

    from lapla.vla.planner import artifact_digest

    with ServerProcess(
        planner_dir, port=0, env=venv_env(OMP_NUM_THREADS="1"), extra_args=["--log-level", "info"]
    ) as srv:
        assert srv.pid and srv.port and srv.stdout_lines == [f"lapla serve: listening on 127.0.0.1:{srv.port}"]
        with DriverClient(srv, timeout_s=30.0) as c:
            assert c.health(SERVICE_NAME) == "SERVING"
            assert artifact_digest(planner_dir)[:16] in c.get_version()["version_id"]
            now = ready_session(c, planner, "proc", route_y=5.0)
            r = c.drive("proc", now)
            assert r.ready and r.command == "left" and r.poses.shape == (1 + planner.layout.future_steps, 4)
    assert srv.returncode == 0, srv.stderr_tail()
    assert "lapla serve: stopped" in srv.stderr_tail()
    with pytest.raises(RuntimeError, match="(?s)exited with code 2 before it was ready.*unrecognized arguments"):
        ServerProcess(planner_dir, env=venv_env(), extra_args=["--no-such-option"]).start()


def test_memory_stays_flat_over_many_sessions(client, planner):
    """A bounded soak: 400 sessions opened, fed, driven (every tenth closed without a drive) and
    closed one after another; the server's RSS after the first 100 and after all 400 differ by less
    than 16 MB (the server runs in this process)."""
    import gc

    import psutil

    me = psutil.Process()

    def soak(first: int, n: int):
        for i in range(first, first + n):
            uuid = f"soak-{i}"
            now = ready_session(client, planner, uuid, offset=(float(i), 0.0), steps=2)
            if i % 10:
                assert client.drive(uuid, now).ready
            client.close_session(uuid)
        gc.collect()
        return me.memory_info().rss

    warm = soak(0, 100)
    after = soak(100, 300)
    print(f"RSS {warm / 2**20:.1f} MB after 100 sessions, {after / 2**20:.1f} MB after 400")
    assert after - warm < 16 * 2**20, f"RSS grew {(after - warm) / 2**20:.1f} MB over 300 sessions"


def test_serving_a_planner_does_not_import_lightning(planner_dir):
    """`lapla serve`'s path (load the planner, tokenise views, plan) stays free of Lightning and
    DeepSpeed: they are training's, and importing Lightning added a fifth to every server start
    (the closed loop starts one per worker and shard)."""
    import subprocess
    import sys

    from conftest import venv_env

    code = f"""
import sys
import numpy as np
sys.path.insert(0, {str(Path(__file__).parent)!r})
from conftest import FrameFactory
from lapla.vla.planner import Planner
planner = Planner.load({str(planner_dir)!r})
frame = FrameFactory()()
out = planner.plan({{"images": list(frame.images), "ego_history": frame.ego_history, "command": "straight"}})
assert np.isfinite(out["plan"]).all() and out["plan"].shape[-1] == 3
print(sorted(m for m in ("lightning", "pytorch_lightning", "deepspeed", "torchmetrics") if m in sys.modules))
"""
    proc = subprocess.run(
        [sys.executable, "-c", code], env=venv_env(OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "[]", proc.stdout
