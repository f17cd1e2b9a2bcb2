"""One shard of one row: its scenarios driven through a real ``lapla serve`` process (or by the
IDM expert), written as ``<shard dir>/scenarios.csv`` and ``timing.json``, and the rollout GIFs of
its ``gif_scenarios`` as ``<gif dir>/<scenario>.gif``.

A row's planner server is started once per shard (``ServerProcess``: a child process on
127.0.0.1, an OS-chosen port, ready when its health check answers SERVING) and every scenario is
one session on it.
"""

from __future__ import annotations

import csv
import importlib
import json
import threading
import time
from pathlib import Path

from tqdm import tqdm

from lapla.closed_loop import scenarios as scenario_file
from lapla.closed_loop.runtime import SIM_DT, PlannerLink, RuntimeSettings, camera_map_arg, planner_layout, run_scenario
from lapla.config.eval_closed import EXPERT

COLUMNS = ("planner", "scenario", "map", "map_seed", "traffic_density", "duration_s", "route_m", "success",
           "fault_collision", "contact", "fault_collision_t", "rear_ended", "offroad", "offroad_t", "progress_m",
           "route_completion", "finished", "jerk", "jerk_max", "lateral_acceleration", "lateral_acceleration_max",
           "mean_speed", "ended", "handover_t", "drives", "planner_fps", "wall_s")


def settings_from(params, scenario_set) -> RuntimeSettings:
    return RuntimeSettings(warmup_s=scenario_set.warmup_s, replan_hz=params.replan_hz,
                           gains=params.controller, gif_every=params.gif_every)


def run_shard(params, row: str, shard: int, out_dir: str | Path, gif_dir: str | Path, progress: bool = True) -> dict:
    """Drive shard ``shard`` of row ``row`` (a key of ``params.planners`` or ``expert``), write its
    files into ``out_dir`` and its GIFs into ``gif_dir``; returns the timing facts."""
    import dataclasses

    from lapla.closed_loop.gif import write_gif

    if row != EXPERT and row not in params.planners:
        raise ValueError(f"unknown row {row!r}: eval_closed.planners has {sorted(params.planners)} (plus {EXPERT!r})")
    if not 0 <= shard < params.shards:
        raise ValueError(f"shard {shard} is not in [0, eval_closed.shards = {params.shards})")
    scenario_set = scenario_file.load(params.scenarios)
    todo = scenario_set.shard(shard, params.shards)
    settings = settings_from(params, scenario_set)
    out = Path(out_dir)
    rows, timing = [], {"row": row, "shard": shard, "scenarios": [s.id for s in todo], "drive_s": [], "plan_s": [],
                        "replan_s": [], "render_s": 0.0, "sim_s": 0.0, "score_s": 0.0, "reset_s": 0.0, "env_s": 0.0,
                        "scenario_file_version": scenario_set.version, "planner": None, "planner_digest": None}
    start = time.perf_counter()

    def drive_all(link):
        bar = tqdm(todo, desc=f"eval_closed {row} shard {shard}", unit="scenario", disable=not progress)
        for scn in bar:
            t0 = time.perf_counter()
            run_settings = dataclasses.replace(settings, gif=scn.id in params.gif_scenarios)
            r = run_scenario(scn, run_settings, link, session_id=f"{row}-{scn.id}")
            wall = time.perf_counter() - t0
            for key in ("drive_s", "plan_s", "replan_s"):
                timing[key].extend(r.timing[key])
            for key in ("render_s", "sim_s", "score_s", "reset_s", "env_s"):
                timing[key] += r.timing[key]
            fps = len(r.timing["replan_s"]) / sum(r.timing["replan_s"]) if r.timing["replan_s"] else None
            rows.append({"planner": row, "scenario": scn.id, "map": scn.map, "map_seed": scn.map_seed,
                         "traffic_density": scn.traffic_density, "duration_s": scn.duration_s, **r.summary,
                         "planner_fps": fps, "wall_s": wall})
            if r.frames:
                write_gif(r.frames, Path(gif_dir) / f"{scn.id}.gif", SIM_DT * settings.gif_every)
            s = r.summary
            bar.set_postfix_str(f"{scn.id}: RC {s['route_completion']:.0f}% FC {int(s['fault_collision'])} "
                                f"OR {int(s['offroad'])}")

    if row == EXPERT:
        drive_all(None)
    else:
        from lapla.serve.client import DriverClient, ServerProcess
        from lapla.eval.baseline_planner import resolve  # a VLA planner or a baseline artifact
        from lapla.vla.planner import artifact_digest

        planner_dir = resolve(params.planners[row])
        timing["planner"], timing["planner_digest"] = str(params.planners[row]), artifact_digest(planner_dir)
        t0 = time.perf_counter()
        # the server takes ~10 s to come up (torch, the planner): import MetaDrive (~4 s) meanwhile
        warm = threading.Thread(target=importlib.import_module, args=("metadrive.envs",), daemon=True)
        warm.start()
        server = ServerProcess(planner_dir, host="127.0.0.1", port=0,  # under the harness's camera ids
                               extra_args=["--camera-map", camera_map_arg(planner_layout(planner_dir))])
        try:  # not `with`: an interrupt while the server starts up must stop it too
            server.start()
            warm.join()
            timing["server_start_s"] = time.perf_counter() - t0
            with DriverClient(server, timeout_s=params.server_timeout_s) as client:
                drive_all(PlannerLink(client, planner_dir))
        finally:
            server.__exit__(None, None, None)  # stop it (SIGTERM, then SIGKILL) and remove its stderr file
    timing["wall_s"] = time.perf_counter() - start
    write_rows(rows, out / "scenarios.csv")
    (out / "timing.json").write_text(json.dumps(timing, indent=1))
    return timing


def write_rows(rows: list[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})


def read_rows(path: Path) -> list[dict]:
    """Rows of a scenarios.csv with their types back (bools, floats, None for empty cells)."""
    bools = {"success", "fault_collision", "rear_ended", "offroad", "finished"}
    text = {"planner", "scenario", "map", "contact", "ended"}
    out = []
    with open(path, newline="") as f:
        for raw in csv.DictReader(f):
            row = {}
            for k, v in raw.items():
                if v == "":
                    row[k] = None
                elif k in bools:
                    row[k] = v == "True"
                elif k in text:
                    row[k] = v
                else:
                    row[k] = float(v)
            out.append(row)
    return out
