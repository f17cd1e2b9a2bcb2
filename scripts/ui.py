"""`make ui`: the MLflow UI on the local store, opened on the runs table of the project's
experiment with the headline columns shown.

1. The store (``<repo>/mlflow.db``) must hold runs of the experiment (``base.experiment``, ``lapla``):
   otherwise the script says so and exits 1 without starting a server.
2. It writes the saved view ``lapla-headline`` into the experiment: the experiment tag
   ``mlflow.sharedViewState.lapla-headline``, the format in which MLflow 3.18's runs page stores a
   view the user saves or shares (a JSON envelope ``{name, createdAt, updatedAt, state}`` whose
   ``state`` is the JSON of the table's columns). The runs page loads it when the URL carries
   ``viewStateShareKey=lapla-headline``; MLflow has no server-side setting for default columns.
3. It starts ``mlflow server`` on 127.0.0.1 (``--port``, ``make ui UI_PORT=...``), polls
   ``/health`` and prints the URL only once the server answers.
4. Ctrl-C (SIGINT) or SIGTERM stops the server (SIGTERM to its process group, so that its uvicorn
   worker goes too; SIGKILL after 20 s) and exits 0.

Usage::

    python scripts/ui.py [--port 5000] [--store mlflow.db] [--experiment lapla]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# The runs table's headline columns, in MLflow's column keys (``<type>.`<name>```). The commit is
# the "Version" attribute column: the UI shows no tag column for ``mlflow.*`` tags, and reads
# ``mlflow.source.git.commit`` into that column.
HEADLINE_METRICS = (
    "closed_loop/success_rate",
    "closed_loop/fault_collision_rate",
    "closed_loop/offroad_rate",
    "closed_loop/route_completion",
    "open_loop/uniad/l2_3s",
)
HEADLINE_PARAMS = ("vla.variant", "vla.seed")
HEADLINE_COLUMNS = (
    ["attributes.`Version`"] + [f"metrics.`{m}`" for m in HEADLINE_METRICS] + [f"params.`{p}`" for p in HEADLINE_PARAMS]
)
VIEW_KEY = "lapla-headline"
WORKFLOW_TYPE = "machine_learning"  # the UI's "Model training" mode (its URL param ``workflowType``)
VIEW_TAG = f"mlflow.sharedViewState.{VIEW_KEY}"  # the tag prefix MLflow 3.18's runs page reads saved views from
VIEW_NAME = "lapla headline"


class UiError(RuntimeError):
    """The store has nothing to show, or the server did not start (the message says which)."""


def experiment_with_runs(store: Path, name: str) -> str:
    """The id of experiment ``name`` in the SQLite store ``store``; UiError when the store, the
    experiment or its runs are missing (nothing is created: MLflow would create an empty store)."""
    if not store.is_file():
        raise UiError(f"no MLflow store at {store}: run `make repro` first (it logs the pipeline's runs there)")
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{store}")
    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        raise UiError(f"{store} has no experiment {name!r}: run `make repro` first")
    if not client.search_runs([experiment.experiment_id], max_results=1):
        raise UiError(f"experiment {name!r} in {store} has no runs: run `make repro` first")
    return experiment.experiment_id


def write_headline_view(store: Path, experiment_id: str) -> None:
    """Set the saved view ``lapla-headline`` (the headline columns) on the experiment, unless it
    holds these columns already."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{store}")
    state = json.dumps({"selectedColumns": HEADLINE_COLUMNS, "columnOrder": HEADLINE_COLUMNS})
    current = client.get_experiment(experiment_id).tags.get(VIEW_TAG)
    if current and json.loads(current).get("state") == state:
        return
    now = int(time.time() * 1000)
    client.set_experiment_tag(
        experiment_id, VIEW_TAG, json.dumps({"name": VIEW_NAME, "createdAt": now, "updatedAt": now, "state": state})
    )


def runs_url(base_url: str, experiment_id: str) -> str:
    """The experiment's runs table with the saved headline view, in the UI's "Model training" mode:
    MLflow 3.18's UI keeps one workflow mode for every page (GenAI by default, in the browser's local
    storage) and takes ``workflowType`` from the URL first; in GenAI mode a run's page sits under
    "Evaluations" and the side bar lists traces and judges."""
    return f"{base_url}/#/experiments/{experiment_id}/runs?viewStateShareKey={VIEW_KEY}&workflowType={WORKFLOW_TYPE}"


