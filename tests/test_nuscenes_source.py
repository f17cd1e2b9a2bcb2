"""The nuScenes source, run with the real nuscenes-devkit over the tiny fixture dataset."""

from __future__ import annotations

import collections
import dataclasses
import io
import json

import numpy as np
import pyarrow as pa
import pytest
from nuscenes_fixture import AGENTS, CAMERAS, DT, SPEED, YAW_RATE, write_nuscenes_fixture
from PIL import Image

from lapla.data.bev import occupancy_from_agents
from lapla.data.schema import TRAJECTORY_SCHEMA, Frame, Layout
from lapla.data.sources.nuscenes import NUSCENES_CAMERAS, iter_frames, iter_trajectories

LAYOUT = Layout(
    cameras=NUSCENES_CAMERAS, history_frames=1, history_steps=4, future_steps=6, dt=0.5, image_width=64, image_height=64
)
SAMPLES = 8


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_nuscenes_fixture(tmp_path_factory.mktemp("nuscenes"), samples_per_scene=SAMPLES)


@pytest.fixture(scope="module")
def frames(dataset):
    rejects = collections.Counter()
    frames = list(iter_frames(dataset["root"], dataset["version"], LAYOUT, rejects))
    assert rejects == {}
    return {f.sample_id: f for f in frames}


def frame_of(frames, scene: dict, k: int) -> Frame:
    return frames[f"nuscenes/{scene['name']}/{scene['sample_tokens'][k]}"]


def test_fixture_uses_official_scene_names_and_camera_order(dataset):
    from nuscenes.utils.splits import create_splits_scenes

    train, val = dataset["scenes"]
    assert train["name"] in create_splits_scenes()["mini_train"]
    assert val["name"] in create_splits_scenes()["mini_val"]
    assert CAMERAS == NUSCENES_CAMERAS


def test_frame_count_per_split(dataset, frames):
    train, val = dataset["scenes"]
    assert sum(f.split == "train" for f in frames.values()) == SAMPLES  # train keeps every keyframe
    assert sum(f.split == "val" for f in frames.values()) == SAMPLES - 3  # val drops the first 3
    expected = [f"nuscenes/{train['name']}/{t}" for t in train["sample_tokens"]]
    expected += [f"nuscenes/{val['name']}/{t}" for t in val["sample_tokens"][3:]]
    assert list(frames) == expected
    first = frame_of(frames, val, 3)
    assert (first.scene_id, first.source, first.timestamp_us) == (val["name"], "nuscenes", val["timestamps"][3])

    only_val = list(iter_frames(dataset["root"], dataset["version"], LAYOUT, collections.Counter(), splits=("val",)))
    assert [f.split for f in only_val] == ["val"] * (SAMPLES - 3)


def test_straight_future_history_and_speed(dataset, frames):
    train = dataset["scenes"][0]
    frame = frame_of(frames, train, 1)
    steps = np.arange(1, 7) * SPEED * DT  # 5 m per step
    np.testing.assert_allclose(frame.ego_future, np.stack([steps, 0 * steps, 0 * steps], 1), atol=1e-4)
    assert frame.future_valid.all()
    assert frame.history_valid.tolist() == [False, False, False, True, True]
    np.testing.assert_allclose(frame.ego_history, [[0, 0, 0]] * 3 + [[-5, 0, 0], [0, 0, 0]], atol=1e-4)
    assert frame.speed == pytest.approx(SPEED, rel=1e-4)
    assert frame.acceleration == pytest.approx(0.0, abs=1e-3)
    assert frame.command == 1  # straight


