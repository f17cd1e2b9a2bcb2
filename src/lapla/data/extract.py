"""The extract stage's logic: one source of frames -> a validated, sharded, hashed dataset.

Output (``extract.output``, replaced atomically)::

    frames/{train,val}/shard-*.parquet     frames (lapla.data.schema)
    trajectories/<source>.parquet          ego trajectories of the frame source
    trajectories/bicycle.parquet           kinematic-bicycle rollouts
    manifest.json                          layout, counts, per-file sha256, dataset digest

Every frame is checked before it is written (:func:`reject_reason`); rejected frames are counted
by reason, and the stage fails, leaving the previous dataset untouched, when the rejected share
exceeds ``extract.max_rejected_share``.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lapla.config import BaseParams
from lapla.config.extract import Params as ExtractParams
from lapla.data.camera_rig import CameraSpec
from lapla.data.images import decode_image
from lapla.data.schema import Frame, Layout
from lapla.data.shards import FrameShardWriter, write_manifest, write_trajectories
from lapla.data.sources import bicycle
from lapla.io import atomic_directory

SAMPLE_EVERY = 37  # every 37th kept frame goes into the report's grid, until it has grid_views
REJECT_REASONS = ("non_finite_pose", "missing_image", "undecodable_image", "non_monotonic_timestamp")


class ExtractError(RuntimeError):
    """The extracted data failed a stage-level check; nothing was written."""


def camera_specs(params: ExtractParams) -> list[CameraSpec]:
    lay = params.layout
    return [
        CameraSpec(
            name=c.name,
            width=lay.image_width,
            height=lay.image_height,
            fov_deg=c.fov_deg,
            x=c.x,
            y=c.y,
            z=c.z,
            yaw_deg=c.yaw_deg,
            pitch_deg=c.pitch_deg,
        )
        for c in params.cameras
    ]


def make_layout(params: ExtractParams) -> Layout:
    lay = params.layout
    if params.source == "nuscenes":
        from lapla.data.sources.nuscenes import NUSCENES_CAMERAS

        cameras, rig, anchor = NUSCENES_CAMERAS, {"source": "nuscenes calibrated_sensor"}, "ego"  # no route
    else:
        specs = camera_specs(params)
        cameras, rig = tuple(s.name for s in specs), {s.name: s.to_dict() for s in specs}
        anchor = params.metadrive.route_anchor
    return Layout(
        cameras=cameras,
        history_frames=lay.history_frames,
        history_steps=lay.history_steps,
        future_steps=lay.future_steps,
        dt=lay.dt,
        image_width=lay.image_width,
        image_height=lay.image_height,
        rig=rig,
        route_anchor=anchor,
    )


def reject_reason(frame: Frame, layout: Layout, last_timestamp: dict[str, int]) -> str | None:
    """Why a frame must not be written, or None. ``last_timestamp`` maps scene -> the previous
    kept frame's timestamp (frames of a scene must come in strictly increasing time)."""
    numbers = [
        frame.ego_history[frame.history_valid],
        frame.ego_future[frame.future_valid],
        np.array([frame.speed, frame.acceleration]),
    ]
    if not all(np.isfinite(a).all() for a in numbers):
        return "non_finite_pose"
    expected = (layout.history_frames + 1) * len(layout.cameras)
    if len(frame.images) != expected or any(not img for img in frame.images):
        return "missing_image"
    for img in frame.images:
        try:
            decode_image(img)
        except ValueError:
            return "undecodable_image"
    previous = last_timestamp.get(frame.scene_id)
    if previous is not None and frame.timestamp_us <= previous:
        return "non_monotonic_timestamp"
    return None


