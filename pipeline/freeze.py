"""DVC stage `freeze`: export the trained prior as the frozen, hashed artifact and register it.

Reads `base`, `prior.output` and `freeze`; writes `freeze.output` (model.safetensors,
config.json, manifest.json) and reports/freeze/{metrics.json, mlflow_run.json}; registers a
`lapla-prior` model version (one per distinct artifact) with alias `candidate`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lapla.config import sections_or_exit


def main() -> int:
    base, prior, params = sections_or_exit("freeze", "base", "prior", "freeze")

    import mlflow

    from lapla.io import atomic_file
    from lapla.prior.frozen import PriorArtifactError, export_frozen, load_frozen
    from lapla.tracking import stage_run
    from lapla.tracking.registry import register_artifact

    try:
        with stage_run("freeze", base, {"prior.output": prior.output, "freeze": params.model_dump()}):
            manifest = export_frozen(prior.output, params.output)
            frozen = load_frozen(params.output)  # the loader later stages use must accept it
            mlflow.log_artifacts(params.output, artifact_path="prior")
            version = register_artifact(
                params.registered_model,
                "prior",
                manifest["artifact_sha256"],
                params.alias,
                tags={"parameters": str(manifest["parameters"])},
            )
            info = {
                "artifact_sha256": manifest["artifact_sha256"],
                "parameters": manifest["parameters"],
                "trainable_parameters": sum(p.requires_grad for p in frozen.parameters()),
                "registered_model": params.registered_model,
                "version": int(version.version),
                "alias": params.alias,
            }
            mlflow.set_tag("lapla.prior_sha256", manifest["artifact_sha256"])
            with atomic_file(Path(base.reports_dir) / "freeze" / "metrics.json") as f:
                json.dump(info, f, indent=2, sort_keys=True)
    except PriorArtifactError as e:
        print(f"freeze: {e}", file=sys.stderr)
        return 1
    print(
        f"freeze: {params.registered_model} v{info['version']} @{params.alias}, sha256 {info['artifact_sha256'][:12]}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
