"""Merge the shards of every row into the closed-loop report: ``metrics.json``, ``table.md`` and
``scenarios.csv``. The merge fails, naming them, when any row misses a shard or a scenario, holds
one twice, or when the shards of a row scored different planner artifacts.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lapla.closed_loop import metrics
from lapla.closed_loop import scenarios as scenario_file
from lapla.closed_loop.shard import read_rows
from lapla.config.eval_closed import EXPERT
from lapla.vla.policies import POLICIES, policy

# The paper's closed-loop table (AlpaSim, 60 scenarios; LaTeX table "Closed-loop planning
# performance on AlpaSim"), published numbers: FC, OR, RC, SR in %, FPS.
PAPER_ALPASIM = (
    ("AutoVLA (action only)", 5.00, 0.00, 33.33, 28.33, 0.532),
    ("AutoVLA (w/ CoT, official checkpoint)", 1.67, 0.00, 15.00, 15.00, 0.215),
    ("LaPla (Ours)", 11.67, 0.00, 71.67, 61.67, 1.582),
)


class MergeError(ValueError):
    """A shard or scenario is missing or inconsistent; the message names each."""


def shard_dir(root: str | Path, row: str, shard: int) -> Path:
    return Path(root) / "shards" / f"{row}-{shard}"


def gif_dir(root: str | Path, row: str, shard: int) -> Path:
    """A shard's GIFs: a DVC-cached out of their own (binary, a few MB: not for git)."""
    return Path(root) / "gifs" / f"{row}-{shard}"


def row_label(row: str, params) -> str:
    """The table's name of a row: ``IDM expert``, ``ar_tokens``, ``LaPla <variant>``, or a baseline's
    open-loop name (``constant velocity``, ``ego-status MLP``)."""
    from lapla.eval.baseline_planner import KIND, LABELS

    if row == EXPERT:
        return "IDM expert"
    path = Path(params.planners[row]) / "config.json"
    config = json.loads(path.read_text()) if path.is_file() else {}
    if config.get("kind") == KIND:
        return LABELS.get(config.get("name"), row)
    variant = config.get("vla", {}).get("variant")
    return policy(variant).label() if variant in POLICIES else row


def collect(params, root: str | Path) -> dict:
    """Every row's per-scenario rows and shard timings; raises MergeError naming what is missing."""
    sset = scenario_file.load(params.scenarios)
    expected = [s.id for s in sset.scenarios]
    problems, out = [], {}
    for row in params.rows():
        rows, timings = [], []
        for shard in range(params.shards):
            d = shard_dir(root, row, shard)
            if not (d / "scenarios.csv").is_file() or not (d / "timing.json").is_file():
                ids = [sc.id for sc in sset.shard(shard, params.shards)]
                problems.append(
                    f"{row}: shard {shard} is missing ({d} has no scenarios.csv / timing.json; "
                    f"its scenarios: {', '.join(ids)})"
                )
                continue
            timing = json.loads((d / "timing.json").read_text())
            if timing.get("scenario_file_version") != sset.version:
                problems.append(
                    f"{row}: shard {shard} ran scenario file version {timing.get('scenario_file_version')}, "
                    f"not {sset.version}"
                )
            rows.extend(read_rows(d / "scenarios.csv"))
            timings.append(timing)
        got = [r["scenario"] for r in rows]
        missing = [i for i in expected if i not in got]
        twice = sorted({i for i in got if got.count(i) > 1})
        unknown = sorted(set(got) - set(expected))
        if missing and len(timings) == params.shards:
            problems.append(f"{row}: scenarios missing: {missing}")
        if twice:
            problems.append(f"{row}: scenarios present more than once: {twice}")
        if unknown:
            problems.append(f"{row}: scenarios not in {params.scenarios}: {unknown}")
        digests = {t.get("planner_digest") for t in timings}
        if len(digests) > 1:
            problems.append(f"{row}: its shards scored different planner artifacts {sorted(map(str, digests))}")
        order = {i: n for n, i in enumerate(expected)}
        out[row] = {
            "rows": sorted(rows, key=lambda r: order.get(r["scenario"], 1e9)),
            "timings": timings,
            "digest": next(iter(digests)) if len(digests) == 1 else None,
        }
    shards_root = Path(root) / "shards"
    known = {shard_dir(root, row, shard).name for row in params.rows() for shard in range(params.shards)}
    stale = (
        sorted(d.name for d in shards_root.iterdir() if d.is_dir() and d.name not in known)
        if shards_root.is_dir()
        else []
    )
    if stale:  # e.g. eval_closed.shards lowered: those folders are no stage's output any more
        problems.append(
            f"{shards_root} holds shard folders of no current row or shard (eval_closed.shards = "
            f"{params.shards}, rows {params.rows()}): {', '.join(stale)}; remove them"
        )
    if problems:
        raise MergeError("the closed-loop shards are incomplete:\n  " + "\n  ".join(problems))
    return {"scenario_set": sset, "rows": out}


