"""Damaged inputs are refused naming the file, and a full disk loses nothing: a corrupted or
truncated Parquet shard, a truncated safetensors file (planner, prior, baseline), ENOSPC while a
dataset or a checkpoint is written (the previous one stays whole, no partial file is left)."""

from __future__ import annotations

import errno
import shutil
from pathlib import Path

import pytest
from conftest import FrameFactory
from test_vla_common import tiny_planner, write_dataset

from lapla.io import DamagedFile


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("damaged") / "data", FrameFactory())


def test_a_corrupted_or_truncated_shard_is_refused_by_name(dataset, tmp_path):
    from lapla.data.shards import iter_frames, read_layout, shard_paths, write_manifest

    root = tmp_path / "data"
    shutil.copytree(dataset, root)
    write_manifest(root, {})
    read_layout(root)  # intact: fine
    shard = shard_paths(root, "val")[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: Parquet may still parse it, the manifest does not match
    shard.write_bytes(bytes(data))
    with pytest.raises(DamagedFile, match=f"{shard.name}: its sha256 differs"):
        read_layout(root)
    truncate(shard)
    (root / "manifest.json").unlink()  # no manifest to compare with: Parquet's own error, named
    with pytest.raises(DamagedFile, match=f"{shard}: not a readable Parquet shard"):
        list(iter_frames(root, "val"))


def test_a_truncated_safetensors_file_is_refused_by_name(tmp_path):
    from lapla.prior.frozen import WEIGHTS, load_prior
    from lapla.vla.planner import TRAINED, Planner

    planner = tiny_planner(tmp_path, FrameFactory())
    truncate(planner / TRAINED)
    with pytest.raises(DamagedFile, match=f"{planner / TRAINED}: not a readable safetensors file"):
        Planner.load(planner)
    prior = tmp_path / "prior"
    assert (prior / WEIGHTS).is_file()
    truncate(prior / WEIGHTS, 0.1)
    with pytest.raises(DamagedFile, match=f"{prior / WEIGHTS}: not a readable safetensors file"):
        load_prior(prior)


def test_a_full_disk_while_writing_a_dataset_keeps_the_previous_one(dataset, tmp_path, monkeypatch):
    """The extract writes its dataset inside an atomic directory: ENOSPC on the second shard leaves
    the previous dataset byte-identical and no temporary folder behind."""
    import pyarrow.parquet as pq

    from lapla.data.shards import FrameShardWriter, file_sha256
    from lapla.io import atomic_directory

    target = tmp_path / "extract"
    shutil.copytree(dataset, target)
    before = {p: file_sha256(p) for p in sorted(target.rglob("*")) if p.is_file()}
    calls, real = [], pq.write_table

    def full_disk(table, where, **kw):
        calls.append(where)
        if len(calls) == 2:
            real(table, where, **kw)  # half-written, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device", str(where))
        return real(table, where, **kw)

    monkeypatch.setattr(pq, "write_table", full_disk)
    factory = FrameFactory()
    with pytest.raises(OSError, match="No space left on device"):
        with atomic_directory(target) as tmp:
            w = FrameShardWriter(tmp / "frames" / "train", factory.layout, shard_frames=2)
            for i in range(6):
                w.write(factory(step=i))
            w.flush()
    assert {p: file_sha256(p) for p in sorted(target.rglob("*")) if p.is_file()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["extract"]  # no .tmp folder left


def test_a_full_disk_while_writing_a_checkpoint_keeps_the_last_one(tmp_path):
    from lapla.vla.train import LAST, LastCheckpoint

    last = tmp_path / LAST
    last.write_bytes(b"the previous checkpoint")

    class FullDisk:
        is_global_zero = True

        def save_checkpoint(self, path, weights_only=None):
            Path(path).write_bytes(b"half a checkpoint")
            raise OSError(errno.ENOSPC, "No space left on device", str(path))

    with pytest.raises(OSError, match="No space left on device"):
        LastCheckpoint(last).save(FullDisk())
    assert last.read_bytes() == b"the previous checkpoint"
    assert sorted(p.name for p in tmp_path.iterdir()) == [LAST]
