#!/usr/bin/env bash
# Install requirements.lock and the project (editable) into a venv: `make install` runs this.
#
# uv does it several times faster than pip (README "Set-up"). uv does not read pip's configuration,
# so the find-links and index settings that `pip config list` shows are passed to it
# (scripts/uv_index_args.py); without them torch==2.13.0 would resolve to PyPI's CUDA build. Where uv
# cannot be installed or fails, pip installs the same lock (LAPLA_INSTALLER=pip forces that path).
#
# Usage: scripts/install.sh VENV PYTHON
set -euo pipefail
venv=${1:?usage: install.sh VENV PYTHON}
python=${2:?usage: install.sh VENV PYTHON}
uv_version=0.13.15
here=$(cd "$(dirname "$0")" && pwd)
py=$venv/bin/python

test -x "$py" || "$python" -m venv "$venv"

with_pip() {
  "$py" -m pip install -q --upgrade pip
  "$py" -m pip install -q -r requirements.lock
  "$py" -m pip install -q --no-deps -e .
}

with_uv() {
  "$py" -m pip install -q "uv==$uv_version" || return 1
  local UV_INDEX_ARGS
  eval "$("$python" "$here/uv_index_args.py" "$py")"
  # pip's semantics across indexes: the best match of the pinned version wherever it lies
  local uv=("$venv/bin/uv" pip install --python "$py" --index-strategy unsafe-best-match "${UV_INDEX_ARGS[@]}")
  "${uv[@]}" -q -r requirements.lock && "${uv[@]}" -q --no-deps -e .
}

if [ "${LAPLA_INSTALLER:-uv}" = uv ] && with_uv; then
  echo "installed requirements.lock with uv $uv_version"
else
  [ "${LAPLA_INSTALLER:-uv}" = uv ] && echo "uv failed: installing with pip instead" >&2
  with_pip
  echo "installed requirements.lock with pip"
fi
# Compile every installed module to bytecode now. uv writes no bytecode by default, and where
# PYTHONDONTWRITEBYTECODE is set (as on the machines this project is developed and tested on) Python
# never writes the caches itself, so each process would compile torch, Lightning, MLflow and
# MetaDrive from source again: `import lightning` took 14-16 s instead of 6-7, opening an MLflow
# store in a new process 3.9 s instead of 0.9 (benchmarks/bench_startup.py). Files already
# compiled are skipped (about 9 s on 2 cores); a file that does not compile on this Python (torch
# ships Python 3.12 syntax in its test helpers) stays source, which is what Python would do.
site=$("$py" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
"$py" -m compileall -qq -j 0 "$site" || true
# the lock means the CPU build of torch on a machine without a GPU (a CUDA build is several GB)
"$py" -c "import torch; torch.__version__.endswith('+cpu') or torch.cuda.is_available() or \
print(f'warning: installed torch {torch.__version__}, a CUDA build on a machine without a GPU: see pip config list')"
