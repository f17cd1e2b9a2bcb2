"""A small, fast pinhole camera rig that renders perspective *semantic* views of a flat world.

The world is the ground plane ``z = 0`` painted from a top-down map (road polygons and lane
lines, a :class:`GroundMap`) plus vehicles as upright cuboids. Pure numpy + OpenCV; no simulator.

Frames and conventions
----------------------
* World and ego frames: x forward, y left, z up, metres; heading in radians, counter-clockwise.
  The ego frame of a pose ``(x, y, heading)`` has its origin at ``(x, y, 0)``.
* Camera frame (OpenCV): x right, y down, z forward (the optical axis).
  ``p_cam = R @ p_ego + t``; :meth:`CameraSpec.extrinsic` is that 4x4 matrix.
* Pixels: ``K`` maps a camera point to continuous image coordinates ``(u, v) = (fx X/Z + cx,
  fy Y/Z + cy)`` with ``cx = W/2``, ``cy = H/2``; pixel ``(row i, col j)`` covers
  ``[j, j+1) x [i, i+1)`` and is sampled at its centre ``(j + 0.5, i + 0.5)``.
* ``max_range``: the rendered world is the disc of that radius around the ego. Ground seen beyond
  it is plain ``ground`` (so the horizon does not depend on the range), vehicles whose centre is
  beyond it are not drawn. Rays that never reach the ground are ``sky``.

Rendering
---------
* Ground: every pixel ray of every camera is intersected with ``z = 0`` once, in the ego frame,
  at construction. Per frame those points are moved into the world with the ego pose (one 2D
  rotation + translation for all cameras at once) and the map labels are gathered there.
* Vehicles: each cuboid is clipped against the near plane ``Z = near`` (its 8 corners in front
  of the plane plus the points where its 12 edges cross it); a perspective projection maps
  that convex solid to a convex polygon, the convex hull of its projected vertices, which is
  filled with ``vehicle``. Vehicles are drawn after the ground, so they occlude it. All vehicles
  share one label, so the drawing order between vehicles does not change the result.
  cv2 fills a pixel when its centre lies within about half a pixel (per axis) of the polygon, so
  silhouettes come out up to one pixel wider and taller than exact pixel-centre coverage.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

SEMANTIC_CLASSES = ("sky", "ground", "road", "lane_line", "vehicle")
SKY, GROUND, ROAD, LANE_LINE, VEHICLE = range(len(SEMANTIC_CLASSES))
PALETTE = np.array(
    [
        [135, 206, 235],  # sky: light blue
        [110, 110, 90],  # ground: grey-olive
        [60, 60, 60],  # road: dark grey
        [255, 255, 255],  # lane_line: white
        [220, 40, 40],  # vehicle: red
    ],
    np.uint8,
)

DEFAULT_VEHICLE_HEIGHT = 1.5  # metres, for boxes without a height column
NEAR_PLANE = 0.1  # metres in front of a camera; geometry closer than this is clipped away
_SHIFT = 4  # fractional bits of the fixed-point vertex coordinates handed to cv2

# Cuboid corners in units of (length, width, height) around the bottom-face centre:
# 0-3 the bottom face counter-clockwise from front-left, 4-7 the top face above them.
_UNIT_CORNERS = np.array(
    [
        [0.5, 0.5, 0.0],
        [-0.5, 0.5, 0.0],
        [-0.5, -0.5, 0.0],
        [0.5, -0.5, 0.0],
        [0.5, 0.5, 1.0],
        [-0.5, 0.5, 1.0],
        [-0.5, -0.5, 1.0],
        [0.5, -0.5, 1.0],
    ]
)
# The 12 cuboid edges as (start corner, end corner): bottom ring, top ring, verticals.
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera mounted on the ego vehicle.

    ``yaw_deg`` turns the optical axis counter-clockwise seen from above (0 forward, 90 left,
    180 back); ``pitch_deg`` tilts it down (positive looks down). No roll.
    """

    name: str
    width: int
    height: int
    fov_deg: float  # horizontal field of view
    x: float
    y: float
    z: float
    yaw_deg: float
    pitch_deg: float = 0.0

    def intrinsics(self) -> np.ndarray:
        """3x3 ``K``: ``fx = fy = (W/2) / tan(fov/2)`` (square pixels), principal point at the
        image centre ``(W/2, H/2)``."""
        f = (self.width / 2) / np.tan(np.radians(self.fov_deg) / 2)
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])

    def rotation(self) -> np.ndarray:
        """3x3 ``R`` from ego to camera axes; its rows are the camera's right, down and forward
        unit vectors written in the ego frame."""
        yaw, pitch = np.radians(self.yaw_deg), np.radians(self.pitch_deg)
        forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.cross(forward, right)  # right x down = forward in a right-handed camera frame
        return np.stack([right, down, forward])

    def position(self) -> np.ndarray:
        """The camera centre in the ego frame."""
        return np.array([self.x, self.y, self.z], np.float64)

    def extrinsic(self) -> np.ndarray:
        """4x4 ego -> camera transform: ``p_cam = R (p_ego - c) = R p_ego - R c``."""
        rot = self.rotation()
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = -rot @ self.position()
        return out

    def to_dict(self) -> dict:
        """A JSON-serialisable description, including ``K`` and the ego -> camera extrinsic."""
        return {
            "name": self.name,
            "width": int(self.width),
            "height": int(self.height),
            "fov_deg": float(self.fov_deg),
            "x": float(self.x),
            "y": float(self.y),
            "z": float(self.z),
            "yaw_deg": float(self.yaw_deg),
            "pitch_deg": float(self.pitch_deg),
            "camera_frame": "opencv: x right, y down, z forward",
            "intrinsics": self.intrinsics().tolist(),
            "ego_to_camera": self.extrinsic().tolist(),
        }


