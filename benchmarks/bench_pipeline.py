"""Pipeline wall time: per stage of a cold ``dvc repro`` of the embedded default, and a no-op
``dvc repro`` (item 5).

* ``noop`` (live): ``dvc status`` first; when every stage is up to date, ``dvc repro`` is timed
  (3 runs, median) in the project itself (cheap: DVC only checks hashes). When a stage is out of
  date the repro is NOT run (it would compute) and the figure is missing, with the stages named.
* ``recorded``: each stage's wall time as its MLflow run recorded it (start and end of the
  stage's ``stage_run``; the stage's process start-up and imports are outside it), found through
  the run id in the stage's ``mlflow_run.json`` output, with the date the run ended: the outputs
  in the workspace now, whenever they were made.
* ``cold`` (recorded by ``--cold``, read back from ``reports/bench/pipeline_cold.json``): a cold
  ``dvc repro`` in a throwaway clone of the committed HEAD (no DVC cache, no outputs, its own
  MLflow store), optionally after a fresh ``make install`` (``--install``), with each stage's
  wall time from DVC's own "Running stage" lines and the total. Takes the full pipeline's time
  (minutes), so ``make bench`` never runs it.

    .venv/bin/python benchmarks/bench_pipeline.py [--smoke]
    .venv/bin/python benchmarks/bench_pipeline.py --cold [--install]   # writes reports/bench/pipeline_cold.json
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Options, add_options, log, machine, options, stats  # noqa: E402

COLD_FILE = "reports/bench/pipeline_cold.json"
RUNNING = re.compile(r"Running stage '([^']+)'")


def _env(repo: Path) -> dict:
    """The environment ``make repro`` gives DVC: the venv's bin first on PATH, one OpenMP thread."""
    venv_bin = str(Path(sys.executable).parent)
    return {
        **os.environ,
        "PATH": f"{venv_bin}{os.pathsep}{os.environ.get('PATH', '')}",  # and the Makefile's exports:
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),  # eval_open's numbers depend on torch's threads
        "MLFLOW_DISABLE_TELEMETRY": "true",
        "PYTHONUNBUFFERED": "1",
    }


