"""The driver protocol (``common.proto``, ``egodriver.proto``) and its generated stubs.

The ``*_pb2*.py`` stubs are build outputs (git-ignored): :func:`generate` runs grpcio-tools'
protoc into this folder when a stub is missing or older than a ``.proto`` file, on first import
of this package (and ``make install`` runs it too). It writes into a temporary folder and moves the
files in, under an exclusive lock on this folder, so parallel processes never see half-written
stubs. The protos import each other as ``lapla/serve/proto/<name>.proto`` and protoc runs from the
folder holding the ``lapla`` package, so the generated imports read
``from lapla.serve.proto import common_pb2`` and work inside the package.

    from lapla.serve.proto import common_pb2, egodriver_pb2, egodriver_pb2_grpc
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]  # the folder that holds the `lapla` package
PROTOS = ("common.proto", "egodriver.proto")
# The AlpaSim release whose protocol these files follow (alpasim_grpc 0.54.0): VersionId.grpc_api_version,
# the value AlpaSim's runtime compares with its own API_VERSION_MESSAGE.
API_VERSION = (0, 54, 0)


def _outputs() -> list[Path]:
    return [HERE / f"{Path(p).stem}{suffix}.py" for p in PROTOS for suffix in ("_pb2", "_pb2_grpc")]


def up_to_date() -> bool:
    newest = max((HERE / p).stat().st_mtime for p in PROTOS)
    return all(out.is_file() and out.stat().st_mtime >= newest for out in _outputs())


def generate(force: bool = False) -> list[Path]:
    """Generate the stubs (when missing or stale, or always with ``force``); returns their paths."""
    if not force and up_to_date():
        return _outputs()
    fd = os.open(HERE, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        if not force and up_to_date():  # another process generated them while we waited
            return _outputs()
        from grpc_tools import protoc

        tmp = Path(tempfile.mkdtemp(prefix=".protoc-", dir=HERE))
        try:
            args = ["grpc_tools.protoc", f"-I{ROOT}", f"--python_out={tmp}", f"--grpc_python_out={tmp}"]
            args += [str(HERE / p) for p in PROTOS]
            if protoc.main(args) != 0:
                raise RuntimeError(f"protoc failed on {', '.join(PROTOS)} (see its message above)")
            made = tmp / HERE.relative_to(ROOT)
            for out in _outputs():
                os.replace(made / out.name, out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    finally:
        os.close(fd)  # releases the lock
    return _outputs()


generate()
