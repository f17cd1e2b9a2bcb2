"""The finetune stage under ``base.launcher: torchrun`` (2 CPU processes over gloo) against one
process with the same global batch: same metrics, one MLflow run, outs written by rank 0 only.

Both runs go through the stage's real entry (``python -m lapla.launch pipeline/finetune.py``) in
a scratch project: the repo's params.yaml with the tiny VLA of test_vla_common, synthetic frames
and a tiny frozen prior. DDP gives each rank ``vla.train.batch_size`` samples (Lightning shards
the epoch's order rank by rank), so the 2-process run uses half the per-rank batch of the
1-process run. The variant is M3_no_vqa: the VQA loss is a mean over a batch's answer tokens,
which DDP averages per rank (the per-rank token counts differ), while the Best-of-N plan loss is
a per-sample mean and averages exactly.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time

import pytest
from conftest import FrameFactory, venv_env
from test_vla_common import finetune_project, run_finetune, write_dataset, write_prior

GLOBAL_BATCH, STEPS = 4, 4  # 8 train frames: 2 steps an epoch, 2 epochs (validation after each)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("torchrun")
    data = write_dataset(tmp / "data", FrameFactory(), n_train=8, n_val=4)
    prior = write_prior(tmp)
    out = {}
    for name, launcher, devices in (("one", "local", 1), ("two", "torchrun", 2)):
        root = finetune_project(tmp / name, data, prior, launcher, devices, GLOBAL_BATCH, variant="M3_no_vqa")
        t0 = time.perf_counter()
        proc = run_finetune(root, timeout=400)
        print(f"{name} ({launcher}, {devices} process(es)): {time.perf_counter() - t0:.1f} s")
        assert proc.returncode == 0, f"{name}:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
        out[name] = (root, proc)
    return out


@pytest.mark.slow
def test_two_processes_match_one(runs):
    one, two = (json.loads((runs[k][0] / "reports" / "finetune" / "metrics.json").read_text()) for k in ("one", "two"))
    assert one["global_step"] == two["global_step"] == STEPS
    keys = [k for k in one if k.startswith(("val/", "val_blank/"))]
    assert {"val/l2_1s", "val/l2_2s", "val/l2_3s", "val/l2_avg"} <= set(keys)
    for k in keys:
        assert two[k] == pytest.approx(one[k], rel=1e-4, abs=1e-5), (k, one[k], two[k])
    assert one["trainable_parameters"] == two["trainable_parameters"]
    assert one["world_size"] == 1 and two["world_size"] == 2  # the DDP run really ran 2 processes
    print(
        "1 process vs 2 (torchrun, gloo): val L2 1s/2s/3s "
        + " | ".join(f"{one[k]:.6f} / {two[k]:.6f}" for k in ("val/l2_1s", "val/l2_2s", "val/l2_3s"))
    )


@pytest.mark.slow
def test_rank_zero_alone_tracks_and_writes(runs):
    for name in ("one", "two"):
        root = runs[name][0]
        record = json.loads((root / "reports" / "finetune" / "mlflow_run.json").read_text())
        with sqlite3.connect(root / "mlflow.db") as db:
            rows = db.execute("SELECT run_uuid, status FROM runs").fetchall()
            params = dict(db.execute("SELECT key, value FROM params WHERE run_uuid = ?", (record["run_id"],)))
            metric_keys = {
                r[0] for r in db.execute("SELECT DISTINCT key FROM metrics WHERE run_uuid = ?", (record["run_id"],))
            }
        assert rows == [(record["run_id"], "FINISHED")], rows  # one run: rank 1 opened none
        assert params["base.launcher"] == ("torchrun" if name == "two" else "local")
        assert {"finetune/val/l2_3s", "val/l2_3s"} <= metric_keys  # the stage's and Lightning's, one run
        planner = root / "models" / "planner"
        assert (planner / "config.json").is_file()
        assert (root / "models" / "finetune" / "last.ckpt").is_file()
        leftovers = [p.name for p in (root / "models" / "finetune").iterdir() if p.name.startswith(".")]
        assert not leftovers, leftovers  # no temporary checkpoint of another rank
    # rank 1 printed no stage summary (it trains only)
    out = runs["two"][1].stdout
    assert out.count("finetune: M3_no_vqa: val L2") == 1, out[-2000:]


def test_launch_rejects_a_missing_script(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "lapla.launch", "nope.py"], cwd=tmp_path, capture_output=True, text=True, env=venv_env()
    )
    assert proc.returncode == 2 and "nope.py: no such script" in proc.stderr