def timing_summary(timings: list[dict]) -> dict:
    drive = np.concatenate([np.asarray(t["drive_s"], np.float64) for t in timings]) if timings else np.zeros(0)
    plan = np.concatenate([np.asarray(t["plan_s"], np.float64) for t in timings]) if timings else np.zeros(0)
    replan = np.concatenate([np.asarray(t["replan_s"], np.float64) for t in timings]) if timings else np.zeros(0)
    out = {
        key: float(sum(t.get(key, 0.0) for t in timings))
        for key in ("wall_s", "sim_s", "reset_s", "env_s", "render_s", "score_s")
    }
    out["drives"] = int(drive.size)
    if drive.size:
        out.update(
            {
                "planner_fps": float(replan.size / replan.sum()),
                "drive_p50_ms": float(np.percentile(drive, 50) * 1e3),
                "drive_p99_ms": float(np.percentile(drive, 99) * 1e3),
                "plan_p50_ms": float(np.percentile(plan, 50) * 1e3),
                "replan_p50_ms": float(np.percentile(replan, 50) * 1e3),
                "replan_p99_ms": float(np.percentile(replan, 99) * 1e3),
                # everything in the drive RPC that is not the planner call: gRPC, (de)serialisation,
                # assembling the observation (decoding the PNG frames) in the server
                "drive_overhead_share": float(1.0 - plan.sum() / drive.sum()),
                # the same over a whole replan (frames, egomotion and route submissions + drive)
                "replan_overhead_share": float(1.0 - plan.sum() / replan.sum()),
                "server_start_s": float(sum(t.get("server_start_s", 0.0) for t in timings)),
            }
        )
    return out


def build(params, root: str | Path) -> dict:
    """The merged report: ``metrics`` (metrics.json), ``table`` (table.md text), ``rows`` (all
    per-scenario rows, for scenarios.csv)."""
    from lapla.eval.baseline_planner import resolve
    from lapla.vla.planner import artifact_digest

    merged = collect(params, root)
    sset = merged["scenario_set"]
    default_digest = artifact_digest(resolve(params.planners[params.default]))
    shard_digest = merged["rows"][params.default]["digest"]
    if shard_digest != default_digest:
        raise MergeError(
            f"the {params.default} shards scored planner {shard_digest}, but "
            f"{params.planners[params.default]} is now {default_digest}: rerun its shards"
        )
    aggregates, timing, labels, all_rows = {}, {}, {}, []
    for row, data in merged["rows"].items():
        timing[row] = timing_summary(data["timings"])
        aggregates[row] = metrics.aggregate(data["rows"], timing[row].get("planner_fps"))
        labels[row] = row_label(row, params)
        all_rows.extend(data["rows"])
    if len(set(labels.values())) != len(labels):  # two planners of one variant: keep them apart
        labels = {r: (f"{lab} ({r})" if list(labels.values()).count(lab) > 1 else lab) for r, lab in labels.items()}
    result = {
        "planner_digest": default_digest,
        "scenarios": len(sset.scenarios),
        "scenario_file_version": sset.version,
        "scenario_file": params.scenarios,
        "scenario_file_sha256": scenario_file.file_digest(params.scenarios),
        "closed_loop": aggregates[params.default],
        "rows": {labels[r]: aggregates[r] for r in params.rows()},
        "timing": {labels[r]: timing[r] for r in params.rows()},
        "replan_hz": params.replan_hz,
    }
    return {"metrics": result, "table": table(result, sset), "rows": all_rows}


def _f(value, digits=2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def table(result: dict, sset) -> str:
    n = result["scenarios"]
    lines = [
        f"# Closed-loop evaluation ({n} scenarios of {sset.name} v{sset.version}, embedded MetaDrive)",
        "",
        "| Model | source | FC (%) ↓ | OR (%) ↓ | RC (%) ↑ | SR (%) ↑ | FPS ↑ | jerk (m/s³) | lat. acc. (m/s²) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in result["rows"].items():
        lines.append(
            f"| {label} | ours, embedded MetaDrive | {_f(r['fault_collision_rate'])} | {_f(r['offroad_rate'])} | "
            f"{_f(r['route_completion'])} | {_f(r['success_rate'])} | {_f(r['planner_fps'], 3)} | "
            f"{_f(r['jerk'])} | {_f(r['lateral_acceleration'])} |"
        )
    for name, fc, orr, rc, sr, fps in PAPER_ALPASIM:
        lines.append(f"| {name} | paper, AlpaSim | {fc:.2f} | {orr:.2f} | {rc:.2f} | {sr:.2f} | {fps:.3f} | – | – |")
    lines += [
        "",
        "FC: at-fault collision (the other box touches the ego's front bumper or side); OR: the ego box leaves the",
        "drivable area; RC: route completion after the warm-up; SR: no at-fault collision and no off-road;",
        f"FPS: replans per second end to end through gRPC (replanning at {result['replan_hz']:g} Hz). The IDM",
        "expert is MetaDrive's privileged IDM policy that produced the training data, driven directly; constant",
        "velocity (the floor) and the ego-status MLP are eval_open's baselines, served like the planners. The paper's",
        "rows are its published AlpaSim numbers (a different simulator, scenes and planner scale): not comparable",
        "one to one.",
        "",
        "| Model | wall (s) | drives | drive p50 / p99 (ms) | planner p50 (ms) | replan p50 / p99 (ms) "
        "| gRPC + serving share of drive / replan |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, t in result["timing"].items():
        if t.get("drives"):
            lines.append(
                f"| {label} | {t['wall_s']:.0f} | {t['drives']} | {t['drive_p50_ms']:.1f} / {t['drive_p99_ms']:.1f} | "
                f"{t['plan_p50_ms']:.1f} | {t['replan_p50_ms']:.1f} / {t['replan_p99_ms']:.1f} | "
                f"{100 * t['drive_overhead_share']:.0f} % / {100 * t['replan_overhead_share']:.0f} % |"
            )
        else:
            lines.append(f"| {label} | {t['wall_s']:.0f} | 0 | – | – | – | – |")
    return "\n".join(lines) + "\n"
