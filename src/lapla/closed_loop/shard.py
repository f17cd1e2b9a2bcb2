"""One shard of one row: its scenarios driven through a real ``lapla serve`` process (or by the
IDM expert), written as ``<shard dir>/scenarios.csv`` and ``timing.json``, and the rollout GIFs of
its ``gif_scenarios`` as ``<gif dir>/<scenario>.gif``.

A row's planner server is started once per shard and worker process (``ServerProcess``: a child
process on 127.0.0.1, an OS-chosen port, ready when its health check answers SERVING) and every
scenario is one session on it.
"""

from __future__ import annotations

import csv
import importlib
import json
import threading
import time
from pathlib import Path

from tqdm import tqdm

from lapla.closed_loop import metrics
from lapla.closed_loop import scenarios as scenario_file
from lapla.closed_loop.runtime import SIM_DT, PlannerLink, RuntimeSettings, camera_map_arg, planner_layout, run_scenario
from lapla.config.eval_closed import EXPERT

COLUMNS = (  # scenarios.csv: the scenario, its metrics (lapla.closed_loop.metrics.METRICS), the run
    *("planner", "scenario", "map", "map_seed", "traffic_density", "duration_s", "route_m"),
    *metrics.COLUMNS,
    *("ended", "handover_t", "drives", "planner_fps", "wall_s"),
)


def settings_from(params, scenario_set) -> RuntimeSettings:
    return RuntimeSettings(
        warmup_s=scenario_set.warmup_s, replan_hz=params.replan_hz, gains=params.controller, gif_every=params.gif_every
    )


def run_shard(params, row: str, shard: int, out_dir: str | Path, gif_dir: str | Path, progress: bool = True) -> dict:
    """Drive shard ``shard`` of row ``row`` (a key of ``params.planners`` or ``expert``), write its
    files into ``out_dir`` and its GIFs into ``gif_dir``; returns the timing facts.

    With ``params.workers`` > 1 the shard's scenarios are split over that many processes (scenario
    i of the shard in process i mod W), each with its own MetaDrive env and planner server; every
    scenario makes its own env, so its row does not depend on W. The rows and per-drive timings
    are merged in the shard's scenario order."""
    if row != EXPERT and row not in params.planners:
        raise ValueError(f"unknown row {row!r}: eval_closed.planners has {sorted(params.planners)} (plus {EXPERT!r})")
    if not 0 <= shard < params.shards:
        raise ValueError(f"shard {shard} is not in [0, eval_closed.shards = {params.shards})")
    scenario_set = scenario_file.load(params.scenarios)
    todo = [s.id for s in scenario_set.shard(shard, params.shards)]
    n = max(1, min(params.workers, len(todo)))
    start = time.perf_counter()
    if n == 1:
        parts = [drive_part(params, row, todo, str(gif_dir), progress, 0)]
    else:
        parts = run_in_processes(
            drive_part,
            [(params, row, todo[w::n], str(gif_dir), progress, w) for w in range(n)],
            initializer=_worker_init,
        )
    done = {sid: (r, t) for part in parts for sid, r, t in part["scenarios"]}
    rows = [done[sid][0] for sid in todo]
    timing = {
        "row": row,
        "shard": shard,
        "scenarios": todo,
        "workers": n,
        "scenario_file_version": scenario_set.version,
        "planner": parts[0]["planner"],
        "planner_digest": parts[0]["planner_digest"],
    }
    for key in ("drive_s", "plan_s", "replan_s"):
        timing[key] = [v for sid in todo for v in done[sid][1][key]]
    for key in ("render_s", "sim_s", "score_s", "reset_s", "env_s"):
        timing[key] = sum(done[sid][1][key] for sid in todo)
    if row != EXPERT:  # the servers start side by side: the shard waited for the slowest
        timing["server_start_s"] = max(part["server_start_s"] for part in parts)
    timing["wall_s"] = time.perf_counter() - start
    out = Path(out_dir)
    write_rows(rows, out / "scenarios.csv")
    (out / "timing.json").write_text(json.dumps(timing, indent=1))
    return timing


