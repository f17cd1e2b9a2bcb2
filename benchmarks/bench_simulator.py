"""The embedded simulator: MetaDrive steps/s, the camera rig on a real MetaDrive map, and the
closed-loop wall time (item 6; the rig on a synthetic town is bench_camera_rig.py).

* MetaDrive 0.4.3, no-render, the ``extract.metadrive`` settings (IDM ego among IDM traffic, 10 Hz
  steps of 5 x 0.02 s physics): one map reset, then repeated chunks of steps; steps/s = chunk /
  time, the median over chunks (each step is a simulator step: 0.1 s of simulated time).
* Per step on that map, the four views of the rig at the layout's size: traffic boxes read,
  ``render``, ``colorize`` and PNG (what the closed loop sends to the planner at a replanning step).
* Closed loop: the wall time of the recorded ``eval_closed`` runs, per row summed over its shards'
  ``timing.json`` (``make bench`` does not drive the 60 scenarios itself: ``dvc repro`` does).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_simulator.py [--smoke]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Options, log, main_for, stats  # noqa: E402


def metadrive(opts: Options) -> dict:
    from lapla.config import read_params, validate_section
    from lapla.data.camera_rig import CameraRig
    from lapla.data.extract import camera_specs
    from lapla.data.images import encode_png
    from lapla.data.sources.metadrive import AGENT_RANGE, ground_map, make_env, traffic_boxes

    extract = validate_section("extract", read_params(opts.params)["extract"])
    md = extract.metadrive
    chunk, chunks = (10, 2) if opts.smoke else (50, 6)
    if opts.smoke:
        md = md.model_copy(update={"map_blocks": 2})
    rig = CameraRig(camera_specs(extract))
    env = make_env(md, num_scenarios=1)
    try:
        start = time.perf_counter()
        env.reset(seed=md.start_seed)
        reset_s = time.perf_counter() - start
        start = time.perf_counter()
        ground, _ = ground_map(env, md.lane_line_width)
        map_s = time.perf_counter() - start
        env.step([0.0, 0.0])  # warm-up step
        rates = []
        for _ in range(chunks):
            start = time.perf_counter()
            for _ in range(chunk):
                _, _, terminated, truncated, _ = env.step([0.0, 0.0])
                if terminated or truncated:
                    env.reset(seed=md.start_seed)
            rates.append(chunk / (time.perf_counter() - start))
        render_ms, png_ms, vehicles = [], [], []
        for i in range(chunk + 1):
            env.step([0.0, 0.0])
            t0 = time.perf_counter()
            ego = env.agent
            x, y = ego.position
            boxes = traffic_boxes(env)
            boxes = boxes[np.hypot(boxes[:, 0] - x, boxes[:, 1] - y) < AGENT_RANGE]
            labels = rig.render(ground, (x, y, ego.heading_theta), boxes[:, [0, 1, 2, 3, 4, 8]])
            t1 = time.perf_counter()
            [encode_png(rgb) for rgb in rig.colorize(labels)]
            t2 = time.perf_counter()
            if i:  # the first is a warm-up
                render_ms.append((t1 - t0) * 1e3)
                png_ms.append((t2 - t0) * 1e3)
                vehicles.append(len(boxes))
    finally:
        env.close()
    return {
        "map_blocks": md.map_blocks,
        "traffic_density": md.traffic_density,
        "chunk_steps": chunk,
        "chunks": chunks,
        "reset_s": reset_s,
        "ground_map_s": map_s,
        "steps_per_s": stats(rates),
        "sim_seconds_per_wall_second": float(np.median(rates)) * 0.1,
        "rig_on_map_ms": {"render": stats(render_ms), "render_colorize_png": stats(png_ms)},
        "views": len(rig.cameras),
        "size": [extract.layout.image_width, extract.layout.image_height],
        "vehicles_in_range_p50": float(np.median(vehicles)) if vehicles else 0.0,
    }


def closed_loop(repo: Path, params_file: str) -> dict:
    """The recorded closed-loop runs: per row (a planner, or the IDM expert), the shards'
    ``timing.json`` of the ``eval_closed`` matrix: scenarios driven, the wall time summed over the
    shards (they run one after the other under ``dvc repro``), and where it went (simulator
    physics, rendering, planner calls over gRPC, the planner itself), with the latest shard's date."""
    import datetime as dt

    from lapla.config import read_params

    section = read_params(params_file).get("eval_closed")
    if not section:
        return {"recorded": False, "reason": "params.yaml has no eval_closed section"}
    root = repo / section.get("output", "reports/eval_closed") / "shards"
    files = sorted(root.glob("*/timing.json")) if root.is_dir() else []
    if not files:
        return {
            "recorded": False,
            "reason": f"no eval_closed shard has run yet (no {root.relative_to(repo)}/*/timing.json)",
        }
    rows: dict[str, dict] = {}
    for path in files:
        try:
            t = json.loads(path.read_text())
        except ValueError:
            continue
        r = rows.setdefault(
            t["row"],
            {
                "shards": 0,
                "scenarios": 0,
                "wall_s": 0.0,
                "sim_s": 0.0,
                "render_s": 0.0,
                "replan_s": 0.0,
                "plan_s": 0.0,
                "server_start_s": 0.0,
                "drives": 0,
                "ended": "",
            },
        )
        r["shards"] += 1
        r["scenarios"] += len(t.get("scenarios", []))
        for key in ("wall_s", "sim_s", "render_s", "server_start_s"):
            r[key] += float(t.get(key) or 0.0)
        r["replan_s"] += float(sum(t.get("replan_s", [])))
        r["plan_s"] += float(sum(t.get("plan_s", [])))
        r["drives"] += len(t.get("drive_s", []))
        ended = dt.datetime.fromtimestamp(path.stat().st_mtime, dt.timezone.utc).isoformat(timespec="seconds")
        r["ended"] = max(r["ended"], ended)
    expected = int(section.get("shards", 1))
    for r in rows.values():
        r["complete"] = r["shards"] == expected
        r["other_s"] = r["wall_s"] - r["sim_s"] - r["render_s"] - r["replan_s"] - r["server_start_s"]
    return {"recorded": True, "shards_expected": expected, "rows": rows}


def run(opts: Options) -> dict:
    log("simulator: MetaDrive")
    return {
        "benchmark": "simulator",
        "smoke": opts.smoke,
        "metadrive": metadrive(opts),
        "closed_loop": closed_loop(Path(opts.repo), opts.params),
    }


if __name__ == "__main__":
    main_for(run, __doc__)
