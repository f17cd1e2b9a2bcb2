"""Camera-rig render time per step, four views, on a synthetic town, on one core (item 6).

A grid of two-lane roads (7 m wide, every 60 m, with edge and centre lines) over a square town,
vehicles scattered in the lanes, the ego driving along a road; the default four-camera rig at the
layout's image size (params.yaml ``extract.layout``, 128 x 128). Per step (all four views):
``render`` (the semantic labels: what the closed loop and the extract stage draw), the same
without vehicles (the ground part), and ``render + colorize + PNG`` (what a step sends to the
planner server). Also the one-off ground-map rasterisation of the town.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_camera_rig.py [--smoke]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Options, main_for, stats  # noqa: E402

SPACING, HALF_WIDTH = 60.0, 3.5


def town(extent: float, spacing: float = SPACING, half_width: float = HALF_WIDTH):
    """Road rectangles and lane lines (both edges and the centre) of a square grid of straight
    roads every ``spacing`` metres, covering [-extent, extent]^2."""
    roads, lines = [], []
    for k in np.arange(-extent, extent + 1e-9, spacing):
        # A road along x at y = k ...
        lo, hi = k - half_width, k + half_width
        rect = np.array([[-extent, lo], [extent, lo], [extent, hi], [-extent, hi]])
        marks = [np.array([[-extent, k + o], [extent, k + o]]) for o in (-half_width, 0.0, half_width)]
        # ... and its mirror along y at x = k (swap the coordinates).
        roads += [rect, rect[:, ::-1]]
        lines += marks + [m[:, ::-1] for m in marks]
    return roads, lines


def scatter_vehicles(
    rng: np.random.Generator, n: int, extent: float, spacing: float = SPACING, half_width: float = HALF_WIDTH
) -> np.ndarray:
    """``n`` boxes (x, y, heading, length, width, height) in the lanes of the road grid."""
    k = rng.choice(np.arange(-extent, extent + 1e-9, spacing), n)
    along = rng.uniform(-extent, extent, n)
    lane = rng.choice([-half_width / 2, half_width / 2], n)
    on_x_road = rng.random(n) < 0.5
    x = np.where(on_x_road, along, k + lane)
    y = np.where(on_x_road, k + lane, along)
    heading = np.where(on_x_road, 0.0, np.pi / 2) + np.where(lane > 0, np.pi, 0.0) + rng.normal(0, 0.05, n)
    size = np.stack([rng.uniform(4.0, 5.0, n), rng.uniform(1.8, 2.1, n), rng.uniform(1.4, 1.9, n)], axis=1)
    return np.column_stack([x, y, heading, size])


def scene(size: int, steps: int, vehicles: int = 400, extent: float = 300.0, seed: int = 0) -> dict:
    """The town, the rig, and per step the ego pose and the boxes in view (none within 5 m)."""
    from lapla.data.camera_rig import CameraRig, GroundMap, default_rig

    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    roads, lines = town(extent)
    ground = GroundMap(roads, lines)
    map_s = time.perf_counter() - t0
    rig = CameraRig(default_rig(size, size))
    boxes = scatter_vehicles(rng, vehicles, extent)
    xs = np.linspace(-0.5 * extent, 0.5 * extent, steps)  # the ego drives along the road y = 0
    poses = [(x, -HALF_WIDTH / 2, rng.normal(0, 0.05)) for x in xs]
    dist = [np.hypot(boxes[:, 0] - p[0], boxes[:, 1] - p[1]) for p in poses]
    return {
        "ground": ground,
        "rig": rig,
        "poses": poses,
        "boxes": [boxes[d > 5.0] for d in dist],
        "in_range": [int(np.sum((d > 5.0) & (d <= rig.max_range))) for d in dist],
        "map_s": map_s,
    }


def png_views(size: int, seed: int = 0) -> list[bytes]:
    """Four rendered, colourised PNG views of one town step (the serving benchmark's images)."""
    from lapla.data.images import encode_png

    s = scene(size, 2, seed=seed)
    labels = s["rig"].render(s["ground"], s["poses"][1], s["boxes"][1])
    return [encode_png(rgb) for rgb in s["rig"].colorize(labels)]


def run(opts: Options) -> dict:
    import cv2

    from lapla.config import read_params
    from lapla.data.images import encode_png

    cv2.setNumThreads(1)
    layout = read_params(opts.params)["extract"]["layout"]
    size = int(layout["image_width"])
    steps = 20 if opts.smoke else 300
    s = scene(size, steps)
    rig, ground = s["rig"], s["ground"]
    empty = np.zeros((0, 6))

    def timed(fn) -> list[float]:
        fn(0)  # warm-up
        out = []
        for i in range(steps):
            start = time.perf_counter()
            fn(i)
            out.append((time.perf_counter() - start) * 1e3)
        return out

    full = timed(lambda i: rig.render(ground, s["poses"][i], s["boxes"][i]))
    ground_only = timed(lambda i: rig.render(ground, s["poses"][i], empty))
    to_png = timed(lambda i: [encode_png(x) for x in rig.colorize(rig.render(ground, s["poses"][i], s["boxes"][i]))])
    return {
        "benchmark": "camera_rig",
        "smoke": opts.smoke,
        "views": len(rig.cameras),
        "size": size,
        "steps": steps,
        "ms_per_step": {
            "render": stats(full),
            "render_ground_only": stats(ground_only),
            "render_colorize_png": stats(to_png),
        },
        "vehicles_in_range_p50": float(np.median(s["in_range"])),
        "map_raster_shape": list(ground.labels.shape),
        "map_build_s": s["map_s"],
    }


if __name__ == "__main__":
    main_for(run, __doc__)
