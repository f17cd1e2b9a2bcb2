"""Shared pieces of the benchmarks: the machine description, round-robin timing, statistics.

Every benchmark module exposes ``run(opts) -> dict`` (``opts``: :class:`Options`) and can be run
alone (``python benchmarks/bench_<name>.py [--smoke]``); ``benchmarks/run.py`` runs them all and
writes ``reports/bench/``. Timing rules: a warm-up first, then repeated runs, figures are medians
(p50) and p99 over the runs; whatever is compared is timed round-robin in one process (run i of
A, run i of B, ...), so drift and the other processes on the machine hit all sides alike, and the
ratios are what counts on a noisy machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Options:
    """What every benchmark reads. ``smoke``: the smallest settings (checks the mechanics and the
    output schema in seconds; its timings mean nothing)."""

    smoke: bool = False
    threads: int = 1  # torch threads of the timed code
    params: str = str(REPO / "params.yaml")  # read only
    repo: str = str(REPO)  # the project whose outputs (data/, models/, reports/, mlflow.db) are read
    workdir: str | None = None  # scratch space (a temporary directory when None)
    seed: int = 0

    def to_dict(self) -> dict:
        """The options, with paths inside the project relative to it (reports name no machine paths)."""
        out = asdict(self)
        for key in ("params", "repo", "workdir"):
            if out[key] is not None:
                path = Path(out[key]).resolve()
                out[key] = path.relative_to(REPO).as_posix() if path.is_relative_to(REPO) else path.name
        return out


def add_options(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--smoke", action="store_true", help="the smallest settings (schema check, not timings)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the timed code (default 1)")
    parser.add_argument("--params", default=str(REPO / "params.yaml"), help="the params file (read only)")
    parser.add_argument("--repo", default=str(REPO), help="the project whose outputs are read")
    parser.add_argument("--workdir", default=None, help="scratch directory (default: a temporary one)")
    return parser


def options(args: argparse.Namespace) -> Options:
    return Options(smoke=args.smoke, threads=args.threads, params=args.params, repo=args.repo, workdir=args.workdir)


def main_for(run: Callable[[Options], dict], doc: str) -> None:
    """The ``__main__`` of a benchmark module: parse the common options, run, print the JSON."""
    parser = add_options(argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter))
    parser.add_argument("--out", default=None, help="also write the result to this JSON file")
    args = parser.parse_args()
    set_threads(args.threads)
    result = run(options(args))
    text = json.dumps(result, indent=1, sort_keys=True, default=_json_default)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(text)


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(max(1, int(threads)))


# ---------------------------------------------------------------------- the machine


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict:
    """CPU model, cores (logical, and those this process may run on), torch threads and versions,
    memory, and the load average (other processes on the machine make every timing noisy)."""
    import torch

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return {
        "cpu": cpu_model(),
        "logical_cores": os.cpu_count(),
        "usable_cores": usable,
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(terse=True),
        "memory_gib": mem,
        "load_average": load_average(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }


def load_average() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


# ---------------------------------------------------------------------- timing


def stats(values) -> dict:
    """p50 / p99 / mean / min / max of a list of numbers, and how many there were."""
    a = np.asarray(list(values), np.float64)
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "mean": None, "min": None, "max": None}
    return {
        "n": int(a.size),
        "p50": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def round_robin(fns: dict[str, Callable[[], object]], runs: int, warmup: int) -> dict[str, list[float]]:
    """Milliseconds of each callable: ``warmup`` untimed rounds, then ``runs`` timed ones, every round
    calling each callable once in turn (so the compared calls share the machine's state)."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for i in range(warmup + runs):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            elapsed = (time.perf_counter() - start) * 1e3
            if i >= warmup:
                times[name].append(elapsed)
    return times


def ratio(numerator: dict, denominator: dict, key: str = "p50") -> float | None:
    a, b = numerator.get(key), denominator.get(key)
    return float(a / b) if a is not None and b else None


class Stopwatch:
    """``with Stopwatch() as sw: ...`` then ``sw.seconds``."""

    def __enter__(self):
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.start


def log(*args) -> None:
    print(*args, file=sys.stderr, flush=True)
