"""A tiny nuScenes dataset in the official table format, loadable by the real nuscenes-devkit.

``write_nuscenes_fixture`` writes ``root/<version>/*.json`` (the 13 tables ``NuScenes.__init__``
loads), small real JPEGs under ``root/samples/CAM_*/``, a tiny LIDAR_TOP ``.pcd.bin`` per sample and
the map PNG the ``map`` table points to (the devkit asserts that it exists).

Scene ``s`` is a *train* scene when ``s`` is even and a *val* scene when ``s`` is odd, named after
the official split lists (``mini_train``/``mini_val`` for v1.0-mini, ``train``/``val`` otherwise).
Keyframes are 0.5 s apart. The ego drives at 10 m/s: straight in train scenes, on a left curve
(yaw rate 0.2 rad/s, radius 50 m) in val scenes. Four agents per scene, placed in the ego frame of
the scene's first sample ("start frame", x forward, y left):

- ``lead``: a car (w 1.8, l 3.8) driving with the ego, always 15 m straight ahead of it;
- ``parked``: a car (w 1.8, l 3.8) standing at (30, 6), aligned with the start heading;
- ``walker``: an adult pedestrian (0.8 x 0.8) starting at (10, -5), walking left at 1.5 m/s;
- ``cone``: a traffic cone at (20, 8), annotated in the first sample only (so the devkit's
  box velocity is NaN).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from nuscenes.utils.splits import create_splits_scenes
from PIL import Image

CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK")
LIDAR = "LIDAR_TOP"
SPEED = 10.0  # m/s
DT = 0.5  # s between keyframes
YAW_RATE = 0.2  # rad/s on the left curve
IMAGE_SIZE = (64, 36)  # width, height of the fixture JPEGs
FIRST_TIMESTAMP = 1532402927647951  # microseconds

CATEGORIES = {
    "car": "vehicle.car",
    "pedestrian": "human.pedestrian.adult",
    "cone": "movable_object.trafficcone",
}
# name -> category, start-frame position, start-frame heading, nuScenes size (w, l, h)
AGENTS = {
    "lead": ("car", (15.0, 0.0), 0.0, (1.8, 3.8, 1.5)),
    "parked": ("car", (30.0, 6.0), 0.0, (1.8, 3.8, 1.6)),
    "walker": ("pedestrian", (10.0, -5.0), np.pi / 2, (0.8, 0.8, 1.7)),
    "cone": ("cone", (20.0, 8.0), 0.0, (0.4, 0.4, 1.0)),
}
WALKER_SPEED = 1.5  # m/s to the left of the start frame


def token(*parts) -> str:
    """A deterministic 32-hex-digit token, the format nuScenes uses."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def quaternion_from_yaw(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``yaw`` about the z axis."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def ego_trajectory(kind: str, start: tuple[float, float, float], n: int) -> np.ndarray:
    """(n, 3) world poses x, y, heading at the keyframes of a straight or left-curve drive."""
    x0, y0, h0 = start
    t = np.arange(n) * DT
    if kind == "straight":
        heading = np.full(n, h0)
        x, y = x0 + SPEED * t * np.cos(h0), y0 + SPEED * t * np.sin(h0)
    else:
        radius = SPEED / YAW_RATE
        heading = h0 + YAW_RATE * t
        x = x0 + radius * (np.sin(heading) - np.sin(h0))
        y = y0 - radius * (np.cos(heading) - np.cos(h0))
    return np.stack([x, y, heading], axis=1)


