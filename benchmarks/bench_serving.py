"""Serving overhead: one replanning step over gRPC on loopback vs the in-process ``plan`` call,
with four camera images per step (item 3).

The tiny default LaPla planner (N = ``vla.candidates``, exported as the pipeline's artifact is) is
served by a real ``lapla serve`` child process (:class:`lapla.serve.client.ServerProcess`, with
the same torch threads); the same artifact is loaded in this process. Each step advances the
clock by dt = 0.5 s and is done three ways, round-robin after a warm-up:

* ``plan``: ``Planner.plan`` on the observation (the 8 PNG views of frames t - 0.5 s and t,
  the ego history, the command): the in-process reference;
* ``session_step``: the gRPC-free :class:`lapla.serve.session.DriveSession` (4 ``add_image``,
  ``add_egomotion``, ``set_route``, ``drive``): the server's logic without the transport;
* ``grpc_step``: :class:`lapla.serve.client.DriverClient` (4 ``submit_image`` RPCs,
  ``submit_egomotion``, ``submit_route``, ``drive``): what a simulator pays per step (``--smoke``
  serves from a gRPC server in this process instead of a child, to skip its start-up).

The views are the camera rig's PNGs of a synthetic town (as the closed loop sends them). The
overhead is taken per step: the gRPC step minus the planner call inside it (the server's
``plan_s``: everything a simulator pays beyond the planner itself; the planner in the server
process may run slower or faster than in this one on a busy machine, which is not serving
overhead), its p50; also p50(grpc_step) - p50(plan). Per gRPC call it is split into the six submit
RPCs, the drive RPC's transport (round trip minus the servicer's own time, ``handler_s``) and the
servicer + session work around the planner (``handler_s`` minus the planner's ``plan_s``).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_serving.py [--smoke]
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_camera_rig import png_views  # noqa: E402
from bench_planner_latency import export_planners, settings  # noqa: E402
from common import Options, log, main_for, stats  # noqa: E402

DT_US = 500_000
T0_US = 1_000_000_000
SPEED = 5.0
ROUTE = np.array([[d, 0.0, 0.0] for d in range(10, 101, 10)], np.float64)  # straight ahead, rig frame


def run(opts: Options) -> dict:
    import torch

    from lapla.serve.client import DriverClient
    from lapla.serve.session import DriveSession, cameras_from_layout

    runs, warmup = (4, 5) if opts.smoke else (40, 6)  # warm-up >= 5 steps: 2 s of egomotion history
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory(prefix="bench_serving_", dir=opts.workdir) as d:
        name = f"lapla_n{settings(opts.params, smoke=opts.smoke)[2].candidates}"
        built = export_planners(Path(d), opts.params, opts.smoke, names=[name])
        planner, layout = built["planners"][name], built["layout"]
        cams = cameras_from_layout(layout)
        views = png_views(layout.image_width)
        assert len(views) == len(layout.cameras)
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MLFLOW_DISABLE_TELEMETRY": "true"}
        log(f"serving: starting lapla serve on {name}" + (" (in-process: smoke)" if opts.smoke else ""))
        t0 = time.perf_counter()
        with served(built["dirs"][name], planner, env, in_process=opts.smoke) as target:
            start_s = time.perf_counter() - t0
            with DriverClient(target, timeout_s=60.0) as client:
                client.start_session("bench", random_seed=0, scene_id="bench", cameras=cams)
                local = DriveSession("bench-local", planner, cams)
                result = steps(planner, local, client, layout, views, runs, warmup)
                client.close_session("bench")
    p, pc = result["ms"], result["per_call_ms"]
    result.update(
        {
            "benchmark": "serving",
            "smoke": opts.smoke,
            "planner": name,
            "threads": threads,
            "images_per_step": len(views),
            "image_bytes": [len(v) for v in views],
            "server_start_s": start_s,
            "server": "in-process (smoke)" if opts.smoke else "lapla serve child process",
            "overhead_ms": {
                "grpc_step_minus_plan_p50": p["grpc_step"]["p50"] - p["plan"]["p50"],
                "grpc_step_minus_server_plan_p50": pc["grpc_step_minus_server_plan"]["p50"],
                "session_step_minus_plan_p50": pc["session_step_minus_plan"]["p50"],
                "drive_rpc_minus_server_plan_p50": pc["drive_rpc_minus_server_plan"]["p50"],
            },
        }
    )
    return result


@contextlib.contextmanager
def served(planner_dir: Path, planner, env: dict, in_process: bool):
    """The address of a running driver service: a ``lapla serve`` child process, or (smoke: no
    child start-up, which costs tens of seconds) the same gRPC server in this process."""
    from lapla.serve.client import ServerProcess
    from lapla.serve.server import serve, stop

    if not in_process:
        with ServerProcess(planner_dir, port=0, env=env) as server:
            yield server.target
        return
    server, port = serve(planner, "127.0.0.1", 0)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        stop(server, 1.0)


def steps(planner, local, client, layout, views, runs: int, warmup: int) -> dict:
    """Round-robin steps of the three paths; milliseconds per path, and per gRPC call the drive
    round trip and the server's planner time."""
    cams = list(layout.cameras)
    hist = np.zeros((layout.history_steps + 1, 3), np.float32)
    hist[:, 0] = np.arange(-layout.history_steps, 1) * SPEED * layout.dt
    obs = {"images": views * (layout.history_frames + 1), "ego_history": hist, "command": "straight", "speed": SPEED}
    times = {"plan": [], "session_step": [], "grpc_step": []}
    per_call = {
        "drive_rpc": [],
        "server_plan": [],
        "drive_rpc_minus_server_plan": [],
        "servicer_minus_plan": [],
        "transport": [],
        "submits": [],
        "session_plan": [],
        "grpc_step_minus_server_plan": [],
        "session_step_minus_plan": [],
    }
    for i in range(warmup + runs):
        t = T0_US + i * DT_US
        pose = [(t, SPEED * (t - T0_US) / 1e6, 0.0, 0.0, 0.0)]
        keep = i >= warmup

        start = time.perf_counter()
        planner.plan(obs)
        elapsed = {"plan": time.perf_counter() - start}

        start = time.perf_counter()
        for cam, im in zip(cams, views):
            local.add_image(cam, im, t - 5_000, t)
        local.add_egomotion(pose, linear_velocity=(SPEED, 0.0, 0.0))
        local.set_route(ROUTE, t)
        res = local.drive(t)
        elapsed["session_step"] = time.perf_counter() - start
        session_plan = res.plan_s

        start = time.perf_counter()
        client.submit_images("bench", dict(zip(cams, views)), frame_start_us=t - 5_000, frame_end_us=t)
        client.submit_egomotion("bench", pose, linear_velocity=(SPEED, 0.0, 0.0))
        client.submit_route("bench", ROUTE, t)
        submitted = time.perf_counter() - start
        r = client.drive("bench", time_now_us=t, time_query_us=t)
        elapsed["grpc_step"] = time.perf_counter() - start

        ready = i >= layout.history_frames  # frames at t and t - 0.5 s exist from the second step on
        if ready and not (r.ready and res.ready):
            raise RuntimeError(f"step {i}: not ready (gRPC: {r.reason!r}; session: {res.reason!r})")
        if keep:
            for k, v in elapsed.items():
                times[k].append(v * 1e3)
            per_call["drive_rpc"].append(r.latency_s * 1e3)
            per_call["server_plan"].append(r.plan_s * 1e3)
            per_call["drive_rpc_minus_server_plan"].append((r.latency_s - r.plan_s) * 1e3)
            handler = float(r.debug.get("handler_s", r.plan_s))  # the servicer's own time, planner included
            per_call["servicer_minus_plan"].append((handler - r.plan_s) * 1e3)
            per_call["transport"].append((r.latency_s - handler) * 1e3)
            per_call["submits"].append(submitted * 1e3)
            per_call["grpc_step_minus_server_plan"].append((elapsed["grpc_step"] - r.plan_s) * 1e3)
            per_call["session_step_minus_plan"].append((elapsed["session_step"] - session_plan) * 1e3)
            per_call["session_plan"].append(session_plan * 1e3)
    return {
        "runs": runs,
        "warmup": warmup,
        "ms": {k: stats(v) for k, v in times.items()},
        "per_call_ms": {k: stats(v) for k, v in per_call.items()},
    }


if __name__ == "__main__":
    main_for(run, __doc__)