def start_server(store: Path, host: str, port: int, log=None) -> subprocess.Popen:
    """``mlflow server`` on the store (artifacts beside it in ``mlartifacts/``), in a process group
    of its own; ``log``: a file for its output (default: this terminal)."""
    cmd = [
        sys.executable,
        "-m",
        "mlflow",
        "server",
        "--backend-store-uri",
        f"sqlite:///{store}",
        "--artifacts-destination",
        str(store.parent / "mlartifacts"),
        "--host",
        host,
        "--port",
        str(port),
        "--workers",
        "1",
    ]
    # no job runner: its eight Huey consumer processes serve GenAI jobs (judges, prompt optimisation), not the
    # runs table, the compare view or the registry
    env = {
        **os.environ,
        "MLFLOW_DISABLE_TELEMETRY": "true",
        "DO_NOT_TRACK": "true",
        "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
    }
    return subprocess.Popen(
        cmd, cwd=store.parent, env=env, stdout=log, stderr=subprocess.STDOUT if log else None, start_new_session=True
    )


def wait_until_up(proc: subprocess.Popen, base_url: str, timeout: float = 120.0) -> None:
    """Return once ``GET /health`` answers 200; UiError when the server exits or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{base_url}/health", timeout=5) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        try:
            code = proc.wait(timeout=0.5)  # the poll interval, and the check that it still runs
        except subprocess.TimeoutExpired:
            continue
        raise UiError(f"mlflow server exited with code {code} before answering at {base_url} (port in use?)")
    raise UiError(f"mlflow server did not answer at {base_url}/health within {timeout:.0f} s")


def stop_server(proc: subprocess.Popen, timeout: float = 20.0) -> None:
    """SIGTERM to the server's process group (``mlflow server`` and the uvicorn worker it starts,
    which would outlive it), then SIGKILL to the group if any of them still runs ``timeout``
    seconds later."""
    import psutil

    try:
        workers = psutil.Process(proc.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        workers = []
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:  # none of them runs
        proc.wait()
        return
    deadline = time.monotonic() + timeout
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pass
    _, alive = psutil.wait_procs(workers, timeout=max(0.0, deadline - time.monotonic()))
    if alive or proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()


def open_ui(store: Path, experiment: str, host: str, port: int, log=None) -> tuple[subprocess.Popen, str]:
    """Check the store, write the headline view, start the server and wait for it: (process, URL)."""
    experiment_id = experiment_with_runs(store, experiment)
    write_headline_view(store, experiment_id)
    base_url = f"http://{host}:{port}"
    proc = start_server(store, host, port, log)
    try:
        wait_until_up(proc, base_url)
    except BaseException:
        stop_server(proc)
        raise
    return proc, runs_url(base_url, experiment_id)


class _Stop(Exception):
    """SIGTERM, turned into an exception like Ctrl-C's KeyboardInterrupt."""


def _raise_stop(signum, frame):
    raise _Stop


def main(argv: list[str] | None = None) -> int:
    from lapla.config import load_section

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--port", type=int, default=5000)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--store", type=Path, default=REPO / "mlflow.db", help="the SQLite store")
    parser.add_argument("--experiment", default=None, help="default: base.experiment of params.yaml")
    args = parser.parse_args(argv)
    experiment = args.experiment or load_section("base", REPO / "params.yaml").experiment
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C even where the caller ignored SIGINT
    signal.signal(signal.SIGTERM, _raise_stop)
    proc = None
    try:
        proc, url = open_ui(args.store.resolve(), experiment, args.host, args.port)
        print(f"MLflow UI, experiment {experiment!r} (runs table, headline columns): {url}", flush=True)
        code = proc.wait()
        print(f"ui: mlflow server exited with code {code}", file=sys.stderr)
        return code or 1
    except UiError as e:
        print(f"ui: {e}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, _Stop):
        print("ui: stopping the MLflow server", file=sys.stderr)
        return 0
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the clean-up short
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if proc is not None:
            stop_server(proc)
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
