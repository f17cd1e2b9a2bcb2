"""DVC stage `promote` (the last stage): move `lapla-planner@champion` to the registered candidate
when the gates of params `promote.gates` pass against the current champion.

Reads `base` and `promote`; writes the decision (promoted or refused, with reasons and numbers) to
the version's tags and reports/register/decision.json, and reports/promote/mlflow_run.json. A
refusal is a valid outcome (exit 0); `promote.dry_run: true` judges without moving the alias.
The same gate runs by hand: `lapla promote [--version N] [--rollback]`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lapla.config import sections_or_exit


def main() -> int:
    base, params = sections_or_exit("promote", "base", "promote")

    import mlflow
    from mlflow.tracking import MlflowClient

    from lapla.tracking import stage_run
    from lapla.tracking.promote import PromotionError, describe, promote

    path = Path(params.candidate)
    if not path.is_file():
        print(f"promote: {path} does not exist: run the register stage first", file=sys.stderr)
        return 1
    candidate = json.loads(path.read_text())
    if candidate.get("registered_model") != params.registered_model:
        print(
            f"promote: {path} registered {candidate.get('registered_model')!r}, promote.registered_model is "
            f"{params.registered_model!r}",
            file=sys.stderr,
        )
        return 2
    try:
        with stage_run("promote", base, {"promote": params.model_dump()}):
            decision = promote(
                MlflowClient(),
                params.registered_model,
                params.gates,
                version=candidate["version"],
                candidate_alias=params.candidate_alias,
                champion_alias=params.champion_alias,
                dry_run=params.dry_run,
                decision_path=params.decision,
            )
            mlflow.log_metrics(
                {
                    "promote/promoted": float(decision["promoted"]),
                    "promote/candidate_version": float(decision["version"]),
                    "promote/champion_version": float(decision["champion_after"] or 0),
                }
            )
            mlflow.set_tags(
                {
                    "lapla.promotion.decision": decision["decision"],
                    "lapla.promotion.version": str(decision["version"]),
                    "lapla.promotion.reasons": "; ".join(decision["reasons"]),
                }
            )
            mlflow.log_artifact(params.decision)
    except PromotionError as e:
        print(f"promote: {e}", file=sys.stderr)
        return 1
    print(describe(decision))
    return 0


if __name__ == "__main__":
    sys.exit(main())
