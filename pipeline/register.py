"""DVC stage `register`: the evaluated planner becomes a `lapla-planner` version with alias `candidate`.

Reads `base` and `register`; logs the planner as an MLflow pyfunc model (its artifact: the exported
planner directory), registers it with both evaluations' metrics, the artifact digests they scored
and the lineage on the version; writes reports/register/{candidate.json, mlflow_run.json}.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lapla.config import sections_or_exit

# run tags copied onto the model version (the pipeline run, commit, experiment, the md5 of every dep)
LINEAGE = ("mlflow.source.git.commit", "lapla.git_dirty", "dvc.dvc_exp_name", "dvc.dvc_exp_baseline_rev")


def main() -> int:
    base, params = sections_or_exit("register", "base", "register")

    import mlflow
    from mlflow.entities import Metric
    from mlflow.tracking import MlflowClient

    from lapla.io import atomic_file
    from lapla.tracking import stage_run
    from lapla.tracking.registry import RegistrationError, register_planner

    out = Path(params.output)
    try:
        with stage_run("register", base, {"register": params.model_dump()}, record_dir=out) as run:
            client = MlflowClient()
            tags = client.get_run(run.info.run_id).data.tags
            lineage = {k: v for k, v in tags.items() if k in LINEAGE or k.startswith("dvc.deps.")}
            parent = tags.get("mlflow.parentRunId")
            if parent:
                lineage["lapla.pipeline_run_id"] = parent
            md5 = tags.get(f"dvc.deps.{params.planner}")
            if md5:  # the run that wrote this artifact (its dvc.outs tag holds the same md5)
                producer = client.search_runs(
                    [run.info.experiment_id],
                    max_results=1,
                    order_by=["start_time DESC"],
                    filter_string=f"tags.`dvc.outs.{params.planner}` = '{md5}'",
                )
                if producer:
                    lineage["lapla.producer_run_id"] = producer[0].info.run_id
            info = register_planner(
                params.planner,
                params.eval_open,
                params.eval_closed,
                params.registered_model,
                params.alias,
                lineage=lineage,
                dvc_md5=md5,
            )
            mlflow.set_tags(
                {"lapla.registered_model": info["registered_model"], "lapla.registered_version": str(info["version"])}
            )
            if parent and info["metrics"]:  # the headline numbers on the pipeline run too, for the compare view
                import time

                now = int(time.time() * 1000)
                client.log_batch(parent, metrics=[Metric(k, v, now, 0) for k, v in sorted(info["metrics"].items())])
            with atomic_file(out / "candidate.json") as f:
                json.dump(info, f, indent=2, sort_keys=True)
            mlflow.log_artifact(str(out / "candidate.json"))
    except (RegistrationError, FileNotFoundError) as e:
        print(f"register: {e}", file=sys.stderr)
        return 1
    missing = [k for k, v in info["evaluations"].items() if v == "missing"]
    print(
        f"register: {info['registered_model']} v{info['version']} @{info['alias']}"
        f"{' (existing version)' if info['reused'] else ''}, artifact {info['artifact_digest'][:12]}"
        + (f"; missing evaluations: {', '.join(missing)} (the promotion gate will refuse it)" if missing else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
