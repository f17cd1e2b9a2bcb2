"""The open-loop baselines as planner artifacts, so the closed loop drives them through the same
``lapla serve`` path as the VLA rows (`eval_closed` rows ``constant_velocity`` and ``ego_mlp``).

``models/baselines/<name>/`` (written by the ``eval_open`` stage, from the very model it scores)::

    config.json            {"kind": "baseline", "name": "constant_velocity" | "ego_mlp", "layout": the
                           dataset layout (as export_planner stores it: cameras, rig, dt, H, P, T),
                           "dataset_digest", and for ego_mlp "ego_mlp": {d_in, hidden, future_steps,
                           fit: {train_frames, steps, lr, seed}}}
    weights.safetensors    ego_mlp only: the MLP's state dict, including the feature scale
                           ``scale`` (features are divided by it, as in :func:`baselines.fit_ego_mlp`)

:class:`BaselinePlanner` has the interface :mod:`lapla.serve.session` and the server use
(``layout``, ``params.variant``, ``plan(observation)`` -> {"candidates": (1, T, 3), "plan": (T, 3)}
float32, x, y, heading in the current ego frame, the heading being the direction of motion of each
step). The baselines read no camera, but the layout keeps the dataset's rig, so the closed loop
renders and submits the same frames as for the VLA rows (the same protocol, timings comparable).

Observation -> the open-loop features (:func:`baselines.ego_status`, :func:`baselines.constant_velocity`):
``ego_history``, ``history_valid``, ``speed`` and ``command`` as the session builds them. The
session passes no ``acceleration``; the training feature is MetaDrive's ``(v(t) - v(t - dt)) / dt``
(``lapla.data.sources.metadrive``), so :func:`acceleration_from_history` estimates ``v(t - dt)``
from the ego history (central difference ``|p_0 - p_-2| / 2 dt``) and uses the observed speed for
``v(t)``. An observation that carries ``acceleration`` (a dataset frame) is used as it is.

:func:`resolve` / :func:`load` accept either kind of artifact (a baseline folder, or whatever
:func:`lapla.vla.planner.resolve_planner` accepts) and dispatch on config.json ``kind``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

CONFIG, WEIGHTS = "config.json", "weights.safetensors"
KIND = "baseline"
NAMES = ("constant_velocity", "ego_mlp")
LABELS = {"constant_velocity": "constant velocity", "ego_mlp": "ego-status MLP"}  # eval_open's row names


@dataclass(frozen=True)
class BaselineParams:
    """What the server and session read from ``planner.params`` (``variant``), and the candidate count."""

    variant: str
    candidates: int = 1


def is_baseline(directory: str | Path) -> bool:
    config = Path(directory) / CONFIG
    if not config.is_file():
        return False
    try:
        return json.loads(config.read_text()).get("kind") == KIND
    except (ValueError, AttributeError):
        return False


def resolve(planner: str | Path) -> Path:
    """A local artifact directory: a baseline folder (config.json ``kind: baseline`` and, for
    ego_mlp, its weights), else :func:`lapla.vla.planner.resolve_planner` (VLA folders, models:/ and
    runs:/ URIs)."""
    from lapla.vla.planner import resolve_planner

    text = str(planner)
    if ":/" not in text and is_baseline(text):
        path = Path(text)
        name = json.loads((path / CONFIG).read_text()).get("name")
        if name not in NAMES:
            raise ValueError(f"{path}: unknown baseline {name!r} (one of {list(NAMES)})")
        if name == "ego_mlp" and not (path / WEIGHTS).is_file():
            raise FileNotFoundError(f"{path}: an ego_mlp baseline artifact needs {WEIGHTS}")
        return path
    return resolve_planner(planner)


def load(planner: str | Path):
    """The planner of an artifact of either kind: a :class:`BaselinePlanner` or a VLA ``Planner``."""
    path = resolve(planner)
    if is_baseline(path):
        return BaselinePlanner.load(path)
    from lapla.vla.planner import Planner

    return Planner.load(path)


def export_baseline(name: str, layout, directory: str | Path, mlp=None, info: dict | None = None) -> dict:
    """Write the baseline ``name``'s artifact into ``directory`` (atomically); ``mlp``: the fitted
    :class:`baselines.EgoMLP` (with its ``scale`` buffer) for ego_mlp. Returns the config."""
    from safetensors.torch import save_file

    from lapla.io import atomic_directory

    if name not in NAMES:
        raise ValueError(f"unknown baseline {name!r} (one of {list(NAMES)})")
    config = {"kind": KIND, "name": name, "layout": json.loads(layout.to_json()), **(info or {})}
    with atomic_directory(directory) as tmp:
        if name == "ego_mlp":
            if mlp is None or not hasattr(mlp, "scale"):
                raise ValueError("ego_mlp needs the fitted EgoMLP (with its feature scale)")
            if mlp.future_steps != layout.future_steps:
                raise ValueError(f"the MLP plans {mlp.future_steps} steps, the layout {layout.future_steps}")
            first = mlp.net[0]
            config["ego_mlp"] = {
                **config.get("ego_mlp", {}),
                "d_in": int(first.in_features),
                "hidden": int(first.out_features),
                "future_steps": int(mlp.future_steps),
            }
            save_file({k: v.detach().contiguous().cpu() for k, v in mlp.state_dict().items()}, str(tmp / WEIGHTS))
        (tmp / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True, default=str))
    return config


def export_baselines(root: str | Path, layout, mlp, info: dict | None = None) -> dict[str, Path]:
    """Both baselines under ``root`` (``root/constant_velocity``, ``root/ego_mlp``), replaced whole.
    ``info``: extra config keys for both (e.g. dataset_digest; ``ego_mlp`` -> its fit settings)."""
    from lapla.io import atomic_directory

    info = dict(info or {})
    mlp_info = info.pop("ego_mlp", {})
    with atomic_directory(root) as tmp:
        export_baseline("constant_velocity", layout, tmp / "constant_velocity", info=info)
        export_baseline("ego_mlp", layout, tmp / "ego_mlp", mlp, info={**info, "ego_mlp": mlp_info})
    return {name: Path(root) / name for name in NAMES}


def headings(xy: np.ndarray) -> np.ndarray:
    """(T, 2) waypoints (from the origin) -> (T, 3) with the heading of each step's motion, as every
    planner's (:func:`lapla.vla.heads.heading_from_positions`: the previous heading, 0 at first,
    where a step is shorter than its ``MIN_STEP_M``)."""
    import torch

    from lapla.vla.heads import with_heading

    return with_heading(torch.from_numpy(np.asarray(xy, np.float64))).numpy().astype(np.float32)


def acceleration_from_history(ego_history: np.ndarray, valid: np.ndarray, speed: float, dt: float) -> float:
    """``(v(t) - v(t - dt)) / dt``, the MetaDrive training feature, with ``v(t)`` the observed speed
    and ``v(t - dt)`` from the history: ``|p_0 - p_-2| / 2 dt`` (p_0 the origin); with only p_-1
    valid, ``|p_0 - p_-1| / dt`` is the speed at t - dt/2, so the difference is over dt/2; 0 with
    no valid past pose."""
    hist = np.asarray(ego_history, np.float64)
    ok = np.asarray(valid, bool)
    if len(hist) >= 3 and ok[-3] and ok[-1]:
        return float((speed - np.hypot(*(hist[-1, :2] - hist[-3, :2])) / (2 * dt)) / dt)
    if len(hist) >= 2 and ok[-2] and ok[-1]:
        return float((speed - np.hypot(*(hist[-1, :2] - hist[-2, :2])) / dt) / (dt / 2))
    return 0.0


class BaselinePlanner:
    def __init__(self, name: str, layout, model=None, config: dict | None = None):
        if name not in NAMES:
            raise ValueError(f"unknown baseline {name!r} (one of {list(NAMES)})")
        self.name, self.layout, self.model, self.config = name, layout, model, config or {}
        self.params = BaselineParams(variant=name)

    @classmethod
    def load(cls, path: str | Path) -> BaselinePlanner:
        from lapla.data.schema import Layout

        path = resolve(path)
        config = json.loads((path / CONFIG).read_text())
        if config.get("kind") != KIND:
            raise ValueError(f"{path}: not a baseline artifact (config.json kind {config.get('kind')!r})")
        layout = Layout.from_json(json.dumps(config["layout"]))
        model = None
        if config["name"] == "ego_mlp":
            import torch

            from lapla.eval.baselines import EgoMLP
            from lapla.io import load_safetensors

            spec = config["ego_mlp"]
            state = load_safetensors(path / WEIGHTS)
            model = EgoMLP(spec["d_in"], spec["future_steps"], spec["hidden"])
            model.register_buffer("scale", torch.ones(spec["d_in"]))
            model.load_state_dict(state)
            model.eval()
            if model.future_steps != layout.future_steps:
                raise ValueError(f"{path}: the MLP plans {model.future_steps} steps, the layout {layout.future_steps}")
        return cls(config["name"], layout, model, config)

    def frame(self, observation: dict) -> SimpleNamespace:
        """The observation as the fields of a Frame the open-loop baseline functions read."""
        from lapla.data.schema import COMMANDS

        lay = self.layout
        hist = np.asarray(observation["ego_history"], np.float32).reshape(lay.history_steps + 1, 3)
        valid = np.asarray(observation.get("history_valid", np.ones(len(hist), bool)), bool).reshape(len(hist))
        cmd = observation.get("command", "straight")
        cmd = COMMANDS.index(cmd) if isinstance(cmd, str) else int(cmd)
        speed = float(observation.get("speed", 0.0))
        accel = observation.get("acceleration")
        accel = acceleration_from_history(hist, valid, speed, lay.dt) if accel is None else float(accel)
        return SimpleNamespace(ego_history=hist, history_valid=valid, speed=speed, acceleration=accel, command=cmd)

    def plan(self, observation: dict, blank: bool = False) -> dict:
        """{"candidates": (1, T, 3), "plan": (T, 3)} float32 in the current ego frame (``blank`` is
        accepted for the Planner's signature: no camera is read)."""
        from lapla.eval import baselines

        frame = self.frame(observation)
        if self.name == "constant_velocity":
            xy = baselines.constant_velocity(frame, self.layout.future_steps)
        else:
            import torch

            with torch.no_grad():
                xy = baselines.predict_ego_mlp(self.model, [frame])[0]
        plan = headings(xy)
        return {"candidates": plan[None].copy(), "plan": plan}