def source_frames(
    params: ExtractParams, base: BaseParams, layout: Layout, counts: collections.Counter, trajectories: list[dict]
) -> Iterator[Frame]:
    """The configured source's frames; its own ego trajectories are appended to ``trajectories``."""
    if params.source == "metadrive":
        from lapla.data.sources import metadrive

        yield from metadrive.collect(params.metadrive, layout, camera_specs(params), counts, trajectories)
    else:
        from lapla.data.sources import nuscenes

        ns = params.nuscenes
        root = Path(ns.dataroot).expanduser()
        if not (root / ns.version).is_dir():
            raise ExtractError(f"extract.nuscenes.dataroot = {ns.dataroot!r}: no '{ns.version}' tables under it")
        trajectories.extend(nuscenes.iter_trajectories(root, ns.version))
        yield from nuscenes.iter_frames(root, ns.version, layout, counts, vqa_json=ns.vqa_json)


def run(params: ExtractParams, base: BaseParams) -> dict:
    """Extract the dataset into ``params.output``; returns the report (metrics and facts)."""
    layout = make_layout(params)
    counts: collections.Counter = collections.Counter()
    trajectories: list[dict] = []
    start = time.perf_counter()
    with atomic_directory(params.output) as out:
        writers = {s: FrameShardWriter(out / "frames" / s, layout, params.shard_frames) for s in ("train", "val")}
        last_timestamp: dict[str, int] = {}
        samples: list[Frame] = []
        for frame in tqdm(source_frames(params, base, layout, counts, trajectories), desc="frames", unit="frame"):
            reason = reject_reason(frame, layout, last_timestamp)
            if reason:
                counts[reason] += 1
                continue
            last_timestamp[frame.scene_id] = frame.timestamp_us
            writers[frame.split].write(frame)
            if len(samples) < params.grid_views and sum(w.frames for w in writers.values()) % SAMPLE_EVERY == 1:
                samples.append(frame)  # spread over the run, for the report's picture
        for w in writers.values():
            w.flush()
        elapsed = time.perf_counter() - start
        kept = sum(w.frames for w in writers.values())
        rejected = sum(counts[r] for r in REJECT_REASONS)  # the sources count theirs under the same names
        share = rejected / max(kept + rejected, 1)
        if kept == 0:
            raise ExtractError(f"the {params.source} source produced no usable frame")
        if share > params.max_rejected_share:
            raise ExtractError(
                f"{rejected} of {kept + rejected} frames rejected ({share:.1%}) > extract.max_rejected_share "
                f"= {params.max_rejected_share}: {dict(counts)}"
            )

        source_rows = write_trajectories(out / "trajectories" / f"{params.source}.parquet", trajectories)
        bp = params.bicycle
        bicycle_rows = write_trajectories(
            out / "trajectories" / "bicycle.parquet",
            tqdm(
                bicycle.iter_trajectories(
                    bp.trajectories,
                    bp.steps,
                    layout.dt,
                    seed=base.seed,
                    wheelbase=bp.wheelbase,
                    max_speed=bp.max_speed,
                    max_accel=bp.max_accel,
                    max_steer_deg=bp.max_steer_deg,
                    val_share=bp.val_share,
                ),
                total=bp.trajectories,
                desc="bicycle rollouts",
                unit="traj",
            ),
        )
        report = {
            "source": params.source,
            "frames/train": writers["train"].frames,
            "frames/val": writers["val"].frames,
            "frames/total": kept,
            "rejected/total": rejected,
            "rejected/share": round(share, 6),
            **{f"rejected/{r}": counts[r] for r in REJECT_REASONS},
            **{k: v for k, v in sorted(counts.items()) if k not in REJECT_REASONS},
            "trajectories/source": source_rows,
            "trajectories/bicycle": bicycle_rows,
        }
        # the manifest holds only what the data determines, so equal inputs give an equal DVC out
        manifest = write_manifest(out, {"layout": layout.to_json(), "report": report})
        report.update({"frames_per_second": kept / elapsed, "extract_seconds": elapsed})
    report["dataset_bytes"] = sum(p.stat().st_size for p in Path(params.output).rglob("*.parquet"))
    report["dataset_digest"] = manifest["dataset_digest"]
    report["samples"] = samples
    return report
