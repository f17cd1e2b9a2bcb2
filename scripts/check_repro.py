"""`make check-repro`: rerun the whole pipeline in a throwaway clone of the committed HEAD and
compare every metric `dvc metrics diff` reports against the committed one.

The clone gets no DVC cache, so every stage runs, with this checkout's venv (its ``src`` first on
``PYTHONPATH``, so the clone's committed code is what runs) and its own MLflow store. Then, in the
clone, ``dvc metrics diff --all --json`` (HEAD, the committed outputs, against the workspace, the
reproduced ones) is judged by ``configs/repro_tolerance.yaml``; every metric that moved beyond its
tolerance is printed with both values, and the exit code is 1 if any did.

Usage::

    python scripts/check_repro.py [--tolerance FILE] [--keep] [--workdir DIR]
    python scripts/check_repro.py --compare-only CLONE   # judge an existing reproduction
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def flatten(diff: dict) -> dict[str, dict]:
    """``dvc metrics diff --json`` ({"diff": {file: {key: {"old", "new", ...}}}} or, in older
    DVC releases, without the "diff" level) -> {"file:key": {"old", "new"}}."""
    files = diff.get("diff", diff)
    return {
        f"{path}:{key}": {"old": v.get("old"), "new": v.get("new")}
        for path, metrics in files.items()
        for key, v in (metrics or {}).items()
    }


def rule_for(name: str, tolerance: dict) -> dict | None:
    """The tolerance of metric ``name`` (None: not compared)."""
    if any(fnmatch.fnmatchcase(name, pattern) for pattern in tolerance.get("ignore", [])):
        return None
    for rule in tolerance.get("rules", []):
        if fnmatch.fnmatchcase(name, rule["match"]):
            return rule
    return tolerance.get("default", {"abs": 0.0, "rel": 0.0})


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def judge(metrics: dict[str, dict], tolerance: dict) -> tuple[list[dict], int]:
    """(the metrics that moved beyond their tolerance, how many were compared)."""
    moved, compared = [], 0
    for name, v in sorted(metrics.items()):
        rule = rule_for(name, tolerance)
        if rule is None:
            continue
        compared += 1
        old, new = v["old"], v["new"]
        if _number(old) and _number(new):
            if math.isnan(old) and math.isnan(new):
                continue
            limit = float(rule.get("abs", 0.0)) + float(rule.get("rel", 0.0)) * abs(old)
            if not abs(new - old) <= limit:
                moved.append({"metric": name, "committed": old, "reproduced": new, "tolerance": limit})
        elif old != new:
            moved.append({"metric": name, "committed": old, "reproduced": new, "tolerance": None})
    return moved, compared


def compare(clone: Path, tolerance_file: Path) -> int:
    tolerance = yaml.safe_load(tolerance_file.read_text()) or {}
    out = subprocess.run(["dvc", "metrics", "diff", "--all", "--json"], cwd=clone, capture_output=True, text=True)
    if out.returncode != 0:
        print(f"check-repro: dvc metrics diff failed in {clone}:\n{out.stderr}", file=sys.stderr)
        return 2
    moved, compared = judge(flatten(json.loads(out.stdout or "{}")), tolerance)
    if not compared:
        print(f"check-repro: no metric to compare in {clone} (is it a reproduction of this project?)", file=sys.stderr)
        return 2
    if moved:
        print(f"check-repro: {len(moved)} of {compared} metrics moved beyond their tolerance ({tolerance_file}):")
        width = max(len(m["metric"]) for m in moved)
        for m in moved:
            tol = "must be equal" if m["tolerance"] is None else f"tolerance {m['tolerance']:.3g}"
            print(
                f"  {m['metric']:<{width}}  committed {m['committed']!r:>22}  "
                f"reproduced {m['reproduced']!r:>22}  ({tol})"
            )
        return 1
    print(f"check-repro: all {compared} compared metrics within tolerance ({tolerance_file})")
    return 0


def reproduce(clone: Path) -> None:
    venv_bin = Path(sys.executable).parent  # this checkout's venv: the same pinned set
    status = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout
    if status.strip():
        print("check-repro: this checkout has uncommitted changes; the clone reproduces the committed HEAD")
    subprocess.run(["git", "clone", "--quiet", "--no-hardlinks", str(REPO), str(clone)], check=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_TRACKING", "DVC_"))}
    env.update(
        PATH=f"{venv_bin}{os.pathsep}{env.get('PATH', '')}",
        PYTHONPATH=str(clone / "src"),
        OMP_NUM_THREADS="1",
        MLFLOW_DISABLE_TELEMETRY="true",
    )
    start = time.perf_counter()
    subprocess.run([str(venv_bin / "lapla"), "params", "check"], cwd=clone, env=env, check=True)
    subprocess.run(["dvc", "repro"], cwd=clone, env=env, check=True)
    print(f"check-repro: reproduced in {clone} in {time.perf_counter() - start:.0f} s")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tolerance", type=Path, default=REPO / "configs" / "repro_tolerance.yaml")
    ap.add_argument("--workdir", type=Path, help="where the clone goes (default: a new temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the clone (it is removed when every metric matched)")
    ap.add_argument("--compare-only", type=Path, metavar="CLONE", help="judge an existing reproduction, run nothing")
    args = ap.parse_args(argv)
    if not args.tolerance.is_file():
        print(f"check-repro: tolerance file {args.tolerance} not found", file=sys.stderr)
        return 2
    if args.compare_only:
        return compare(args.compare_only, args.tolerance)
    parent = Path(tempfile.mkdtemp(prefix="lapla-check-repro-", dir=args.workdir))
    clone = parent / "lapla"
    reproduce(clone)
    code = compare(clone, args.tolerance)
    if code == 0 and not args.keep:
        shutil.rmtree(parent)
    else:
        print(f"check-repro: the reproduction is kept in {clone}")
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
