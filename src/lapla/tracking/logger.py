"""Training-loop logging that survives the tracking server going away.

:func:`lightning_logger` gives Lightning an ``MLFlowLogger`` on the stage's own run (opened by
``stage_run``: Lightning never creates a run of its own, and fluent logging, system metrics and
Lightning's metrics land in that one run). It logs asynchronously (MLflow's async queue, whose
HTTP calls retry with backoff), so an outage never blocks a training step, and it keeps every batch
until MLflow reports it landed: a batch the queue gave up on (retries exhausted) is re-sent when
the stage ends (:func:`drain`, called by ``stage_run``), waiting for the server up to
``LAPLA_TRACKING_FLUSH_TIMEOUT`` seconds (default 900). It leaves the run's status to ``stage_run``
(Lightning's own logger would mark the run FINISHED when ``fit`` returns).

Under multi-process training open the run on rank 0 only, broadcast its id, and build the logger
from that id on every rank (Lightning logs from rank 0).
"""

from __future__ import annotations

import logging
import os
import threading
import time

from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

_log = logging.getLogger(__name__)
_OPEN: list[BufferingClient] = []  # the clients of this stage's loggers, drained when the stage ends
# error codes of a server that answered and refused the data (re-sending cannot help)
REJECTED = {
    "INVALID_PARAMETER_VALUE",
    "BAD_REQUEST",
    "RESOURCE_DOES_NOT_EXIST",
    "RESOURCE_ALREADY_EXISTS",
    "PERMISSION_DENIED",
    "UNAUTHENTICATED",
    "INVALID_STATE",
}


class BufferingClient(MlflowClient):
    """An MlflowClient whose asynchronous ``log_batch`` calls are kept until they have landed."""

    def __init__(self, tracking_uri: str):
        super().__init__(tracking_uri)
        self._pending: list[tuple] = []
        self._lock = threading.Lock()
        self.resent = 0

    def log_batch(self, run_id, metrics=(), params=(), tags=(), synchronous=None):
        op = super().log_batch(run_id, metrics=metrics, params=params, tags=tags, synchronous=synchronous)
        if op is not None:  # asynchronous: keep the data until the operation is known to have succeeded
            with self._lock:
                self._pending.append((run_id, list(metrics), list(params), list(tags), op))
                if len(self._pending) > 256:
                    self._prune()
        return op

    def _prune(self) -> None:
        keep = []
        for item in self._pending:
            futures = getattr(item[-1], "_operation_futures", None)
            if futures is None or not all(f.done() for f in futures) or any(f.exception() for f in futures):
                keep.append(item)
        self._pending = keep

    def drain(self, timeout: float | None = None) -> int:
        """Wait for every asynchronous batch; re-send those that failed (synchronously, retrying
        until ``timeout`` seconds have passed). Returns how many batches were re-sent."""
        timeout = float(os.environ.get("LAPLA_TRACKING_FLUSH_TIMEOUT", 900)) if timeout is None else timeout
        with self._lock:
            pending, self._pending = self._pending, []
        failed = []
        for item in pending:
            try:
                item[-1].wait()
            except Exception:  # noqa: BLE001 - any failure: the batch is re-sent below
                failed.append(item)
        deadline = time.monotonic() + timeout
        for run_id, metrics, params, tags, _ in failed:
            while True:
                try:
                    super().log_batch(run_id, metrics=metrics, params=params, tags=tags, synchronous=True)
                    break
                except Exception as e:  # noqa: BLE001 - connection errors, 5xx, ...
                    if isinstance(e, MlflowException) and e.error_code in REJECTED:  # refused, not an outage
                        _log.warning("the tracking server rejected a logged batch: %s", e.message)
                        break
                    if time.monotonic() > deadline:
                        raise MlflowException(
                            f"{len(failed)} metric batches could not be sent to "
                            f"{self.tracking_uri} within {timeout:.0f} s: {e}"
                        ) from None
                    _log.warning(
                        "tracking server %s unreachable, re-sending %d batches: %s",
                        self.tracking_uri,
                        len(failed),
                        type(e).__name__,
                    )
                    time.sleep(2.0)
        self.resent += len(failed)
        return len(failed)


def lightning_logger(run, tracking_uri: str | None = None):
    """Lightning's MLFlowLogger on ``run`` (an ActiveRun or a run id), asynchronous and buffered."""
    import mlflow
    from lightning.pytorch.loggers import MLFlowLogger

    class StageLogger(MLFlowLogger):
        def finalize(self, status: str = "success") -> None:
            """Leave the run open: ``stage_run`` ends it and drains this logger with the stage."""

    run_id = run if isinstance(run, str) else run.info.run_id
    uri = tracking_uri or mlflow.get_tracking_uri()
    logger = StageLogger(run_id=run_id, tracking_uri=uri, synchronous=False)
    logger._mlflow_client = client = BufferingClient(uri)
    _OPEN.append(client)
    return logger


def drain(timeout: float | None = None) -> int:
    """Drain every logger opened since the last call (``stage_run`` calls it when a stage ends)."""
    total = 0
    while _OPEN:
        total += _OPEN.pop().drain(timeout)
    return total
