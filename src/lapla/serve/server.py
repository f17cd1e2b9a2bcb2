"""The AlpaSim-compatible driver service: ``egodriver.EgodriverService`` over gRPC.

A thin translation layer over :mod:`lapla.serve.session`: each RPC validates its request,
converts the protobuf messages to plain values, calls the session and converts the answer back.
Errors become gRPC status codes and never take the server down:

==========================  ==================  ==========================================
what                        status              example
==========================  ==================  ==========================================
unknown session id          NOT_FOUND           drive/submit_* on a closed session
malformed input             INVALID_ARGUMENT    out-of-order timestamps, undecodable image,
                                                camera id not in the session, missing
                                                planner camera at start_session, bad pose
session id already open     ALREADY_EXISTS      start_session twice
limits                      RESOURCE_EXHAUSTED  message > max_message_bytes (gRPC itself),
                                                image > max_image_pixels, too many sessions
remote shut_down disabled   PERMISSION_DENIED   shut_down without --allow-shutdown
a bug                       INTERNAL            (logged with its traceback)
==========================  ==================  ==========================================

Cameras: each of the planner's views is fed by one session camera (``--camera-map ROLE=ID``, else
a camera named like the view, else AlpaSim's rig: :mod:`lapla.serve.cameras`), its frames resampled
to the trained view; ``--allow-missing-cameras`` turns a view without a camera into a black one.
Unknown fields of AlpaSim's messages are ignored; ``get_version`` reports the AlpaSim protocol
release the protos follow.

The standard gRPC health service (``grpc.health.v1.Health``) reports SERVING for ``""`` and
``egodriver.EgodriverService`` once the planner is loaded, NOT_SERVING while shutting down.
"""

from __future__ import annotations

import functools
import json
import logging
import subprocess
import threading
import time
import weakref
from concurrent import futures
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from lapla.serve.cameras import CameraMapError, parse_camera_map
from lapla.serve.proto import API_VERSION, common_pb2, egodriver_pb2, egodriver_pb2_grpc
from lapla.serve.session import (
    CameraInfo,
    InvalidRequest,
    LimitExceeded,
    LockedPlanner,
    SessionError,
    SessionExists,
    SessionRegistry,
    SessionSettings,
    UnknownSession,
    yaw_from_quat,
)

SERVICE_NAME = egodriver_pb2.DESCRIPTOR.services_by_name["EgodriverService"].full_name
DEFAULT_MAX_MESSAGE_BYTES = 16 * 1024 * 1024
log = logging.getLogger("lapla.serve")
_HEALTH: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class PermissionDenied(Exception):
    """An RPC this server is configured to refuse: PERMISSION_DENIED."""


def _rpc(method):
    """Run an RPC body; map session errors to status codes (the server stays up)."""

    @functools.wraps(method)
    def wrapper(self, request, context):
        try:
            return method(self, request, context)
        except UnknownSession as e:
            context.abort(grpc.StatusCode.NOT_FOUND, e.args[0])
        except SessionExists as e:
            context.abort(grpc.StatusCode.ALREADY_EXISTS, str(e))
        except LimitExceeded as e:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(e))
        except SessionError as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        except PermissionDenied as e:
            context.abort(grpc.StatusCode.PERMISSION_DENIED, str(e))
        except Exception as e:  # noqa: BLE001 - a bug must not kill the server
            log.exception("%s failed", method.__name__)
            context.abort(grpc.StatusCode.INTERNAL, f"{method.__name__}: {type(e).__name__}: {e}")

    return wrapper


