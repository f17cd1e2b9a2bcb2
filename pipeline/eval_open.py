"""DVC stage `eval_open`: open-loop L2 and collision (ST-P3 and UniAD conventions) of the planner
and the training-free baselines on the val split.

Reads `base`, `extract.output`, `eval_open`; writes reports/eval_open/{metrics.json, table.md,
bev/*.png, mlflow_run.json} and the baselines as planner artifacts for the closed loop,
models/baselines/{constant_velocity, ego_mlp} (`eval_open.baselines_output`).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from lapla.config import sections_or_exit
from lapla.vla.policies import policy


def main() -> int:
    base, extract, params = sections_or_exit("eval_open", "base", "extract", "eval_open")

    import mlflow
    import torch

    from lapla.eval import open_loop, run_open

    torch.set_num_threads(params.threads)  # the numbers must not depend on the machine's core count
    from lapla.io import atomic_file
    from lapla.tracking import stage_run

    out = Path(params.output)
    with stage_run("eval_open", base, {"extract.output": extract.output, "eval_open": params.model_dump()}):
        result = run_open.run(params, extract.output, base.seed)
        metrics = {
            "samples": result["samples"],
            "source": result["source"],
            "planner": result["planner"],
            "by_command": result["by_command"],
            "rows": {},
        }
        planner_row = policy(result["planner"]["variant"]).open_loop_row() if result["planner"] else None
        for label, r in result["rows"]:
            metrics["rows"][label] = r
            key = re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_")  # "lapla_m3_n_1_plan_cameras_blanked"
            mlflow.log_metrics(open_loop.flatten_metrics(r, prefix=f"open_loop/{key}"))
            if label == planner_row:  # the planner's own figures under stable names: open_loop/uniad/l2_3s
                mlflow.log_metrics(open_loop.flatten_metrics(r, prefix="open_loop"))
        with atomic_file(out / "metrics.json") as f:
            json.dump(metrics, f, indent=1, sort_keys=True, default=float)
        with atomic_file(out / "table.md") as f:
            f.write(run_open.table(result))
        paths = run_open.write_figures(result["figures"], out / "bev")
        exported = run_open.export_baselines(result, params, extract.output, base.seed)  # the closed-loop rows
        for name, path in exported.items():
            mlflow.log_artifacts(str(path), f"baselines/{name}")
        for path in [out / "metrics.json", out / "table.md", *paths]:
            mlflow.log_artifact(str(path))
    print((out / "table.md").read_text())
    for name, path in exported.items():
        print(f"eval_open: baseline planner {name} -> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