def _dvc(repo: Path, *args: str, timeout: float = 600) -> tuple[float, subprocess.CompletedProcess]:
    start = time.perf_counter()
    proc = subprocess.run(
        [str(Path(sys.executable).parent / "dvc"), *args],
        cwd=repo,
        env=_env(repo),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return time.perf_counter() - start, proc


def noop(repo: Path, runs: int = 3) -> dict:
    """Timed no-op ``dvc repro`` runs, only when ``dvc status`` says everything is up to date."""
    status_s, proc = _dvc(repo, "status", "--json")
    if proc.returncode != 0:
        return {"measured": False, "reason": _failure("dvc status", proc), "status_s": status_s}
    changed = sorted(json.loads(proc.stdout or "{}"))
    if changed:
        return {
            "measured": False,
            "status_s": status_s,
            "out_of_date": changed,
            "reason": f"{len(changed)} stage(s) out of date ({', '.join(changed[:4])}"
            f"{', ...' if len(changed) > 4 else ''}): a repro would compute",
        }
    times = []
    for _ in range(runs):
        seconds, proc = _dvc(repo, "repro")
        if proc.returncode != 0:
            return {"measured": False, "reason": _failure("dvc repro", proc), "status_s": status_s}
        if RUNNING.search(proc.stdout):  # something changed between status and repro: not a no-op
            return {
                "measured": False,
                "status_s": status_s,
                "reason": f"dvc repro ran stages {RUNNING.findall(proc.stdout)} (inputs changed meanwhile)",
            }
        times.append(seconds)
    return {"measured": True, "runs": runs, "s": stats(times), "status_s": status_s}


def _failure(what: str, proc: subprocess.CompletedProcess) -> str:
    text = (proc.stderr or proc.stdout).strip()
    if "rwlock" in text or "is busy" in text:
        return f"{what}: another dvc process holds the project's lock (a repro is running)"
    return f"{what} failed: {text.splitlines()[0][:200] if text else f'exit code {proc.returncode}'}"


def stage_records(repo: Path) -> list[tuple[str, Path]]:
    """(stage, its mlflow_run.json) for every stage of the project's dvc.yaml that records one."""
    from dvc.repo import Repo

    with Repo(str(repo)) as r:
        out = []
        for stage in r.index.stages:
            paths = [str(o.def_path) for o in stage.outs]
            found = [p for p in paths if p.endswith("mlflow_run.json")]
            found += [f"{p}/mlflow_run.json" for p in paths if not Path(p).suffix]  # a folder out records inside
            if found:
                out.append((stage.name, repo / found[0]))  # not .addressing: relative to the cwd
        return out


def _client(uri: str, repo: Path):
    from mlflow.tracking import MlflowClient

    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri[len(prefix) :].startswith("/"):
        uri = prefix + str(repo / uri[len(prefix) :])  # the local store is anchored at the project root
    return MlflowClient(tracking_uri=uri)


def recorded(repo: Path) -> dict:
    """Per stage: the wall time of its recorded MLflow run (see the module docstring)."""
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    rows, clients = {}, {}
    for stage, record in stage_records(repo):
        if not record.is_file():
            rows[stage] = {"recorded": False, "reason": f"no {record.relative_to(repo)}"}
            continue
        info = json.loads(record.read_text())
        uri = os.environ.get("MLFLOW_TRACKING_URI") or info.get("tracking_uri") or "sqlite:///mlflow.db"
        try:
            client = clients.setdefault(uri, _client(uri, repo))
            run = client.get_run(info["run_id"]).info
        except Exception as e:  # noqa: BLE001 (a store that lost the run, or is unreachable: say which)
            missing = "RESOURCE_DOES_NOT_EXIST" in str(getattr(e, "error_code", "")) or "not found" in str(e).lower()
            why = "is not in the tracking store (reset since?)" if missing else f"is not readable ({type(e).__name__})"
            rows[stage] = {"recorded": False, "reason": f"run {info.get('run_id')} {why}"}
            continue
        if run.end_time is None:
            rows[stage] = {"recorded": False, "reason": f"run {run.run_id} has not ended ({run.status})"}
            continue
        rows[stage] = {
            "recorded": True,
            "seconds": (run.end_time - run.start_time) / 1e3,
            "status": run.status,
            "run_id": run.run_id,
            "start": _iso(run.start_time),
            "end": _iso(run.end_time),
        }
    done = [r for r in rows.values() if r.get("recorded")]
    summary = {"stages": len(rows), "recorded": len(done), "sum_s": sum(r["seconds"] for r in done)}
    if done:
        first, last = min(r["start"] for r in done), max(r["end"] for r in done)
        summary.update(
            first_start=first,
            last_end=last,
            span_s=(dt.datetime.fromisoformat(last) - dt.datetime.fromisoformat(first)).total_seconds(),
        )
        slowest = max((k for k, r in rows.items() if r.get("recorded")), key=lambda k: rows[k]["seconds"])
        summary["slowest"] = {"stage": slowest, "seconds": rows[slowest]["seconds"]}
    return {"stages": rows, "summary": summary}


def _iso(ms: int) -> str:
    return dt.datetime.fromtimestamp(ms / 1e3, dt.timezone.utc).isoformat(timespec="seconds")


def smoke_project(tmp: Path) -> Path:
    """A throwaway one-stage DVC project (no git) to time a no-op repro of in the smoke run."""
    root = tmp / "project"
    root.mkdir()
    (root / "params.yaml").write_text("word: a\n")
    (root / "dvc.yaml").write_text(
        "stages:\n  make:\n    cmd: cp params.yaml a.txt\n    params: [word]\n    outs: [a.txt]\n"
    )
    seconds, proc = _dvc(root, "init", "--no-scm", "-q")
    if proc.returncode:
        raise RuntimeError(f"dvc init failed: {proc.stderr}")
    seconds, proc = _dvc(root, "repro")
    if proc.returncode:
        raise RuntimeError(f"dvc repro failed: {proc.stderr}")
    return root


def cold(repo: Path, install: bool, workdir: str | None = None, keep: bool = False) -> dict:
    """A cold ``dvc repro`` (and optionally ``make install``) in a throwaway clone of HEAD."""
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True
    ).stdout.strip()
    tmp = Path(tempfile.mkdtemp(prefix="lapla_cold_", dir=workdir))
    clone = tmp / "lapla"
    try:
        subprocess.run(["git", "clone", "--quiet", "--no-hardlinks", str(repo), str(clone)], check=True)
        env = _env(clone)
        result = {
            "commit": head,
            "machine": machine(),
            "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "install": install,
        }
        if install:
            log("cold: make install")
            start = time.perf_counter()
            subprocess.run(
                ["make", "install"], cwd=clone, check=True, env={k: v for k, v in env.items() if k != "VIRTUAL_ENV"}
            )
            result["install_s"] = time.perf_counter() - start
            env = {**env, "PATH": f"{clone / '.venv' / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}"}
            dvc = str(clone / ".venv" / "bin" / "dvc")
        else:
            # the current venv; the clone's own sources first (the venv's editable install points here)
            env["PYTHONPATH"] = str(clone / "src")
            dvc = str(Path(sys.executable).parent / "dvc")
        log("cold: dvc repro (minutes)")
        marks, lines = [], []
        start = time.perf_counter()
        proc = subprocess.Popen(
            [dvc, "repro"], cwd=clone, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
        )
        for line in proc.stdout:
            now = time.perf_counter() - start
            lines.append(line.rstrip())
            m = RUNNING.search(line)
            if m:
                marks.append((m.group(1), now))
                log(f"cold: {now:7.1f} s  {m.group(1)}")
        code = proc.wait()
        total = time.perf_counter() - start
        if code != 0:
            raise RuntimeError("cold dvc repro failed; its output ends with:\n" + "\n".join(lines[-30:]))
        ends = [t for _, t in marks[1:]] + [total]
        result["repro_s"] = total
        result["stages_s"] = {name: end - t for (name, t), end in zip(marks, ends)}
        result["recorded"] = recorded(clone)
        seconds, _ = _dvc(clone, "repro")
        result["noop_after_s"] = seconds
        if install:
            result["total_with_install_s"] = result["install_s"] + total
        return result
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)


