"""lapla pins numpy's and torch's CPU kernels to AVX2 on x86-64, so runs reproduce across CPU models."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

import lapla


def test_pins_set_unset_keys_only_and_can_be_turned_off(monkeypatch):
    monkeypatch.setattr(platform, "machine", lambda: "x86_64")
    for key in lapla.CPU_PINS:
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE")  # a user's own choice wins
    monkeypatch.delenv("LAPLA_CPU_PINS", raising=False)
    pins = lapla.pin_cpu_kernels()
    assert pins["ATEN_CPU_CAPABILITY"] == "avx2" and "AVX512F" in pins["NPY_DISABLE_CPU_FEATURES"].split()
    assert pins["ONEDNN_MAX_CPU_ISA"] == "AVX512_CORE" == os.environ["ONEDNN_MAX_CPU_ISA"]
    monkeypatch.delenv("ATEN_CPU_CAPABILITY")
    monkeypatch.setenv("LAPLA_CPU_PINS", "0")
    assert lapla.pin_cpu_kernels() == {} and "ATEN_CPU_CAPABILITY" not in os.environ
    monkeypatch.setenv("LAPLA_CPU_PINS", "1")
    monkeypatch.setattr(platform, "machine", lambda: "aarch64")  # numpy there has no AVX-512 targets to name
    assert lapla.pin_cpu_kernels() == {} and "ATEN_CPU_CAPABILITY" not in os.environ


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"), reason="x86-64 pins")
def test_a_fresh_process_runs_numpy_and_torch_without_avx512():
    code = (
        "import lapla, numpy, torch\n"
        "from numpy.core._multiarray_umath import __cpu_dispatch__ as d, __cpu_features__ as f\n"
        "import json; print(json.dumps({'numpy': [k for k in d if f[k] and k.startswith('AVX512')],"
        " 'torch': torch.backends.cpu.get_cpu_capability(), 'missed': lapla.cpu_pins_missed()}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in lapla.CPU_PINS and k != "LAPLA_CPU_PINS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    found = json.loads(out.stdout.strip().splitlines()[-1])
    assert found["numpy"] == [] and found["torch"] in ("AVX2", "DEFAULT") and found["missed"] == []
