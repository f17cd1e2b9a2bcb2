"""DVC matrix stage `eval_closed@<row>-<shard>`: drive one shard of the closed-loop scenarios with
one row: a planner of `eval_closed.planners` through a real `lapla serve` process on loopback, or
`expert` (MetaDrive's IDM expert, no planner).

Usage: python pipeline/eval_closed.py ROW SHARD. Reads `base`, `eval_closed`; writes
reports/eval_closed/shards/<row>-<shard>/{scenarios.csv, timing.json, mlflow_run.json} and the
rollout GIFs of eval_closed.gif_scenarios into reports/eval_closed/gifs/<row>-<shard>/.
"""

from __future__ import annotations

import signal
import sys

from lapla.config import sections_or_exit


def main(argv: list[str]) -> int:
    base, params = sections_or_exit("eval_closed", "base", "eval_closed")
    rows = params.rows()
    if len(argv) != 2 or argv[0] not in rows or not argv[1].isdigit() or int(argv[1]) >= params.shards:
        print(
            f"eval_closed: usage: eval_closed.py {{{'|'.join(rows)}}} SHARD (0 .. {params.shards - 1}), got {argv}",
            file=sys.stderr,
        )
        return 2
    row, shard = argv[0], int(argv[1])
    # SIGTERM (a stopped `dvc repro`, a CI timeout) unwinds like Ctrl-C: the server child is stopped,
    # the half-written shard folder removed and the MLflow run marked failed
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))

    import mlflow

    from lapla.closed_loop import metrics
    from lapla.closed_loop.report import gif_dir, shard_dir
    from lapla.closed_loop.shard import read_rows, run_shard
    from lapla.io import atomic_directory
    from lapla.tracking import stage_run

    out = shard_dir(params.output, row, shard)
    with stage_run(
        "eval_closed",
        base,
        {"eval_closed": params.model_dump(), "row": row, "shard": shard},
        record_dir=out,
        run_name=f"eval_closed@{row}-{shard}",
    ):
        with atomic_directory(out) as tmp, atomic_directory(gif_dir(params.output, row, shard)) as gifs:
            timing = run_shard(params, row, shard, tmp, gifs)
            shard_rows = read_rows(tmp / "scenarios.csv")
            fps = len(timing["replan_s"]) / sum(timing["replan_s"]) if timing["replan_s"] else None
            agg = metrics.aggregate(shard_rows, fps)
            mlflow.log_metrics(
                {f"shard/{k}": v for k, v in agg.items() if v is not None} | {"shard/wall_s": timing["wall_s"]}
            )
            mlflow.log_artifact(str(tmp / "scenarios.csv"))
            if any(gifs.iterdir()):
                mlflow.log_artifacts(str(gifs), "gifs")
    print(
        f"eval_closed {row} shard {shard}: {len(shard_rows)} scenarios in {timing['wall_s']:.0f} s, "
        + ", ".join(f"{k} {v:.2f}" for k, v in agg.items() if v is not None)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
