"""One driving session of the planner service, in plain Python (no gRPC).

A :class:`DriveSession` holds what a simulator submits during one rollout: per-camera frame caches,
the ego trajectory (poses in the scenario's *local* frame), the route (waypoints in the *rig* frame,
x forward, y left, z up) and the derived navigation command. :meth:`DriveSession.drive` turns them
into the :class:`lapla.vla.planner.Planner` observation and the plan back into timed local-frame
poses. The gRPC servicer (:mod:`lapla.serve.server`) is a thin translation layer over it; the
closed-loop harness and the benchmarks use it in-process.

Observation, for a drive at ``time_now_us`` (dt = the planner's ``layout.dt``, 0.5 s):

* images: for each of the planner's views (layout order), fed by the session camera the camera
  map assigns it and resampled to the trained view (:mod:`lapla.serve.cameras`), and each
  k = H..0, the cached frame
  (timestamp = ``frame_end_us``, never later than ``time_now_us``) nearest to
  ``time_now_us - k dt``; it must lie within ``frame_tolerance_s`` (dt / 2 by default), else the
  session is not ready yet;
* ego history: the P+1 poses at ``t_cur - k dt`` (k = P..0, ``t_cur = min(time_now_us, latest
  pose)``), linearly interpolated (heading unwrapped) from the submitted poses and transformed
  into the ego frame at ``t_cur`` (the last row is (0, 0, 0)); poses before the first submitted
  one are marked invalid;
* command and route points: from the latest route, by :func:`lapla.data.route.command_from_points`
  and :func:`lapla.data.route.route_points`, the functions that labelled the training frames
  (trailing non-finite waypoints are padding and dropped; a route with no finite waypoint gives
  "straight" and no route points; one that gives no route points (a single waypoint behind the
  ego) keeps the previous command and route; "straight" and no route before any route:
  ``route_valid`` false).

The plan (T poses at dt spacing in the ego frame) comes back as local-frame poses: first the
current ego pose at ``time_now_us``, then the waypoints at ``time_now_us + j / output_rate_hz``
(1 / dt by default: the plan's own steps; another rate resamples the plan linearly); the Best-of-N
candidates the same way (without the current pose). Until every camera has its frames and a pose
has arrived, ``drive`` returns an empty plan and the reason.
"""

from __future__ import annotations

import bisect
import io
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from lapla.data.bev import to_ego_frame, wrap_angle
from lapla.data.images import decode_image
from lapla.data.route import command_from_points, route_points
from lapla.serve.cameras import CameraMapError, ViewAdapter, resolve_camera_map

MAX_CAMERA_SIDE = 65_536  # pixels: a declared resolution beyond this is refused at start_session
MAX_TIME_US = 2**63 - 1  # timestamps are fixed64 on the wire; beyond int64 is refused


class SessionError(ValueError):
    """A request the session cannot accept (the server answers INVALID_ARGUMENT)."""


class InvalidRequest(SessionError):
    """Malformed or inconsistent input: out-of-order timestamps, bad image, unknown camera, ..."""


class LimitExceeded(SessionError):
    """A resource limit (image pixels, number of sessions): RESOURCE_EXHAUSTED."""


class UnknownSession(KeyError):
    """No open session has this id: NOT_FOUND."""


class SessionExists(SessionError):
    """A session with this id is already open: ALREADY_EXISTS."""


def check_time_us(value, what: str = "timestamp") -> int:
    """An integer timestamp in [0, 2^63): fixed64 on the wire, int64 inside."""
    t = int(value)
    if not 0 <= t <= MAX_TIME_US:
        raise InvalidRequest(f"{what} {t} is outside [0, 2^63) microseconds")
    return t


# ---------------------------------------------------------------- geometry helpers


def yaw_from_quat(w: float, x: float, y: float, z: float) -> float:
    """The rotation about +z (yaw) of a quaternion (w, x, y, z); normalised first."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise InvalidRequest(f"quaternion ({w}, {x}, {y}, {z}) has zero or non-finite norm")
    w, x, y, z = w / n, x / n, y / n, z / n
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation by ``yaw`` about +z."""
    return math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)


