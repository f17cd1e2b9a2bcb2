"""The eval_open stage's logic: score the planner and the baselines on the val split."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lapla.data.route import COMMAND_INDEX
from lapla.data.schema import COMMANDS, Frame
from lapla.data.shards import iter_frames, read_layout
from lapla.eval import baselines, open_loop, plots, tables


def arrays(frames: list[Frame]) -> dict:
    occ = np.stack([f.occupancy for f in frames])  # (S, F, 2, G, G): vehicles, pedestrians
    return {
        "gt_xy": np.stack([f.ego_future[:, :2] for f in frames]),
        "gt_mask": np.stack([f.future_valid for f in frames]),
        "occupancy": occ[:, :, 0].astype(np.uint8),  # UniAD / AutoVLA: vehicles only
        "occupancy_stp3": (occ[:, :, 0] | occ[:, :, 1]).astype(np.uint8),  # ST-P3: vehicles + pedestrians
        "command": np.array([f.command for f in frames]),
    }


def score(pred: np.ndarray, data: dict, candidates: np.ndarray | None = None) -> dict:
    return open_loop.evaluate(
        pred, data["gt_xy"], data["gt_mask"], data["occupancy"], candidates, occupancy_stp3=data["occupancy_stp3"]
    )


def by_command(pred: np.ndarray, data: dict) -> dict:
    out = {}
    for c, name in enumerate(COMMANDS):
        idx = np.flatnonzero(data["command"] == c)
        if len(idx):
            sub = {k: v[idx] for k, v in data.items() if k != "command"}
            r = open_loop.evaluate(
                pred[idx], sub["gt_xy"], sub["gt_mask"], sub["occupancy"], occupancy_stp3=sub["occupancy_stp3"]
            )
            out[name] = {
                "samples": int(len(idx)),
                "uniad_l2_avg": r["uniad"]["l2_avg"],
                "uniad_collision_avg": r["uniad"]["collision_avg"],
                "stp3_l2_avg": r["stp3"]["l2_avg"],
            }
    return out


def observation(frame: Frame) -> dict:
    return {
        "images": frame.images,
        "ego_history": frame.ego_history,
        "history_valid": frame.history_valid,
        "command": frame.command,
        "route": frame.route,
        "route_valid": frame.route_valid,
        "speed": frame.speed,
    }


ROUTE_OFFSET_M = 1.0  # the sideways offset of the route-offset check


def input_checks(planner, val: list[Frame], plan: np.ndarray, dt: float | None = None) -> dict:
    """Does the planner read its conditioning? The mean change (m, over the T waypoints) of its
    plan when the command is swapped (left <-> right, straight -> left) and when the route is
    mirrored (y -> -y; frames with a route), and on the frames whose route bends (> 2 m lateral
    30 m ahead) the share whose plan moves toward the mirrored route at the horizon. With ``dt``
    (the waypoints' interval), ``route_offset_response_<t>s`` at each whole second t: the route
    moved ``ROUTE_OFFSET_M`` to the right, as if the ego stood that far left of it, the share of
    the offset the plan takes back by t (1: on the moved route, 0: the offset ignored)."""
    swap = {0: 2, 1: 0, 2: 0}
    swapped = np.stack(
        [planner.plan({**observation(fr), "command": swap[int(fr.command)]})["plan"][:, :2] for fr in val]
    )
    out = {"command_swap_plan_change_m": float(np.linalg.norm(plan - swapped, axis=-1).mean())}
    routed = [i for i, fr in enumerate(val) if fr.route_valid]
    if routed and getattr(planner.params, "route_tokens", 0):
        mirrored = np.stack(
            [
                planner.plan({**observation(val[i]), "route": val[i].route * np.float32([1, -1])})["plan"][:, :2]
                for i in routed
            ]
        )
        out["route_mirror_plan_change_m"] = float(np.linalg.norm(plan[routed] - mirrored, axis=-1).mean())
        lateral = np.array([val[i].route[COMMAND_INDEX, 1] for i in routed])  # at the command's distance
        bent = np.abs(lateral) > 2.0
        if bent.any():
            lateral = lateral[bent]
            moved = mirrored[bent, -1, 1] - plan[routed][bent, -1, 1]
            out["route_mirror_follows_share"] = float(np.mean(np.sign(moved) == -np.sign(lateral)))
        if dt:
            offset = np.float32([0, ROUTE_OFFSET_M])
            shifted = np.stack(
                [planner.plan({**observation(val[i]), "route": val[i].route - offset})["plan"][:, :2] for i in routed]
            )
            taken_back = (plan[routed][..., 1] - shifted[..., 1]) / ROUTE_OFFSET_M  # (frames, T)
            for k in range(taken_back.shape[1]):
                t = (k + 1) * dt
                if abs(t - round(t)) < 1e-6:
                    out[f"route_offset_response_{round(t)}s"] = float(taken_back[:, k].mean())
    return out


def heading_vs_travel(plans: np.ndarray, min_step: float = 0.05) -> float:
    """The largest |yaw - direction of travel| (rad) over the waypoints of (B, T, 3) plans whose
    step from the previous waypoint (the origin first) is at least ``min_step``: the returned
    headings must follow the returned path (a controller that tracks the full pose follows both)."""
    steps = np.diff(np.concatenate([np.zeros_like(plans[:, :1, :2]), plans[..., :2]], axis=1), axis=1)
    moving = np.linalg.norm(steps, axis=-1) >= min_step
    err = np.abs((plans[..., 2] - np.arctan2(steps[..., 1], steps[..., 0]) + np.pi) % (2 * np.pi) - np.pi)
    return float(err[moving].max()) if moving.any() else 0.0


def run(params, dataset_dir: str, seed: int) -> dict:
    """Returns {"rows": [(label, result)], "by_command", "plots": [(label, frames, plans, cands)], ...}."""
    layout = read_layout(dataset_dir)
    val = list(iter_frames(dataset_dir, "val"))
    if not val:
        raise ValueError(f"{dataset_dir} has no val frames")
    data = arrays(val)
    f = layout.future_steps
    predictions: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    if "constant_velocity" in params.baselines:
        predictions["constant velocity"] = (np.stack([baselines.constant_velocity(fr, f) for fr in val]), None)
    mlp, train_frames = None, 0
    if "ego_mlp" in params.baselines or params.baselines_output:  # exported even when not scored
        train = list(iter_frames(dataset_dir, "train"))
        mlp = baselines.fit_ego_mlp(train, f, params.ego_mlp.hidden, params.ego_mlp.steps, params.ego_mlp.lr, seed)
        train_frames = len(train)
        del train
    if "ego_mlp" in params.baselines:
        predictions["ego-status MLP"] = (baselines.predict_ego_mlp(mlp, val), None)
    planner_info = {}
    if params.planner:
        from lapla.vla.planner import Planner, artifact_digest
        from lapla.vla.policies import policy

        planner = Planner.load(params.planner)
        outs = [planner.plan(observation(fr)) for fr in val]
        variant = planner.params.variant
        cands = np.stack([o["candidates"][..., :2] for o in outs])
        plan = np.stack([o["plan"][:, :2] for o in outs])
        predictions[policy(variant).open_loop_row()] = (plan, cands)
        planner_info = {
            "variant": variant,
            "candidates": int(cands.shape[1]),
            "digest": artifact_digest(params.planner),
            "heading_vs_travel_max_rad": heading_vs_travel(np.stack([o["plan"] for o in outs])),
        }
        if params.blank_cameras:  # the camera-use check: same frames, every view black
            blanked = np.stack([planner.plan(observation(fr), blank=True)["plan"][:, :2] for fr in val])
            predictions[policy(variant).open_loop_row(blanked=True)] = (blanked, None)
            planner_info["cameras_blanked_plan_change_m"] = float(np.linalg.norm(plan - blanked, axis=-1).mean())
        planner_info.update(input_checks(planner, val, plan, layout.dt))
    rows, commands, figures = [], {}, []
    spread = (
        np.linspace(0, len(val) - 1, min(params.plot_frames, len(val))).round().astype(int)
        if params.plot_frames
        else []
    )
    for label, (pred, cands) in predictions.items():
        result = score(pred, data, cands)
        rows.append((label, result))
        if cands is not None and cands.shape[1] > 1:
            rows.append((label.replace("N=1 plan", f"N={cands.shape[1]} oracle"), result["oracle"]))
        commands[label] = by_command(pred, data)
        if "blanked" not in label:
            figures.append(
                (
                    label,
                    [val[i] for i in spread],
                    [pred[i] for i in spread],
                    [cands[i] if cands is not None else None for i in spread],
                )
            )
    return {
        "rows": rows,
        "by_command": commands,
        "figures": figures,
        "source": val[0].source,
        "samples": len(val),
        "planner": planner_info,
        "baselines": {"layout": layout, "ego_mlp": mlp, "train_frames": train_frames},
    }


def export_baselines(result: dict, params, dataset_dir: str, seed: int) -> dict:
    """Write ``params.baselines_output``/{constant_velocity, ego_mlp} (the MLP fitted in :func:`run`)
    as planner artifacts for the closed loop; returns {name: path} ({} when baselines_output is null)."""
    import json

    from lapla.eval.baseline_planner import export_baselines as export

    if not params.baselines_output:
        return {}
    b = result["baselines"]
    manifest = Path(dataset_dir) / "manifest.json"
    digest = json.loads(manifest.read_text()).get("dataset_digest") if manifest.is_file() else None
    info = {
        "dataset_digest": digest,
        "ego_mlp": {
            "fit": {
                "train_frames": b["train_frames"],
                "hidden": params.ego_mlp.hidden,
                "steps": params.ego_mlp.steps,
                "lr": params.ego_mlp.lr,
                "seed": seed,
            }
        },
    }
    return export(params.baselines_output, b["layout"], b["ego_mlp"], info)


def write_figures(figures, directory: Path) -> list[Path]:
    """One BEV PNG per planner in ``directory`` (replaced whole, atomically)."""
    from lapla.io import atomic_directory

    names = []
    with atomic_directory(directory) as tmp:
        for label, frames, plans, cands in figures:
            name = label.split(" (")[0].replace(" ", "_").replace("'", "").lower() + ".png"
            plots.bev_figure(frames, plans, cands, label, tmp / name)
            names.append(name)
    return [directory / n for n in names]


def table(result: dict) -> str:
    """The paper-layout table, then the per-command breakdown (UniAD convention, averages)."""
    lines = [
        "",
        "Per command (UniAD L2 avg m / collision avg %, ST-P3 L2 avg m; samples):",
        "",
        "| Model | " + " | ".join(COMMANDS) + " |",
        "|---|" + "---|" * len(COMMANDS),
    ]
    for label, per in result["by_command"].items():
        cells = [
            f"{per[c]['uniad_l2_avg']:.2f} / {per[c]['uniad_collision_avg']:.2f}, {per[c]['stp3_l2_avg']:.2f}; "
            f"{per[c]['samples']}"
            if c in per
            else "-"
            for c in COMMANDS
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return tables.markdown(result["rows"], result["source"]) + "\n".join(lines) + "\n"
