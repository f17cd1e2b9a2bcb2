"""The extract stage's picture: a grid of sample frames, one row each: the current camera views
and a bird's-eye view (drivable area grey, vehicles at the first future step red, pedestrians
orange, the ego's future waypoints green, its past poses blue), shown with forward up."""

from __future__ import annotations

import cv2
import numpy as np

from lapla.data.bev import ego_to_grid
from lapla.data.images import decode_image
from lapla.data.schema import Frame, Layout


def bev_image(frame: Frame, layout: Layout, size: int) -> np.ndarray:
    g = layout.grid_size
    img = np.full((g, g, 3), 30, np.uint8)
    if frame.drivable_valid:
        img[frame.drivable] = (110, 110, 110)
    img[frame.occupancy[0, 0]] = (220, 40, 40)
    img[frame.occupancy[0, 1]] = (250, 160, 20)
    img = np.ascontiguousarray(img[::-1])  # the grid's rows grow forward: flip to show forward up
    for poses, valid, colour in (
        (frame.ego_history, frame.history_valid, (60, 120, 255)),
        (frame.ego_future, frame.future_valid, (40, 220, 80)),
    ):
        for col, row in ego_to_grid(poses[valid][:, :2], g, layout.grid_resolution):
            cv2.circle(img, (int(col), int(g - row)), 2, colour, -1)
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)


def sample_grid(frames: list[Frame], layout: Layout) -> np.ndarray:
    """(rows * h, (C + 1) * w, 3) RGB mosaic of the frames' current views plus their BEV."""
    h, w = layout.image_height, layout.image_width
    c = len(layout.cameras)
    rows = []
    for frame in frames:
        current = frame.images[-c:]  # time-major: the last C images are the current frame
        views = [cv2.resize(decode_image(b), (w, h)) for b in current]
        rows.append(np.concatenate([*views, bev_image(frame, layout, h)[:, : min(w, h)]], axis=1))
    if not rows:
        return np.zeros((h, w, 3), np.uint8)
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    return np.concatenate(rows, axis=0)
