"""Ego-frame geometry and bird's-eye-view rasters in the UniAD grid layout.

Canonical ego frame: x forward, y left, metres, heading counter-clockwise in radians.

Grid (the UniAD layout, as UniAD's occupancy labels and planning metric index it):
``grid[r, c]``, G x G cells of ``res`` metres over [-G*res/2, G*res/2). The row index grows
forward (row 0 is furthest behind), the column index grows rightward (column 0 is furthest left).
A cell is set when its centre lies inside a box or polygon. The centre of cell (r, c) is at
``x = -half + res * (r + 0.5)`` (forward) and ``y = half - res * (c + 0.5)`` (y left), where
``half = G * res / 2``. Shown as a picture with forward up, the grid is flipped vertically.
"""

from __future__ import annotations

import cv2
import numpy as np

from lapla.data.schema import GRID_RESOLUTION, GRID_SIZE


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def to_ego_frame(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World poses (N, 3) -> poses in the ego frame of ``origin`` (x, y, heading)."""
    poses = np.asarray(poses, np.float64)
    ox, oy, oh = origin
    c, s = np.cos(oh), np.sin(oh)
    dx, dy = poses[..., 0] - ox, poses[..., 1] - oy
    out = np.empty_like(poses)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap_angle(poses[..., 2] - oh)
    return out


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(K, >=5) boxes x, y, heading, length, width -> (K, 4, 2) corners, counter-clockwise."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, boxes.shape[-1] if np.ndim(boxes) > 1 else 5)
    x, y, h, length, width = (boxes[:, i] for i in range(5))
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])  # (4, 2) in (l, w) units
    lx = local[None, :, 0] * length[:, None]
    ly = local[None, :, 1] * width[:, None]
    c, s = np.cos(h)[:, None], np.sin(h)[:, None]
    return np.stack([x[:, None] + c * lx - s * ly, y[:, None] + s * lx + c * ly], axis=-1)


def ego_to_grid(xy: np.ndarray, size: int = GRID_SIZE, res: float = GRID_RESOLUTION) -> np.ndarray:
    """Ego-frame points (..., 2) -> continuous grid coordinates (..., 2) as (col, row), cell units,
    where integer + 0.5 is a cell centre (the convention cv2 fill functions use)."""
    half = size * res / 2
    xy = np.asarray(xy, np.float64)
    col = (half - xy[..., 1]) / res
    row = (half + xy[..., 0]) / res
    return np.stack([col, row], axis=-1)


def cell_centres(size: int = GRID_SIZE, res: float = GRID_RESOLUTION) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame (x, y) of every cell centre, each (size,): x per row, y per column."""
    half = size * res / 2
    offsets = res * (np.arange(size) + 0.5)
    return -half + offsets, half - offsets


def rasterize_polygons(polygons, size: int = GRID_SIZE, res: float = GRID_RESOLUTION) -> np.ndarray:
    """Fill ego-frame polygons (list of (N, 2) arrays) into a (size, size) bool grid.

    Each polygon is filled on its own (overlaps stay filled); cv2's scan conversion may also set
    a cell whose centre is within half a cell of the edge, which is fine for area maps. Use
    :func:`rasterize_boxes` for the exact centre-inside rule."""
    grid = np.zeros((size, size), np.uint8)
    shift = 4  # sub-cell precision for cv2
    for poly in polygons:
        if len(poly) < 3:
            continue
        # cv2 fills pixel (c, r) around its integer coordinate; move cell centres there.
        g = (ego_to_grid(poly, size, res) - 0.5) * (1 << shift)
        cv2.fillPoly(grid, [np.round(g).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=shift)
    return grid.astype(bool)


def rasterize_boxes(boxes: np.ndarray, size: int = GRID_SIZE, res: float = GRID_RESOLUTION) -> np.ndarray:
    """Fill ego-frame boxes (K, >=5: x, y, heading, length, width) into a (size, size) bool grid:
    exactly the cells whose centre lies inside a box (edges included)."""
    grid = np.zeros((size, size), bool)
    xs, ys = cell_centres(size, res)
    for x, y, heading, length, width in np.asarray(boxes, np.float64).reshape(
        -1, np.shape(boxes)[-1] if np.ndim(boxes) > 1 else 5
    )[:, :5]:
        reach = 0.5 * np.hypot(length, width)
        rows = np.flatnonzero(np.abs(xs - x) <= reach)
        cols = np.flatnonzero(np.abs(ys - y) <= reach)
        if rows.size == 0 or cols.size == 0:
            continue
        dx = xs[rows][:, None] - x
        dy = ys[cols][None, :] - y
        c, s = np.cos(heading), np.sin(heading)
        along, across = c * dx + s * dy, -s * dx + c * dy  # cell centres in the box's own frame
        eps = 1e-9
        inside = (np.abs(along) <= length / 2 + eps) & (np.abs(across) <= width / 2 + eps)
        grid[np.ix_(rows, cols)] |= inside
    return grid


def occupancy_from_agents(agents_per_step, size: int = GRID_SIZE, res: float = GRID_RESOLUTION) -> np.ndarray:
    """Per future step (K_t, 8) agent boxes -> (F, 2, G, G): vehicles, pedestrians."""
    out = np.zeros((len(agents_per_step), 2, size, size), bool)
    for t, boxes in enumerate(agents_per_step):
        boxes = np.asarray(boxes, np.float32).reshape(-1, 8)
        for channel in (0, 1):
            out[t, channel] = rasterize_boxes(boxes[boxes[:, 7] == channel], size, res)
    return out


def command_from_future(ego_future: np.ndarray, valid: np.ndarray, threshold: float = 2.0) -> int:
    """The navigation command from the future lateral offset (the rule used for nuScenes by
    ST-P3/UniAD-style planners): the last valid future waypoint's y beyond +threshold metres is
    *left*, below -threshold is *right*, otherwise *straight*. No valid waypoint -> straight."""
    idx = np.flatnonzero(np.asarray(valid, bool))
    if idx.size == 0:
        return 1
    y = float(ego_future[idx[-1], 1])
    return 0 if y > threshold else 2 if y < -threshold else 1
