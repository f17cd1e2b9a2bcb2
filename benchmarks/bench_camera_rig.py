"""Time :class:`lapla.data.camera_rig.CameraRig` on a synthetic town, on one core.

A grid of two-lane roads (7 m wide, every 60 m, with edge and centre lines) over a square town,
vehicles scattered on the roads, the ego on a road; the default four-camera rig. Prints the median
milliseconds per frame (all four views), the ground-only part, the number of vehicles within
``max_range``, and one JSON line with the same figures.

    OMP_NUM_THREADS=1 PYTHONPATH=src python benchmarks/bench_camera_rig.py --repeats 300 --size 128
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy starts its thread pool

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from lapla.data.camera_rig import CameraRig, GroundMap, default_rig  # noqa: E402


def town(extent: float, spacing: float, half_width: float):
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


def scatter_vehicles(rng: np.random.Generator, n: int, extent: float, spacing: float, half_width: float) -> np.ndarray:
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=300, help="frames to time")
    parser.add_argument("--size", type=int, default=128, help="image width and height in pixels")
    parser.add_argument("--vehicles", type=int, default=400, help="vehicles in the whole town")
    parser.add_argument("--extent", type=float, default=300.0, help="half side of the town, metres")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cv2.setNumThreads(1)

    spacing, half_width = 60.0, 3.5
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    roads, lines = town(args.extent, spacing, half_width)
    ground = GroundMap(roads, lines)
    map_s = time.perf_counter() - t0
    rig = CameraRig(default_rig(args.size, args.size))
    boxes = scatter_vehicles(rng, args.vehicles, args.extent, spacing, half_width)

    # The ego drives along the road y = 0 through the town; one pose per timed frame.
    xs = np.linspace(-0.5 * args.extent, 0.5 * args.extent, args.repeats)
    poses = [(x, -half_width / 2, rng.normal(0, 0.05)) for x in xs]
    # Other vehicles never occupy the ego's own space: drop those within 5 m of it.
    distances = [np.hypot(boxes[:, 0] - p[0], boxes[:, 1] - p[1]) for p in poses]
    frame_boxes = [boxes[d > 5.0] for d in distances]
    in_range = [int(np.sum((d > 5.0) & (d <= rig.max_range))) for d in distances]
    no_boxes = [np.zeros((0, 6))] * len(poses)

    def time_frames(boxes_per_frame: list[np.ndarray]) -> np.ndarray:
        """Milliseconds per rendered frame (all views), after one warm-up frame."""
        rig.render(ground, poses[0], boxes_per_frame[0])
        times = []
        for pose, frame in zip(poses, boxes_per_frame):
            start = time.perf_counter()
            rig.render(ground, pose, frame)
            times.append(time.perf_counter() - start)
        return np.array(times) * 1e3

    total = time_frames(frame_boxes)
    ground_only = time_frames(no_boxes)
    result = {
        "views": len(rig.cameras),
        "size": args.size,
        "repeats": args.repeats,
        "median_ms": round(float(np.median(total)), 3),
        "p90_ms": round(float(np.percentile(total, 90)), 3),
        "ground_only_median_ms": round(float(np.median(ground_only)), 3),
        "vehicles_in_range_median": float(np.median(in_range)),
        "map_raster_shape": list(ground.labels.shape),
        "map_build_s": round(map_s, 3),
    }
    print(f"{len(rig.cameras)} views of {args.size}x{args.size}: median {result['median_ms']:.3f} ms/frame "
          f"(p90 {result['p90_ms']:.3f}; ground only {result['ground_only_median_ms']:.3f}), "
          f"median {result['vehicles_in_range_median']:.0f} vehicles within {rig.max_range:.0f} m")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
