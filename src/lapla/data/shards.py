"""Sharded Parquet storage of frames and trajectories.

Why Parquet: it is columnar (a training loader reads only the columns it needs: images and poses,
not occupancy), streamable (row groups are read one at a time with ``iter_batches``), typed (the
Arrow schema of :mod:`lapla.data.schema` travels inside every file with the layout as metadata),
compressed (zstd: semantic views and bit-packed grids shrink several-fold), readable by every data
tool (pandas, DuckDB, Spark), and already a dependency of MLflow and DVC. Shards of a fixed size
keep DVC's per-file hashing incremental and let loaders split work across processes.

Layout of a dataset directory::

    frames/<split>/shard-00000.parquet ...   (split = train | val)
    trajectories/<source>.parquet            (the prior's corpus)
    manifest.json                            (counts, layout, per-file sha256, dataset digest)

Writers build the whole directory under a temporary sibling and move it into place at the end
(:func:`lapla.io.atomic_directory`), so a failed run never leaves a half-written dataset or destroys the
previous one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterable, Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from lapla.data.schema import TRAJECTORY_SCHEMA, Frame, Layout
from lapla.io import DamagedFile, atomic_file

ROW_GROUP_ROWS = 32
COMPRESSION = "zstd"


class FrameShardWriter:
    """Writes frames of one split into ``shard-NNNNN.parquet`` files of ``shard_frames`` rows."""

    def __init__(self, directory: str | Path, layout: Layout, shard_frames: int):
        self.directory = Path(directory)
        self.layout = layout
        self.schema = layout.arrow_schema()
        self.shard_frames = shard_frames
        self.rows: list[dict] = []
        self.shards = 0
        self.frames = 0

    def write(self, frame: Frame) -> None:
        self.rows.append(frame.to_row(self.layout))
        self.frames += 1
        if len(self.rows) >= self.shard_frames:
            self.flush()

    def flush(self) -> None:
        if not self.rows:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        table = pa.Table.from_pylist(self.rows, schema=self.schema)
        path = self.directory / f"shard-{self.shards:05d}.parquet"
        pq.write_table(table, path, compression=COMPRESSION, row_group_size=ROW_GROUP_ROWS)
        self.rows = []
        self.shards += 1


def write_trajectories(path: str | Path, rows: Iterable[dict]) -> int:
    """Write trajectory-corpus rows (see ``TRAJECTORY_SCHEMA``); returns the row count."""
    rows = list(rows)
    table = pa.Table.from_pylist(rows, schema=TRAJECTORY_SCHEMA)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression=COMPRESSION, row_group_size=1024)
    return len(rows)


def shard_paths(root: str | Path, split: str | None = None) -> list[Path]:
    base = Path(root) / "frames"
    splits = [split] if split else sorted(p.name for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
    return [p for s in splits for p in sorted((base / s).glob("shard-*.parquet"))]


@contextlib.contextmanager
def _reading(path: Path):
    """Turn Parquet's errors on a damaged file into :class:`lapla.io.DamagedFile` naming it."""
    try:
        yield
    except (pa.ArrowException, OSError) as e:
        if isinstance(e, FileNotFoundError):
            raise
        raise DamagedFile(
            f"{path}: not a readable Parquet shard ({type(e).__name__}: {e}); restore the dataset "
            "(`dvc checkout data/extract`, or `dvc repro -f extract`)"
        ) from None


def verify_manifest(root: str | Path) -> None:
    """Check every data file of a dataset directory against its ``manifest.json`` sha256 (a
    truncated or corrupted shard, a file added or removed): :class:`lapla.io.DamagedFile` naming
    the first that differs. A directory without a manifest is not checked."""
    root = Path(root)
    manifest = root / "manifest.json"
    if not manifest.is_file():
        return
    try:
        files = json.loads(manifest.read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DamagedFile(f"{manifest}: not a dataset manifest ({type(e).__name__}: {e})") from None
    found = {str(p.relative_to(root)) for p in root.rglob("*.parquet")}
    for rel in sorted(set(files) | found):
        if rel not in files or rel not in found:
            raise DamagedFile(f"{root / rel}: {'not in' if rel not in files else 'missing, listed in'} {manifest.name}")
        if file_sha256(root / rel) != files[rel]:
            raise DamagedFile(
                f"{root / rel}: its sha256 differs from {manifest.name} (a truncated or corrupted file); "
                "restore the dataset (`dvc checkout data/extract`, or `dvc repro -f extract`)"
            )


def read_layout(path: str | Path) -> Layout:
    """The layout stored in a shard file, or in the first shard of a dataset directory (whose files
    are first checked against its manifest: :func:`verify_manifest`)."""
    path = Path(path)
    if path.is_dir():
        verify_manifest(path)
        shards = shard_paths(path)
        if not shards:
            raise FileNotFoundError(f"{path} holds no frame shards (expected frames/<split>/shard-*.parquet)")
        path = shards[0]
    with _reading(path):
        meta = pq.read_schema(path).metadata or {}
    if b"lapla" not in meta or b'"cameras"' not in meta[b"lapla"]:
        raise ValueError(f"{path} is not a lapla frame shard: its Parquet metadata has no frame layout under 'lapla'")
    return Layout.from_json(meta[b"lapla"])


def iter_frames(root: str | Path, split: str | None = None, columns: list[str] | None = None) -> Iterator[Frame | dict]:
    """Stream frames of a dataset directory, one row group at a time.

    With ``columns`` set, yields plain dicts of just those columns (cheap partial reads)."""
    for path in shard_paths(root, split):
        layout = read_layout(path)
        with _reading(path):
            batches = pq.ParquetFile(path).iter_batches(batch_size=ROW_GROUP_ROWS, columns=columns)
            for batch in batches:  # a damaged row group fails here, named
                rows = batch.to_pylist()
                for row in rows:
                    yield row if columns else Frame.from_row(row, layout)


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(root: str | Path, info: dict) -> dict:
    """Hash every data file under ``root`` and write ``manifest.json``; returns the manifest.

    ``dataset_digest`` is the sha256 of the sorted (relative path, file sha256) list: equal
    digests mean byte-identical datasets."""
    root = Path(root)
    files = {str(p.relative_to(root)): file_sha256(p) for p in sorted(root.rglob("*.parquet"))}
    digest = hashlib.sha256(json.dumps(sorted(files.items())).encode()).hexdigest()
    manifest = {**info, "files": files, "dataset_digest": digest}
    with atomic_file(root / "manifest.json") as f:
        json.dump(manifest, f, indent=2, sort_keys=True)
    return manifest
