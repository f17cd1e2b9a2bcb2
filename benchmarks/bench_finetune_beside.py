"""The finetune stage's two variants one after the other against side by side, in one run.

The stage's real entry (``python -m lapla.launch pipeline/finetune.py``) in a scratch project:
the project's params.yaml with ``vla.train.steps`` shortened (``--steps``, default 600), the
project's extracted data (``vla.data``) and frozen prior (``freeze.output``), a fresh checkpoint
folder for every run (nothing resumes). Three runs: LaPla alone (``vla.variant``), the
``ar_tokens`` baseline alone (``--variant ar_tokens``), then both (``--beside ar_tokens``, as
dvc.yaml's cmd; side by side where the machine has a core per variant). Reports each run's wall
time, each variant's ``train_seconds`` / ``backbone_seconds`` / ``stage_seconds`` and val L2@3s
(the same in both modes: the check that side by side trains the same planners), the load average
after each run, and the ratio (alone + alone) / both.

Needs the pipeline's ``extract`` and ``freeze`` outputs; takes about 5 minutes at 600 steps on 2
cores. Not part of ``make bench``.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_finetune_beside.py [--steps 600] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import REPO, load_average, machine  # noqa: E402

RUNS = (("alone", []), ("alone_ar_tokens", ["--variant", "ar_tokens"]), ("beside", ["--beside", "ar_tokens"]))
KEYS = ("train_seconds", "backbone_seconds", "stage_seconds", "val/l2_3s")


def scratch_params(root: Path, steps: int) -> None:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for path in (REPO / params["vla"]["data"], REPO / params["freeze"]["output"]):
        if not path.exists():
            raise SystemExit(f"bench_finetune_beside: {path.relative_to(REPO)} is missing: run `dvc repro freeze`")
    params["base"]["tracking_uri"] = "sqlite:///mlflow.db"
    params["freeze"]["output"] = str(REPO / params["freeze"]["output"])
    params["vla"]["data"] = str(REPO / params["vla"]["data"])
    params["vla"]["train"]["steps"] = steps
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def run(steps: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PATH": f"{REPO / '.venv' / 'bin'}{os.pathsep}{os.environ['PATH']}"}
    for var in ("DVC_ROOT", "DVC_STAGE", "MLFLOW_TRACKING_URI"):
        env.pop(var, None)
    out = {"steps": steps, "machine": machine(), "load_before": load_average(), "runs": {}}
    with tempfile.TemporaryDirectory(prefix="lapla_beside_") as tmp:
        for name, args in RUNS:
            root = Path(tmp) / name
            root.mkdir()
            scratch_params(root, steps)
            cmd = [sys.executable, "-m", "lapla.launch", str(REPO / "pipeline" / "finetune.py"), *args]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode:
                raise SystemExit(f"bench_finetune_beside: {name} failed:\n{proc.stderr[-3000:]}")
            got = {"wall_s": wall, "load_after": load_average()}
            for report in ("finetune", "finetune_ar_tokens"):
                path = root / "reports" / report / "metrics.json"
                if path.is_file():
                    metrics = json.loads(path.read_text())
                    got[report] = {k: metrics[k] for k in KEYS}
            out["runs"][name] = got
            print(f"{name}: {wall:.1f} s", file=sys.stderr, flush=True)
    r = out["runs"]
    out["sequential_s"] = r["alone"]["wall_s"] + r["alone_ar_tokens"]["wall_s"]
    out["ratio"] = out["sequential_s"] / r["beside"]["wall_s"]
    out["same_val_l2"] = all(
        r["beside"][rep]["val/l2_3s"] == r[alone][rep]["val/l2_3s"]
        for rep, alone in (("finetune", "alone"), ("finetune_ar_tokens", "alone_ar_tokens"))
    )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=600, help="vla.train.steps of every run (default 600)")
    ap.add_argument("--out", help="also write the result to this JSON file")
    args = ap.parse_args()
    result = run(args.steps)
    text = json.dumps(result, indent=1, sort_keys=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
