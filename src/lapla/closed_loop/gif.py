"""Top-down rollout GIFs: the map around the ego (ego heading up), traffic, the route, the plan
and its candidates.

Colours: road dark grey, lane lines white, ground olive; traffic red, the ego blue (orange once it
has an at-fault contact, magenta off the road); the route green, the Best-of-N candidates thin
cyan, the chosen plan yellow.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lapla.data.camera_rig import PALETTE

EGO, EGO_FAULT, EGO_OFFROAD = (40, 110, 230), (255, 140, 0), (230, 0, 230)
TRAFFIC, ROUTE, PLAN, CANDIDATE = (220, 40, 40), (40, 200, 80), (255, 230, 0), (0, 200, 220)


class TopDown:
    def __init__(self, ground=None, size_px: int = 240, metres_per_px: float = 0.25, ahead_share: float = 0.65):
        """A ``size_px`` square view of ``size_px * metres_per_px`` metres, the ego
        ``ahead_share`` of the way down (more road ahead than behind)."""
        self.size, self.res = size_px, metres_per_px
        cols, rows = np.meshgrid(np.arange(size_px) + 0.5, np.arange(size_px) + 0.5)
        self._origin_row = ahead_share * size_px
        # ego-frame coordinates of each pixel centre: up = forward (x), left = left (y)
        self._fwd = ((self._origin_row - rows) * metres_per_px).astype(np.float32)
        self._left = ((size_px / 2 - cols) * metres_per_px).astype(np.float32)

    def _px(self, pts_world: np.ndarray, pose) -> np.ndarray:
        x, y, yaw = pose
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = pts_world[..., 0] - x, pts_world[..., 1] - y
        fwd, left = c * dx + s * dy, -s * dx + c * dy
        col = self.size / 2 - left / self.res
        row = self._origin_row - fwd / self.res
        return np.stack([col, row], axis=-1)

    def draw(
        self,
        ground,
        ego: tuple,
        traffic: np.ndarray,
        route: np.ndarray,
        plan,
        candidates,
        text: str = "",
        contact: str | None = None,
        offroad: bool = False,
    ) -> np.ndarray:
        """One (size, size, 3) uint8 RGB frame; ``ego`` = (x, y, yaw, length, width)."""
        from lapla.closed_loop.metrics import box_corners

        x, y, yaw, length, width = ego
        pose = (x, y, yaw)
        if ground is not None:
            c, s = np.cos(yaw), np.sin(yaw)
            wx, wy = x + c * self._fwd - s * self._left, y + s * self._fwd + c * self._left
            img = PALETTE[ground.lookup(np.stack([wx, wy], axis=-1))].copy()
        else:
            img = np.full((self.size, self.size, 3), PALETTE[1], np.uint8)

        def poly(points, colour, thickness=1):
            pts = np.round(self._px(np.asarray(points, np.float64), pose) * 16).astype(np.int32)
            cv2.polylines(img, [pts], False, colour, thickness, cv2.LINE_AA, 4)

        poly(route, ROUTE, 2)
        for cand in candidates or []:
            poly(cand, CANDIDATE, 1)
        if plan is not None and len(plan) >= 2:
            poly(plan, PLAN, 2)
        for box in np.asarray(traffic).reshape(-1, np.shape(traffic)[-1] if np.size(traffic) else 5):
            corners = self._px(box_corners(*box[:5]), pose)
            cv2.fillConvexPoly(img, np.round(corners * 16).astype(np.int32), TRAFFIC, cv2.LINE_AA, 4)
        colour = EGO_FAULT if contact in ("front", "side") else EGO_OFFROAD if offroad else EGO
        corners = self._px(box_corners(x, y, yaw, length, width), pose)
        cv2.fillConvexPoly(img, np.round(corners * 16).astype(np.int32), colour, cv2.LINE_AA, 4)
        if text:
            cv2.putText(img, text, (4, 12), cv2.FONT_HERSHEY_PLAIN, 0.8, (255, 255, 255), 1, cv2.LINE_AA)
        return img


def write_gif(frames: list[np.ndarray], path: str | Path, frame_s: float) -> Path:
    """Frames -> an endlessly looping GIF at ``frame_s`` seconds a frame (Pillow)."""
    from PIL import Image

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=round(frame_s * 1000), loop=0, optimize=False
    )
    return path
