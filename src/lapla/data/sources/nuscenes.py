"""nuScenes -> lapla frames, read from a local dataset root with nuscenes-devkit 1.2.0.

The protocol is the one AutoVLA and UniAD evaluate with:

- **Split**: the official scene lists of ``nuscenes.utils.splits.create_splits_scenes`` (``train``
  and ``val``; ``mini_train`` and ``mini_val`` for v1.0-mini, labelled ``train`` and ``val``).
  Scenes in neither list (the test scenes) are skipped.
- **Samples**: keyframes only (2 Hz, so ``dt`` is 0.5 s). In *val*, every keyframe except the
  first 3 of each scene (they lack the history the planners need); on v1.0-trainval that is 5,569
  samples. In *train*, every keyframe is kept (missing history is marked invalid instead).
- **Ego pose**: the ``ego_pose`` of the sample's LIDAR_TOP sample_data (CAM_FRONT if there is no
  lidar), heading = yaw of its quaternion. The nuScenes ego frame is already x forward, y left, so
  world -> ego is :func:`lapla.data.bev.to_ego_frame` about that pose.
- **History / future**: ``history_steps`` keyframes before and ``future_steps`` keyframes after
  along the scene's ``prev``/``next`` chain; past the scene's start or end a pose is zeros and
  invalid.
- **Command**: :func:`lapla.data.bev.command_from_future`: the last valid future waypoint more
  than 2 m to the left (y > 2) is *left*, more than 2 m to the right is *right*, otherwise
  *straight*.
- **Speed / acceleration**: distance to the previous keyframe's pose over the elapsed time
  (to the next keyframe's at a scene start); acceleration is the change of speed between the two
  pose steps ending at the keyframe over the elapsed time (the scene's first two steps for its
  first two keyframes; 0 in a scene of fewer than 3 keyframes).
- **Cameras**: ``NUSCENES_CAMERAS`` for the current keyframe and ``history_frames`` earlier
  keyframes (time-major, oldest first; at a scene start the earliest keyframe is repeated), resized
  to the layout's image size and re-encoded as JPEG quality 90.
- **Agents**: the sample_annotation boxes of the current and every future keyframe in the current
  ego frame (x, y, yaw, length = size[1], width = size[0], since nuScenes sizes are w, l, h;
  velocity from ``NuScenes.box_velocity`` rotated into the ego frame, NaN -> 0; category 0 for
  ``vehicle.*``, 1 for ``human.pedestrian.*``, 2 otherwise). A future step past the scene end has
  no boxes.
- **Occupancy**: the future boxes rasterised by :func:`lapla.data.bev.occupancy_from_agents`. A
  future step past the scene end is entirely occupied (both channels all True), UniAD's convention
  for missing frames, so a planner is never rewarded for driving into unknown space.
- **Drivable area**: not available (zeros, ``drivable_valid`` False): the map expansion is a
  separate download, not part of the devkit tables.
- **VQA**: :func:`lapla.data.vqa.templated_vqa`, followed by the human pairs of an optional
  DriveLM-format JSON file (see :func:`load_drivelm_qa`).

Bad input is counted in ``rejects`` and the frame is skipped:

- ``non_finite_pose``: an ego pose in the frame's window (history, current, future and the
  neighbours speed and acceleration use) is missing, NaN or infinite;
- ``non_monotonic_timestamp``: the keyframe timestamps of that window are not strictly increasing;
- ``missing_image``: a camera of the frame has no keyframe or its file does not exist;
- ``undecodable_image``: PIL cannot decode a camera file.
"""

from __future__ import annotations

import collections
import io
import json
import logging
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.splits import create_splits_scenes
from PIL import Image
from pyquaternion import Quaternion
from tqdm import tqdm

from lapla.data.bev import command_from_future, occupancy_from_agents, to_ego_frame
from lapla.data.schema import CATEGORY_OTHER, CATEGORY_PEDESTRIAN, CATEGORY_VEHICLE, Frame, Layout
from lapla.data.vqa import templated_vqa

log = logging.getLogger(__name__)

NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK")
KEYFRAME_DT = 0.5  # seconds between nuScenes keyframes (2 Hz)
VAL_SKIPPED_SAMPLES = 3  # val drops the first 3 keyframes of every scene
JPEG_QUALITY = 90
# devkit split names per version -> lapla split label
OFFICIAL_SPLITS = {
    "v1.0-trainval": {"train": "train", "val": "val"},
    "v1.0-mini": {"mini_train": "train", "mini_val": "val"},
}


