"""Process start-up: the imports every stage, server and test process pays, with the venv's
bytecode against compiling from source.

Each stage of the pipeline, each ``lapla serve``, each closed-loop worker and most slow tests are a
new Python process that imports torch, MLflow, Lightning or MetaDrive first. Where
``PYTHONDONTWRITEBYTECODE`` is set (as on the CI machines), Python never writes the ``__pycache__``
files itself, so unless the install compiled them (``scripts/install.sh`` does) every process
compiles those packages from source again. Per target, a fresh ``python -c "import ..."`` is timed
(wall, round-robin) two ways, in one run:

* ``bytecode``: as installed (the venv's ``__pycache__``);
* ``source``: ``-X pycache_prefix=<a folder>`` with ``PYTHONDONTWRITEBYTECODE=1``: Python looks for
  bytecode only in that folder, which holds the standard library's (compiled into it first, as an
  installed Python has it) and none of the venv's, and writes none: a venv that was never compiled.

Also the venv's share of modules with bytecode (what the install left). Ratios are source ÷
bytecode of the p50s.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_startup.py [--smoke]
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Options, log, main_for, ratio, round_robin, stats  # noqa: E402

# what the processes of the pipeline import first (the stage scripts import lapla.tracking, i.e.
# MLflow; the training stages Lightning; a closed-loop worker MetaDrive; `lapla serve` the planner)
TARGETS = {
    "torch": "import torch",
    "mlflow": "import mlflow",
    "lightning": "import lightning",
    "metadrive": "import metadrive.envs",
    "finetune stage": "import lapla.tracking, lapla.vla.train",
    "lapla serve": "import lapla.serve.server, lapla.vla.planner",
}
SMOKE_TARGETS = {"json": "import json"}


def bytecode_share(site: Path) -> dict:
    """Of the ``.py`` files under ``site``, how many have this interpreter's bytecode beside them."""
    tag = sys.implementation.cache_tag
    sources = compiled = 0
    for path in site.rglob("*.py"):
        sources += 1
        compiled += (path.parent / "__pycache__" / f"{path.stem}.{tag}.pyc").is_file()
    return {"modules": sources, "with_bytecode": compiled, "share": compiled / sources if sources else None}


def python(statement: str, env: dict, extra: list[str]):
    """A callable that runs ``statement`` in a fresh interpreter (``extra``: its options)."""
    return lambda: subprocess.run([sys.executable, *extra, "-c", statement], env=env, check=True, capture_output=True)


def run(opts: Options) -> dict:
    targets = SMOKE_TARGETS if opts.smoke else TARGETS
    warmup, runs = (0, 1) if opts.smoke else (1, 3)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MLFLOW_DISABLE_TELEMETRY": "true"}
    site = Path(sysconfig.get_paths()["purelib"])
    out: dict = {
        "benchmark": "startup",
        "smoke": opts.smoke,
        "runs": runs,
        "warmup": warmup,
        "venv": bytecode_share(site),
        "targets": {},
    }
    with tempfile.TemporaryDirectory(dir=opts.workdir) as prefix:
        stdlib = sysconfig.get_paths()["stdlib"]
        # -S: no site, so no .pth file imports (and compiles) a module of the venv into the prefix
        compile_stdlib = [sys.executable, "-S", "-X", f"pycache_prefix={prefix}", "-m", "compileall", "-qq", "-j", "0"]
        compile_stdlib.append(stdlib)
        # (exit code 1 for the standard library's deliberately broken lib2to3 test data: not checked)
        subprocess.run(compile_stdlib, env={**env, "PYTHONDONTWRITEBYTECODE": ""}, capture_output=True)
        # where the source mode would write the venv's bytecode (the venv's path as given, and resolved)
        venv_bytecode = {Path(prefix + str(site.absolute())), Path(prefix + str(site.resolve()))}
        modes = {
            "bytecode": (env, []),
            "source": ({**env, "PYTHONDONTWRITEBYTECODE": "1"}, ["-X", f"pycache_prefix={prefix}"]),
        }
        for name, statement in targets.items():
            calls = {mode: python(statement, mode_env, extra) for mode, (mode_env, extra) in modes.items()}
            ms = round_robin(calls, runs, warmup)  # bytecode, source, bytecode, ...
            assert not any(p.exists() for p in venv_bytecode), "the prefix holds bytecode of the venv"
            s = {mode: stats([t / 1e3 for t in v]) for mode, v in ms.items()}  # seconds
            out["targets"][name] = {
                "statement": statement,
                "s": s,
                "source_over_bytecode_p50": ratio(s["source"], s["bytecode"]),
            }
            log(
                f"startup {name}: bytecode {s['bytecode']['p50']:.2f} s, source {s['source']['p50']:.2f} s "
                f"({out['targets'][name]['source_over_bytecode_p50']:.2f}x)"
            )
    return out


if __name__ == "__main__":
    main_for(run, __doc__)
