"""Gated promotion of a ``lapla-planner`` version to the ``champion`` alias, and rollback.

The gate reads the version (written by the register stage, so any version can be judged from the
registry alone) and passes only when

* both evaluations are present (``lapla.eval_open`` / ``lapla.eval_closed`` = present, with their
  metrics) and scored this artifact (their planner digests equal ``lapla.artifact_digest``);
* closed-loop success rate >= the champion's + ``promote.gates.sr_margin`` (percentage points; no
  champion yet: passes);
* closed-loop fault-collision rate <= ``promote.gates.max_fault_collision_rate`` (%);
* open-loop UniAD L2 at 3 s <= ``promote.gates.max_open_l2_3s`` (m);
* the version is not the champion already.

The gate reads the metrics from the version's logged model (``version_metrics``). Every decision,
promoted or refused, goes to the version's description (a markdown block per decision, newest
first: each gate with its numbers and reason, the champion before and after), to a few tags
(``lapla.promotion.decision``, ``.reasons``, ``.time``, ``.champion_before``) and to the decision
file (``reports/register/decision.json``). The alias moves last, after the tags, so a
failure half-way leaves the champion where it was. A promotion (or rollback) holds a registry-wide
lock for the model: the registered model ``<name>.promotion-lock``, whose creation is atomic in the
tracking store (SQLite, PostgreSQL or a server), so two concurrent promotions run one after the
other and the second is judged against the first's result. ``rollback`` points the champion back
at the version recorded as ``lapla.promotion.previous_champion`` of the current one.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from datetime import UTC, datetime
from pathlib import Path

from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from lapla.io import atomic_file

SR, FAULT, L2 = "closed_loop/success_rate", "closed_loop/fault_collision_rate", "open_loop/uniad/l2_3s"
PREFIX = "lapla.promotion."


class PromotionError(RuntimeError):
    """The promotion cannot be judged (no such version, no candidate, lock timeout, nothing to roll back)."""


def _now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def logged_model_id(version) -> str | None:
    """The logged model a version was registered from (MLflow's SQL registry keeps it as the
    version's source, ``models:/<model id>``)."""
    import re

    if getattr(version, "model_id", None):
        return version.model_id
    found = re.fullmatch(r"models:/(m-[0-9a-f]+)", version.source or "")
    return found.group(1) if found else None


def version_metrics(client: MlflowClient, version) -> dict[str, float]:
    """The evaluation metrics of a version: its logged model's metrics (the register stage logs
    them there), else, for a version registered before that, numeric tags of the metric names."""
    metrics: dict[str, float] = {}
    for key, value in version.tags.items():
        if "/" in key and not key.startswith(("lapla.", "dvc.", "mlflow.")):
            try:
                metrics[key] = float(value)
            except ValueError:
                continue
    model_id = logged_model_id(version)
    if model_id:
        try:
            logged = client.get_logged_model(model_id)
        except MlflowException:
            logged = None
        for m in getattr(logged, "metrics", None) or []:
            metrics[m.key] = float(m.value)
    return metrics


def _version_summary(version, metrics: dict[str, float]) -> dict | None:
    if version is None:
        return None
    return {
        "version": int(version.version),
        "artifact_digest": version.tags.get("lapla.artifact_digest"),
        "dvc_md5": version.tags.get("lapla.dvc_md5"),
        "metrics": {k: metrics[k] for k in (SR, FAULT, L2) if k in metrics},
    }


def evaluate(
    candidate,
    champion,
    gates,
    metrics: dict[str, float] | None = None,
    champion_metrics: dict[str, float] | None = None,
) -> list[dict]:
    """The gate's checks of ``candidate`` (its evaluation ``metrics``) against ``champion`` (None: no
    champion yet; its ``champion_metrics``); each ``{"gate", "passed", "reason", ...numbers}``."""
    checks: list[dict] = []
    metrics, champion_metrics = metrics or {}, champion_metrics or {}

    def check(gate: str, passed: bool, reason: str, **numbers) -> None:
        checks.append({"gate": gate, "passed": bool(passed), "reason": reason, **numbers})

    tags = candidate.tags
    needs = {"eval_open": [L2], "eval_closed": [SR, FAULT]}
    for kind, keys in needs.items():
        missing = [k for k in keys if metrics.get(k) is None]
        present = tags.get(f"lapla.{kind}") == "present" and not missing
        check(
            f"{kind}_present",
            present,
            f"{kind} present"
            if present
            else f"{kind} missing (the version has no {', '.join(missing) or kind} recorded)",
        )
    digest = tags.get("lapla.artifact_digest")
    scored = {kind: tags.get(f"lapla.{kind}.planner_digest") for kind in needs}
    same = bool(digest) and all(d == digest for d in scored.values())
    check(
        "same_artifact",
        same,
        "both evaluations scored this artifact"
        if same
        else "the evaluations did not score this artifact: "
        + ", ".join(f"{k} {(d or 'none')[:12]}" for k, d in scored.items())
        + f" vs artifact {(digest or 'none')[:12]}",
        artifact_digest=digest,
        **{f"{k}_digest": d for k, d in scored.items()},
    )
    l2 = metrics.get(L2)
    if l2 is not None:
        check(
            "open_loop_l2_3s",
            l2 <= gates.max_open_l2_3s,
            f"open-loop L2@3s {l2:.3f} m {'<=' if l2 <= gates.max_open_l2_3s else '>'} limit {gates.max_open_l2_3s} m",
            value=l2,
            limit=gates.max_open_l2_3s,
        )
    fault = metrics.get(FAULT)
    if fault is not None:
        ok = fault <= gates.max_fault_collision_rate
        check(
            "fault_collision_rate",
            ok,
            f"fault-collision rate {fault:.2f} % {'<=' if ok else '>'} limit {gates.max_fault_collision_rate} %",
            value=fault,
            limit=gates.max_fault_collision_rate,
        )
    sr = metrics.get(SR)
    if sr is not None:
        if champion is None:
            check("success_rate_vs_champion", True, "no champion yet", value=sr)
        elif (champ_sr := champion_metrics.get(SR)) is None:
            check(
                "success_rate_vs_champion",
                True,
                f"champion v{champion.version} has no closed-loop success rate",
                value=sr,
                champion_version=int(champion.version),
            )
        else:
            need = champ_sr + gates.sr_margin
            check(
                "success_rate_vs_champion",
                sr >= need,
                f"closed-loop success rate {sr:.2f} % {'>=' if sr >= need else '<'} champion v{champion.version}'s "
                f"{champ_sr:.2f} % + margin {gates.sr_margin}",
                value=sr,
                champion=champ_sr,
                margin=gates.sr_margin,
                champion_version=int(champion.version),
            )
    if champion is not None and str(champion.version) == str(candidate.version):
        check("not_champion_already", False, f"v{candidate.version} is the champion already")
    return checks


def _alias_version(client: MlflowClient, name: str, alias: str):
    try:
        return client.get_model_version_by_alias(name, alias)
    except MlflowException as e:
        if e.error_code in ("RESOURCE_DOES_NOT_EXIST", "INVALID_PARAMETER_VALUE", "NOT_FOUND"):
            return None
        raise


def _get_version(client: MlflowClient, name: str, version) -> object:
    try:
        return client.get_model_version(name, str(version))
    except MlflowException as e:
        raise PromotionError(f"{name} has no version {version}: {e.message}") from None


@contextlib.contextmanager
def promotion_lock(client: MlflowClient, name: str, timeout: float = 120.0, stale_after: float = 900.0):
    """Hold the registry-wide promotion lock of model ``name`` (see the module docstring); a lock
    older than ``stale_after`` seconds (a crashed holder) is broken."""
    lock = f"{name}.promotion-lock"
    holder = f"{socket.gethostname()}:{os.getpid()}:{time.time_ns()}"
    deadline = time.monotonic() + timeout
    while True:
        try:
            client.create_registered_model(
                lock,
                tags={"holder": holder, "acquired_at": f"{time.time():.3f}"},
                description=f"held while `lapla promote` moves an alias of {name}",
            )
            break
        except MlflowException as e:
            if e.error_code != "RESOURCE_ALREADY_EXISTS":
                raise
        try:
            held = client.get_registered_model(lock)
        except MlflowException:
            continue  # released in between: try again
        age = time.time() - float(held.tags.get("acquired_at", time.time()))
        if age > stale_after:
            with contextlib.suppress(MlflowException):
                client.delete_registered_model(lock)
            continue
        if time.monotonic() > deadline:
            raise PromotionError(
                f"the promotion lock {lock} is held by {held.tags.get('holder')} ({age:.0f} s); try again later"
            )
        time.sleep(0.2)
    try:
        yield
    finally:
        client.delete_registered_model(lock)


DECISION_HEADING = "### "  # each decision block of a version's description starts with one
KEEP_DECISIONS = 20  # the description keeps the latest decisions, newest first


def decision_markdown(decision: dict) -> str:
    """A decision as a markdown block for the version's description: what was decided and why,
    every gate with its numbers, the champion before and after."""
    d = decision
    head = f"{DECISION_HEADING}{d['time']}: {d['action']} → **{d['decision']}**"
    lines = [head, ""]
    if d["action"] == "rollback":
        lines.append(f"@{d['champion_alias']} rolled back from v{d['champion_before']} to v{d['champion_after']}.")
        return "\n".join(lines)
    lines += ["| gate | result | why |", "|---|---|---|"]
    lines += [f"| {c['gate']} | {'pass' if c['passed'] else '**fail**'} | {c['reason']} |" for c in d["checks"]]
    before = "none" if d["champion_before"] is None else f"v{d['champion_before']}"
    after = "none" if d["champion_after"] is None else f"v{d['champion_after']}"
    lines += ["", f"@{d['champion_alias']}: {before} → {after}" + (" (dry run: nothing moved)" if d["dry_run"] else "")]
    return "\n".join(lines)


def _record(client: MlflowClient, name: str, version: str, decision: dict) -> None:
    """Prepend the decision to the version's description (the registry page shows it in full)."""
    current = (client.get_model_version(name, str(version)).description or "").strip()
    intro, *blocks = ("\n" + current).split("\n" + DECISION_HEADING)  # intro: text above the decisions
    blocks = [DECISION_HEADING + b.strip() for b in blocks][: KEEP_DECISIONS - 1]
    text = "\n\n".join(x for x in [intro.strip(), decision_markdown(decision), *blocks] if x)
    client.update_model_version(name, str(version), description=text)


def _write(path: str | Path | None, decision: dict) -> None:
    if path:
        with atomic_file(path) as f:
            json.dump(decision, f, indent=2, sort_keys=True)


def promote(
    client: MlflowClient,
    name: str,
    gates,
    version=None,
    candidate_alias: str = "candidate",
    champion_alias: str = "champion",
    dry_run: bool = False,
    decision_path: str | Path | None = None,
) -> dict:
    """Judge ``version`` (default: the one at ``candidate_alias``) against the champion and move
    ``champion_alias`` to it when every gate passes. Returns (and writes) the decision."""
    if version is None:
        cand = _alias_version(client, name, candidate_alias)
        if cand is None:
            raise PromotionError(f"{name} has no version with alias @{candidate_alias}; pass --version")
        version = cand.version
    lock = contextlib.nullcontext() if dry_run else promotion_lock(client, name)
    with lock:
        candidate = _get_version(client, name, version)
        champion = _alias_version(client, name, champion_alias)
        metrics = version_metrics(client, candidate)
        champion_metrics = version_metrics(client, champion) if champion is not None else {}
        checks = evaluate(candidate, champion, gates, metrics, champion_metrics)
        passed = all(c["passed"] for c in checks)
        reasons = [c["reason"] for c in checks if not c["passed"]] or ["all gates passed"]
        stamp = _now()
        before = int(champion.version) if champion is not None else None
        promoted = passed and not dry_run
        decision = {
            "action": "promote",
            "model": name,
            "version": int(candidate.version),
            "dry_run": dry_run,
            "decision": ("would promote" if passed else "refused")
            if dry_run
            else ("promoted" if passed else "refused"),
            "promoted": promoted,
            "reasons": reasons,
            "checks": checks,
            "champion_alias": champion_alias,
            "candidate": _version_summary(candidate, metrics),
            "champion": _version_summary(champion, champion_metrics),
            "champion_before": before,
            "champion_after": int(candidate.version) if promoted else before,
            "gates": gates.model_dump(),
            "time": stamp,
        }
        rejudged = not passed and champion is not None and champion.version == candidate.version
        if rejudged:  # the champion itself judged again and refused: it stays champion, its decision stands
            decision["decision"] = "refused (stays champion)"
        if not dry_run:
            v = candidate.version
            if rejudged:
                client.set_model_version_tag(name, v, PREFIX + "rejudged", f"{stamp}: refused: {'; '.join(reasons)}")
            else:  # a few tags to read at a glance and to filter by; the whole decision is the description
                for key, value in {
                    "decision": decision["decision"],
                    "reasons": "; ".join(reasons),
                    "time": stamp,
                    "champion_before": str(before) if before is not None else "none",
                }.items():
                    client.set_model_version_tag(name, v, PREFIX + key, value)
            if promoted:
                client.set_model_version_tag(
                    name, v, PREFIX + "previous_champion", str(before) if before is not None else "none"
                )
            _record(client, name, v, decision)
            if promoted:
                client.set_registered_model_alias(name, champion_alias, v)  # last: the one visible change
        _write(decision_path, decision)
    return decision


def rollback(
    client: MlflowClient, name: str, champion_alias: str = "champion", decision_path: str | Path | None = None
) -> dict:
    """Point ``champion_alias`` back at the champion before the current one."""
    with promotion_lock(client, name):
        current = _alias_version(client, name, champion_alias)
        if current is None:
            raise PromotionError(f"{name} has no @{champion_alias}: nothing to roll back")
        previous = current.tags.get(PREFIX + "previous_champion")
        if not previous or previous == "none":
            raise PromotionError(
                f"{name} v{current.version} was the first @{champion_alias}: no previous champion to restore"
            )
        restored = _get_version(client, name, previous)
        stamp = _now()
        decision = {
            "action": "rollback",
            "model": name,
            "version": int(restored.version),
            "dry_run": False,
            "decision": "rolled back",
            "promoted": False,
            "reasons": [f"rollback: v{current.version} -> v{restored.version}"],
            "checks": [],
            "champion_alias": champion_alias,
            "candidate": _version_summary(restored, version_metrics(client, restored)),
            "champion": _version_summary(current, version_metrics(client, current)),
            "champion_before": int(current.version),
            "champion_after": int(restored.version),
            "time": stamp,
        }
        client.set_model_version_tag(name, current.version, PREFIX + "decision", "rolled back")
        client.set_model_version_tag(name, current.version, PREFIX + "rolled_back", stamp)
        client.set_model_version_tag(name, restored.version, PREFIX + "restored", stamp)
        _record(client, name, current.version, decision)
        _record(client, name, restored.version, decision)
        client.set_registered_model_alias(name, champion_alias, restored.version)
        _write(decision_path, decision)
    return decision


def describe(decision: dict) -> str:
    d = decision
    head = f"{d['model']} v{d['version']}: {d['decision']}"
    if d["action"] == "rollback":
        return f"{d['model']}: @{d['champion_alias']} rolled back v{d['champion_before']} -> v{d['champion_after']}"
    lines = [
        head + (f" (@{d['champion_alias']} v{d['champion_before']} -> v{d['champion_after']})" if d["promoted"] else "")
    ]
    lines += [f"  {'ok  ' if c['passed'] else 'FAIL'} {c['reason']}" for c in d["checks"]]
    return "\n".join(lines)


def cli(args) -> int:
    """``lapla promote``: 0 promoted (or rolled back, or a dry run that would promote), 1 refused,
    2 an error (bad params, no such version, the tracking store unreachable)."""
    import sys

    import mlflow

    from lapla.config import ParamsError, load_section
    from lapla.tracking import TrackingUnavailable, check_reachable, tracking_uri

    try:
        base, params = load_section("base", args.params), load_section("promote", args.params)
    except ParamsError as e:
        print(f"lapla: {e}", file=sys.stderr)
        return 2
    uri = tracking_uri(base.tracking_uri)
    try:
        check_reachable(uri)
    except TrackingUnavailable as e:
        print(f"lapla: {e}", file=sys.stderr)
        return 2
    mlflow.set_tracking_uri(uri)
    client = MlflowClient(uri)
    name = args.model or params.registered_model
    try:
        if args.rollback:
            decision = rollback(client, name, params.champion_alias, params.decision)
        else:
            decision = promote(
                client,
                name,
                params.gates,
                args.version,
                params.candidate_alias,
                params.champion_alias,
                dry_run=args.dry_run or params.dry_run,
                decision_path=params.decision,
            )
    except PromotionError as e:
        print(f"lapla: {e}", file=sys.stderr)
        return 2
    print(describe(decision))
    print(f"decision written to {params.decision}")
    return 0 if decision["promoted"] or decision["decision"] in ("rolled back", "would promote") else 1