def run_in_processes(fn, calls: list[tuple], processes: int | None = None, initializer=None) -> list:
    """``[fn(*args) for args in calls]`` on ``processes`` spawned processes (one per call by default),
    results in the calls' order.

    Not ``multiprocessing.Pool``: there a worker that dies (a simulator crash) leaves the caller
    waiting for its result forever; here it raises ``BrokenProcessPool``. On any exception,
    including SIGTERM's SystemExit and Ctrl-C, the workers are terminated (each unwinds through
    its SIGTERM handler, stopping its planner server) instead of being waited for."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(processes or len(calls), mp_context=mp.get_context("spawn"), initializer=initializer)
    try:
        results = list(pool.map(fn, *zip(*calls)))
    except BaseException:
        for proc in list(pool._processes.values()):  # no public terminate before Python 3.14
            proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return results


def _worker_init() -> None:
    import os
    import signal
    import sys

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # a stopped stage terminates the pool: unwind, so that this worker's planner server is stopped too
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))


def settle_heap() -> None:
    """Move every object alive now (the imported modules: MetaDrive, torch, gRPC) out of the
    garbage collector's reach. MetaDrive's ``env.close`` runs ``gc.collect()`` twice, and over an
    unfrozen heap of ~350 k objects that took 0.5 s per scenario, as long as its reset; frozen, it
    scans only what the scenarios made since. The frozen objects are never collected (they live as
    long as the worker anyway); the rollouts do not depend on when garbage is collected (the same
    rows with and without)."""
    import gc

    importlib.import_module("metadrive.envs")
    gc.collect()
    gc.freeze()


def drive_part(params, row: str, scenario_ids: list[str], gif_dir: str, progress: bool, position: int) -> dict:
    """Drive ``scenario_ids`` (in order) with row ``row`` in this process: its own planner server
    for a planner row. Returns {"scenarios": [(id, row dict, timing dict)], "planner",
    "planner_digest", "server_start_s"}."""
    import dataclasses

    from lapla.closed_loop.gif import write_gif

    scenario_set = scenario_file.load(params.scenarios)
    by_id = {s.id: s for s in scenario_set.scenarios}
    settings = settings_from(params, scenario_set)
    out = {"scenarios": [], "planner": None, "planner_digest": None, "server_start_s": 0.0}

    def drive_all(link):
        settle_heap()
        bar = tqdm(
            [by_id[i] for i in scenario_ids],
            desc=f"eval_closed {row} [{position}]",
            unit="scenario",
            disable=not progress,
            position=position,
        )
        for scn in bar:
            t0 = time.perf_counter()
            run_settings = dataclasses.replace(settings, gif=scn.id in params.gif_scenarios)
            r = run_scenario(scn, run_settings, link, session_id=f"{row}-{scn.id}")
            wall = time.perf_counter() - t0
            fps = len(r.timing["replan_s"]) / sum(r.timing["replan_s"]) if r.timing["replan_s"] else None
            out["scenarios"].append(
                (
                    scn.id,
                    {
                        "planner": row,
                        "scenario": scn.id,
                        "map": scn.map,
                        "map_seed": scn.map_seed,
                        "traffic_density": scn.traffic_density,
                        "duration_s": scn.duration_s,
                        **r.summary,
                        "planner_fps": fps,
                        "wall_s": wall,
                    },
                    r.timing,
                )
            )
            if r.frames:
                write_gif(r.frames, Path(gif_dir) / f"{scn.id}.gif", SIM_DT * settings.gif_every)
            s = r.summary
            bar.set_postfix_str(
                f"{scn.id}: RC {s['route_completion']:.0f}% FC {int(s['fault_collision'])} OR {int(s['offroad'])}"
            )

    if row == EXPERT:
        drive_all(None)
        return out
    from lapla.eval.baseline_planner import resolve  # a VLA planner or a baseline artifact
    from lapla.serve.client import DriverClient, ServerProcess
    from lapla.vla.planner import artifact_digest

    planner_dir = resolve(params.planners[row])
    out["planner"], out["planner_digest"] = str(params.planners[row]), artifact_digest(planner_dir)
    t0 = time.perf_counter()
    # the server takes ~10 s to come up (torch, the planner): import MetaDrive (~4 s) meanwhile
    warm = threading.Thread(target=importlib.import_module, args=("metadrive.envs",), daemon=True)
    warm.start()
    server = ServerProcess(
        planner_dir,
        host="127.0.0.1",
        port=0,  # under the harness's camera ids
        extra_args=["--camera-map", camera_map_arg(planner_layout(planner_dir))],
    )
    try:  # not `with`: an interrupt while the server starts up must stop it too
        server.start()
        warm.join()
        out["server_start_s"] = time.perf_counter() - t0
        with DriverClient(server, timeout_s=params.server_timeout_s) as client:
            drive_all(PlannerLink(client, planner_dir))
    finally:
        server.__exit__(None, None, None)  # stop it (SIGTERM, then SIGKILL) and remove its stderr file
    return out


def write_rows(rows: list[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})


def read_rows(path: Path) -> list[dict]:
    """Rows of a scenarios.csv with their types back (bools, floats, None for empty cells)."""
    bools = {m.name for m in metrics.METRICS if m.kind is bool}
    text = {"planner", "scenario", "map", "ended"} | {m.name for m in metrics.METRICS if m.kind is str}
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