def camera_from_proto(cam) -> CameraInfo:
    spec = cam.intrinsics
    logical_id = cam.logical_id or spec.logical_id
    which = spec.WhichOneof("camera_param")
    fx = fy = cx = cy = 0.0
    model, forward, backward, radial = "", (), (), ()
    if which in ("opencv_pinhole_param", "opencv_fisheye_param"):
        p = getattr(spec, which)
        fx, fy, cx, cy = p.focal_length_x, p.focal_length_y, p.principal_point_x, p.principal_point_y
        model = "pinhole" if which == "opencv_pinhole_param" else "fisheye"
        radial = tuple(p.radial_coeffs) if model == "fisheye" else ()
    elif which == "ftheta_param":
        f = spec.ftheta_param
        cx, cy, model = f.principal_point_x, f.principal_point_y, "ftheta"
        forward, backward = tuple(f.angle_to_pixeldist_poly), tuple(f.pixeldist_to_angle_poly)
    v, q = cam.rig_to_camera.vec, cam.rig_to_camera.quat
    values = [fx, fy, cx, cy, v.x, v.y, v.z, q.w, q.x, q.y, q.z, *forward, *backward, *radial]
    if not all(np.isfinite(values)):
        raise InvalidRequest(f"camera {logical_id!r}: non-finite intrinsics or pose")
    return CameraInfo(
        logical_id,
        int(spec.resolution_w),
        int(spec.resolution_h),
        fx,
        fy,
        cx,
        cy,
        (v.x, v.y, v.z, q.w, q.x, q.y, q.z),
        model,
        forward,
        backward,
        radial,
    )


def camera_to_proto(cam: CameraInfo):
    x, y, z, qw, qx, qy, qz = cam.rig_to_camera
    spec = egodriver_pb2.CameraSpec(
        logical_id=cam.logical_id,
        resolution_w=cam.width,
        resolution_h=cam.height,
        shutter_type=egodriver_pb2.GLOBAL,
        opencv_pinhole_param=egodriver_pb2.OpenCVPinholeCameraParam(
            focal_length_x=cam.fx, focal_length_y=cam.fy, principal_point_x=cam.cx, principal_point_y=cam.cy
        ),
    )
    pose = common_pb2.Pose(vec=common_pb2.Vec3(x=x, y=y, z=z), quat=common_pb2.Quat(w=qw, x=qx, y=qy, z=qz))
    return egodriver_pb2.AvailableCamera(intrinsics=spec, rig_to_camera=pose, logical_id=cam.logical_id)


def trajectory_to_proto(poses: np.ndarray, z: float = 0.0):
    """(K, 4) [t_us, x, y, yaw] -> common.Trajectory (planar poses at height ``z``)."""
    rows = np.asarray(poses, np.float64).reshape(-1, 4)
    out = common_pb2.Trajectory()
    half = rows[:, 3] / 2
    for t, x, y, w, qz in zip(
        np.round(rows[:, 0]).astype(np.int64).tolist(),
        rows[:, 1].tolist(),
        rows[:, 2].tolist(),
        np.cos(half).tolist(),
        np.sin(half).tolist(),
    ):
        p = out.poses.add()
        p.timestamp_us = t
        v, q = p.pose.vec, p.pose.quat
        v.x, v.y, v.z = x, y, z
        q.w, q.z = w, qz
    return out


def trajectory_from_proto(traj) -> list[tuple[int, float, float, float, float]]:
    """common.Trajectory -> [(t_us, x, y, z, yaw), ...]."""
    return [
        (
            int(p.timestamp_us),
            p.pose.vec.x,
            p.pose.vec.y,
            p.pose.vec.z,
            yaw_from_quat(p.pose.quat.w, p.pose.quat.x, p.pose.quat.y, p.pose.quat.z),
        )
        for p in traj.poses
    ]


