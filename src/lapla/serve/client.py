"""A Python client of the driver service, and a ``lapla serve`` child process for tests and
closed-loop runs.

    from lapla.serve.client import CameraInfo, DriveResult, DriverClient, ServerProcess

    with ServerProcess("models/planner", port=0) as server:      # waits for health SERVING
        c = DriverClient(server, timeout_s=10.0)                 # or DriverClient("127.0.0.1:6789")
        c.start_session("uuid-1", random_seed=0, scene_id="s0", cameras=cams)
        c.submit_images("uuid-1", {"CAM_FRONT": png_bytes}, frame_start_us=t0, frame_end_us=t1)
        c.submit_egomotion("uuid-1", poses=[(t_us, x, y, z, yaw)], linear_velocity=(vx, vy, vz))
        c.submit_route("uuid-1", waypoints_rig=np.zeros((0, 3)), timestamp_us=t)
        r = c.drive("uuid-1", time_now_us=t, time_query_us=t)
        # r.poses (K, 4) = [t_us, x, y, yaw] local frame (K = 0 while not ready); r.candidates,
        # r.command, r.latency_s (gRPC round trip), r.plan_s (the planner call, server side)
        c.close_session("uuid-1"); c.close()

Every RPC raises ``grpc.RpcError`` on a non-OK status (``e.code()``, ``e.details()``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from lapla.serve.proto import common_pb2, egodriver_pb2, egodriver_pb2_grpc
from lapla.serve.server import (
    DEFAULT_MAX_MESSAGE_BYTES,
    SERVICE_NAME,
    camera_to_proto,
    trajectory_to_proto,
    yaw_from_quat,
)
from lapla.serve.session import CameraInfo, cameras_from_layout, quat_from_yaw

__all__ = ["CameraInfo", "DriveResult", "DriverClient", "ServerProcess", "cameras_from_layout"]


@dataclass
class DriveResult:
    poses: np.ndarray  # (K, 4) [t_us, x, y, yaw], local frame; K = 0 while the session is not ready
    candidates: list[np.ndarray]  # Best-of-N candidates, (K-1, 4) each, same columns
    command: str  # left / straight / right, as derived from the route
    latency_s: float  # the drive RPC's round trip, seen by the client
    ready: bool = False
    reason: str = ""
    plan_s: float = 0.0  # the planner call inside the server
    z: float = 0.0
    terminate_session: bool = False
    debug: dict = field(default_factory=dict)


def _rows(traj) -> tuple[np.ndarray, float]:
    rows = [
        (
            p.timestamp_us,
            p.pose.vec.x,
            p.pose.vec.y,
            yaw_from_quat(p.pose.quat.w, p.pose.quat.x, p.pose.quat.y, p.pose.quat.z),
        )
        for p in traj.poses
    ]
    z = traj.poses[0].pose.vec.z if traj.poses else 0.0
    return np.asarray(rows, np.float64).reshape(-1, 4), float(z)


def _vec3(v) -> common_pb2.Vec3:
    x, y, z = (float(a) for a in v)
    return common_pb2.Vec3(x=x, y=y, z=z)


class DriverClient:
    """Blocking client of ``egodriver.EgodriverService`` on ``target`` ("host:port" or a
    :class:`ServerProcess`); ``timeout_s`` is each RPC's deadline."""

    def __init__(self, target, timeout_s: float = 10.0, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES):
        self.target = target.target if isinstance(target, ServerProcess) else str(target)
        self.timeout_s = timeout_s
        self.channel = grpc.insecure_channel(
            self.target,
            options=[
                ("grpc.max_send_message_length", int(max_message_bytes)),
                ("grpc.max_receive_message_length", int(max_message_bytes)),
            ],
        )
        self.stub = egodriver_pb2_grpc.EgodriverServiceStub(self.channel)
        self.health_stub = health_pb2_grpc.HealthStub(self.channel)

    # ------------------------------------------------------------ sessions

    def start_session(
        self, session_uuid: str, random_seed: int = 0, scene_id: str | None = None, cameras: list[CameraInfo] = ()
    ) -> None:
        req = egodriver_pb2.DriveSessionRequest(session_uuid=session_uuid, random_seed=int(random_seed))
        if scene_id is not None:
            req.debug_info.scene_id = scene_id
        req.rollout_spec.vehicle.available_cameras.extend(camera_to_proto(c) for c in cameras)
        self.stub.start_session(req, timeout=self.timeout_s)

    def close_session(self, session_uuid: str) -> None:
        self.stub.close_session(
            egodriver_pb2.DriveSessionCloseRequest(session_uuid=session_uuid), timeout=self.timeout_s
        )

    # ------------------------------------------------------------ observations

    def submit_image(self, session_uuid: str, logical_id: str, image, frame_start_us: int, frame_end_us: int) -> None:
        """One frame: encoded PNG/JPEG bytes, or an (H, W, 3) uint8 array (sent as PNG)."""
        if not isinstance(image, (bytes, bytearray, memoryview)):
            from lapla.data.images import encode_png

            image = encode_png(np.asarray(image))
        req = egodriver_pb2.RolloutCameraImage(
            session_uuid=session_uuid,
            camera_image=egodriver_pb2.RolloutCameraImage.CameraImage(
                frame_start_us=int(frame_start_us),
                frame_end_us=int(frame_end_us),
                image_bytes=bytes(image),
                logical_id=logical_id,
            ),
        )
        self.stub.submit_image_observation(req, timeout=self.timeout_s)

    def submit_images(self, session_uuid: str, images: dict, frame_start_us: int, frame_end_us: int) -> None:
        """One frame per camera ({logical_id: image}), all with the same exposure times."""
        for logical_id, image in images.items():
            self.submit_image(session_uuid, logical_id, image, frame_start_us, frame_end_us)

    def submit_egomotion(
        self,
        session_uuid: str,
        poses,
        linear_velocity=None,
        linear_acceleration=None,
        angular_velocity=None,
        angular_acceleration=None,
    ) -> None:
        """Poses ``[(t_us, x, y, z, yaw), ...]`` (local frame, time-ordered). Each dynamic quantity
        (rig frame) is a 3-vector, given to every pose, or an (N, 3) array, one row per pose."""
        rows = [tuple(p) for p in poses]
        traj = common_pb2.Trajectory()
        for t, x, y, z, yaw in rows:
            w, qx, qy, qz = quat_from_yaw(float(yaw))
            traj.poses.add(
                timestamp_us=int(t),
                pose=common_pb2.Pose(
                    vec=common_pb2.Vec3(x=float(x), y=float(y), z=float(z)), quat=common_pb2.Quat(w=w, x=qx, y=qy, z=qz)
                ),
            )
        req = egodriver_pb2.RolloutEgoTrajectory(session_uuid=session_uuid, trajectory=traj)
        given = {
            "linear_velocity": linear_velocity,
            "linear_acceleration": linear_acceleration,
            "angular_velocity": angular_velocity,
            "angular_acceleration": angular_acceleration,
        }
        given = {
            k: np.broadcast_to(np.asarray(v, np.float64), (len(rows), 3)) for k, v in given.items() if v is not None
        }
        if given:
            for i in range(len(rows)):
                req.dynamic_states.add(**{k: _vec3(v[i]) for k, v in given.items()})
        self.stub.submit_egomotion_observation(req, timeout=self.timeout_s)

    def submit_route(self, session_uuid: str, waypoints_rig, timestamp_us: int) -> None:
        """Route waypoints (K, 3) (or (K, 2)) in the rig frame at ``timestamp_us``."""
        wp = np.asarray(waypoints_rig, np.float64)
        wp = wp.reshape(-1, wp.shape[-1] if wp.ndim == 2 else 3)
        if wp.shape[1] == 2:
            wp = np.c_[wp, np.zeros(len(wp))]
        route = egodriver_pb2.Route(timestamp_us=int(timestamp_us), waypoints=[_vec3(w) for w in wp])
        self.stub.submit_route(
            egodriver_pb2.RouteRequest(session_uuid=session_uuid, route=route), timeout=self.timeout_s
        )

    def submit_ground_truth(self, session_uuid: str, trajectory_rig, timestamp_us: int) -> None:
        """The recording's trajectory (K, 4) [t_us, x, y, yaw] in the rig frame at ``timestamp_us``."""
        gt = egodriver_pb2.GroundTruth(timestamp_us=int(timestamp_us), trajectory=trajectory_to_proto(trajectory_rig))
        self.stub.submit_recording_ground_truth(
            egodriver_pb2.GroundTruthRequest(session_uuid=session_uuid, ground_truth=gt), timeout=self.timeout_s
        )

    # ------------------------------------------------------------ driving

    def drive(
        self, session_uuid: str, time_now_us: int, time_query_us: int | None = None, renderer_data: bytes = b""
    ) -> DriveResult:
        req = egodriver_pb2.DriveRequest(
            session_uuid=session_uuid,
            time_now_us=int(time_now_us),
            time_query_us=int(time_now_us if time_query_us is None else time_query_us),
            renderer_data=renderer_data,
        )
        start = time.perf_counter()
        resp = self.stub.drive(req, timeout=self.timeout_s)
        latency = time.perf_counter() - start
        poses, z = _rows(resp.trajectory)
        cands = [_rows(t)[0] for t in resp.debug_info.sampled_trajectories]
        debug = json.loads(resp.debug_info.unstructured_debug_info or b"{}")
        return DriveResult(
            poses,
            cands,
            debug.get("command", ""),
            latency,
            bool(debug.get("ready", len(poses) > 0)),
            debug.get("reason", ""),
            float(debug.get("plan_s", 0.0)),
            z,
            resp.terminate_session,
            debug,
        )

    def get_version(self) -> dict:
        v = self.stub.get_version(common_pb2.Empty(), timeout=self.timeout_s)
        api = v.grpc_api_version
        return {
            "version_id": v.version_id,
            "git_hash": v.git_hash,
            "grpc_api_version": (api.major, api.minor, api.patch),
        }

    def health(self, service: str = "") -> str:
        """The health status name of ``service`` ("" = the server): SERVING, NOT_SERVING, ..."""
        resp = self.health_stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=self.timeout_s)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)

    def shut_down(self) -> None:
        self.stub.shut_down(common_pb2.Empty(), timeout=self.timeout_s)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ServerProcess:
    """``lapla serve`` as a real child process: started on enter, ready once it printed its
    listening line and its health check answers SERVING; on exit it gets SIGTERM (graceful stop)
    and, if it has not exited after ``stop_timeout_s``, SIGKILL. ``env`` is the child's whole
    environment (default: this process's); ``extra_args`` are appended to the command line."""

    def __init__(
        self,
        planner,
        host: str = "127.0.0.1",
        port: int = 0,
        env: dict | None = None,
        extra_args=(),
        startup_timeout_s: float = 180.0,
        stop_timeout_s: float = 30.0,
    ):
        self.planner, self.host, self.requested_port = str(planner), host, int(port)
        self.env, self.extra_args = env, [str(a) for a in extra_args]
        self.startup_timeout_s, self.stop_timeout_s = startup_timeout_s, stop_timeout_s
        self.proc: subprocess.Popen | None = None
        self.port: int | None = None
        self.target: str | None = None
        self.stdout_lines: list[str] = []
        self.returncode: int | None = None
        self._stderr = None
        self._reader: threading.Thread | None = None
        self._stderr_text = ""

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def command(self) -> list[str]:
        return [
            sys.executable,
            "-m",
            "lapla.cli",
            "serve",
            "--planner",
            self.planner,
            "--host",
            self.host,
            "--port",
            str(self.requested_port),
            *self.extra_args,
        ]

    def stderr_tail(self, chars: int = 4000) -> str:
        """The end of the server's stderr (kept after the process is gone)."""
        if self._stderr is None:
            return ""
        if not self._stderr.closed:
            self._stderr.flush()
        path = Path(self._stderr.name)
        if path.is_file():
            self._stderr_text = path.read_text(errors="replace")
        return self._stderr_text[-chars:]

    def _read_stdout(self, ready: threading.Event) -> None:
        for line in self.proc.stdout:
            self.stdout_lines.append(line.rstrip("\n"))
            if line.startswith("lapla serve: listening on ") and self.target is None:
                self.target = line.strip().rsplit(" ", 1)[-1]
                self.port = int(self.target.rsplit(":", 1)[1])
                ready.set()
        ready.set()  # stdout closed: the process ended

    def start(self) -> ServerProcess:
        self._stderr = tempfile.NamedTemporaryFile("w+", prefix="lapla-serve-", suffix=".stderr", delete=False)
        self.proc = subprocess.Popen(
            self.command(),
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            env=self.env if self.env is not None else dict(os.environ),
        )
        ready = threading.Event()
        self._reader = threading.Thread(target=self._read_stdout, args=(ready,), daemon=True)
        self._reader.start()
        deadline = time.monotonic() + self.startup_timeout_s
        while not ready.wait(0.2):
            if time.monotonic() > deadline:
                self._fail(f"did not print its listening line within {self.startup_timeout_s:.0f} s")
        if self.target is None:
            self.proc.wait(10)
            self._fail(f"exited with code {self.proc.returncode} before it was ready")
        with DriverClient(self.target, timeout_s=5.0) as probe:
            while True:
                try:
                    if probe.health() == "SERVING" and probe.health(SERVICE_NAME) == "SERVING":
                        break
                except grpc.RpcError:
                    pass
                if self.proc.poll() is not None:
                    self._fail(f"exited with code {self.proc.returncode} before it was ready")
                if time.monotonic() > deadline:
                    self._fail(f"health check not SERVING within {self.startup_timeout_s:.0f} s")
                time.sleep(0.1)
        return self

    def _fail(self, what: str):
        tail = self.stderr_tail()
        self.stop()
        raise RuntimeError(f"lapla serve ({' '.join(self.command())}) {what}; its stderr ends with:\n{tail}")

    def stop(self) -> int | None:
        """SIGTERM, wait, SIGKILL if needed; returns the exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.returncode = self.proc.returncode
        self._reader.join(5.0)  # reaches the end of stdout once the process is gone
        if self.proc.stdout and not self._reader.is_alive():
            self.proc.stdout.close()
        if self._stderr is not None:
            self._stderr.close()
        return self.returncode

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc):
        self.stop()
        if self._stderr is not None:
            self.stderr_tail()  # keep the text, remove the file
            Path(self._stderr.name).unlink(missing_ok=True)
