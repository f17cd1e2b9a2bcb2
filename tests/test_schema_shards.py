"""The frame schema and its sharded Parquet storage, plus the atomic-write helpers."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lapla.data.schema import SCHEMA_VERSION, TRAJECTORY_SCHEMA, Layout
from lapla.data.shards import (
    FrameShardWriter,
    iter_frames,
    read_layout,
    shard_paths,
    write_manifest,
    write_trajectories,
)
from lapla.io import atomic_directory, atomic_file


def write_split(root, frames, layout, split="train", shard_frames=3):
    writer = FrameShardWriter(root / "frames" / split, layout, shard_frames)
    for frame in frames:
        writer.write(frame)
    writer.flush()
    return writer


def test_round_trip_through_shards(tmp_path, frame_factory, frames_equal):
    frames = [frame_factory(scene="s0", step=i) for i in range(5)]
    frames += [frame_factory(scene="s1", step=i, split="val") for i in range(2)]
    # the generator draws varying agent counts per step; make sure the edge cases are in
    frames[0].agents[0] = np.zeros((0, 8), np.float32)
    frames[1].agents[3] = np.arange(7 * 8, dtype=np.float32).reshape(7, 8)
    assert len({len(a) for f in frames for a in f.agents}) >= 3
    layout = frame_factory.layout
    write_split(tmp_path, frames[:5], layout, "train")
    write_split(tmp_path, frames[5:], layout, "val")
    back = list(iter_frames(tmp_path))
    assert [f.sample_id for f in back] == [f.sample_id for f in frames]  # splits sorted: train, val
    for a, b in zip(frames, back):
        frames_equal(a, b)
    assert back[1].agents[3][6, 7] == 55.0
    assert back[0].agents[0].shape == (0, 8)
    assert back[0].history_valid.dtype == bool and back[0].occupancy.dtype == bool
    assert [f.sample_id for f in iter_frames(tmp_path, "val")] == [f.sample_id for f in frames[5:]]


def test_shards_split_by_shard_frames(tmp_path, frame_factory):
    frames = [frame_factory(step=i) for i in range(7)]
    writer = write_split(tmp_path, frames, frame_factory.layout, shard_frames=3)
    paths = shard_paths(tmp_path, "train")
    assert [p.name for p in paths] == ["shard-00000.parquet", "shard-00001.parquet", "shard-00002.parquet"]
    assert [pq.read_metadata(p).num_rows for p in paths] == [3, 3, 1]
    assert (writer.frames, writer.shards) == (7, 3)
    writer.flush()  # nothing buffered: no empty shard
    assert len(shard_paths(tmp_path, "train")) == 3


def test_read_layout_from_shard_and_directory(tmp_path, frame_factory):
    write_split(tmp_path, [frame_factory()], frame_factory.layout)
    layout = read_layout(shard_paths(tmp_path)[0])
    assert layout == frame_factory.layout
    assert layout.rig == {"note": "synthetic"}
    assert read_layout(tmp_path) == layout
    meta = json.loads(pq.read_schema(shard_paths(tmp_path)[0]).metadata[b"lapla"])
    assert meta["schema_version"] == SCHEMA_VERSION


def test_read_layout_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="holds no frame shards"):
        read_layout(tmp_path)
    plain = tmp_path / "plain.parquet"
    pq.write_table(pa.table({"a": [1]}), plain)
    with pytest.raises(ValueError, match="not a lapla frame shard"):
        read_layout(plain)


def test_read_layout_of_a_trajectory_file_is_a_clear_error(tmp_path):
    path = tmp_path / "bicycle.parquet"
    write_trajectories(
        path,
        [
            {
                "trajectory_id": "a",
                "source": "bicycle",
                "split": "train",
                "kind": "straight",
                "dt": 0.5,
                "poses": [[0, 0, 0]],
            }
        ],
    )
    with pytest.raises(ValueError, match="not a lapla frame shard"):
        read_layout(path)


def test_layout_route_anchor_round_trips_and_leaves_ego_datasets_unchanged(frame_factory):
    """route_anchor: "lane" is written and read back; the default "ego" is not written, so a
    dataset made before the field existed has the same bytes and reads back as "ego"."""
    layout = frame_factory.layout
    assert "route_anchor" not in json.loads(layout.to_json())
    assert Layout.from_json(layout.to_json()).route_anchor == "ego"
    lane = dataclasses.replace(layout, route_anchor="lane")
    assert Layout.from_json(lane.to_json()).route_anchor == "lane"
    with pytest.raises(ValueError, match="route_anchor 'road'"):
        dataclasses.replace(layout, route_anchor="road")


def test_layout_rejects_other_schema_version(frame_factory):
    d = json.loads(frame_factory.layout.to_json())
    assert Layout.from_json(json.dumps(d)) == frame_factory.layout
    d["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(ValueError) as info:
        Layout.from_json(json.dumps(d))
    assert f"version {SCHEMA_VERSION + 1}" in str(info.value) and f"reads {SCHEMA_VERSION}" in str(info.value)


@pytest.mark.parametrize(
    "field, value",
    [
        ("images", lambda f: f.images[:-1]),
        ("ego_history", lambda f: f.ego_history[:-1]),
        ("history_valid", lambda f: np.ones(2, bool)),
        ("ego_future", lambda f: np.zeros((6, 2), np.float32)),
        ("future_valid", lambda f: np.ones(7, bool)),
        ("agents", lambda f: f.agents[:-1]),
        ("occupancy", lambda f: f.occupancy[:, :1]),
        ("drivable", lambda f: f.drivable[:100]),
    ],
)
def test_to_row_rejects_wrong_shape(frame_factory, field, value):
    frame = frame_factory()
    setattr(frame, field, value(frame))
    with pytest.raises(ValueError, match=rf"synthetic/s0/0000: {field} has shape"):
        frame.to_row(frame_factory.layout)


def test_to_row_rejects_bad_split_and_command(frame_factory):
    with pytest.raises(ValueError, match="split must be"):
        frame_factory(split="test").to_row(frame_factory.layout)
    with pytest.raises(ValueError, match="command must be"):
        frame_factory(command=3).to_row(frame_factory.layout)


def test_to_row_rejects_agent_boxes_with_wrong_field_count(frame_factory):
    frame = frame_factory()
    frame.agents[2] = np.ones((4, 6), np.float32)
    with pytest.raises(ValueError, match="agents"):
        frame.to_row(frame_factory.layout)


def test_partial_read_returns_dicts(tmp_path, frame_factory):
    frames = [frame_factory(step=i) for i in range(4)]
    write_split(tmp_path, frames, frame_factory.layout, shard_frames=2)
    rows = list(iter_frames(tmp_path, columns=["sample_id", "speed"]))
    assert all(isinstance(r, dict) and set(r) == {"sample_id", "speed"} for r in rows)
    assert [r["sample_id"] for r in rows] == [f.sample_id for f in frames]
    np.testing.assert_array_equal([r["speed"] for r in rows], np.float32([f.speed for f in frames]))


def test_manifest_digest(tmp_path, frame_factory):
    write_split(tmp_path, [frame_factory(step=i) for i in range(3)], frame_factory.layout, shard_frames=2)
    write_trajectories(
        tmp_path / "trajectories" / "t.parquet",
        [
            {
                "trajectory_id": "a",
                "source": "x",
                "split": "train",
                "kind": "k",
                "dt": 0.5,
                "poses": [[0, 0, 0], [1, 0, 0]],
            }
        ],
    )
    first = write_manifest(tmp_path, {"note": 1})
    on_disk = json.loads((tmp_path / "manifest.json").read_text())
    assert on_disk == first and on_disk["note"] == 1
    assert set(first["files"]) == {
        "frames/train/shard-00000.parquet",
        "frames/train/shard-00001.parquet",
        "trajectories/t.parquet",
    }
    again = write_manifest(tmp_path, {"note": 2})  # info does not enter the digest
    assert again["dataset_digest"] == first["dataset_digest"]
    path = tmp_path / "frames/train/shard-00001.parquet"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    changed = write_manifest(tmp_path, {"note": 1})
    assert changed["dataset_digest"] != first["dataset_digest"]
    assert changed["files"]["frames/train/shard-00000.parquet"] == first["files"]["frames/train/shard-00000.parquet"]
    assert changed["files"]["frames/train/shard-00001.parquet"] != first["files"]["frames/train/shard-00001.parquet"]
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    assert write_manifest(tmp_path, {})["dataset_digest"] == first["dataset_digest"]


def test_trajectories_round_trip(tmp_path):
    rows = [
        {
            "trajectory_id": f"t{i}",
            "source": "bicycle",
            "split": "train",
            "kind": "straight",
            "dt": 0.5,
            "poses": [[float(i), 0.0, 0.0]] * 3,
        }
        for i in range(3)
    ]
    assert write_trajectories(tmp_path / "t.parquet", rows) == 3
    table = pq.read_table(tmp_path / "t.parquet")
    assert table.schema.equals(TRAJECTORY_SCHEMA) and table.column("poses").to_pylist()[2][0] == [2.0, 0.0, 0.0]


def snapshot(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_atomic_directory_keeps_old_on_error(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "a.txt").write_text("old")
    before = snapshot(target)
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_directory(target) as tmp:
            assert tmp != target and tmp.parent == target.parent
            (tmp / "b.txt").write_text("new")
            raise RuntimeError("boom")
    assert snapshot(target) == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temp sibling left


def test_atomic_directory_replaces_on_success(tmp_path):
    target = tmp_path / "deep" / "out"
    with atomic_directory(target) as tmp:  # parent created, no old one
        (tmp / "a.txt").write_text("first")
    assert snapshot(target) == {"a.txt": b"first"}
    with atomic_directory(target) as tmp:
        assert (target / "a.txt").read_text() == "first"  # still the old one inside the block
        (tmp / "b.txt").write_text("second")
    assert snapshot(target) == {"b.txt": b"second"}
    assert [p.name for p in target.parent.iterdir()] == ["out"]


def test_atomic_file(tmp_path):
    target = tmp_path / "sub" / "f.json"
    with atomic_file(target) as f:
        f.write("one")
    assert target.read_text() == "one"
    with pytest.raises(KeyError):
        with atomic_file(target) as f:
            f.write("two, half")
            raise KeyError("boom")
    assert target.read_text() == "one"
    with atomic_file(target, "wb") as f:
        f.write(b"three")
    assert target.read_bytes() == b"three"
    assert [p.name for p in target.parent.iterdir()] == ["f.json"]


def test_frame_is_a_dataclass_with_every_schema_column(frame_factory):
    names = [f.name for f in dataclasses.fields(frame_factory())]
    assert names == frame_factory.layout.arrow_schema().names
