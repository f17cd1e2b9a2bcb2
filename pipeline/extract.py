"""DVC stage `extract`: driving frames + the prior's trajectory corpus, logged to MLflow.

Reads params.yaml sections `base` and `extract`; writes `extract.output` (DVC out) and
reports/extract/{metrics.json, samples.png, mlflow_run.json}.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lapla.config import sections_or_exit


def main() -> int:
    base, params = sections_or_exit("extract", "base", "extract")

    import mlflow

    from lapla.data import extract, report
    from lapla.data.images import encode_png
    from lapla.io import atomic_file
    from lapla.tracking import stage_run

    reports = Path(base.reports_dir) / "extract"
    try:
        with stage_run("extract", base, {"base": base.model_dump(), "extract": params.model_dump()}):
            result = extract.run(params, base)
            samples = result.pop("samples")
            metrics = {k: float(v) for k, v in result.items() if isinstance(v, (int, float))}
            mlflow.log_metrics({f"extract/{k}": v for k, v in metrics.items()})
            mlflow.set_tag("lapla.dataset_digest", result["dataset_digest"])
            with atomic_file(reports / "metrics.json") as f:
                json.dump(result, f, indent=2, sort_keys=True)
            with atomic_file(reports / "samples.png", "wb") as f:
                f.write(encode_png(report.sample_grid(samples, extract.make_layout(params))))
            for path in (reports / "metrics.json", reports / "samples.png", Path(params.output) / "manifest.json"):
                mlflow.log_artifact(str(path))
    except extract.ExtractError as e:  # the run is marked FAILED; the previous dataset is untouched
        print(f"extract: {e}", file=sys.stderr)
        return 1
    print(
        f"extract: {result['frames/total']} frames ({result['frames/train']} train, {result['frames/val']} val), "
        f"{result['rejected/total']} rejected, {result['dataset_bytes'] / 1e6:.1f} MB, "
        f"digest {result['dataset_digest'][:12]}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