def test_left_curve_future_and_command(dataset, frames):
    val = dataset["scenes"][1]
    frame = frame_of(frames, val, 3)
    t = np.arange(1, 5) * DT  # samples 4..7 exist, steps 5 and 6 are past the scene end
    radius = SPEED / YAW_RATE
    expected = np.stack([radius * np.sin(YAW_RATE * t), radius * (1 - np.cos(YAW_RATE * t)), YAW_RATE * t], 1)
    np.testing.assert_allclose(frame.ego_future[:4], expected, atol=1e-4)
    assert frame.future_valid.tolist() == [True] * 4 + [False] * 2
    assert frame.command == 0  # left: the last valid waypoint is ~3.9 m to the left
    assert frame.speed == pytest.approx(SPEED, rel=1e-3)  # chord length over 0.5 s, just under 10 m/s


def test_validity_at_scene_end(dataset, frames):
    train = dataset["scenes"][0]
    near_end = frame_of(frames, train, 5)
    assert near_end.future_valid.tolist() == [True, True, False, False, False, False]
    assert (near_end.ego_future[2:] == 0).all()
    assert [len(a) for a in near_end.agents[3:]] == [0, 0, 0, 0]  # steps 3..6 have no keyframe
    last = frame_of(frames, train, SAMPLES - 1)
    assert not last.future_valid.any()
    assert last.command == 1  # no valid waypoint -> straight
    assert last.speed == pytest.approx(SPEED, rel=1e-4)


def test_agents_in_current_ego_frame(dataset, frames):
    train = dataset["scenes"][0]
    frame = frame_of(frames, train, 1)
    now = frame.agents[0]
    lead = now[np.argmin(np.hypot(now[:, 0] - 15, now[:, 1]))]
    np.testing.assert_allclose(lead, [15, 0, 0, 3.8, 1.8, SPEED, 0, 0], atol=1e-3)  # length 3.8, width 1.8, vehicle
    for k in range(1, 7):  # the lead car keeps its 15 m gap; in the current frame it moves 5 m a step
        assert np.min(np.hypot(frame.agents[k][:, 0] - (15 + 5 * k), frame.agents[k][:, 1])) < 1e-3
    walker = now[now[:, 7] == 1]
    np.testing.assert_allclose(walker[:, [0, 1, 5, 6]], [[10 - 5, -5 + 0.75, 0, 1.5]], atol=1e-3)
    assert (now[:, 7] == 2).sum() == 0  # the cone is annotated in the first keyframe only
    first = frame_of(frames, train, 0).agents[0]
    cone = first[first[:, 7] == 2]
    np.testing.assert_allclose(cone, [[20, 8, 0, 0.4, 0.4, 0, 0, 2]], atol=1e-3)  # NaN velocity -> 0
    assert frame.vqa[:2] == [
        ("Is there a vehicle ahead in our lane?", "Yes."),
        ("How far is the nearest vehicle ahead?", "About 13 meters."),  # 15 m minus half its length
    ]


def cell_centres(g=200, res=0.5):
    """Ego x, y of every cell centre (bev.py: x = -half + res (r + 0.5), y = half - res (c + 0.5))."""
    half = g * res / 2
    offsets = res * (np.arange(g) + 0.5)
    return (-half + offsets)[:, None], (half - offsets)[None, :]


def expected_cells(boxes):
    """Cells whose centre lies inside one of the axis-aligned (x, y, length, width) boxes."""
    x, y = cell_centres()
    mask = np.zeros((200, 200), bool)
    for cx, cy, length, width in boxes:
        mask |= (np.abs(x - cx) < length / 2) & (np.abs(y - cy) < width / 2)
    return mask


def test_occupancy_cells(dataset, frames):
    train = dataset["scenes"][0]
    frame = frame_of(frames, train, 0)
    (px, py) = AGENTS["parked"][1]
    for k in range(1, 7):  # future step k: the lead car at (15 + 5k, 0), the parked car at (30, 6)
        vehicles = frame.occupancy[k - 1, 0]
        np.testing.assert_array_equal(vehicles, expected_cells([(15 + 5 * k, 0, 3.8, 1.8), (px, py, 3.8, 1.8)]))
    # the lead car at step 1 is centred at x=20, y=0: rows 136..143 (the row grows forward) and columns 98..101
    rows, cols = np.nonzero(expected_cells([(20, 0, 3.8, 1.8)]))
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (136, 143, 98, 101)
    assert frame.occupancy[0, 0, 136:144, 98:102].all()
    # the walker at step 1 is at (10, -4.25): row int((50 + 10) / 0.5) = 120, column int((50 + 4.25) / 0.5) = 108
    assert frame.occupancy[0, 1, 120, 108]
    assert not (frame.occupancy[:, 1] & frame.occupancy[:, 0]).any()


