"""DVC stage `quantization_report`: gather the quantizer matrix into the paper's table.

Reads reports/quantizers/*/result.json; writes reports/prior/quantization.{md,json} and
reports/prior/quantization.png (the table as an image) and reports/prior/spiral.png, and logs
them to MLflow.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lapla.config import sections_or_exit


def main() -> int:
    (base,) = sections_or_exit("quantization_report", "base")

    import mlflow

    from lapla.io import atomic_file
    from lapla.prior import report
    from lapla.tracking import stage_run

    files = sorted((Path(base.reports_dir) / "quantizers").glob("*/result.json"))
    if not files:
        print(
            "quantization_report: no reports/quantizers/*/result.json; run the quantizers stage first", file=sys.stderr
        )
        return 1
    results = [json.loads(p.read_text()) for p in files]
    out = Path(base.reports_dir) / "prior"
    with stage_run("quantization_report", base, {"base": base.model_dump()}):
        rows = report.table_rows(results)
        ordering = report.ordering_holds(rows)
        note = (
            "Measured on the held-out windows of this pipeline's corpus (embedded simulator + bicycle "
            "rollouts, or nuScenes when configured), every learned variant with the same training budget. "
            "Does the paper's ordering (ADE) hold here, per size 0/1/2? "
            + "; ".join(
                f"{claim}: {[ordering[s][claim] for s in sorted(ordering)]}"
                for claim in ("full_chain", "residual_beats_flat", "history_helps")
            )
            + "."
        )
        with atomic_file(out / "quantization.md") as f:
            f.write(report.markdown(rows, note))
        with atomic_file(out / "quantization.json") as f:
            json.dump({"rows": rows, "ordering_holds": ordering}, f, indent=2)
        report.table_figure(rows, str(out / "quantization.png"))
        report.spiral_figure(results, str(out / "spiral.png"))
        for r in rows:
            mlflow.log_metrics(
                {
                    f"quantization/{r['key']}/ade": r["ade"],
                    f"quantization/{r['key']}/fde": r["fde"],
                    f"quantization/{r['key']}/usage": r["usage"],
                }
            )
        for name in ("quantization.md", "quantization.json", "quantization.png", "spiral.png"):
            mlflow.log_artifact(str(out / name))
    print((out / "quantization.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
