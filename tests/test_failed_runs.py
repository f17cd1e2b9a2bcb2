"""A failed stage loses nothing: with a bad value in its params.yaml section, plain `dvc repro`
of each stage of the real dvc.yaml fails and leaves every output of the project byte-identical
(every out is `persist: true`, and each stage validates its params before it writes), and
`lapla params check` (run by `make repro` first) refuses the same values before DVC starts.

The project is a throwaway git + DVC copy of dvc.yaml, pipeline/ and src/lapla with the shrunk
params; every dep and out the stages name exists as a small placeholder file (nothing is computed:
each stage must stop at its params)."""

from __future__ import annotations

import copy
import hashlib
import subprocess
from pathlib import Path

import pytest
import yaml
from conftest import REPO, dvc_project, tiny_params, write_params

pytestmark = pytest.mark.slow

# stage -> (params key path, a value its section refuses); quantization_report reads no params.
BAD = {
    "extract": ("extract.metadrive.train_maps", "many"),
    "prior": ("prior.train.steps", "two hundred"),
    "quantizers": ("quantizers.steps", "x"),
    "freeze": ("freeze.alias", ""),
    "finetune": ("vla.train.steps", "two hundred"),
    "eval_open": ("eval_open.plot_frames", "x"),
    "eval_closed@lapla-0": ("eval_closed.replan_hz", "fast"),
    "eval_closed@expert-0": ("eval_closed.replan_hz", "fast"),
    "eval_closed_report": ("eval_closed.replan_hz", "fast"),
    "register": ("register.alias", ""),
    "promote": ("promote.gates.max_open_l2_3s", "x"),
}


def tree_digest(root: Path, paths) -> dict[str, str]:
    out = {}
    for p in paths:
        path = root / p
        files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]
        for f in files:
            out[str(f.relative_to(root))] = hashlib.sha256(f.read_bytes()).hexdigest() if f.exists() else "missing"
    return out


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("failed-runs")
    params = tiny_params()
    env = dvc_project(root, params, extra_dirs=("configs",))
    from dvc.repo import Repo

    with Repo(str(root)) as repo:
        stages = list(repo.index.stages)
        outs = sorted({str(Path(o.fs_path).relative_to(root)) for s in stages for o in s.outs})
        deps = sorted(
            {
                str(Path(d.fs_path).relative_to(root))
                for s in stages
                for d in s.deps
                if hasattr(d, "fs_path") and not (root / Path(d.fs_path).relative_to(root)).exists()
            }
        )
    for i, p in enumerate(sorted(set(outs) | set(deps))):  # placeholders: a file, or a folder with one
        path = root / p
        if path.suffix:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(f"previous output {i}\n".encode())
        else:
            path.mkdir(parents=True, exist_ok=True)
            (path / "previous.txt").write_text(f"previous output {i}\n")
    return {"root": root, "env": env, "params": params, "outs": outs}


def with_value(params: dict, key: str, value) -> dict:
    out = copy.deepcopy(params)
    *head, last = key.split(".")
    node = out
    for k in head:
        node = node[k]
    node[last] = value
    return out


@pytest.mark.parametrize("stage", list(BAD))
def test_a_bad_param_leaves_every_output_intact(project, stage):
    root, env = project["root"], project["env"]
    key, value = BAD[stage]
    before = tree_digest(root, project["outs"])
    write_params(root, with_value(project["params"], key, value))
    try:
        proc = subprocess.run(
            ["dvc", "repro", "--single-item", stage], cwd=root, env=env, capture_output=True, text=True, timeout=300
        )
        check = subprocess.run(
            ["lapla", "params", "check"], cwd=root, env=env, capture_output=True, text=True, timeout=120
        )
    finally:
        write_params(root, project["params"])
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert key.split(".")[-1] in proc.stdout + proc.stderr, proc.stdout + proc.stderr  # the stage names the key
    assert tree_digest(root, project["outs"]) == before
    assert check.returncode == 2 and key.split(".")[-1] in check.stderr


def test_the_outputs_are_persistent_in_dvc_yaml():
    spec = yaml.safe_load((REPO / "dvc.yaml").read_text())
    loose = []
    for name, stage in spec["stages"].items():
        for kind in ("outs", "metrics", "plots"):
            for item in stage.get(kind, []):
                path, opts = next(iter(item.items())) if isinstance(item, dict) else (item, {})
                if not (opts or {}).get("persist"):
                    loose.append(f"{name}: {path}")
    assert not loose, loose
