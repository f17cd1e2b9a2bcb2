"""Which simulator camera feeds which of the planner's views, and how its frames are resampled.

The planner was trained on a rig of named views (its layout's cameras: ``CAM_FRONT``,
``CAM_FRONT_LEFT``, ... with the pinhole intrinsics of ``layout.rig``). A simulator offers its own
cameras at ``start_session`` (logical id, resolution, intrinsics, pose on the rig). Two steps:

1. **The camera map** (:func:`resolve_camera_map`): for each planner view (a *role*) the session
   camera that feeds it, in this order: the server's ``--camera-map ROLE=ID`` entry; a session
   camera named like the role; the first of :data:`ALPASIM_CAMERAS` ``[role]`` the session
   offers (AlpaSim's NVIDIA rig). A role left without a camera is an error naming the role and the
   ids offered, or, with ``allow_missing``, a black view (flagged in every drive's debug info).
2. **Resampling** (:class:`ViewAdapter`): each frame is decoded once, when it arrives, and turned
   into the planner's view of that role: the part of the session image that covers the planner
   camera's field of view (by the session camera's own projection: pinhole ``u = cx + fx tan a``,
   OpenCV fisheye ``u = cx + fx theta_d(a)``, f-theta by its polynomial), padded black where the
   session camera sees less, then resized to the planner's resolution (area interpolation).
   A camera whose size and intrinsics are the planner's is used as is (the embedded closed loop);
   one without intrinsics is only resized. Lens distortion and the camera's pose are not
   corrected: the pose difference (optical-axis yaw) is reported, as is what was done.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# AlpaSim's NVIDIA rig: for each planner view the session cameras that can feed it, best first.
# The front and cross cameras see 120 degrees, so the planner's 70-degree views are crops of them;
# the back view (90 degrees) is cut from the 120-degree rear camera when the scene renders it,
# else from a 70-degree rear corner camera (AlpaSim's 4-camera configuration: padded at the sides).
ALPASIM_CAMERAS: dict[str, tuple[str, ...]] = {
    "CAM_FRONT": ("camera_front_wide_120fov", "camera_front_narrow_50fov", "camera_front_tele_30fov"),
    "CAM_FRONT_LEFT": ("camera_cross_left_120fov",),
    "CAM_FRONT_RIGHT": ("camera_cross_right_120fov",),
    "CAM_BACK": ("camera_rear_wide_120fov", "camera_rear_left_70fov", "camera_rear_right_70fov"),
    "CAM_BACK_LEFT": ("camera_rear_left_70fov",),
    "CAM_BACK_RIGHT": ("camera_rear_right_70fov",),
}


class CameraMapError(ValueError):
    """A camera map that cannot be honoured (the session answers INVALID_ARGUMENT)."""


def parse_camera_map(text: str | None, roles=None) -> dict[str, str]:
    """``"ROLE=ID,ROLE=ID"`` -> {role: id}; each role once, both sides non-empty; with ``roles``
    (the planner's views) every role must be one of them."""
    out: dict[str, str] = {}
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        role, sep, cam = (s.strip() for s in item.partition("="))
        if not sep or not role or not cam:
            raise CameraMapError(f"camera map entry {item!r}: expected ROLE=ID")
        if role in out:
            raise CameraMapError(f"camera map names {role} twice")
        out[role] = cam
    if roles is not None:
        unknown = sorted(set(out) - set(roles))
        if unknown:
            raise CameraMapError(f"camera map roles {unknown} are not the planner's views {list(roles)}")
    return out


def resolve_camera_map(
    roles, offered, camera_map: dict[str, str] | None = None, allow_missing: bool = False
) -> dict[str, str | None]:
    """{role: session camera id, or None for a black view} (see the module docstring)."""
    offered = list(offered)
    camera_map = camera_map or {}
    out: dict[str, str | None] = {}
    for role in roles:
        if role in camera_map:
            cam = camera_map[role]
            if cam not in offered and not allow_missing:
                raise CameraMapError(
                    f"the camera map feeds {role} from {cam!r}, which the session does not offer (it offers {offered})"
                )
            out[role] = cam if cam in offered else None
            continue
        tried = (role, *ALPASIM_CAMERAS.get(role, ()))
        cam = next((c for c in tried if c in offered), None)
        if cam is None and not allow_missing:
            raise CameraMapError(
                f"no session camera for the planner's {role} (tried {list(tried)}; the session "
                f"offers {offered}): map one with `lapla serve --camera-map {role}=ID`, or "
                "start the server with --allow-missing-cameras for a black view"
            )
        out[role] = cam
    return out


@dataclass(frozen=True)
class Projection:
    """Where a ray at angle ``a`` (radians from the optical axis, along one image axis) lands:
    ``kind`` pinhole / fisheye / ftheta / none; focal lengths, principal point, f-theta
    polynomial (pixel distance -> angle, or angle -> pixel distance) and fisheye k1..k4."""

    kind: str
    width: int
    height: int
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    angle_to_pixels: tuple[float, ...] = ()
    pixels_to_angle: tuple[float, ...] = ()
    radial: tuple[float, ...] = ()

    def radius(self, a: float, focal: float) -> float:
        """Pixel distance from the principal point of a ray at ``a`` radians (sign kept)."""
        s, a = math.copysign(1.0, a), abs(a)
        if self.kind == "pinhole":
            return s * focal * math.tan(a)
        if self.kind == "fisheye":
            k = (tuple(self.radial) + (0.0,) * 4)[:4]
            return s * focal * a * (1 + sum(ki * a ** (2 * i + 2) for i, ki in enumerate(k)))
        if self.angle_to_pixels:
            return s * float(np.polyval(self.angle_to_pixels[::-1], a))
        r = np.linspace(0.0, 4.0 * max(self.width, self.height), 4097)
        ang = np.polyval(self.pixels_to_angle[::-1], r)
        return s * float(np.interp(a, np.maximum.accumulate(ang), r))

    def window(self, extents: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """Pixel bounds (u0, u1, v0, v1) of the view whose half-angles are ``extents`` (left,
        right, up, down)."""
        left, right, up, down = extents
        return (
            self.cx + self.radius(-left, self.fx),
            self.cx + self.radius(right, self.fx),
            self.cy + self.radius(-up, self.fy),
            self.cy + self.radius(down, self.fy),
        )


def camera_projection(cam) -> Projection:
    """The :class:`Projection` of a session camera (:class:`lapla.serve.session.CameraInfo`)."""
    kind = cam.model or ("pinhole" if cam.fx > 0 and cam.fy > 0 else "none")
    if kind == "ftheta" and not (cam.angle_to_pixels or cam.pixels_to_angle):
        kind = "none"
    if kind in ("pinhole", "fisheye") and not (cam.fx > 0 and cam.fy > 0):
        kind = "none"
    return Projection(
        kind,
        int(cam.width),
        int(cam.height),
        cam.fx,
        cam.fy,
        cam.cx,
        cam.cy,
        tuple(cam.angle_to_pixels),
        tuple(cam.pixels_to_angle),
        tuple(cam.radial),
    )


def optical_axis_yaw_deg(rig_to_camera) -> float:
    """The yaw (degrees, left positive) of a camera's optical axis (OpenCV z) on the rig, from
    ``rig_to_camera = (x, y, z, qw, qx, qy, qz)``: the camera's orientation in the rig frame."""
    _, _, _, w, x, y, z = rig_to_camera
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    axis_x, axis_y = 2 * (x * z + w * y), 2 * (y * z - w * x)  # third column of the rotation matrix
    return math.degrees(math.atan2(axis_y, axis_x))


class ViewAdapter:
    """Turns frames of one session camera into the planner's view of one role (module docstring).

    ``target`` is the planner's camera (a CameraInfo from the layout), ``source`` the session's.
    :meth:`apply` takes an (H, W, 3) uint8 frame of the source's resolution and returns the view;
    :attr:`info` says what it does (for the debug info)."""

    def __init__(self, role: str, target, source):
        self.role, self.target, self.source = role, target, source
        self.size = (int(target.width), int(target.height))
        tp, sp = camera_projection(target), camera_projection(source)
        same = (int(source.width), int(source.height)) == self.size and (
            "none" in (tp.kind, sp.kind)
            or np.allclose(
                [source.fx, source.fy, source.cx, source.cy], [target.fx, target.fy, target.cx, target.cy], atol=1e-3
            )
        )
        info = {
            "camera": source.logical_id,
            "from": [int(source.width), int(source.height)],
            "to": list(self.size),
            "projection": sp.kind,
        }
        self.window = None
        if same:
            info["resample"] = "none"
        elif tp.kind != "pinhole" or sp.kind == "none":
            info["resample"] = "resize"
            info["note"] = "no intrinsics to match the field of view: resized only"
        else:
            extents = (
                math.atan(target.cx / target.fx),
                math.atan((target.width - target.cx) / target.fx),
                math.atan(target.cy / target.fy),
                math.atan((target.height - target.cy) / target.fy),
            )
            u0, u1, v0, v1 = sp.window(extents)
            if not (u1 > u0 and v1 > v0):
                raise CameraMapError(
                    f"{role}: camera {source.logical_id!r} cannot cover the planner's view "
                    f"(window {u0:.0f}..{u1:.0f} x {v0:.0f}..{v1:.0f} px)"
                )
            self.window = (u0, u1, v0, v1)
            inside = (
                max(0.0, min(u1, source.width) - max(u0, 0.0))
                * max(0.0, min(v1, source.height) - max(v0, 0.0))
                / ((u1 - u0) * (v1 - v0))
            )
            info["resample"] = "crop+resize" if inside > 0.999 else "crop+pad+resize"
            info["window_px"] = [round(u0, 1), round(u1, 1), round(v0, 1), round(v1, 1)]
            info["covered"] = round(inside, 4)
            if sp.kind != "pinhole":
                info["note"] = f"{sp.kind} lens: cropped to the planner's field of view, not rectified"
        yaw_t, yaw_s = optical_axis_yaw_deg(target.rig_to_camera), optical_axis_yaw_deg(source.rig_to_camera)
        info["yaw_offset_deg"] = round((yaw_s - yaw_t + 180.0) % 360.0 - 180.0, 1)
        self.info = info

    def apply(self, rgb: np.ndarray) -> np.ndarray:
        import cv2

        h, w = rgb.shape[:2]
        if (w, h) != (int(self.source.width), int(self.source.height)) and self.source.width and self.source.height:
            raise ValueError(
                f"{self.source.logical_id}: a {w}x{h} frame from a camera declared "
                f"{self.source.width}x{self.source.height}"
            )
        if self.info["resample"] == "none":
            return rgb
        if self.window is None:
            return cv2.resize(rgb, self.size, interpolation=cv2.INTER_AREA)
        u0, u1, v0, v1 = (int(round(v)) for v in self.window)
        pad = (max(0, -v0), max(0, v1 - h), max(0, -u0), max(0, u1 - w))
        if any(pad):
            rgb = np.pad(rgb, ((pad[0], pad[1]), (pad[2], pad[3]), (0, 0)))
        crop = rgb[v0 + pad[0] : v1 + pad[0], u0 + pad[2] : u1 + pad[2]]
        return cv2.resize(np.ascontiguousarray(crop), self.size, interpolation=cv2.INTER_AREA)