def default_rig(width: int = 128, height: int = 128) -> tuple[CameraSpec, ...]:
    """Four cameras laid out like nuScenes' CAM_FRONT, CAM_FRONT_LEFT, CAM_FRONT_RIGHT and
    CAM_BACK, 1.5 m high and pitched 5 degrees down; positions relative to the vehicle centre.
    The front and side cameras see 70 degrees horizontally, the back one 90."""
    pitch = 5.0
    return (
        CameraSpec("front", width, height, 70.0, 0.5, 0.0, 1.5, 0.0, pitch),
        CameraSpec("front_left", width, height, 70.0, 0.3, 0.5, 1.5, 55.0, pitch),
        CameraSpec("front_right", width, height, 70.0, 0.3, -0.5, 1.5, -55.0, pitch),
        CameraSpec("back", width, height, 90.0, -1.5, 0.0, 1.5, 180.0, pitch),
    )


DEFAULT_RIG = default_rig()


class GroundMap:
    """World-space top-down label raster of the static scene, built once per map.

    ``labels[r, c]`` (uint8: ground 1, road 2, lane_line 3) is the cell covering world
    ``x in [x0 + c res, x0 + (c+1) res)``, ``y in [y0 + r res, y0 + (r+1) res)``, where
    ``(x0, y0) = origin``. The raster spans the bounding box of all geometry plus ``margin``
    metres; its outermost cells are always ``ground``, so a lookup clamped to the raster reads
    ``ground`` everywhere outside it.
    """

    def __init__(
        self,
        road_polygons: list[np.ndarray],
        lane_lines: list[np.ndarray],
        resolution: float = 0.1,
        margin: float = 20.0,
        line_width: float = 0.15,
    ):
        """``road_polygons``: world-frame (N, 2) polygons of drivable surface (each filled on its
        own, so overlapping polygons union); ``lane_lines``: world-frame (N, 2) polylines drawn
        ``line_width`` metres wide, rounded to whole cells (at least one), on top of the road."""
        if resolution <= 0 or margin < resolution:
            raise ValueError("need resolution > 0 and margin >= resolution")
        polygons = [np.asarray(p, np.float64).reshape(-1, 2) for p in road_polygons]
        lines = [np.asarray(p, np.float64).reshape(-1, 2) for p in lane_lines]
        points = [p for p in polygons + lines if len(p)]
        if points:
            stacked = np.concatenate(points)
            lo, hi = stacked.min(axis=0), stacked.max(axis=0)
        else:
            lo = hi = np.zeros(2)
        lo = lo - margin
        cols, rows = np.ceil((hi + margin - lo) / resolution).astype(int) + 1
        self.resolution = float(resolution)
        self.origin = (float(lo[0]), float(lo[1]))
        self.labels = np.full((rows, cols), GROUND, np.uint8)

        scale = 1 << _SHIFT
        for poly in polygons:
            if len(poly) >= 3:
                # cv2 puts pixel centres on integer coordinates; cell centres sit at index + 0.5
                # in raster units, hence the - 0.5.
                cv2.fillPoly(self.labels, [self._to_fixed(poly, scale)], ROAD, cv2.LINE_8, _SHIFT)
        thickness = max(1, int(round(line_width / resolution)))
        for line in lines:
            if len(line) >= 2:
                pts = [self._to_fixed(line, scale)]
                cv2.polylines(self.labels, pts, False, LANE_LINE, thickness, cv2.LINE_8, _SHIFT)
        # Guarantee the border is ground, whatever was drawn: clamped lookups rely on it.
        self.labels[[0, -1], :] = GROUND
        self.labels[:, [0, -1]] = GROUND

    def _to_fixed(self, xy: np.ndarray, scale: int) -> np.ndarray:
        """World (N, 2) points -> cv2 fixed-point raster coordinates (col, row) as int32."""
        raster = (xy - np.asarray(self.origin)) / self.resolution - 0.5
        return np.round(raster * scale).astype(np.int32)

    def lookup(self, world_xy: np.ndarray) -> np.ndarray:
        """Labels at world points (..., 2); points outside the raster read ``ground``."""
        world_xy = np.asarray(world_xy, np.float64)
        col = (world_xy[..., 0] - self.origin[0]) / self.resolution
        row = (world_xy[..., 1] - self.origin[1]) / self.resolution
        rows, cols = self.labels.shape
        # Clamp onto the all-ground border, then floor (truncation equals floor once >= 0).
        col = np.clip(col, 0, cols - 1).astype(np.intp)
        row = np.clip(row, 0, rows - 1).astype(np.intp)
        return self.labels[row, col]