def read_cold(repo: Path) -> dict | None:
    path = repo / COLD_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def run(opts: Options) -> dict:
    repo = Path(opts.repo)
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_", dir=opts.workdir) as d:
        if opts.smoke:  # never a repro of the project in the smoke run
            live = noop(smoke_project(Path(d)), runs=1)
            live["project"] = "a throwaway one-stage project (smoke)"
        else:
            live = noop(repo)
            live["project"] = "this project"
    return {
        "benchmark": "pipeline",
        "smoke": opts.smoke,
        "noop": live,
        "recorded": recorded(repo),
        "cold": read_cold(repo),
    }


def main() -> None:
    parser = add_options(
        argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    )
    parser.add_argument("--cold", action="store_true", help=f"run a cold repro in a throwaway clone, write {COLD_FILE}")
    parser.add_argument("--install", action="store_true", help="with --cold: time a fresh `make install` first")
    parser.add_argument("--keep", action="store_true", help="with --cold: keep the clone (its path is printed)")
    parser.add_argument("--out", default=None, help="also write the result to this JSON file")
    args = parser.parse_args()
    opts = options(args)
    if args.cold:
        result = cold(Path(opts.repo), args.install, opts.workdir, args.keep)
        from lapla.io import atomic_file

        out = Path(opts.repo) / COLD_FILE
        with atomic_file(out) as f:
            f.write(json.dumps(result, indent=1, sort_keys=True) + "\n")
        log(f"wrote {out}")
    else:
        result = run(opts)
    text = json.dumps(result, indent=1, sort_keys=True)
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