def test_box_on_cell_boundaries_fills_only_cells_with_centre_inside():
    box = np.array([[20, 0, 0, 4.0, 2.0, 0, 0, 0]], np.float32)
    np.testing.assert_array_equal(occupancy_from_agents([box])[0, 0], expected_cells([(20, 0, 4.0, 2.0)]))


def test_missing_future_frames_are_fully_occupied(dataset, frames):
    frame = frame_of(frames, dataset["scenes"][0], 5)
    assert frame.occupancy[2:].all()
    assert not frame.occupancy[:2].all()
    assert frame.occupancy[:2].sum() < 200 * 200
    assert not frame.drivable.any() and frame.drivable_valid is False


def test_images_time_major_and_resized(dataset, frames):
    train = dataset["scenes"][0]
    first, second = frame_of(frames, train, 0), frame_of(frames, train, 1)
    assert len(first.images) == 8
    assert first.images[:4] == first.images[4:]  # no earlier keyframe: the earliest one repeats
    assert second.images[:4] == first.images[4:]
    for c in range(4):  # the fixture colours camera c of keyframe k as (40 c, 20 k, 200)
        image = Image.open(io.BytesIO(second.images[4 + c]))
        assert (image.format, image.size) == ("JPEG", (64, 64))
        np.testing.assert_allclose(np.asarray(image).reshape(-1, 3).mean(0), (40 * c, 20, 200), atol=6)


def test_arrow_round_trip(frames):
    rows = [f.to_row(LAYOUT) for f in frames.values()]
    table = pa.Table.from_pylist(rows, schema=LAYOUT.arrow_schema())
    assert table.num_rows == len(frames)
    for original, row in zip(frames.values(), table.to_pylist()):
        back = Frame.from_row(row, LAYOUT)
        for name in ("sample_id", "scene_id", "split", "timestamp_us", "images", "command", "drivable_valid", "vqa"):
            assert getattr(back, name) == getattr(original, name), name
        for name in ("ego_history", "history_valid", "ego_future", "future_valid", "occupancy", "drivable"):
            np.testing.assert_array_equal(getattr(back, name), getattr(original, name), err_msg=name)
        assert back.speed == pytest.approx(original.speed, rel=1e-6)
        for a, b in zip(back.agents, original.agents):
            np.testing.assert_array_equal(a, b)


def test_drivelm_vqa_is_appended(dataset, tmp_path):
    val = dataset["scenes"][1]
    sample = val["sample_tokens"][4]
    qa = {"perception": [{"Q": "What is ahead?", "A": "A car."}], "planning": [{"Q": "Safe to go?", "A": "Yes."}]}
    path = tmp_path / "drivelm.json"
    path.write_text(json.dumps({val["token"]: {"scene_description": "", "key_frames": {sample: {"QA": qa}}}}))
    rejects = collections.Counter()
    frames = list(iter_frames(dataset["root"], dataset["version"], LAYOUT, rejects, vqa_json=path, splits=("val",)))
    by_token = {f.sample_id.rsplit("/", 1)[1]: f for f in frames}
    assert by_token[sample].vqa[-2:] == [("What is ahead?", "A car."), ("Safe to go?", "Yes.")]
    assert by_token[sample].vqa[0] == ("Is there a vehicle ahead in our lane?", "Yes.")
    assert all(len(f.vqa) == len(by_token[sample].vqa) - 2 for t, f in by_token.items() if t != sample)


