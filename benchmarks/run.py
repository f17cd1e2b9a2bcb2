"""The benchmark runner (``make bench``): every benchmark in one process, then the table.

Writes ``reports/bench/<name>.json`` per benchmark (its figures, the options, the machine, the
load average before and after it, its duration), ``reports/bench/summary.json`` (all of them and
the goal rows) and ``reports/bench/table.md`` (the goals table and the details); ``--readme``
also replaces the README's table between the ``bench:begin`` / ``bench:end`` markers. A benchmark
that fails is recorded with its error and the others still run (exit code 1 at the end). With
``--only``, the table also shows the other benchmarks' latest results from the output directory,
each with its own date.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/run.py [--smoke] [--only serving,training] [--readme]

Benchmarks (see each module's docstring): camera_rig, simulator (MetaDrive, closed loop),
pipeline (no-op and recorded cold repro), training, serving, planner_latency (tiny and mid-size;
the longest, ~half of the run), startup (imports in a fresh process, with and without bytecode).
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib
import json
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import report  # noqa: E402
from common import REPO, _json_default, add_options, load_average, log, machine, options, set_threads  # noqa: E402

BENCHMARKS = {
    "camera_rig": "bench_camera_rig",
    "simulator": "bench_simulator",
    "pipeline": "bench_pipeline",
    "training": "bench_training",
    "serving": "bench_serving",
    "planner_latency": "bench_planner_latency",
    "startup": "bench_startup",
}


def write_json(path: Path, data: dict) -> None:
    from lapla.io import atomic_file

    with atomic_file(path) as f:
        f.write(json.dumps(data, indent=1, sort_keys=True, default=_json_default) + "\n")


def main(argv=None) -> int:
    parser = add_options(
        argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    )
    parser.add_argument("--only", default="", help=f"comma-separated subset of {','.join(BENCHMARKS)}")
    parser.add_argument("--out", default=str(REPO / "reports" / "bench"), help="output directory")
    parser.add_argument("--readme", action="store_true", help="also update the README's benchmark table")
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()] or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; known: {list(BENCHMARKS)}")
    set_threads(args.threads)
    opts = options(args)
    out = Path(args.out)
    start = time.perf_counter()
    date = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    about = machine()
    results, failed = {}, []
    for name in names:
        log(f"bench: {name} ...")
        load_before, t0 = load_average(), time.perf_counter()
        try:
            result = importlib.import_module(BENCHMARKS[name]).run(opts)
        except Exception as e:  # noqa: BLE001 (recorded, the other benchmarks still run)
            traceback.print_exc()
            result = {"benchmark": name, "error": f"{type(e).__name__}: {e}"}
            failed.append(name)
        result["run"] = {
            "seconds": time.perf_counter() - t0,
            "load_average_before": load_before,
            "load_average_after": load_average(),
            "date": date,
            "options": opts.to_dict(),
        }
        results[name] = result
        write_json(out / f"{name}.json", {**result, "machine": about})
        log(f"bench: {name} done in {result['run']['seconds']:.0f} s")
    reused = {}
    for name in BENCHMARKS:  # with --only: the other benchmarks' latest results, marked with their dates
        path = out / f"{name}.json"
        if name not in results and path.is_file():
            old = json.loads(path.read_text())
            if old.get("smoke") == opts.smoke and "run" in old:
                old.pop("machine", None)
                reused[name] = old["run"]["date"]
                results[name] = old
    if "pipeline" in reused:  # its cold run is a file of its own (bench_pipeline.py --cold), maybe newer
        from bench_pipeline import read_cold

        results["pipeline"]["cold"] = read_cold(Path(opts.repo))
    results = {k: results[k] for k in BENCHMARKS if k in results}
    summary = {
        "date": date,
        "machine": about,
        "smoke": opts.smoke,
        "seconds": time.perf_counter() - start,
        "benchmarks": names,
        "reused": reused,
        "results": results,
    }
    summary["goals"] = report.goals(results, date)
    write_json(out / "summary.json", summary)
    text = report.table(summary)
    from lapla.io import atomic_file

    with atomic_file(out / "table.md") as f:
        f.write(text + "\n")
    if args.readme:
        readme = Path(opts.repo) / "README.md"
        new = report.update_readme(readme.read_text(), summary)
        with atomic_file(readme) as f:
            f.write(new)
        log(f"bench: updated the table in {readme.name}")
    print(text)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
