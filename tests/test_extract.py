"""The extract stage's logic: frame checks, reject accounting, the atomic output, and real runs of
both sources (MetaDrive on the shrunk params, nuScenes on the tiny fixture dataset)."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import FrameFactory, sections, tiny_params
from nuscenes_fixture import write_nuscenes_fixture

from lapla.data import extract
from lapla.data.extract import REJECT_REASONS, ExtractError, make_layout, reject_reason
from lapla.data.images import decode_image
from lapla.data.schema import GRID_SIZE, TRAJECTORY_SCHEMA
from lapla.data.shards import iter_frames, read_layout, shard_paths
from lapla.data.sources.nuscenes import NUSCENES_CAMERAS


def snapshot(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------ (a) reject_reason


@pytest.fixture
def good(frame_factory):
    frame = frame_factory(scene="s0", step=4)
    frame.history_valid[:] = True
    frame.future_valid[:] = True
    assert reject_reason(frame, frame_factory.layout, {}) is None
    return frame


def test_reject_non_finite_pose(good, frame_factory):
    lay = frame_factory.layout
    good.ego_future[2, 0] = np.nan
    assert reject_reason(good, lay, {}) == "non_finite_pose"
    good.future_valid[2] = False  # an invalid slot may hold anything
    assert reject_reason(good, lay, {}) is None
    good.ego_history[1, 2] = np.inf
    assert reject_reason(good, lay, {}) == "non_finite_pose"
    good.ego_history[1, 2] = 0
    good.speed = float("nan")
    assert reject_reason(good, lay, {}) == "non_finite_pose"


def test_reject_missing_image(good, frame_factory):
    lay = frame_factory.layout
    images = list(good.images)
    good.images = images[:-1]
    assert reject_reason(good, lay, {}) == "missing_image"
    good.images = images[:-1] + [b""]
    assert reject_reason(good, lay, {}) == "missing_image"


def test_reject_corrupt_image(good, frame_factory):
    good.images = list(good.images)
    good.images[1] = b"\x89PNG\r\n\x1a\n but then garbage"
    assert reject_reason(good, frame_factory.layout, {}) == "undecodable_image"


def test_reject_non_monotonic_timestamp(good, frame_factory):
    lay = frame_factory.layout
    ts = good.timestamp_us
    assert reject_reason(good, lay, {"s0": ts}) == "non_monotonic_timestamp"  # equal is not after
    assert reject_reason(good, lay, {"s0": ts + 1}) == "non_monotonic_timestamp"
    assert reject_reason(good, lay, {"s0": ts - 1}) is None
    assert reject_reason(good, lay, {"other": ts + 10}) is None  # other scenes do not matter


# ------------------------------------------------------------------ (b), (c) extract.run with a fake source


def fake_source(bad: bool = True, good_per_scene: int = 10):
    """A source_frames stand-in: 2 train scenes + 1 val scene of good frames; with ``bad``, one frame
    of each reject reason (4 in all) interleaved."""

    def source_frames(params, base, layout, counts, trajectories):
        factory = FrameFactory(layout)
        trajectories.append(
            {
                "trajectory_id": "fake/0",
                "source": "metadrive",
                "split": "train",
                "kind": "driving",
                "dt": 0.5,
                "poses": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
            }
        )
        counts["episodes"] += 3
        for scene, split in (("a", "train"), ("b", "train"), ("c", "val")):
            for step in range(good_per_scene):
                frame = factory(scene=scene, step=step, split=split)
                yield frame
                if not bad or scene != "a":
                    continue
                if step == 2:  # NaN pose, with a far-future timestamp that must not count as "last"
                    nan = factory(scene=scene, step=1000, split=split)
                    nan.future_valid[:] = True
                    nan.ego_future[0, 1] = np.nan
                    yield nan
                elif step == 4:
                    yield factory(scene=scene, step=step, split=split, sample_id="dup-time")  # same time as step 4
                elif step == 6:
                    yield factory(
                        scene=scene,
                        step=step,
                        split=split,
                        timestamp_us=frame.timestamp_us + 1,
                        images=[b""] * len(frame.images),
                        sample_id="no-images",
                    )
                elif step == 8:
                    corrupt = factory(
                        scene=scene, step=step, split=split, timestamp_us=frame.timestamp_us + 1, sample_id="corrupt"
                    )
                    corrupt.images = list(corrupt.images)
                    corrupt.images[-1] = b"not an image"
                    yield corrupt

    return source_frames


def fake_params(tmp_path, **overrides):
    params = tiny_params(output=str(tmp_path / "data" / "extract"), **overrides)
    params["extract"]["bicycle"]["trajectories"] = 12
    return sections(params)


def test_run_counts_rejects_and_keeps_good_frames(tmp_path, monkeypatch):
    monkeypatch.setattr(extract, "source_frames", fake_source(bad=True))
    base, params = fake_params(tmp_path, max_rejected_share=0.2, grid_views=2)
    report = extract.run(params, base)
    assert {f"rejected/{r}": report[f"rejected/{r}"] for r in REJECT_REASONS} == {
        "rejected/non_finite_pose": 1,
        "rejected/missing_image": 1,
        "rejected/undecodable_image": 1,
        "rejected/non_monotonic_timestamp": 1,
    }
    assert report["rejected/total"] == 4
    assert report["rejected/share"] == pytest.approx(4 / 34)
    assert (report["frames/train"], report["frames/val"], report["frames/total"]) == (20, 10, 30)
    assert report["episodes"] == 3  # the source's own counts are reported too
    assert (report["trajectories/source"], report["trajectories/bicycle"]) == (1, 12)
    assert len(report["samples"]) <= 2 and report["dataset_bytes"] > 0
    out = tmp_path / "data" / "extract"
    kept = list(iter_frames(out))
    ids = [f.sample_id for f in kept]
    assert len(ids) == 30 and not {"dup-time", "no-images", "corrupt"} & set(ids)
    assert all(f.timestamp_us < 1000 * 500_000 for f in kept)
    assert sorted({f.split for f in iter_frames(out, "val")}) == ["val"]
    layout = read_layout(out)
    assert layout == make_layout(params) and layout.cameras == tuple(c.name for c in params.cameras)
    manifest = (out / "manifest.json").read_text()
    assert report["dataset_digest"] in manifest
    assert pq.read_table(out / "trajectories" / "metadrive.parquet").num_rows == 1


def test_run_fails_above_max_rejected_share_and_keeps_old_output(tmp_path, monkeypatch):
    out = tmp_path / "data" / "extract"
    monkeypatch.setattr(extract, "source_frames", fake_source(bad=False))
    base, params = fake_params(tmp_path, max_rejected_share=0.05)
    good_report = extract.run(params, base)
    before = snapshot(out)
    assert good_report["rejected/total"] == 0 and "manifest.json" in before

    monkeypatch.setattr(extract, "source_frames", fake_source(bad=True))  # 4 / 34 = 11.8 % > 5 %
    with pytest.raises(ExtractError, match=r"4 of 34 frames rejected .* > extract.max_rejected_share = 0.05"):
        extract.run(params, base)
    assert snapshot(out) == before
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["extract"]  # no temp dirs left


def test_run_output_is_byte_reproducible(tmp_path, monkeypatch):
    monkeypatch.setattr(extract, "source_frames", fake_source(bad=False))
    snapshots = []
    for i in range(2):
        base, params = fake_params(tmp_path / f"run{i}")
        extract.run(params, base)
        snapshots.append(snapshot(tmp_path / f"run{i}" / "data" / "extract"))
    assert {k for k in snapshots[0] if k != "manifest.json"} == {k for k in snapshots[1] if k != "manifest.json"}
    assert all(snapshots[0][k] == snapshots[1][k] for k in snapshots[0] if k != "manifest.json")  # the data is
    assert snapshots[0]["manifest.json"] == snapshots[1]["manifest.json"]


def test_run_fails_without_any_frame(tmp_path, monkeypatch):
    monkeypatch.setattr(extract, "source_frames", lambda *a: iter(()))
    base, params = fake_params(tmp_path)
    with pytest.raises(ExtractError, match="produced no usable frame"):
        extract.run(params, base)
    assert list((tmp_path / "data").iterdir()) == []


# ------------------------------------------------------------------ (d) real MetaDrive run


@pytest.fixture(scope="module")
def metadrive_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("metadrive")
    raw = tiny_params(output=str(root / "extract"))
    raw["extract"]["metadrive"]["workers"] = 2  # the default's worker pool, one map each
    base, params = sections(raw)
    report = extract.run(params, base)
    return root / "extract", params, report


@pytest.mark.slow
def test_metadrive_extract(metadrive_run):
    out, params, report = metadrive_run
    layout = read_layout(out)
    assert layout.cameras == tuple(c.name for c in params.cameras)
    assert {p.parent.name for p in shard_paths(out)} == {"train", "val"}
    frames = list(iter_frames(out))
    assert report["frames/total"] == len(frames) > 0 and report["rejected/total"] == 0
    assert report["frames/train"] > 0 and report["frames/val"] > 0
    p, f, g = layout.history_steps + 1, layout.future_steps, layout.grid_size
    for frame in frames:
        assert frame.ego_history.shape == (p, 3) and frame.ego_future.shape == (f, 3)
        assert frame.occupancy.shape == (f, 2, g, g) and frame.drivable.shape == (g, g)
        assert len(frame.images) == (layout.history_frames + 1) * len(layout.cameras)
        assert len(frame.agents) == f + 1
        np.testing.assert_allclose(frame.ego_history[-1], 0, atol=1e-5)
        assert frame.drivable_valid and frame.drivable[g // 2 - 1 : g // 2 + 1, g // 2 - 1 : g // 2 + 1].all()
        assert frame.vqa and all(q and a for q, a in frame.vqa)
        assert np.isfinite(frame.ego_future).all() and frame.speed >= 0
    assert any(frame.occupancy[:, 0].any() for frame in frames)  # traffic shows up somewhere
    assert not any(frame.occupancy[:, 1].any() for frame in frames)  # MetaDrive traffic has no pedestrians
    for img in frames[0].images:
        assert decode_image(img).shape == (layout.image_height, layout.image_width, 3)
    train = {fr.scene_id for fr in frames if fr.split == "train"}
    val = {fr.scene_id for fr in frames if fr.split == "val"}
    assert train and val and not train & val
    for name, source in (("metadrive", "metadrive"), ("bicycle", "bicycle")):
        table = pq.read_table(out / "trajectories" / f"{name}.parquet")
        assert table.schema.equals(TRAJECTORY_SCHEMA)
        assert table.num_rows > 0 and set(table.column("source").to_pylist()) == {source}
    assert report["trajectories/bicycle"] == params.bicycle.trajectories == 50
    assert 1 <= report["trajectories/source"] <= params.metadrive.train_maps + params.metadrive.val_maps
    # the command and the route: what `lapla serve` would derive from the harness's waypoints
    assert all(fr.route_valid and fr.route.shape == (12, 2) for fr in frames)
    assert all(np.all(np.diff(fr.route[:, 0]) > -5.0) and abs(fr.route[0, 1]) < 2.5 for fr in frames)
    assert {"episodes", "episodes_recovery", "episodes_cut_crash"} <= set(report)


# ------------------------------------------------------------------ (e) nuScenes through extract.run


def nuscenes_params(tmp_path, dataroot, **overrides):
    params = tiny_params(source="nuscenes", output=str(tmp_path / "out"), **overrides)
    params["extract"]["nuscenes"].update(dataroot=str(dataroot), version="v1.0-mini")
    params["extract"]["layout"].update(image_width=64, image_height=64)
    return sections(params)


def test_nuscenes_extract(tmp_path):
    facts = write_nuscenes_fixture(tmp_path / "nuscenes", samples_per_scene=8)
    base, params = nuscenes_params(tmp_path, facts["root"])
    report = extract.run(params, base)
    out = tmp_path / "out"
    layout = read_layout(out)
    assert layout.cameras == NUSCENES_CAMERAS and layout.rig == {"source": "nuscenes calibrated_sensor"}
    assert (report["frames/train"], report["frames/val"]) == (8, 5)  # val drops each scene's first 3
    frames = list(iter_frames(out))
    assert {f.split for f in frames} == {"train", "val"} and {f.source for f in frames} == {"nuscenes"}
    assert decode_image(frames[0].images[0]).shape == (64, 64, 3)
    assert all(f.occupancy.shape[-1] == GRID_SIZE for f in frames)
    assert pq.read_table(out / "trajectories" / "nuscenes.parquet").num_rows == 2
    assert report["trajectories/bicycle"] == 50


def test_nuscenes_extract_without_tables(tmp_path):
    (tmp_path / "empty").mkdir()
    base, params = nuscenes_params(tmp_path, tmp_path / "empty")
    with pytest.raises(ExtractError, match="no 'v1.0-mini' tables"):
        extract.run(params, base)
    assert not (tmp_path / "out").exists()


def test_nuscenes_source_rejects_count_towards_rejected_share(tmp_path):
    facts = write_nuscenes_fixture(tmp_path / "nuscenes", samples_per_scene=8)
    val = facts["scenes"][1]
    val["images"][val["sample_tokens"][6]]["CAM_FRONT_LEFT"].write_bytes(b"these bytes are not a JPEG")
    base, params = nuscenes_params(tmp_path, facts["root"], max_rejected_share=0.5)
    report = extract.run(params, base)
    assert report["frames/total"] == 11
    assert report["rejected/undecodable_image"] == 2  # val keyframes 6 and 7 (see test_nuscenes_source)
    assert report["rejected/share"] == pytest.approx(2 / 13)


def test_source_frames_signature():  # the contract the fakes above stand in for
    import inspect

    assert list(inspect.signature(extract.source_frames).parameters) == [
        "params",
        "base",
        "layout",
        "counts",
        "trajectories",
    ]


# ------------------------------------------------------------------ (f) recovery data and cuts


def _keyframes(n: int, noisy=(), off_road=()):
    from lapla.data.route import ROUTE_POINTS
    from lapla.data.sources.metadrive import Keyframe

    return [
        Keyframe(
            timestamp_us=500_000 * k,
            pose=np.array([5.0 * k, 0.0, 0.0]),
            speed=10.0,
            command=1,
            route=np.zeros((ROUTE_POINTS, 2), np.float32),
            route_valid=True,
            off_road=k in off_road,
            noisy=k in noisy,
            lane_count=1,
            traffic=np.zeros((0, 8)),
            images=[b"png"] * 2,
        )
        for k in range(n)
    ]


def test_frames_with_noise_or_off_road_in_their_future_are_dropped_history_kept():
    import collections

    from lapla.data.schema import Layout
    from lapla.data.sources.metadrive import frames_from_keyframes

    layout = Layout(
        cameras=("CAM_A",), history_frames=1, history_steps=4, future_steps=6, dt=0.5, image_width=16, image_height=16
    )
    polygon = [np.array([[-100.0, -10.0], [200.0, -10.0], [200.0, 10.0], [-100.0, 10.0]])]
    counts = collections.Counter()
    keys = _keyframes(30, noisy={12}, off_road={20})
    kept = {int(f.sample_id[-4:]) for f in frames_from_keyframes(keys, polygon, layout, "m", "train", counts)}
    # frame k's future is keyframes k+1..k+6: noise at 12 drops frames 6..11, off-road at 20 drops 14..19
    assert kept == set(range(4, 24)) - set(range(6, 12)) - set(range(14, 20))
    assert counts["steering_noise_future"] == 6 and counts["ego_off_road_future"] == 6
    assert 12 in kept and 13 in kept  # the noise in their history: the expert's recovery is the label


def test_steering_noise_bursts_are_seeded_bounded_and_off_by_default():
    from lapla.config import validate_section
    from lapla.data.sources.metadrive import SteeringNoise

    params = tiny_params()["extract"]
    off = validate_section("extract", {**params, "metadrive": {**params["metadrive"], "recovery_share": 0.0}}).metadrive
    assert not any(SteeringNoise(off, seed, 0.1).next() for seed in range(20) for _ in range(50))
    on = validate_section(
        "extract", {**params, "metadrive": {**params["metadrive"], "recovery_share": 1.0, "noise_rate_hz": 1.0}}
    ).metadrive
    a = [SteeringNoise(on, 3, 0.1).next() for _ in range(1)]
    seq = lambda seed: [n.next() for n in [SteeringNoise(on, seed, 0.1)] for _ in range(300)]  # noqa: E731
    assert seq(3) == seq(3) and seq(3) != seq(4) and a
    values = np.array(seq(3))
    assert (values != 0).any() and (values == 0).any() and np.abs(values).max() <= on.noise_steer
    # a burst is one constant offset lasting noise_burst_s (0.5 .. 1.5 s: 5 .. 15 steps)
    runs = np.split(values, np.flatnonzero(np.diff(values)) + 1)
    lengths = [len(r) for r in runs[:-1] if r[0] != 0]  # the last run may be cut by the sequence's end
    assert lengths and min(lengths) >= 5 and max(lengths) <= 15, lengths


def test_expert_lane_change_reaches_the_ego_policy(monkeypatch):
    """``expert_lane_change: false`` turns MetaDrive's IDM lane changes off for the ego's policy
    (the class the env is built with), and leaves them to IDM itself when true."""
    import metadrive.envs
    from metadrive.policy.idm_policy import IDMPolicy

    from lapla.config import validate_section
    from lapla.data.sources.metadrive import make_env, noisy_idm_policy

    def idm_init(self, *args, **kwargs):  # IDMPolicy's own __init__ needs a running engine
        self.enable_lane_change = True

    monkeypatch.setattr(IDMPolicy, "__init__", idm_init)
    assert noisy_idm_policy(False)().enable_lane_change is False
    assert noisy_idm_policy(True)().enable_lane_change is True
    monkeypatch.setattr(metadrive.envs, "MetaDriveEnv", lambda config: config)  # the config make_env builds
    params = tiny_params()["extract"]
    for lane_change in (True, False):
        md = validate_section(
            "extract", {**params, "metadrive": {**params["metadrive"], "expert_lane_change": lane_change}}
        ).metadrive
        assert make_env(md, 1)["agent_policy"] is noisy_idm_policy(lane_change)


def test_scenario_pool_maps_drive_the_generators_block_strings(monkeypatch):
    """``map_kinds: scenario_pool``: map seed start_seed + i is built on the closed-loop generator's
    block string MAP_POOL[i mod 20] (a new env whenever the string changes, one engine per process);
    ``random`` keeps MetaDrive's procedural maps of ``map_blocks`` blocks."""
    import types

    import metadrive.envs

    from lapla.closed_loop import scenarios
    from lapla.config import validate_section
    from lapla.data.sources import metadrive as md_source

    assert scenarios.MAP_POOL is md_source.MAP_POOL  # one map mix for the generator and extract
    params = tiny_params()["extract"]

    def section(kinds):
        return validate_section(
            "extract", {**params, "metadrive": {**params["metadrive"], "map_kinds": kinds}}
        ).metadrive

    random_, pool = section("random"), section("scenario_pool")
    start = pool.start_seed
    assert [md_source.map_of(random_, start + i) for i in range(3)] == [random_.map_blocks] * 3
    assert [md_source.map_of(pool, start + i) for i in (0, 1, 20, 27)] == ["CS", "CX", "CS", md_source.MAP_POOL[7]]
    built = []

    class FakeEnv:  # records the map each env is built on; its episode ends at once
        def __init__(self, config):
            built.append(config["map"])
            self.config, self.closed = config, False

        def close(self):
            self.closed = True

    monkeypatch.setattr(metadrive.envs, "MetaDriveEnv", FakeEnv)
    monkeypatch.setattr(md_source, "run_episode", lambda env, seed, *a: ([], [], {"recovery": False, "crashed": False}))
    monkeypatch.setattr(md_source, "CameraRig", lambda cameras: None)
    try:
        for seed in (start, start + 20, start + 1):
            md_source._episode((seed, "train"), pool, types.SimpleNamespace(dt=0.5), [], num_scenarios=30)
    finally:
        md_source._close_env()
    assert built == ["CS", "CX"]  # seeds 0 and 20 share "CS"'s env; seed 1 needs "CX"'s
