"""Atomic writes: a failed stage never leaves a half-written output or destroys the last good one;
safe reads of weights that name the file when it is damaged."""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_directory(target: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary directory that replaces ``target`` only if the block succeeds."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(target, old)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_file(target: str | Path, mode: str = "w") -> Iterator:
    """Open a temporary sibling of ``target`` for writing; move it into place on success."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        with open(tmp, mode) as f:
            yield f
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


class DamagedFile(ValueError):
    """A file that exists but cannot be read as what it should be (truncated, corrupted)."""


def load_safetensors(path: str | Path) -> dict:
    """The tensors of a safetensors file; :class:`DamagedFile` naming the file when it is truncated
    or is not one (safetensors never unpickles, so nothing in the file runs)."""
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except FileNotFoundError:
        raise
    except Exception as e:  # noqa: BLE001 - SafetensorError, OSError: all mean the same here
        raise DamagedFile(
            f"{path}: not a readable safetensors file ({type(e).__name__}: {e}); restore it "
            "(`dvc checkout`, or re-run the stage that wrote it)"
        ) from None
