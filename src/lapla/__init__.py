"""lapla: the reproducible pipeline for LaPla, a latent-aligned VLA driving planner.

Importing ``lapla`` pins numpy's and torch's CPU kernels to AVX2 on x86-64 (:data:`CPU_PINS`),
before either is imported: their AVX-512 kernels round differently (numpy's AVX-512 transcendental
functions, oneDNN's kernels under torch, torch's vectorised ATen loops), so on a CPU with AVX-512
the simulator's episodes, and everything trained on them, came out different from a CPU without
it. Each stage's entry point imports ``lapla`` first, and its child processes inherit the
environment. A value already set in the environment wins; ``LAPLA_CPU_PINS=0`` leaves the kernels
to the libraries (README: "Reproducing the committed numbers").
"""

import os
import platform
import sys

__version__ = "0.1.0"

CPU_PINS = {
    # numpy 1.26's dispatched AVX-512 targets (numpy skips a listed target the CPU does not have)
    "NPY_DISABLE_CPU_FEATURES": "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL",
    "ATEN_CPU_CAPABILITY": "avx2",  # torch's ATen CPU kernels
    "ONEDNN_MAX_CPU_ISA": "AVX2",  # oneDNN, behind some of torch's CPU ops (the prior's training changed with it)
}


def pin_cpu_kernels() -> dict[str, str]:
    """Set :data:`CPU_PINS` in ``os.environ`` (x86-64 only; unset keys only); the pins in effect."""
    if os.environ.get("LAPLA_CPU_PINS", "1") == "0" or platform.machine().lower() not in ("x86_64", "amd64"):
        return {}
    for key, value in CPU_PINS.items():
        os.environ.setdefault(key, value)
    return {key: os.environ[key] for key in CPU_PINS}


def cpu_pins_missed() -> list[str]:
    """The pinned libraries that this process imported before ``lapla`` (their kernels are not pinned)."""
    return [name for name in ("numpy", "torch") if name in _IMPORTED_BEFORE]


_IMPORTED_BEFORE = {name for name in ("numpy", "torch") if name in sys.modules}
pin_cpu_kernels()