def ego_to_local(poses_ego: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    """(..., 3) poses (x, y, heading) in the ego frame of ``origin`` (local x, y, yaw) -> local frame."""
    p = np.asarray(poses_ego, np.float64)
    ox, oy, oh = origin
    c, s = math.cos(oh), math.sin(oh)
    out = np.empty_like(p)
    out[..., 0] = ox + c * p[..., 0] - s * p[..., 1]
    out[..., 1] = oy + s * p[..., 0] + c * p[..., 1]
    out[..., 2] = wrap_angle(oh + p[..., 2])
    return out


def resample_plan(plan: np.ndarray, dt: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(..., T, 3) ego-frame waypoints at ``dt, 2 dt, ..`` -> (times_s, poses (..., T', 3)) at
    ``j / rate_hz``, j = 1.. up to the plan's horizon: positions linearly interpolated from the
    origin, headings the resampled path's direction of travel (lapla.vla.heads)."""
    plan = np.asarray(plan, np.float64)
    steps = plan.shape[-2]
    taus = dt * np.arange(1, steps + 1)
    if abs(rate_hz * dt - 1.0) < 1e-9:
        return taus, plan
    n = int(math.floor(steps * dt * rate_hz + 1e-9))
    new = np.arange(1, n + 1) / rate_hz
    knots = np.r_[0.0, taus]
    full = np.concatenate([np.zeros(plan.shape[:-2] + (1, 2)), plan[..., :2]], axis=-2).reshape(-1, steps + 1, 2)
    xy = np.stack([np.stack([np.interp(new, knots, f[:, i]) for i in range(2)], 1) for f in full])
    import torch

    from lapla.vla.heads import with_heading

    out = with_heading(torch.from_numpy(xy)).numpy()  # headings: the resampled path's own
    return new, out.reshape(plan.shape[:-2] + (n, 3))


# ---------------------------------------------------------------- cameras


@dataclass(frozen=True)
class CameraInfo:
    """A camera of the rollout: its logical id, resolution, pinhole intrinsics (pixels) and its
    pose on the rig, ``rig_to_camera = (x, y, z, qw, qx, qy, qz)`` (AlpaSim's field: the camera's
    position and orientation in the rig frame)."""

    logical_id: str
    width: int = 0
    height: int = 0
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    rig_to_camera: tuple[float, float, float, float, float, float, float] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    model: str = ""  # pinhole | fisheye | ftheta; "" = pinhole when fx, fy are given
    angle_to_pixels: tuple[float, ...] = ()  # f-theta polynomials (coefficients, lowest order first)
    pixels_to_angle: tuple[float, ...] = ()
    radial: tuple[float, ...] = ()  # fisheye k1..k4


def cameras_from_layout(layout) -> list[CameraInfo]:
    """The planner's training cameras (``layout.rig``, when it describes them), in layout order;
    cameras the rig does not describe get the layout's image size and no intrinsics."""
    out = []
    for name in layout.cameras:
        spec = layout.rig.get(name) if isinstance(layout.rig, dict) else None
        if not isinstance(spec, dict) or "intrinsics" not in spec:
            out.append(CameraInfo(name, layout.image_width, layout.image_height))
            continue
        from scipy.spatial.transform import Rotation

        k = np.asarray(spec["intrinsics"], np.float64)
        ego_to_cam = np.asarray(spec["ego_to_camera"], np.float64)
        rot_cam_in_rig = ego_to_cam[:3, :3].T  # columns: the camera axes written in the rig frame
        qx, qy, qz, qw = Rotation.from_matrix(rot_cam_in_rig).as_quat()
        out.append(
            CameraInfo(
                name,
                int(spec["width"]),
                int(spec["height"]),
                float(k[0, 0]),
                float(k[1, 1]),
                float(k[0, 2]),
                float(k[1, 2]),
                (float(spec["x"]), float(spec["y"]), float(spec["z"]), float(qw), float(qx), float(qy), float(qz)),
            )
        )
    return out


def image_size(data: bytes) -> tuple[int, int]:
    """(width, height) from an encoded image's header (no decoding); InvalidRequest if the bytes are
    not an image Pillow recognises."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            return im.size
    except Image.DecompressionBombError as e:  # the header declares more pixels than Pillow will open
        raise LimitExceeded(f"image too large: {e}") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InvalidRequest(f"undecodable image ({type(e).__name__}: {e})") from None


# ---------------------------------------------------------------- the session


@dataclass
class SessionSettings:
    frame_tolerance_s: float | None = None  # |frame time - wanted time| allowed; None = dt / 2
    output_rate_hz: float | None = None  # rate of the returned poses; None = 1 / dt (the plan's steps)
    max_frames_per_camera: int = 32
    max_image_pixels: int = 4096 * 4096
    keep_margin_s: float = 1.0  # frames / poses older than the history window plus this are dropped
    camera_map: dict[str, str] = field(default_factory=dict)  # planner view -> session camera id
    allow_missing_cameras: bool = False  # a view without a session camera is black (else refused)


@dataclass
class DrivePlan:
    """The answer of :meth:`DriveSession.drive`. ``poses`` (K, 4) = [t_us, x, y, yaw] in the local
    frame (K = 0 while not ready), ``z`` the current height, ``candidates`` (K-1, 4) each."""

    ready: bool
    reason: str
    command: str
    poses: np.ndarray
    z: float = 0.0
    candidates: list[np.ndarray] = field(default_factory=list)
    plan_s: float = 0.0
    frame_times_us: dict[str, list[int]] = field(default_factory=dict)
    notes: dict = field(default_factory=dict)  # the session's camera map, missing views, route notes

    def debug_info(self) -> dict:
        return {
            "ready": self.ready,
            "reason": self.reason,
            "command": self.command,
            "plan_s": self.plan_s,
            "frame_times_us": self.frame_times_us,
            "candidates": len(self.candidates),
            **self.notes,
        }


class LockedPlanner:
    """A planner whose ``plan`` runs one call at a time (sessions share one model)."""

    def __init__(self, planner):
        self.planner, self._lock = planner, threading.Lock()
        self.layout, self.params = planner.layout, planner.params

    def plan(self, observation: dict) -> dict:
        with self._lock:
            return self.planner.plan(observation)


class DriveSession:
    def __init__(
        self,
        uuid: str,
        planner,
        cameras: list[CameraInfo] | None = None,
        random_seed: int = 0,
        scene_id: str = "",
        settings: SessionSettings | None = None,
    ):
        if not uuid:
            raise InvalidRequest("session_uuid is empty")
        self.uuid, self.planner, self.random_seed, self.scene_id = uuid, planner, int(random_seed), scene_id
        self.settings = settings or SessionSettings()
        lay = planner.layout
        self.dt_us = int(round(lay.dt * 1e6))
        self.history_frames, self.history_steps = lay.history_frames, lay.history_steps
        self.required = tuple(lay.cameras)
        tol = self.settings.frame_tolerance_s
        self.tolerance_us = int(round((lay.dt / 2 if tol is None else tol) * 1e6))
        rate = self.settings.output_rate_hz
        self.output_rate_hz = 1.0 / lay.dt if rate is None else float(rate)
        if not self.output_rate_hz > 0:
            raise InvalidRequest(f"output rate {self.output_rate_hz} Hz must be positive")

        trained = cameras_from_layout(lay)
        cameras = list(cameras) if cameras is not None else trained
        ids = [c.logical_id for c in cameras]
        if any(not i for i in ids):
            raise InvalidRequest("a camera has an empty logical_id")
        if len(set(ids)) != len(ids):
            raise InvalidRequest(f"duplicate camera logical_id in {ids}")
        for c in cameras:
            if not (0 <= c.width <= MAX_CAMERA_SIDE and 0 <= c.height <= MAX_CAMERA_SIDE):
                raise InvalidRequest(
                    f"camera {c.logical_id!r}: {c.width}x{c.height} px is beyond {MAX_CAMERA_SIDE} px a side"
                )
            if c.width * c.height > self.settings.max_image_pixels:
                raise LimitExceeded(
                    f"camera {c.logical_id!r}: {c.width}x{c.height} px exceeds the limit of "
                    f"{self.settings.max_image_pixels} pixels"
                )
        self.cameras = {c.logical_id: c for c in cameras}
        try:
            feeds = resolve_camera_map(
                self.required, ids, self.settings.camera_map, self.settings.allow_missing_cameras
            )
            by_role = {c.logical_id: c for c in trained}
            self.views = {
                role: ViewAdapter(role, by_role[role], self.cameras[cam])
                for role, cam in feeds.items()
                if cam is not None
            }
        except CameraMapError as e:
            raise InvalidRequest(str(e)) from None
        self.black = {
            role: np.zeros((by_role[role].height, by_role[role].width, 3), np.uint8)  # missing views
            for role, cam in feeds.items()
            if cam is None
        }
        self.notes = {"cameras": {role: v.info for role, v in self.views.items()}}
        if self.black:
            self.notes["missing_cameras"] = list(self.black)
        self._roles_of: dict[str, list[str]] = {}
        for role, view in self.views.items():
            self._roles_of.setdefault(view.source.logical_id, []).append(role)
        self._frames: dict[str, list] = {c: [] for c in self.required}  # (frame_end_us, view), time-ordered
        self._frame_times: dict[str, set[int]] = {}  # per session camera: its recent frames' times
        self.keep_frames_us = (
            self.history_frames * self.dt_us + self.tolerance_us + int(self.settings.keep_margin_s * 1e6)
        )
        self._times: list[int] = []  # ego poses, time-ordered
        self._poses: list[tuple[float, float, float, float]] = []  # x, y, z, yaw (local)
        self._speed = 0.0
        self.route: np.ndarray | None = None
        self.route_time_us: int | None = None
        self.command = "straight"
        self.route_points, self.route_valid = route_points(np.zeros((0, 2)))
        self.ground_truth: tuple[int, np.ndarray] | None = None
        self.last_drive_us: int | None = None
        self.drives = 0
        self._lock = threading.RLock()

    # ------------------------------------------------------------ inputs

    def add_image(self, logical_id: str, image, frame_start_us: int, frame_end_us: int) -> None:
        """One camera frame (encoded PNG/JPEG bytes or an (H, W, 3) uint8 array), timed by
        ``frame_end_us``. Frames may arrive in any order (a simulator uploads them concurrently):
        each is decoded, resampled into the planner views it feeds and inserted at its time; refused
        are a duplicate time of the same camera and a frame older than the last ``drive`` (it can
        no longer be used as planned). A frame of a camera no view uses is checked and dropped."""
        if logical_id not in self.cameras:
            raise InvalidRequest(f"camera {logical_id!r} is not one of the session's cameras {list(self.cameras)}")
        start, end = check_time_us(frame_start_us, "frame_start_us"), check_time_us(frame_end_us, "frame_end_us")
        if end < start:
            raise InvalidRequest(f"{logical_id}: frame_end_us {end} is before frame_start_us {start}")
        if isinstance(image, (bytes, bytearray, memoryview)):
            image = bytes(image)
            w, h = image_size(image)
            if w * h > self.settings.max_image_pixels:
                raise LimitExceeded(
                    f"{logical_id}: image of {w}x{h} pixels exceeds the limit of "
                    f"{self.settings.max_image_pixels} pixels"
                )
            try:
                image = decode_image(image)
            except ValueError as e:
                raise InvalidRequest(f"{logical_id}: {e}") from None
        else:
            image = np.asarray(image)
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise InvalidRequest(
                    f"{logical_id}: an image array must be (H, W, 3) uint8, got {image.shape} {image.dtype}"
                )
        roles = self._roles_of.get(logical_id, [])
        try:
            views = [(role, self.views[role].apply(image)) for role in roles]
        except ValueError as e:
            raise InvalidRequest(str(e)) from None
        with self._lock:
            if self.last_drive_us is not None and end < self.last_drive_us:
                raise InvalidRequest(
                    f"{logical_id}: frame_end_us {end} is older than the last drive at "
                    f"{self.last_drive_us}: too late to be used"
                )
            stored = self._frame_times.setdefault(logical_id, set())
            if end in stored:
                raise InvalidRequest(f"{logical_id}: a frame with frame_end_us {end} was already submitted")
            stored.add(end)
            horizon = max(stored) - self.keep_frames_us  # older frames can no longer be picked
            stored.difference_update([t for t in stored if t < horizon])
            for role, view in views:
                cache = self._frames[role]
                bisect.insort(cache, (end, view), key=lambda f: f[0])
                drop = 0
                while len(cache) - drop > 1 and (
                    cache[drop][0] < horizon or len(cache) - drop > self.settings.max_frames_per_camera
                ):
                    drop += 1
                del cache[:drop]

    def add_egomotion(self, poses, linear_velocity=None, linear_acceleration=None, angular_velocity=None) -> None:
        """Ego poses ``[(t_us, x, y, z, yaw), ...]`` in the local frame, strictly time-ordered; the
        first may repeat the latest stored time (it replaces that pose), never go before it. The
        velocities (rig frame, of the latest pose) are kept for the observation's ``speed``."""
        rows = [tuple(p) for p in poses]
        if not rows:
            raise InvalidRequest("the ego trajectory has no poses")
        if any(len(r) != 5 for r in rows):
            raise InvalidRequest("each ego pose must be (t_us, x, y, z, yaw)")
        times = [check_time_us(r[0], "ego pose timestamp_us") for r in rows]
        values = np.asarray([r[1:] for r in rows], np.float64)
        if not np.isfinite(values).all():
            raise InvalidRequest("the ego trajectory has non-finite values")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise InvalidRequest(f"out-of-order ego poses: timestamps {times} are not strictly increasing")
        speed = None
        if linear_velocity is not None:  # checked before anything is stored
            v = np.asarray(linear_velocity, np.float64)
            if v.shape != (3,) or not np.isfinite(v).all():
                raise InvalidRequest("linear_velocity must be 3 finite numbers")
            speed = float(np.hypot(v[0], v[1]))
        with self._lock:
            if self._times and times[0] < self._times[-1]:
                raise InvalidRequest(
                    f"out-of-order ego poses: timestamp {times[0]} is before the latest "
                    f"submitted pose's {self._times[-1]}"
                )
            if self._times and times[0] == self._times[-1]:
                self._times.pop()
                self._poses.pop()
            self._times.extend(times)
            self._poses.extend(tuple(float(v) for v in row) for row in values)
            horizon = self._times[-1] - self.history_steps * self.dt_us - int(self.settings.keep_margin_s * 1e6)
            drop = 0
            while drop < len(self._times) - 2 and self._times[drop + 1] <= horizon:
                drop += 1
            del self._times[:drop], self._poses[:drop]
            if speed is not None:
                self._speed = speed

    def set_route(self, waypoints_rig, timestamp_us: int) -> None:
        """The route: (K, 3) waypoints in the rig frame at ``timestamp_us`` (non-decreasing).
        Non-finite waypoints at the end are padding (AlpaSim pads every route to a fixed length)
        and are dropped; a non-finite waypoint before a finite one is refused. A route with no
        finite waypoint gives the "straight" command and no route points (noted in the debug
        info); one that gives no route points (a single waypoint behind) keeps the previous ones."""
        wp = np.asarray(waypoints_rig, np.float64)
        if wp.size == 0:
            wp = np.zeros((0, 3))
        if wp.ndim != 2 or wp.shape[1] not in (2, 3):
            raise InvalidRequest(f"route waypoints must be (K, 3), got {list(wp.shape)}")
        finite = np.isfinite(wp).all(axis=1)
        kept = int(np.flatnonzero(finite)[-1]) + 1 if finite.any() else 0
        if not finite[:kept].all():
            bad = int(np.flatnonzero(~finite[:kept])[0])
            raise InvalidRequest(
                f"route waypoint {bad} is non-finite but a later one is finite (only trailing "
                "padding may be non-finite)"
            )
        t = check_time_us(timestamp_us, "route timestamp_us")
        with self._lock:
            if self.route_time_us is not None and t < self.route_time_us:
                raise InvalidRequest(
                    f"out-of-order route: timestamp {t} is before the previous route's {self.route_time_us}"
                )
            self.route, self.route_time_us = wp[:kept], t
            self.notes.pop("route", None)
            if kept < len(wp):
                self.notes["route"] = f"{len(wp) - kept} trailing non-finite waypoints (padding) dropped"
            if kept == 0:
                self.command = "straight"
                self.route_points, self.route_valid = route_points(np.zeros((0, 2)))
                self.notes["route"] = (
                    f"the route has no finite waypoint ({len(wp)} submitted): command straight, no route points"
                )
                return
            points, valid = route_points(wp[:kept])
            if valid:
                self.command = command_from_points(points, valid)
                self.route_points, self.route_valid = points, valid

    def set_ground_truth(self, trajectory_rig: np.ndarray, timestamp_us: int) -> None:
        """The recording's ground-truth trajectory (rig frame), kept for debugging; the planner never
        sees it."""
        traj = np.asarray(trajectory_rig, np.float64)
        if traj.size and not np.isfinite(traj).all():
            raise InvalidRequest("ground-truth trajectory has non-finite values")
        with self._lock:
            self.ground_truth = (int(timestamp_us), traj)

    # ------------------------------------------------------------ planning

    def _select_frames(self, time_now_us: int):
        """For each planner camera, the frames for k = H..0, or the reason they are missing."""
        picked, times = {}, {}
        for cam in self.required:
            if cam in self.black:  # --allow-missing-cameras: a black view, flagged in the debug info
                picked[cam], times[cam] = [self.black[cam]] * (self.history_frames + 1), []
                continue
            cache = [f for f in self._frames[cam] if f[0] <= time_now_us]
            if not cache:
                return None, None, f"waiting for camera frames: {cam} has no frame at or before {time_now_us} us"
            stamps = np.asarray([f[0] for f in cache], np.int64)
            picked[cam], times[cam] = [], []
            for k in range(self.history_frames, -1, -1):
                want = time_now_us - k * self.dt_us
                i = int(np.argmin(np.abs(stamps - want)))
                if abs(int(stamps[i]) - want) > self.tolerance_us:
                    return (
                        None,
                        None,
                        (
                            f"waiting for camera frames: {cam} has no frame within "
                            f"{self.tolerance_us / 1e3:.0f} ms of t-{k * self.dt_us / 1e6:g} s"
                        ),
                    )
                picked[cam].append(cache[i][1])
                times[cam].append(int(stamps[i]))
        images = [picked[cam][j] for j in range(self.history_frames + 1) for cam in self.required]
        return images, times, ""

    def _ego_history(self, time_now_us: int):
        """(ego_history (P+1, 3), history_valid, current local pose (x, y, z, yaw), t_cur) or None."""
        if not self._times or self._times[0] > time_now_us:
            return None
        t = np.asarray(self._times, np.float64)
        p = np.asarray(self._poses, np.float64)
        t_cur = float(min(time_now_us, self._times[-1]))
        wanted = t_cur - self.dt_us * np.arange(self.history_steps, -1, -1, dtype=np.float64)
        valid = wanted >= t[0]
        yaw = np.unwrap(p[:, 3])
        world = np.stack([np.interp(wanted, t, p[:, 0]), np.interp(wanted, t, p[:, 1]), np.interp(wanted, t, yaw)], 1)
        current = (
            float(world[-1, 0]),
            float(world[-1, 1]),
            float(np.interp(t_cur, t, p[:, 2])),
            float(wrap_angle(world[-1, 2])),
        )
        hist = to_ego_frame(world, world[-1]).astype(np.float32)
        hist[-1] = 0.0
        return hist, valid, current, t_cur

    def observation(self, time_now_us: int) -> tuple[dict | None, str, dict]:
        """(the planner observation, "", extras) when ready, else (None, reason, {})."""
        with self._lock:
            ego = self._ego_history(int(time_now_us))
            if ego is None:
                return None, f"waiting for an ego pose at or before {time_now_us} us", {}
            images, times, reason = self._select_frames(int(time_now_us))
            if images is None:
                return None, reason, {}
            hist, valid, current, t_cur = ego
            obs = {
                "images": images,
                "ego_history": hist,
                "history_valid": valid,
                "command": self.command,
                "route": self.route_points,
                "route_valid": self.route_valid,
                "speed": self._speed,
            }
            return obs, "", {"current": current, "t_cur_us": t_cur, "frame_times_us": times}

    def drive(self, time_now_us: int, time_query_us: int | None = None) -> DrivePlan:
        """Plan at ``time_now_us`` (non-decreasing across calls); an empty plan while not ready."""
        now = check_time_us(time_now_us, "time_now_us")
        with self._lock:
            if self.last_drive_us is not None and now < self.last_drive_us:
                raise InvalidRequest(
                    f"out-of-order drive: time_now_us {now} is before the previous drive's {self.last_drive_us}"
                )
            self.last_drive_us = now
            self.drives += 1
            obs, reason, extra = self.observation(now)
            command, notes = self.command, dict(self.notes)
            if obs is None:
                return DrivePlan(False, reason, command, np.zeros((0, 4)), notes=notes)
            start = time.perf_counter()
            out = self.planner.plan(obs)
            plan_s = time.perf_counter() - start
        x, y, z, yaw = extra["current"]
        taus, plan = resample_plan(out["plan"], self.dt_us / 1e6, self.output_rate_hz)
        stamps = now + np.round(taus * 1e6)

        def timed(ego_poses: np.ndarray) -> np.ndarray:  # (..., K, 3) ego -> (..., K, 4) [t_us, x, y, yaw] local
            local = ego_to_local(ego_poses, (x, y, yaw))
            return np.concatenate([np.broadcast_to(stamps[:, None], local.shape[:-1] + (1,)), local], axis=-1)

        poses = np.vstack([[now, x, y, yaw], timed(plan)])
        cands = timed(resample_plan(np.asarray(out["candidates"]), self.dt_us / 1e6, self.output_rate_hz)[1])
        candidates = list(cands)
        return DrivePlan(True, "", command, poses, z, candidates, plan_s, extra["frame_times_us"], notes)


class SessionRegistry:
    """The open sessions of one server, by id (thread-safe)."""

    def __init__(self, planner, settings: SessionSettings | None = None, max_sessions: int = 256):
        self.planner, self.settings, self.max_sessions = planner, settings or SessionSettings(), max_sessions
        self._sessions: dict[str, DriveSession] = {}
        self._lock = threading.Lock()

    def open(
        self, uuid: str, cameras: list[CameraInfo] | None, random_seed: int = 0, scene_id: str = ""
    ) -> DriveSession:
        session = DriveSession(uuid, self.planner, cameras, random_seed, scene_id, self.settings)
        with self._lock:
            if uuid in self._sessions:
                raise SessionExists(f"session {uuid!r} is already open")
            if len(self._sessions) >= self.max_sessions:
                raise LimitExceeded(f"{len(self._sessions)} sessions are open, the limit is {self.max_sessions}")
            self._sessions[uuid] = session
        return session

    def get(self, uuid: str) -> DriveSession:
        with self._lock:
            session = self._sessions.get(uuid)
        if session is None:
            raise UnknownSession(f"no open session {uuid!r}")
        return session

    def close(self, uuid: str) -> DriveSession:
        with self._lock:
            session = self._sessions.pop(uuid, None)
        if session is None:
            raise UnknownSession(f"no open session {uuid!r}")
        return session

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)