class _Rejected(Exception):
    """A frame cannot be built; ``reason`` is the key counted in ``rejects``."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def iter_frames(
    dataroot, version: str, layout: Layout, rejects: collections.Counter, vqa_json=None, splits=("train", "val")
) -> Iterator[Frame]:
    """Yield one :class:`Frame` per kept keyframe of the official ``splits`` (see the module docstring).

    ``layout.cameras`` must be ``NUSCENES_CAMERAS`` and ``layout.dt`` 0.5 s. Rejected frames are
    counted in ``rejects`` by reason and not yielded.
    """
    if tuple(layout.cameras) != NUSCENES_CAMERAS:
        raise ValueError(f"layout cameras {tuple(layout.cameras)} differ from the nuScenes cameras {NUSCENES_CAMERAS}")
    if not np.isclose(layout.dt, KEYFRAME_DT):
        raise ValueError(f"layout dt is {layout.dt} s, but nuScenes keyframes are {KEYFRAME_DT} s apart")
    for split in splits:
        if split not in ("train", "val"):
            raise ValueError(f"unknown split {split!r}: nuScenes frames are 'train' or 'val'")
    extra_qa = load_drivelm_qa(vqa_json) if vqa_json is not None else {}
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    scenes = [(record, split) for record, split in _official_scenes(nusc, version) if split in splits]
    first = {"train": 0, "val": VAL_SKIPPED_SAMPLES}
    total = sum(max(record["nbr_samples"] - first[split], 0) for record, split in scenes)
    with tqdm(total=total, desc=f"nuscenes {version}", unit="sample") as progress:
        for record, split in scenes:
            scene = _Scene(nusc, record, split)  # one at a time: it caches the scene's images
            for i in range(first[split], len(scene)):
                progress.update()
                try:
                    yield _frame(scene, i, layout, extra_qa)
                except _Rejected as rejected:
                    rejects[rejected.reason] += 1


def iter_trajectories(dataroot, version: str) -> Iterator[dict]:
    """One row per scene for lapla.data.schema.TRAJECTORY_SCHEMA: trajectory_id, source='nuscenes',
    split, kind='driving', dt=0.5, poses=(N,3) list of [x, y, heading] world-frame ego poses at the keyframes.

    Scenes of the official train and val splits only; a scene with a missing or non-finite ego
    pose is skipped (a trajectory with a hole is no use to the prior).
    """
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    for record, split in _official_scenes(nusc, version):
        scene = _Scene(nusc, record, split)
        if not np.isfinite(scene.poses).all():
            log.warning("nuScenes scene %s has a missing or non-finite ego pose; no trajectory for it", scene.name)
            continue
        yield {
            "trajectory_id": f"nuscenes/{scene.name}",
            "source": "nuscenes",
            "split": split,
            "kind": "driving",
            "dt": KEYFRAME_DT,
            "poses": scene.poses.tolist(),
        }


def load_drivelm_qa(path) -> dict[str, list[tuple[str, str]]]:
    """Read a DriveLM-format VQA file into sample token -> [(question, answer), ...].

    The format (DriveLM-nuScenes ``train_sample.json`` and friends; OmniDrive exports converted to
    it): ``{scene_token: {"key_frames": {sample_token: {"QA": {task: [{"Q": ..., "A": ...}]}}}}}``
    where ``task`` is ``perception``, ``prediction``, ``planning`` or ``behavior``. Pairs keep the
    file's order. Other keys (``scene_description``, ``key_object_infos``, ...) are ignored.
    """
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a DriveLM VQA file is a JSON object keyed by scene token, got {type(data).__name__}")
    pairs: dict[str, list[tuple[str, str]]] = {}
    for scene_token, scene in data.items():
        if not isinstance(scene, dict) or not isinstance(scene.get("key_frames"), dict):
            raise ValueError(f"{path}: scene {scene_token} has no 'key_frames' object (not the DriveLM format)")
        for sample_token, key_frame in scene["key_frames"].items():
            tasks = key_frame.get("QA", {}) if isinstance(key_frame, dict) else None
            if not isinstance(tasks, dict):
                raise ValueError(f"{path}: key frame {sample_token} has no 'QA' object (not the DriveLM format)")
            pairs.setdefault(sample_token, []).extend(
                (str(qa["Q"]), str(qa["A"])) for task in tasks.values() for qa in task
            )
    return pairs


def _official_scenes(nusc: NuScenes, version: str) -> list[tuple[dict, str]]:
    """(scene record, split label) for the dataset's scenes in the official train/val lists."""
    if version not in OFFICIAL_SPLITS:
        raise ValueError(
            f"nuScenes version {version!r} has no official train/val split; use one of {sorted(OFFICIAL_SPLITS)}"
        )
    official = create_splits_scenes()
    label = {name: split for devkit_split, split in OFFICIAL_SPLITS[version].items() for name in official[devkit_split]}
    return [(record, label[record["name"]]) for record in nusc.scene if record["name"] in label]


