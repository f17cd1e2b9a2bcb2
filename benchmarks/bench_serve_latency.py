"""Latency of ``drive`` through ``lapla serve`` against the in-process plan, and the gRPC share.

One synthetic rollout (random camera views of the planner's layout size as PNG, a straight 6 m/s
ego drive, a straight route) is fed twice: first in-process to a
:class:`lapla.serve.session.DriveSession` (timing ``drive`` and the ``Planner.plan`` call inside
it), then over gRPC to a real ``lapla serve`` process on loopback (:class:`ServerProcess`), timing
the client's ``drive`` round trip and reading the server's own times from the response's debug
info (the plan, and the whole servicer call). Prints p50/p99 of each and the gRPC share,
``(round trip - plan) / round trip`` per call (everything but the planner: serialisation,
transport, the servicer and the session bookkeeping), and one JSON line with the same figures.

    OMP_NUM_THREADS=1 PYTHONPATH=src python benchmarks/bench_serve_latency.py --planner models/planner --runs 100
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before torch starts its thread pool

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

T0, DT_US = 1_000_000, 500_000


def rollout(layout, steps: int, seed: int = 0):
    """Per step: (t_us, {camera: png}, pose (t, x, y, z, yaw))."""
    from lapla.data.images import encode_png

    g = np.random.default_rng(seed)
    pool = [
        encode_png(g.integers(0, 256, (layout.image_height, layout.image_width, 3), dtype=np.uint8)) for _ in range(8)
    ]
    out = []
    for k in range(steps):
        t = T0 + k * DT_US
        images = {c: pool[(k + i) % len(pool)] for i, c in enumerate(layout.cameras)}
        out.append((t, images, (t, 3.0 * k, 0.0, 0.0, 0.0)))
    return out


ROUTE = np.array([[2.0, 0.0, 0.0], [10.0, 0.0, 0.0], [30.0, 0.0, 0.0]])


def stats(ms) -> dict:
    a = np.asarray(ms, np.float64)
    return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}


def in_process(planner, steps, warmup: int) -> dict:
    from lapla.serve.session import DriveSession

    s = DriveSession("bench", planner)
    drive_ms, plan_ms = [], []
    for i, (t, images, pose) in enumerate(steps):
        for cam, png in images.items():
            s.add_image(cam, png, t - 1000, t)
        s.add_egomotion([pose], linear_velocity=(6.0, 0.0, 0.0))
        s.set_route(ROUTE, t)
        start = time.perf_counter()
        r = s.drive(t)
        elapsed = time.perf_counter() - start
        if i > warmup:
            assert r.ready, r.reason
            drive_ms.append(elapsed * 1e3)
            plan_ms.append(r.plan_s * 1e3)
    return {"drive_ms": stats(drive_ms), "plan_ms": stats(plan_ms), "candidates": len(r.candidates)}


def over_grpc(planner_path: str, layout, steps, warmup: int) -> dict:
    from lapla.serve.client import DriverClient, ServerProcess, cameras_from_layout

    with ServerProcess(planner_path, port=0, env=dict(os.environ)) as srv:
        with DriverClient(srv, timeout_s=60.0) as c:
            c.start_session("bench", cameras=cameras_from_layout(layout))
            rtt_ms, plan_ms, handler_ms, share, submit_ms = [], [], [], [], []
            for i, (t, images, pose) in enumerate(steps):
                start = time.perf_counter()
                c.submit_images("bench", images, t - 1000, t)
                c.submit_egomotion("bench", [pose], linear_velocity=(6.0, 0.0, 0.0))
                c.submit_route("bench", ROUTE, t)
                submitted = time.perf_counter() - start
                r = c.drive("bench", t, t)
                if i > warmup:
                    assert r.ready, r.reason
                    rtt_ms.append(r.latency_s * 1e3)
                    plan_ms.append(r.plan_s * 1e3)
                    handler_ms.append(r.debug["handler_s"] * 1e3)
                    share.append((r.latency_s - r.plan_s) / r.latency_s)
                    submit_ms.append(submitted * 1e3)
            c.close_session("bench")
    overhead = np.asarray(rtt_ms) - np.asarray(plan_ms)
    servicer = np.asarray(handler_ms) - np.asarray(plan_ms)
    transport = np.asarray(rtt_ms) - np.asarray(handler_ms)
    return {
        "drive_rtt_ms": stats(rtt_ms),
        "server_plan_ms": stats(plan_ms),
        "overhead_ms": stats(overhead),
        "servicer_ms": stats(servicer),
        "transport_ms": stats(transport),
        "grpc_share": stats(share),
        "submit_step_ms": stats(submit_ms),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", required=True, help="a planner directory")
    parser.add_argument("--runs", type=int, default=100, help="timed drive calls (each side)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed drive calls first")
    args = parser.parse_args()

    from lapla.vla.planner import Planner

    planner = Planner.load(args.planner)
    steps = rollout(planner.layout, args.runs + args.warmup + 2)
    local = in_process(planner, steps, args.warmup)
    remote = over_grpc(args.planner, planner.layout, steps, args.warmup)
    lay = planner.layout
    print(
        f"planner {args.planner} ({planner.params.variant}, {local['candidates']} candidates, "
        f"{len(lay.cameras)} cameras x {lay.history_frames + 1} frames of {lay.image_width}x{lay.image_height}), "
        f"{args.runs} drive calls after {args.warmup} warm-up, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}"
    )
    print(f"{'':<34} {'p50':>8} {'p99':>8}  (ms)")
    rows = [
        ("in-process DriveSession.drive", local["drive_ms"]),
        ("in-process Planner.plan", local["plan_ms"]),
        ("gRPC drive round trip", remote["drive_rtt_ms"]),
        ("server-side Planner.plan", remote["server_plan_ms"]),
        ("gRPC overhead (round trip - plan)", remote["overhead_ms"]),
        ("  servicer + session (excl. plan)", remote["servicer_ms"]),
        ("  transport + (de)serialisation", remote["transport_ms"]),
        ("submit images+pose+route per step", remote["submit_step_ms"]),
    ]
    for name, s in rows:
        print(f"{name:<34} {s['p50']:8.2f} {s['p99']:8.2f}")
    print(
        f"gRPC share of the drive round trip: p50 {remote['grpc_share']['p50']:.1%}, "
        f"p99 {remote['grpc_share']['p99']:.1%}"
    )
    print(
        json.dumps(
            {
                "benchmark": "serve_latency",
                "planner": args.planner,
                "variant": planner.params.variant,
                "runs": args.runs,
                "warmup": args.warmup,
                "in_process": local,
                "grpc": remote,
            },
            sort_keys=True,
        )
    )


if __name__ == "__main__":
    main()