class EgodriverServicer(egodriver_pb2_grpc.EgodriverServiceServicer):
    def __init__(self, registry: SessionRegistry, version: common_pb2.VersionId, on_shutdown=None):
        self.registry, self.version, self.on_shutdown = registry, version, on_shutdown

    @_rpc
    def start_session(self, request, context):
        cams = [camera_from_proto(c) for c in request.rollout_spec.vehicle.available_cameras]
        scene = request.debug_info.scene_id if request.HasField("debug_info") else ""
        self.registry.open(request.session_uuid, cams, request.random_seed, scene)
        log.info("session %s opened (scene %r, %d cameras)", request.session_uuid, scene, len(cams))
        return common_pb2.SessionRequestStatus()

    @_rpc
    def close_session(self, request, context):
        s = self.registry.close(request.session_uuid)
        log.info("session %s closed after %d drive calls", s.uuid, s.drives)
        return common_pb2.Empty()

    @_rpc
    def submit_image_observation(self, request, context):
        session = self.registry.get(request.session_uuid)
        if not request.HasField("camera_image"):
            raise InvalidRequest("the request has no camera_image")
        im = request.camera_image
        if not im.image_bytes:
            raise InvalidRequest(f"{im.logical_id or '?'}: empty image_bytes")
        session.add_image(im.logical_id, im.image_bytes, im.frame_start_us, im.frame_end_us)
        return common_pb2.Empty()

    @_rpc
    def submit_egomotion_observation(self, request, context):
        session = self.registry.get(request.session_uuid)
        poses = trajectory_from_proto(request.trajectory)
        states = request.dynamic_states
        if len(states) and len(states) != len(poses):
            raise InvalidRequest(f"{len(states)} dynamic_states for {len(poses)} poses (must be 1:1 or none)")
        velocity = None
        if len(states):
            v = states[-1].linear_velocity
            velocity = (v.x, v.y, v.z)
        session.add_egomotion(poses, linear_velocity=velocity)
        return common_pb2.Empty()

    @_rpc
    def submit_route(self, request, context):
        session = self.registry.get(request.session_uuid)
        wp = np.asarray([(w.x, w.y, w.z) for w in request.route.waypoints], np.float64).reshape(-1, 3)
        session.set_route(wp, request.route.timestamp_us)
        return common_pb2.Empty()

    @_rpc
    def submit_recording_ground_truth(self, request, context):
        session = self.registry.get(request.session_uuid)
        gt = request.ground_truth
        rows = np.asarray(
            [(t, x, y, yaw) for t, x, y, _, yaw in trajectory_from_proto(gt.trajectory)], np.float64
        ).reshape(-1, 4)
        session.set_ground_truth(rows, gt.timestamp_us)
        return common_pb2.Empty()

    @_rpc
    def drive(self, request, context):
        start = time.perf_counter()
        session = self.registry.get(request.session_uuid)
        result = session.drive(request.time_now_us, request.time_query_us)
        response = egodriver_pb2.DriveResponse()
        if result.ready:
            response.trajectory.CopyFrom(trajectory_to_proto(result.poses, result.z))
            for cand in result.candidates:
                response.debug_info.sampled_trajectories.append(trajectory_to_proto(cand, result.z))
        info = {
            **result.debug_info(),
            "time_query_us": int(request.time_query_us),
            "handler_s": time.perf_counter() - start,
        }  # the servicer's time, planner included
        response.debug_info.unstructured_debug_info = json.dumps(info, sort_keys=True).encode()
        return response

    @_rpc
    def get_version(self, request, context):
        return self.version

    @_rpc
    def shut_down(self, request, context):
        if self.on_shutdown is None:
            raise PermissionDenied("remote shut_down is disabled (start `lapla serve` with --allow-shutdown)")
        log.info("shut_down requested by %s", context.peer())
        self.on_shutdown()
        return common_pb2.Empty()


def _git_hash() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def version_message(planner, digest: str = "") -> common_pb2.VersionId:
    import lapla

    major, minor, patch = API_VERSION
    text = f"lapla {lapla.__version__}; planner {planner.params.variant}"
    if digest:
        text += f" sha256:{digest[:16]}"
    text += f"; protocol alpasim_grpc {major}.{minor}.{patch}"
    return common_pb2.VersionId(
        version_id=text,
        git_hash=_git_hash(),
        grpc_api_version=common_pb2.VersionId.APIVersion(major=major, minor=minor, patch=patch),
    )