class _Scene:
    """One scene's keyframe chain with its world ego poses; boxes and images are loaded on demand
    and kept while the scene is read (each keyframe serves several frames)."""

    def __init__(self, nusc: NuScenes, record: dict, split: str):
        self.nusc, self.name, self.split = nusc, record["name"], split
        self.samples = []
        token = record["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            self.samples.append(sample)
            token = sample["next"]
        self.timestamps = np.array([s["timestamp"] for s in self.samples], np.int64)
        self.poses = np.array([self._ego_pose(s) for s in self.samples], np.float64).reshape(-1, 3)
        self._boxes: dict[int, np.ndarray] = {}
        self._images: dict[str, bytes | str] = {}

    def __len__(self) -> int:
        return len(self.samples)

    def _ego_pose(self, sample: dict) -> tuple[float, float, float]:
        """World (x, y, heading) of the sample's LIDAR_TOP (else CAM_FRONT) ego pose; NaN if absent."""
        channel = "LIDAR_TOP" if "LIDAR_TOP" in sample["data"] else "CAM_FRONT"
        if channel not in sample["data"]:
            return (np.nan, np.nan, np.nan)
        sample_data = self.nusc.get("sample_data", sample["data"][channel])
        pose = self.nusc.get("ego_pose", sample_data["ego_pose_token"])
        values = np.asarray(pose["translation"][:2] + pose["rotation"], np.float64)
        if not np.isfinite(values).all():
            return (np.nan, np.nan, np.nan)
        return (values[0], values[1], Quaternion(pose["rotation"]).yaw_pitch_roll[0])

    def world_boxes(self, i: int) -> np.ndarray:
        """(K, 8) annotation boxes of keyframe ``i`` in the world frame: x, y, yaw, length, width,
        vx, vy, category."""
        if i not in self._boxes:
            rows = []
            for ann_token in self.samples[i]["anns"]:
                ann = self.nusc.get("sample_annotation", ann_token)
                velocity = np.nan_to_num(self.nusc.box_velocity(ann_token)[:2], nan=0.0)
                width, length = ann["size"][0], ann["size"][1]
                yaw = Quaternion(ann["rotation"]).yaw_pitch_roll[0]
                x, y = ann["translation"][:2]
                rows.append([x, y, yaw, length, width, velocity[0], velocity[1], _category(ann["category_name"])])
            self._boxes[i] = np.array(rows, np.float64).reshape(-1, 8)
        return self._boxes[i]

    def image(self, i: int, camera: str, size: tuple[int, int]) -> bytes:
        """Keyframe ``i``'s ``camera`` JPEG resized to ``size`` (w, h); raises _Rejected."""
        sample_data_token = self.samples[i]["data"].get(camera)
        if sample_data_token is None:
            raise _Rejected("missing_image")
        if sample_data_token not in self._images:
            self._images[sample_data_token] = _encode_image(self.nusc.get_sample_data_path(sample_data_token), size)
        encoded = self._images[sample_data_token]
        if isinstance(encoded, str):
            raise _Rejected(encoded)
        return encoded


def _encode_image(path: str, size: tuple[int, int]) -> bytes | str:
    """JPEG bytes of the image at ``path`` resized to ``size``, or the rejection reason."""
    if not os.path.isfile(path):
        return "missing_image"
    try:
        with Image.open(path) as image:
            image.draft("RGB", size)  # JPEG: decode at the smallest 1/2^k scale still >= size (much faster)
            resized = image.convert("RGB").resize(size, Image.Resampling.BILINEAR)
    except (OSError, SyntaxError):  # UnidentifiedImageError and truncated files are OSErrors
        return "undecodable_image"
    out = io.BytesIO()
    resized.save(out, format="JPEG", quality=JPEG_QUALITY)
    return out.getvalue()


def _category(name: str) -> int:
    if name.startswith("vehicle."):
        return CATEGORY_VEHICLE
    if name.startswith("human.pedestrian."):
        return CATEGORY_PEDESTRIAN
    return CATEGORY_OTHER


def _boxes_in_ego(world: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World boxes (K, 8) -> the ego frame of ``origin`` (positions, headings and velocities)."""
    out = world.copy()
    out[:, :3] = to_ego_frame(world[:, :3], origin)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    out[:, 5] = c * world[:, 5] + s * world[:, 6]
    out[:, 6] = -s * world[:, 5] + c * world[:, 6]
    return out.astype(np.float32)


def _step_speed(scene: _Scene, k: int) -> float:
    """Ego speed over the pose step from keyframe k-1 to keyframe k."""
    distance = np.hypot(*(scene.poses[k, :2] - scene.poses[k - 1, :2]))
    return float(distance / (1e-6 * (scene.timestamps[k] - scene.timestamps[k - 1])))


def _speed(scene: _Scene, i: int) -> float:
    """Speed at keyframe i: over the step from the previous keyframe (from the next at a scene start)."""
    return _step_speed(scene, max(i, 1)) if len(scene) > 1 else 0.0


def _acceleration(scene: _Scene, i: int) -> float:
    """Change of speed between the two pose steps ending at keyframe i (the first two steps of the
    scene for its first two keyframes) over the elapsed time; 0 with fewer than 3 keyframes."""
    k = max(i, 2)
    if k >= len(scene):
        return 0.0
    dt = 1e-6 * (scene.timestamps[k] - scene.timestamps[k - 1])
    return (_step_speed(scene, k) - _step_speed(scene, k - 1)) / dt


def _frame(scene: _Scene, i: int, layout: Layout, extra_qa: dict) -> Frame:
    """The frame of keyframe ``i``; raises _Rejected."""
    n, p, f = len(scene), layout.history_steps, layout.future_steps
    # every keyframe the frame reads a pose or timestamp of (speed and acceleration need up to two
    # steps, taken forward at a scene start)
    window = slice(max(0, i - max(p, 2)), min(n, max(i + f, 2) + 1))
    if not np.isfinite(scene.poses[window]).all():
        raise _Rejected("non_finite_pose")
    if not (np.diff(scene.timestamps[window]) > 0).all():
        raise _Rejected("non_monotonic_timestamp")

    size = (layout.image_width, layout.image_height)
    keyframes = [max(j, 0) for j in range(i - layout.history_frames, i + 1)]  # oldest first, repeat at the start
    images = [scene.image(j, camera, size) for j in keyframes for camera in layout.cameras]

    origin = scene.poses[i]
    history_idx = np.arange(i - p, i + 1)
    history_valid = history_idx >= 0
    ego_history = np.zeros((p + 1, 3), np.float32)
    ego_history[history_valid] = to_ego_frame(scene.poses[history_idx[history_valid]], origin)
    future_idx = np.arange(i + 1, i + f + 1)
    future_valid = future_idx < n
    ego_future = np.zeros((f, 3), np.float32)
    ego_future[future_valid] = to_ego_frame(scene.poses[future_idx[future_valid]], origin)

    speed = _speed(scene, i)
    command = command_from_future(ego_future, future_valid)

    agents = [_boxes_in_ego(scene.world_boxes(j), origin) for j in range(i, i + f + 1) if j < n]
    agents += [np.zeros((0, 8), np.float32)] * (f + 1 - len(agents))
    occupancy = occupancy_from_agents(agents[1:], layout.grid_size, layout.grid_resolution)
    occupancy[~future_valid] = True

    sample = scene.samples[i]
    return Frame(
        sample_id=f"nuscenes/{scene.name}/{sample['token']}",
        source="nuscenes",
        scene_id=scene.name,
        split=scene.split,
        timestamp_us=int(sample["timestamp"]),
        images=images,
        ego_history=ego_history,
        history_valid=history_valid,
        ego_future=ego_future,
        future_valid=future_valid,
        speed=speed,
        acceleration=_acceleration(scene, i),
        command=command,
        agents=agents,
        occupancy=occupancy,
        drivable=np.zeros((layout.grid_size, layout.grid_size), bool),
        drivable_valid=False,
        vqa=templated_vqa(agents[0], command, speed) + extra_qa.get(sample["token"], []),
    )