def test_wrong_cameras_are_refused(dataset):
    layout = dataclasses.replace(LAYOUT, cameras=("CAM_FRONT",))
    with pytest.raises(ValueError, match="CAM_FRONT_LEFT"):
        next(iter_frames(dataset["root"], dataset["version"], layout, collections.Counter()))


def run(facts) -> tuple[list[Frame], collections.Counter]:
    rejects = collections.Counter()
    return list(iter_frames(facts["root"], facts["version"], LAYOUT, rejects)), rejects


def test_missing_camera_file_is_rejected(tmp_path):
    facts = write_nuscenes_fixture(tmp_path, samples_per_scene=SAMPLES)
    train = facts["scenes"][0]
    facts["scenes"][0]["images"][train["sample_tokens"][4]]["CAM_BACK"].unlink()
    frames, rejects = run(facts)
    assert rejects == {"missing_image": 2}  # keyframe 4, and keyframe 5 whose history frame it is
    kept = {f.sample_id.rsplit("/", 1)[1] for f in frames}
    assert not kept & set(train["sample_tokens"][4:6]) and len(frames) == SAMPLES + SAMPLES - 3 - 2


def test_corrupt_camera_file_is_rejected(tmp_path):
    facts = write_nuscenes_fixture(tmp_path, samples_per_scene=SAMPLES)
    val = facts["scenes"][1]
    val["images"][val["sample_tokens"][6]]["CAM_FRONT_LEFT"].write_bytes(b"these bytes are not a JPEG")
    frames, rejects = run(facts)
    assert rejects == {"undecodable_image": 2}  # keyframes 6 and 7
    assert len(frames) == SAMPLES + SAMPLES - 3 - 2


def edit_table(facts, table: str, edit) -> None:
    path = facts["table_dir"] / f"{table}.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))


def test_non_finite_pose_is_rejected(tmp_path):
    facts = write_nuscenes_fixture(tmp_path, samples_per_scene=SAMPLES)
    val = facts["scenes"][1]

    def poison(poses):  # NaN ego pose at val keyframe 0 (all sensors), which val frames 3 and 4 reach back to
        for pose in poses:
            if pose["timestamp"] == val["timestamps"][0]:
                pose["translation"][0] = float("nan")
        return poses

    edit_table(facts, "ego_pose", poison)
    frames, rejects = run(facts)
    assert rejects == {"non_finite_pose": 2}
    assert [f.sample_id.rsplit("/", 1)[1] for f in frames if f.split == "val"] == val["sample_tokens"][5:]


def test_non_monotonic_timestamp_is_rejected(tmp_path):
    facts = write_nuscenes_fixture(tmp_path, samples_per_scene=SAMPLES)
    train = facts["scenes"][0]

    def repeat(samples):  # train keyframe 3 gets keyframe 2's timestamp
        for sample in samples:
            if sample["token"] == train["sample_tokens"][3]:
                sample["timestamp"] = train["timestamps"][2]
        return samples

    edit_table(facts, "sample", repeat)
    frames, rejects = run(facts)
    assert rejects == {"non_monotonic_timestamp": 7}  # every train frame whose window holds keyframes 2 and 3
    assert [f.sample_id.rsplit("/", 1)[1] for f in frames if f.split == "train"] == train["sample_tokens"][7:]


def test_trajectories(dataset):
    rows = list(iter_trajectories(dataset["root"], dataset["version"]))
    table = pa.Table.from_pylist(rows, schema=TRAJECTORY_SCHEMA)
    assert table.num_rows == 2
    for row, scene in zip(rows, dataset["scenes"]):
        assert (row["trajectory_id"], row["source"], row["split"], row["kind"], row["dt"]) == (
            f"nuscenes/{scene['name']}",
            "nuscenes",
            scene["split"],
            "driving",
            0.5,
        )
        np.testing.assert_allclose(row["poses"], scene["ego_poses"], atol=1e-6)