def load_planner(planner_uri: str | Path):
    """(planner, artifact digest) for a planner directory or a models:/ / runs:/ URI; config.json's
    ``kind: baseline`` loads an open-loop baseline (lapla.eval.baseline_planner), else the VLA Planner."""
    from lapla.eval.baseline_planner import BaselinePlanner, is_baseline, resolve
    from lapla.vla.planner import Planner, artifact_digest

    path = resolve(planner_uri)
    return (BaselinePlanner if is_baseline(path) else Planner).load(path), artifact_digest(path)


def serve(
    planner,
    host: str = "127.0.0.1",
    port: int = 6789,
    *,
    max_workers: int = 16,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    max_sessions: int = 256,
    settings: SessionSettings | None = None,
    on_shutdown=None,
    digest: str = "",
) -> tuple[grpc.Server, int]:
    """Start the driver service for ``planner`` (a Planner, or a path / models:/ URI to load) on
    ``host:port`` (0 picks a free port); returns the started server and its bound port.
    ``on_shutdown`` (a callable) enables the shut_down RPC. Stop it with :func:`stop`."""
    if isinstance(planner, (str, Path)):
        planner, digest = load_planner(planner)
    registry = SessionRegistry(LockedPlanner(planner), settings, max_sessions)
    options = [
        ("grpc.max_receive_message_length", int(max_message_bytes)),
        ("grpc.max_send_message_length", int(max_message_bytes)),
        ("grpc.so_reuseport", 0),
    ]
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="egodriver"), options=options
    )
    egodriver_pb2_grpc.add_EgodriverServiceServicer_to_server(
        EgodriverServicer(registry, version_message(planner, digest), on_shutdown), server
    )
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    try:
        bound = server.add_insecure_port(address)
    except RuntimeError as e:
        raise OSError(f"cannot listen on {address}: {e}") from None
    if not bound:
        raise OSError(f"cannot listen on {address}")
    server.start()
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    _HEALTH[server] = health_servicer
    server.lapla_registry = registry
    return server, bound


def stop(server: grpc.Server, grace_s: float = 10.0) -> None:
    """Graceful stop: health NOT_SERVING, refuse new calls, let in-flight calls finish (up to
    ``grace_s``), then return."""
    health_servicer = _HEALTH.get(server)
    if health_servicer is not None:
        health_servicer.enter_graceful_shutdown()
    server.stop(grace_s).wait()


def run(args) -> int:
    """``lapla serve``: load, listen, print the ready line, serve until SIGTERM/SIGINT (or an
    allowed shut_down RPC), stop gracefully, exit 0."""
    import signal
    import sys

    logging.basicConfig(
        level=getattr(logging, args.log_level.upper()),
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        planner, digest = load_planner(args.planner)
    except (FileNotFoundError, ValueError, OSError) as e:
        print(f"lapla serve: cannot load the planner {args.planner}: {e}", file=sys.stderr)
        return 1
    done = threading.Event()
    try:
        camera_map = parse_camera_map(args.camera_map, planner.layout.cameras)
    except CameraMapError as e:
        print(f"lapla serve: --camera-map: {e}", file=sys.stderr)
        return 2
    settings = SessionSettings(
        frame_tolerance_s=args.frame_tolerance_s,
        output_rate_hz=args.output_rate_hz,
        max_image_pixels=args.max_image_pixels,
        camera_map=camera_map,
        allow_missing_cameras=args.allow_missing_cameras,
    )
    try:
        server, port = serve(
            planner,
            args.host,
            args.port,
            max_workers=args.workers,
            max_message_bytes=int(args.max_message_mb * 1024 * 1024),
            max_sessions=args.max_sessions,
            settings=settings,
            on_shutdown=done.set if args.allow_shutdown else None,
            digest=digest,
        )
    except OSError as e:
        print(f"lapla serve: {e}", file=sys.stderr)
        return 1
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    host = f"[{args.host}]" if ":" in args.host else args.host
    print(f"lapla serve: listening on {host}:{port}", flush=True)
    while not done.wait(1.0):
        pass
    log.info("shutting down (grace %.1f s)", args.grace_s)
    stop(server, args.grace_s)
    print("lapla serve: stopped", file=sys.stderr, flush=True)
    return 0