class CameraRig:
    """Renders semantic label images for a fixed set of cameras (all of one image size, so the
    views stack into one (C, H, W) array); see the module docstring."""

    def __init__(self, cameras: Sequence[CameraSpec], max_range: float = 80.0):
        """Precompute, per camera, where every pixel ray meets the ground (ego frame) and the
        projection constants used for vehicles."""
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise ValueError("a rig needs at least one camera")
        shapes = {(c.height, c.width) for c in self.cameras}
        if len(shapes) != 1:
            raise ValueError(f"all cameras must share one image size, got {sorted(shapes)}")
        self.height, self.width = shapes.pop()
        if any(c.z <= 0 for c in self.cameras):
            raise ValueError("every camera must be above the ground (z > 0)")
        self.max_range = float(max_range)

        self._rotations = np.stack([c.rotation() for c in self.cameras])  # (C, 3, 3) ego -> cam
        self._translations = np.stack([c.extrinsic()[:3, 3] for c in self.cameras])  # (C, 3)
        intrinsics = np.stack([c.intrinsics() for c in self.cameras])
        self._fx, self._fy = intrinsics[:, 0, 0], intrinsics[:, 1, 1]
        self._cx, self._cy = intrinsics[:, 0, 2], intrinsics[:, 1, 2]
        self._frustum = self._frustum_planes()

        self._base, self._ground_index, self._ground_xy = self._ground_tables()

    def _ground_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Intersect every pixel ray with ``z = 0``.

        A ray from camera centre ``c`` along ``d = R^T K^-1 (u, v, 1)`` (ego frame) hits the
        ground at ``c + s d`` with ``s = -c_z / d_z``, which needs ``d_z < 0``. Returns the base
        labels (C, H, W) (sky where there is no hit, ground where the hit lies beyond
        ``max_range`` of the ego), the flat indices into (C, H, W) of the pixels whose hit lies
        within range, and those hits' ego-frame (x, y) as a float32 (2, N) array.
        """
        h, w = self.height, self.width
        rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
        base = np.full((len(self.cameras), h, w), SKY, np.uint8)
        index, xy = [], []
        for i, cam in enumerate(self.cameras):
            # Camera-frame ray through each pixel centre, scaled so that its Z is 1.
            ray_x = (cols + 0.5 - self._cx[i]) / self._fx[i]
            ray_y = (rows + 0.5 - self._cy[i]) / self._fy[i]
            ray_cam = np.stack([ray_x, ray_y, np.ones_like(rows)], axis=-1)
            ray_ego = ray_cam @ self._rotations[i]  # row-vector form of R^T d
            centre = cam.position()
            dz = ray_ego[..., 2]
            down = dz < 0
            s = np.zeros_like(dz)
            s[down] = -centre[2] / dz[down]
            hit = centre[:2] + s[..., None] * ray_ego[..., :2]
            in_range = down & (np.hypot(hit[..., 0], hit[..., 1]) <= self.max_range)
            base[i][down & ~in_range] = GROUND
            index.append(np.flatnonzero(in_range) + i * h * w)
            xy.append(hit[in_range])
        ground_xy = np.concatenate(xy).T.astype(np.float32)
        return base, np.concatenate(index), np.ascontiguousarray(ground_xy)

    def _frustum_planes(self) -> np.ndarray:
        """(C, 5, 4) half-spaces ``a X + b Y + c Z + d >= 0`` (camera frame) bounding what a
        camera sees: the near plane and the four image borders. For ``Z > 0``,
        ``0 <= u = fx X/Z + cx`` is ``fx X + cx Z >= 0``; likewise for the other borders."""
        planes = np.zeros((len(self.cameras), 5, 4))
        planes[:, 0, 2], planes[:, 0, 3] = 1.0, -NEAR_PLANE  # Z >= near
        planes[:, 1, 0], planes[:, 1, 2] = self._fx, self._cx  # u >= 0
        planes[:, 2, 0], planes[:, 2, 2] = -self._fx, self.width - self._cx  # u <= W
        planes[:, 3, 1], planes[:, 3, 2] = self._fy, self._cy  # v >= 0
        planes[:, 4, 1], planes[:, 4, 2] = -self._fy, self.height - self._cy  # v <= H
        return planes

    def render(self, ground: GroundMap, ego_pose: tuple[float, float, float], boxes: np.ndarray) -> np.ndarray:
        """Semantic labels (C, H, W) uint8, cameras in rig order.

        ``ego_pose``: world (x, y, heading). ``boxes``: (K, >=5) world-frame vehicle boxes
        ``x, y, heading, length, width[, height]`` (centre of the footprint; height from column 5,
        else 1.5 m). The boxes must not include the ego itself (a camera inside a box sees only
        ``vehicle``). Note that lapla schema agent rows carry ``vx`` in column 5, so pass them as
        ``agents[:, :5]`` or with a height column put in its place.
        """
        out = self._base.copy()
        self._draw_ground(out, ground, ego_pose)
        self._draw_vehicles(out, ego_pose, boxes)
        return out

    def _draw_ground(self, out: np.ndarray, ground: GroundMap, ego_pose) -> None:
        """Gather the map labels under every in-range ground pixel, all cameras in one pass.

        An ego point ``(ex, ey)`` is at world ``(ox + cos h ex - sin h ey, oy + sin h ex +
        cos h ey)``; dividing by the resolution after subtracting the raster origin gives
        raster units, so the whole map is one affine transform of the precomputed points."""
        ox, oy, heading = (float(v) for v in ego_pose)
        c, s = np.cos(heading) / ground.resolution, np.sin(heading) / ground.resolution
        affine = np.array([[c, -s], [s, c]], np.float32)
        offset = np.array(
            [[(ox - ground.origin[0]) / ground.resolution], [(oy - ground.origin[1]) / ground.resolution]], np.float32
        )
        col_row = affine @ self._ground_xy
        col_row += offset
        rows, cols = ground.labels.shape
        # Clamp onto the raster's all-ground border; truncation is floor for values >= 0.
        np.clip(col_row[0], 0, cols - 1, out=col_row[0])
        np.clip(col_row[1], 0, rows - 1, out=col_row[1])
        flat = col_row[1].astype(np.intp)
        flat *= cols
        flat += col_row[0].astype(np.intp)
        out.reshape(-1)[self._ground_index] = ground.labels.reshape(-1)[flat]

    def _draw_vehicles(self, out: np.ndarray, ego_pose, boxes: np.ndarray) -> None:
        """Fill each vehicle's near-clipped silhouette into every camera that can see it."""
        boxes = np.asarray(boxes, np.float64)
        if boxes.size == 0:
            return
        boxes = boxes.reshape(-1, boxes.shape[-1])
        ox, oy, heading = (float(v) for v in ego_pose)
        # Box centres and headings in the ego frame (inverse rotation by the ego heading).
        c, s = np.cos(heading), np.sin(heading)
        dx, dy = boxes[:, 0] - ox, boxes[:, 1] - oy
        bx, by = c * dx + s * dy, -s * dx + c * dy
        in_range = np.hypot(bx, by) <= self.max_range
        if not in_range.any():
            return
        boxes, bx, by = boxes[in_range], bx[in_range], by[in_range]
        bh = boxes[:, 2] - heading
        height = boxes[:, 5] if boxes.shape[1] >= 6 else np.full(len(boxes), DEFAULT_VEHICLE_HEIGHT)

        # (K, 8, 3) ego-frame corners: scale the unit cuboid, rotate by the box heading, shift.
        local = _UNIT_CORNERS[None] * np.stack([boxes[:, 3], boxes[:, 4], height], axis=-1)[:, None, :]
        cb, sb = np.cos(bh)[:, None], np.sin(bh)[:, None]
        lx, ly, lz = local[..., 0], local[..., 1], local[..., 2]
        corners = np.stack([bx[:, None] + cb * lx - sb * ly, by[:, None] + sb * lx + cb * ly, lz], axis=-1)
        # (C, K, 8, 3) camera-frame corners: p_cam = R p_ego + t for every camera.
        cam = np.einsum("cij,knj->ckni", self._rotations, corners) + self._translations[:, None, None, :]

        # Frustum culling: a box is invisible to a camera when all 8 corners lie outside one of
        # its bounding half-spaces (exact for the near plane, conservative for the borders).
        side = np.einsum("cpj,cknj->ckpn", self._frustum[..., :3], cam) + self._frustum[:, None, :, 3:4]
        visible = ~np.any(np.all(side < 0, axis=-1), axis=-1)  # (C, K)
        cam_idx, box_idx = np.nonzero(visible)
        if cam_idx.size == 0:
            return
        pts = cam[cam_idx, box_idx]  # (V, 8, 3)

        # Near-plane clipping: the clipped solid's vertices are the corners with Z >= near plus,
        # on every edge A-B crossing the plane, the point A + t (B - A), t = (near - Za)/(Zb - Za).
        a, b = pts[:, _EDGES[:, 0]], pts[:, _EDGES[:, 1]]  # (V, 12, 3)
        za, zb = a[..., 2], b[..., 2]
        crossing = (za - NEAR_PLANE) * (zb - NEAR_PLANE) < 0
        t = np.divide(NEAR_PLANE - za, zb - za, out=np.zeros_like(za), where=crossing)
        vertices = np.concatenate([pts, a + t[..., None] * (b - a)], axis=1)  # (V, 20, 3)
        valid = np.concatenate([pts[..., 2] >= NEAR_PLANE, crossing], axis=1)

        # Pinhole projection (invalid vertices get a harmless depth; they are dropped below),
        # then to cv2 fixed point with pixel centres moved onto integer coordinates.
        depth = np.maximum(vertices[..., 2], NEAR_PLANE)
        u = self._fx[cam_idx, None] * vertices[..., 0] / depth + self._cx[cam_idx, None]
        v = self._fy[cam_idx, None] * vertices[..., 1] / depth + self._cy[cam_idx, None]
        fixed = np.round((np.stack([u, v], axis=-1) - 0.5) * (1 << _SHIFT)).astype(np.int32)

        for i in range(cam_idx.size):
            hull = cv2.convexHull(fixed[i][valid[i]])
            cv2.fillConvexPoly(out[cam_idx[i]], hull, VEHICLE, cv2.LINE_8, _SHIFT)

    def colorize(self, labels: np.ndarray) -> np.ndarray:
        """Labels (..., H, W) -> RGB (..., H, W, 3) uint8 through :data:`PALETTE`."""
        return PALETTE[np.asarray(labels)]
