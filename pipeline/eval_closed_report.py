"""DVC stage `eval_closed_report`: merge the closed-loop shards of every row (it fails, naming them,
if any shard or scenario is missing) into reports/eval_closed/{metrics.json, table.md,
scenarios.csv}; logs the default planner's aggregate to MLflow as closed_loop/<key>, plus the
table, the per-scenario CSV and the rollout GIFs.

Reads `base`, `eval_closed` and the shard folders reports/eval_closed/shards/<row>-<shard>/.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lapla.config import sections_or_exit


def main() -> int:
    base, params = sections_or_exit("eval_closed_report", "base", "eval_closed")

    import mlflow

    from lapla.closed_loop import report
    from lapla.closed_loop.shard import write_rows
    from lapla.io import atomic_file
    from lapla.tracking import stage_run

    out = Path(params.output)
    try:
        merged = report.build(params, out)
    except report.MergeError as e:
        print(f"eval_closed_report: {e}", file=sys.stderr)
        return 1
    with stage_run("eval_closed_report", base, {"eval_closed": params.model_dump()}, record_dir=out):
        result = merged["metrics"]
        mlflow.log_metrics({f"closed_loop/{k}": v for k, v in result["closed_loop"].items() if v is not None})
        with atomic_file(out / "metrics.json") as f:
            json.dump(result, f, indent=1, sort_keys=False)
        with atomic_file(out / "table.md") as f:
            f.write(merged["table"])
        tmp = out / ".scenarios.csv.tmp"
        write_rows(merged["rows"], tmp)
        tmp.replace(out / "scenarios.csv")
        for path in (out / "metrics.json", out / "table.md", out / "scenarios.csv"):
            mlflow.log_artifact(str(path))
        for gif in sorted((out / "gifs").glob("*/*.gif")):  # present unless only the shards were pulled
            mlflow.log_artifact(str(gif), f"gifs/{gif.parent.name.rsplit('-', 1)[0]}")
    print(merged["table"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
