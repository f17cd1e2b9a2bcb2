"""Score planners closed-loop on any scenario file, outside the DVC graph: ``lapla eval closed``.

For tuning on scenarios generated from other seeds (``python -m lapla.closed_loop.scenarios
--write FILE --start-seed S``), never on the evaluation set ``closed_loop_v1``. Each planner (a
path, a baseline artifact, or ``expert``) drives every scenario of the file through the same code as
the ``eval_closed`` stage (a real ``lapla serve`` per shard, the controller of ``eval_closed``'s
params); ``workers`` shards run at once, one process each. Writes ``<output>/<row>/scenarios.csv``
and ``<output>/summary.json`` (the aggregate per row, and per row the scenario ids it failed); with
``gifs`` (scenario ids), each row's rollout GIFs of them as ``<output>/<row>/gifs/<scenario>.gif``.
"""

from __future__ import annotations

import json
from pathlib import Path

from lapla.config.eval_closed import EXPERT


def _shard(args) -> tuple[list[dict], dict]:
    params, row, shard, out, gif_dir = args
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from lapla.closed_loop.shard import read_rows, run_shard

    d = Path(out) / f"{row}-{shard}"
    timing = run_shard(params, row, shard, d, gif_dir, progress=False)
    return read_rows(d / "scenarios.csv"), timing


def unknown_scenarios(scenarios: str, ids: list[str]) -> list[str]:
    """Those of ``ids`` that the scenario file does not hold."""
    from lapla.closed_loop.scenarios import load

    known = {s.id for s in load(scenarios).scenarios}
    return [i for i in ids if i not in known]


def score(
    params, planners: dict[str, str], scenarios: str, output: str, workers: int = 2, gifs: list[str] = ()
) -> dict:
    """{row: aggregate} of every planner row on ``scenarios`` (see the module docstring)."""
    from lapla.closed_loop import metrics
    from lapla.closed_loop.shard import run_in_processes, write_rows

    missing = unknown_scenarios(scenarios, list(gifs))
    if missing:
        raise ValueError(f"{scenarios} holds no scenario {', '.join(missing)} (asked for a GIF)")
    rows = {k: v for k, v in planners.items() if k != EXPERT}
    run_params = params.model_copy(
        update={
            "scenarios": str(scenarios),
            "planners": rows,
            "shards": workers,
            "workers": 1,
            "gif_scenarios": list(gifs),
        }
    )  # the pool below is the parallelism
    out = Path(output)
    jobs = [(run_params, row, s, out / "shards", out / row / "gifs") for row in planners for s in range(workers)]
    results = run_in_processes(_shard, [(job,) for job in jobs], processes=workers)
    summary = {"scenarios": str(scenarios), "rows": {}}
    for row in planners:
        mine = [r for (job, r) in zip(jobs, results) if job[1] == row]
        scen = sorted((x for rs, _ in mine for x in rs), key=lambda x: x["scenario"])
        replans = [s for _, t in mine for s in t["replan_s"]]
        agg = metrics.aggregate(scen, len(replans) / sum(replans) if replans else None)
        agg["failed"] = [x["scenario"] for x in scen if not x["success"]]
        agg["scenarios"] = len(scen)
        summary["rows"][row] = agg
        write_rows(scen, out / row / "scenarios.csv")
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
