"""Print, for a shell to ``eval``, uv's index arguments for pip's configuration.

uv does not read pip's configuration (pip.conf, PIP_* variables). Where pip is told to look in a
local wheel folder or extra indexes (where the CPU build of torch lies, for one), uv must be told
the same, or it resolves ``torch==2.13.0`` to PyPI's multi-GB CUDA build. This reads what
``pip config list`` shows (every scope; the later one wins for a key, as in pip) and prints the
matching uv options (``--index-url``, ``--extra-index-url``, ``--find-links``,
``--allow-insecure-host``) as the bash array ``UV_INDEX_ARGS``, and pip's certificate bundle
(``cert``) as ``export SSL_CERT_FILE=...``, which uv reads. Standard library only: it runs before
the project's venv has anything in it.

Usage: python3 scripts/uv_index_args.py [PYTHON]   (PYTHON: whose pip to ask; default this one)
"""

from __future__ import annotations

import shlex
import subprocess
import sys

OPTIONS = {
    "index-url": "--index-url",
    "extra-index-url": "--extra-index-url",
    "find-links": "--find-links",
    "trusted-host": "--allow-insecure-host",
}


def pip_config(python: str) -> dict[str, str]:
    """{key: value} of ``pip config list`` (``global.find-links='/x'`` -> find-links: /x)."""
    out = subprocess.run([python, "-m", "pip", "config", "list"], capture_output=True, text=True, check=True).stdout
    config = {}
    for line in out.splitlines():
        name, sep, value = line.partition("=")
        if not sep or "." not in name:
            continue
        key = name.rsplit(".", 1)[1]
        config[key] = " ".join(shlex.split(value))  # the value is quoted by pip
    return config


def uv_args(config: dict[str, str]) -> list[str]:
    args = []
    for key, flag in OPTIONS.items():
        for value in config.get(key, "").split():
            args += [flag, value]
    return args


def shell_lines(config: dict[str, str]) -> list[str]:
    lines = [f"UV_INDEX_ARGS=({' '.join(shlex.quote(a) for a in uv_args(config))})"]
    if config.get("cert"):
        lines.append(f"export SSL_CERT_FILE={shlex.quote(config['cert'])}")
    return lines


if __name__ == "__main__":
    print("\n".join(shell_lines(pip_config(sys.argv[1] if len(sys.argv) > 1 else sys.executable))))