def from_frame(pose: np.ndarray, xy: tuple[float, float]) -> np.ndarray:
    """A point given in the ego frame of ``pose`` -> world x, y."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([pose[0] + c * xy[0] - s * xy[1], pose[1] + s * xy[0] + c * xy[1]])


def official_scene_names(version: str) -> tuple[list[str], list[str]]:
    splits = create_splits_scenes()
    if version == "v1.0-mini":
        return splits["mini_train"], splits["mini_val"]
    return splits["train"], splits["val"]


def write_nuscenes_fixture(root: Path, version: str = "v1.0-mini", scenes: int = 2, samples_per_scene: int = 8) -> dict:
    """Write the dataset under ``root`` and return facts for the tests to assert against:

    ``root``, ``version``, ``table_dir`` (where the JSON tables are), and ``scenes``: one dict per
    scene with ``name``, ``token``, ``split``, ``kind`` (straight | left), ``sample_tokens``,
    ``timestamps`` (us), ``ego_poses`` ((N, 3) world x, y, heading) and ``images``
    (sample token -> camera -> JPEG path).
    """
    root = Path(root)
    train_names, val_names = official_scene_names(version)
    if (scenes + 1) // 2 > len(train_names) or scenes // 2 > len(val_names):
        raise ValueError(f"{version} has too few official scenes for a fixture of {scenes} scenes")
    tables: dict[str, list[dict]] = {
        name: []
        for name in (
            "attribute",
            "calibrated_sensor",
            "category",
            "ego_pose",
            "instance",
            "log",
            "map",
            "sample",
            "sample_annotation",
            "sample_data",
            "scene",
            "sensor",
            "visibility",
        )
    }
    tables["category"] = [{"token": token("category", n), "name": n, "description": n} for n in CATEGORIES.values()]
    tables["attribute"] = [
        {"token": token("attribute", n), "name": n, "description": n} for n in ("vehicle.moving", "pedestrian.moving")
    ]
    tables["visibility"] = [
        {"token": str(i + 1), "level": level, "description": f"visibility of whole object is {level}"}
        for i, level in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"))
    ]
    channels = CAMERAS + (LIDAR,)
    tables["sensor"] = [
        {"token": token("sensor", ch), "channel": ch, "modality": "lidar" if ch == LIDAR else "camera"}
        for ch in channels
    ]
    map_token = token("map")
    map_file = f"maps/{map_token}.png"
    (root / "maps").mkdir(parents=True, exist_ok=True)
    Image.new("L", (8, 8), 255).save(root / map_file)
    for ch in channels:
        (root / "samples" / ch).mkdir(parents=True, exist_ok=True)

    facts = {"root": root, "version": version, "table_dir": root / version, "scenes": []}
    for s in range(scenes):
        split, kind = ("train", "straight") if s % 2 == 0 else ("val", "left")
        name = (train_names if split == "train" else val_names)[s // 2]
        facts["scenes"].append(_write_scene(root, tables, s, name, split, kind, samples_per_scene))
    tables["map"] = [
        {
            "token": map_token,
            "log_tokens": [r["token"] for r in tables["log"]],
            "category": "semantic_prior",
            "filename": map_file,
        }
    ]
    (root / version).mkdir(parents=True, exist_ok=True)
    for name, records in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(records, indent=0))
    return facts


def _write_scene(root: Path, tables: dict, s: int, name: str, split: str, kind: str, n: int) -> dict:
    scene_token, log_token = token("scene", name), token("log", name)
    logfile = f"n015-2018-07-{10 + s:02d}-11-22-45+0800"
    tables["log"].append(
        {
            "token": log_token,
            "logfile": logfile,
            "vehicle": "n015",
            "date_captured": f"2018-07-{10 + s:02d}",
            "location": "singapore-onenorth",
        }
    )
    calibrated = {}
    for ch in CAMERAS + (LIDAR,):
        calibrated[ch] = token("calibrated_sensor", name, ch)
        intrinsic = [] if ch == LIDAR else [[40.0, 0.0, 32.0], [0.0, 40.0, 18.0], [0.0, 0.0, 1.0]]
        tables["calibrated_sensor"].append(
            {
                "token": calibrated[ch],
                "sensor_token": token("sensor", ch),
                "translation": [1.0, 0.0, 1.5],
                "rotation": [1.0, 0.0, 0.0, 0.0],
                "camera_intrinsic": intrinsic,
            }
        )

    poses = ego_trajectory(kind, (400.0 + 300.0 * s, 1100.0 + 50.0 * s, 0.4 + 0.5 * s), n)
    timestamps = [FIRST_TIMESTAMP + s * 10**8 + 500_000 * k for k in range(n)]
    sample_tokens = [token("sample", name, k) for k in range(n)]
    images: dict[str, dict[str, Path]] = {}
    for k, sample_token in enumerate(sample_tokens):
        tables["sample"].append(
            {
                "token": sample_token,
                "timestamp": timestamps[k],
                "scene_token": scene_token,
                "prev": sample_tokens[k - 1] if k > 0 else "",
                "next": sample_tokens[k + 1] if k + 1 < n else "",
            }
        )
        images[sample_token] = {}
        for c, ch in enumerate(CAMERAS + (LIDAR,)):
            filename = f"samples/{ch}/{logfile}__{ch}__{timestamps[k]}." + ("pcd.bin" if ch == LIDAR else "jpg")
            if ch == LIDAR:
                np.zeros((4, 5), np.float32).tofile(root / filename)
            else:
                colour = (40 * c, 20 * k, 200 - 60 * s)
                Image.new("RGB", IMAGE_SIZE, colour).save(root / filename, quality=90)
                images[sample_token][ch] = root / filename
            pose_token = token("ego_pose", name, ch, k)
            tables["ego_pose"].append(
                {
                    "token": pose_token,
                    "timestamp": timestamps[k],
                    "rotation": quaternion_from_yaw(poses[k, 2]),
                    "translation": [float(poses[k, 0]), float(poses[k, 1]), 0.0],
                }
            )
            tables["sample_data"].append(
                {
                    "token": token("sample_data", name, ch, k),
                    "sample_token": sample_token,
                    "ego_pose_token": pose_token,
                    "calibrated_sensor_token": calibrated[ch],
                    "timestamp": timestamps[k],
                    "fileformat": "pcd" if ch == LIDAR else "jpg",
                    "is_key_frame": True,
                    "height": 0 if ch == LIDAR else IMAGE_SIZE[1],
                    "width": 0 if ch == LIDAR else IMAGE_SIZE[0],
                    "filename": filename,
                    "prev": token("sample_data", name, ch, k - 1) if k > 0 else "",
                    "next": token("sample_data", name, ch, k + 1) if k + 1 < n else "",
                }
            )

    for agent, (category, start_xy, start_heading, size) in AGENTS.items():
        steps = range(1) if agent == "cone" else range(n)
        ann_tokens = [token("sample_annotation", name, agent, k) for k in steps]
        for k in steps:
            if agent == "lead":
                xy, heading = from_frame(poses[k], start_xy), poses[k, 2]
            else:
                local = (start_xy[0], start_xy[1] + (WALKER_SPEED * DT * k if agent == "walker" else 0.0))
                xy, heading = from_frame(poses[0], local), poses[0, 2] + start_heading
            attribute = "pedestrian.moving" if agent == "walker" else "vehicle.moving"
            attributes = [] if agent == "cone" else [token("attribute", attribute)]
            tables["sample_annotation"].append(
                {
                    "token": ann_tokens[k],
                    "sample_token": sample_tokens[k],
                    "instance_token": token("instance", name, agent),
                    "visibility_token": "4",
                    "attribute_tokens": attributes,
                    "translation": [float(xy[0]), float(xy[1]), size[2] / 2],
                    "size": list(size),
                    "rotation": quaternion_from_yaw(heading),
                    "prev": ann_tokens[k - 1] if k > 0 else "",
                    "next": ann_tokens[k + 1] if k + 1 < len(ann_tokens) else "",
                    "num_lidar_pts": 10,
                    "num_radar_pts": 1,
                }
            )
        tables["instance"].append(
            {
                "token": token("instance", name, agent),
                "category_token": token("category", CATEGORIES[category]),
                "nbr_annotations": len(ann_tokens),
                "first_annotation_token": ann_tokens[0],
                "last_annotation_token": ann_tokens[-1],
            }
        )

    tables["scene"].append(
        {
            "token": scene_token,
            "log_token": log_token,
            "nbr_samples": n,
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
            "name": name,
            "description": f"fixture, {kind} drive",
        }
    )
    return {
        "name": name,
        "token": scene_token,
        "split": split,
        "kind": kind,
        "sample_tokens": sample_tokens,
        "timestamps": timestamps,
        "ego_poses": poses,
        "images": images,
    }
