"""The exported planner artifact and the :class:`Planner` that loads it.

``models/planner/``::

    config.json            typed vla params, dataset layout, sequence layout, config hash, the
                           prior's artifact_sha256, the backbone spec, metrics
    trained.safetensors    what was trained: LoRA adapters, queries, phi_hist, phi_fut,
                           perturbations (M2: the decoder copy; ar_tokens: the new token rows)
    prior/                 a copy of the frozen prior artifact (its manifest's sha256 is checked)
    backbone/              the tiny backbone's weights + tokenizer (save_pretrained: its image
                           tokenizer is pretrained, so config + seed alone would not reproduce it);
                           with a real Emu3 checkpoint this folder is absent and config.json names
                           the checkpoint path instead (the weights are never copied)

``Planner.load(path).plan(observation)`` runs one forward pass (``ar_tokens``: greedy decoding,
one prefill + T-1 KV-cached steps, N = 1) and returns ``candidates`` (N, T, 3) and ``plan`` (T, 3)
(x, y, heading in the current ego frame). The plan is chosen by
``vla.select``: ``score`` (default; the candidate the learned selector phi_score ranks first),
``medoid`` (the candidate with the smallest mean L2 distance to the other candidates), ``mean``, or
``first`` (candidate 0, the deterministic mode's only one); every choice but ``mean`` is a decoded,
kinematically consistent candidate. Every pose's heading is the direction of travel into it
(:func:`lapla.vla.heads.heading_from_positions`). The oracle selector lives in evaluation.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from lapla.io import atomic_directory, load_safetensors

TRAINED, CONFIG = "trained.safetensors", "config.json"


def artifact_digest(directory: str | Path) -> str:
    """sha256 over the planner directory's files (relative path and content, in sorted order): the
    identity evaluations and the registry record, so a promotion gate can check that both
    evaluations scored the same artifact."""
    import hashlib

    root = Path(directory)
    if not (root / CONFIG).is_file():
        raise FileNotFoundError(f"{root}: not a planner artifact (no {CONFIG})")
    total = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        total.update(path.relative_to(root).as_posix().encode() + b"\0")
        total.update(hashlib.sha256(path.read_bytes()).hexdigest().encode() + b"\n")
    return total.hexdigest()


def artifact_metrics(metrics: dict | None) -> dict:
    """The metrics an exported planner keeps: what the model is, not how its run went (timings and
    whether it resumed stay in the report and the MLflow run), so the same weights give the same
    artifact digest whether a fine-tune ran through or was killed and resumed."""
    return {k: v for k, v in (metrics or {}).items() if not (k.endswith("_seconds") or k == "resumed")}


def export_planner(result, params, layout, directory: str | Path, metrics: dict | None = None) -> dict:
    """Write the planner artifact of a trained model: ``result`` is a :class:`lapla.vla.train.FitResult`
    (its model, backbone_dir and backbone_spec, prior_path and prior, config_hash, counts)."""
    from lapla.prior.frozen import resolve

    model = result.model
    with atomic_directory(directory) as tmp:
        save_file(model.trainable_state_dict(), str(tmp / TRAINED))
        spec = dict(result.backbone_spec)
        if spec.get("kind") == "tiny":
            shutil.copytree(result.backbone_dir, tmp / "backbone")
        shutil.copytree(resolve(result.prior_path), tmp / "prior")
        config = {
            "vla": params.model_dump(),
            "layout": json.loads(layout.to_json()),
            "sequence": model.seq.to_dict(),
            "n_visual": model.seq.n_visual,
            "config_hash": result.config_hash,
            "prior_sha256": result.prior.artifact_sha256,
            "backbone": spec,
            "metrics": artifact_metrics(metrics),
            "parameters": result.counts,
            "extra": getattr(model, "export_extra", lambda: {})(),
        }
        (tmp / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True, default=str))
    return config


def resolve_planner(planner: str | Path) -> Path:
    """A local planner directory for ``planner``: a path, or a registry URI
    (``models:/lapla-planner@champion``, ``models:/lapla-planner/3``, ``runs:/...``) whose artifacts
    are downloaded by MLflow and searched for the exported planner (a folder with config.json and
    trained.safetensors)."""
    text = str(planner)
    if ":/" not in text:
        path = Path(text)
        if not (path / CONFIG).is_file() or not (path / TRAINED).is_file():
            raise FileNotFoundError(f"{path}: not a planner artifact (needs {CONFIG} and {TRAINED})")
        return path
    import mlflow

    local = Path(mlflow.artifacts.download_artifacts(artifact_uri=text))
    found = sorted(p.parent for p in local.rglob(CONFIG) if (p.parent / TRAINED).is_file())
    if not found:
        raise FileNotFoundError(f"{text}: its artifacts hold no planner (no folder with {CONFIG} and {TRAINED})")
    return min(found, key=lambda p: len(p.parts))


class Planner:
    def __init__(self, model, params, layout, backbone, config: dict):
        self.model, self.params, self.layout, self.backbone, self.config = model, params, layout, backbone, config
        from lapla.vla.backbone import VisualTokenCache

        self.tokens = VisualTokenCache(size=8 * (layout.history_frames + 1) * len(layout.cameras))

    @classmethod
    def load(cls, path: str | Path) -> Planner:
        from lapla.config.vla import Params
        from lapla.data.schema import Layout
        from lapla.prior.frozen import load_frozen
        from lapla.vla.backbone import load_backbone
        from lapla.vla.build import build_model, seed_all
        from lapla.vla.policies import policy

        path = resolve_planner(path)
        config = json.loads((path / CONFIG).read_text())
        params = Params.model_validate(config["vla"])
        layout = Layout.from_json(json.dumps(config["layout"]))
        bdir = path / "backbone" if config["backbone"].get("kind") == "tiny" else Path(config["backbone"]["path"])
        backbone, tok = load_backbone(bdir)
        prior = load_frozen(path / "prior")
        if prior.artifact_sha256 != config["prior_sha256"]:
            raise ValueError(
                f"{path}/prior: sha256 {prior.artifact_sha256} is not the planner's {config['prior_sha256']}"
            )
        codebook = None
        if policy(params.variant).action_vocabulary:
            codebook = np.asarray(config["extra"]["kdisk_codebook"], np.float32)
        seed_all(0)  # as training's build_module(seed 0) seeds (the trained tensors are then loaded)
        model = build_model(params, layout, backbone, tok, prior, config["n_visual"], codebook=codebook)
        model.load_trainable(load_safetensors(path / TRAINED))
        model.eval()
        return cls(model, params, layout, backbone, config)

    def batch(self, observation: dict, blank: bool = False) -> dict:
        from lapla.data.route import ROUTE_POINTS
        from lapla.data.schema import COMMANDS
        from lapla.vla.backbone import black_views, frame_images, visual_token_ids
        from lapla.vla.sequence import history_features

        lay = self.layout
        images = observation["images"]
        want = (lay.history_frames + 1) * len(lay.cameras)
        if len(images) != want:
            raise ValueError(
                f"observation has {len(images)} images, the planner needs {want} "
                f"({lay.history_frames + 1} frames x {len(lay.cameras)} cameras, time-major)"
            )
        hist = np.asarray(observation["ego_history"], np.float32).reshape(lay.history_steps + 1, 3)
        valid = np.asarray(observation.get("history_valid", np.ones(len(hist), bool)), bool)
        cmd = observation["command"]
        cmd = COMMANDS.index(cmd) if isinstance(cmd, str) else int(cmd)
        size = self.params.backbone.image_size
        views = black_views(images) if blank else list(images)
        ids = self.tokens.ids(views, lambda new: visual_token_ids(self.backbone, frame_images(new, size)))
        route = observation.get("route")
        route_valid = route is not None and bool(observation.get("route_valid", True))
        route = (
            np.asarray(route, np.float32).reshape(ROUTE_POINTS, 2)
            if route_valid
            else np.zeros((ROUTE_POINTS, 2), np.float32)
        )
        return {
            "visual_ids": ids.view(1, -1),
            "hist_feat": torch.from_numpy(history_features(hist, valid))[None],
            "command": torch.tensor([cmd]),
            "route": torch.from_numpy(route)[None],
            "route_valid": torch.tensor([route_valid]),
        }

    @torch.no_grad()
    def plan(self, observation: dict, blank: bool = False) -> dict:
        """One forward pass (ar_tokens: T decoding steps) -> {"candidates": (N, T, 3), "plan": (T, 3)}
        numpy float32. The observation: ``images`` ((H+1) x C encoded bytes or (H, W, 3) uint8
        arrays, oldest frame first, cameras in the layout's order), ``ego_history`` ((P+1, 3)
        poses, current last),
        optional ``history_valid``, ``command`` (0/1/2 or left/straight/right), optional ``route``
        ((ROUTE_POINTS, 2) route points, lapla.data.route.route_points) and ``route_valid``
        (no route: the route tokens are masked out); ``speed`` is accepted and unused (the
        sequence carries no ego status). ``blank``: every view replaced by a
        black image (the camera-use check)."""
        from lapla.vla.heads import select

        out = self.model(self.batch(observation, blank))
        cands = out["candidates"]
        return {
            "candidates": cands[0].numpy().astype(np.float32),
            "plan": select(cands, self.params.select, out.get("scores"))[0].numpy().astype(np.float32),
        }
