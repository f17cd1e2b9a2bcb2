"""Saving the prior, the frozen artifact, and the only loader later stages use.

A prior directory holds ``model.safetensors`` (weights) and ``config.json`` (the typed
:class:`PriorConfig`). The *frozen* artifact adds ``manifest.json``: the sha256 of both files and
of the artifact as a whole (``artifact_sha256``, over the two file hashes). :func:`load_frozen`
checks every hash before it builds the module, so a tampered or half-copied artifact is refused
with an error naming the file, and returns the module in eval mode with ``requires_grad=False``
on every parameter.

``PATH_OR_MODELS_URI`` may be a local directory or an MLflow URI (``models:/lapla-prior@champion``,
``models:/lapla-prior/3``, ``runs:/<id>/prior``), which is downloaded first.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from safetensors.torch import save_file

from lapla.data.shards import file_sha256
from lapla.io import atomic_directory, load_safetensors
from lapla.prior.rvq_vae import PriorConfig, ResidualVQVAE

WEIGHTS, CONFIG, MANIFEST = "model.safetensors", "config.json", "manifest.json"


class PriorArtifactError(ValueError):
    """A prior artifact is missing files or does not match its manifest."""


def save_prior(model: ResidualVQVAE, directory: str | Path) -> None:
    """Write weights and config into ``directory`` (replaced atomically)."""
    with atomic_directory(directory) as tmp:
        state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS))
        (tmp / CONFIG).write_text(json.dumps(model.config.to_dict(), indent=2, sort_keys=True))


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PriorArtifactError(f"{path}: not readable JSON ({e})") from None
    if not isinstance(data, dict):
        raise PriorArtifactError(f"{path}: expected a JSON object")
    return data


def _build(directory: Path) -> ResidualVQVAE:
    for name in (WEIGHTS, CONFIG):
        if not (directory / name).is_file():
            raise PriorArtifactError(f"{directory}: missing {name}")
    try:
        config = PriorConfig.from_dict(_read_json(directory / CONFIG))
        model = ResidualVQVAE(config)
    except (TypeError, KeyError, ValueError) as e:
        raise PriorArtifactError(f"{directory / CONFIG}: not a valid prior config ({e})") from None
    state = load_safetensors(directory / WEIGHTS)  # DamagedFile (a ValueError) naming a truncated file
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except (OSError, RuntimeError, ValueError) as e:  # unreadable file, or tensor shapes that do not fit
        raise PriorArtifactError(f"{directory / WEIGHTS}: weights do not fit the config ({str(e)[:300]})") from None
    if missing or unexpected:
        raise PriorArtifactError(
            f"{directory / WEIGHTS}: weights do not fit the config "
            f"(missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]})"
        )
    return model


def _artifact_sha256(files: dict[str, str]) -> str:
    return hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()


def load_prior(directory: str | Path) -> ResidualVQVAE:
    """A trainable prior from a saved directory (no manifest needed)."""
    return _build(Path(directory))


def export_frozen(source: str | Path, target: str | Path) -> dict:
    """Copy a saved prior into a frozen artifact with its sha256 manifest; returns the manifest."""
    source = Path(source)
    model = _build(source)  # refuse to freeze something that does not load
    untrained = [i for i, layer in enumerate(model.quantizer.layers) if not bool(layer._codebook.initted)]
    if untrained:
        raise PriorArtifactError(
            f"{source}: codebooks of layers {untrained} were never initialised (an untrained prior)"
        )
    with atomic_directory(target) as tmp:
        for name in (WEIGHTS, CONFIG):
            (tmp / name).write_bytes((source / name).read_bytes())
        files = {name: file_sha256(tmp / name) for name in (WEIGHTS, CONFIG)}
        manifest = {
            "files": files,
            "artifact_sha256": _artifact_sha256(files),
            "config": model.config.to_dict(),
            "parameters": sum(p.numel() for p in model.parameters()),
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
    return manifest


def resolve(path_or_uri: str | Path) -> Path:
    """A local directory for a path or an MLflow ``models:/`` / ``runs:/`` URI."""
    text = str(path_or_uri)
    if text.startswith(("models:/", "runs:/", "mlflow-artifacts:/")):
        import mlflow
        from mlflow.exceptions import MlflowException

        try:
            return Path(mlflow.artifacts.download_artifacts(artifact_uri=text))
        except (MlflowException, OSError) as e:
            raise PriorArtifactError(
                f"{text}: cannot be resolved in the tracking store {mlflow.get_tracking_uri()} ({str(e)[:200]})"
            ) from None
    path = Path(text)
    if not path.is_dir():
        raise PriorArtifactError(f"{text}: not a directory and not an MLflow models:/ or runs:/ URI")
    return path


def load_frozen(path_or_uri: str | Path) -> ResidualVQVAE:
    """The frozen prior: hashes verified, eval mode, no parameter requires grad."""
    directory = resolve(path_or_uri)
    manifest_path = directory / MANIFEST
    if not manifest_path.is_file():
        raise PriorArtifactError(f"{directory}: no {MANIFEST}; only artifacts of the freeze stage can be loaded frozen")
    manifest = _read_json(manifest_path)
    files = manifest.get("files")
    if not isinstance(files, dict) or set(files) != {WEIGHTS, CONFIG}:
        raise PriorArtifactError(f"{manifest_path}: must list the sha256 of exactly {WEIGHTS} and {CONFIG}")
    if manifest.get("artifact_sha256") != _artifact_sha256(files):
        raise PriorArtifactError(f"{manifest_path}: artifact_sha256 does not match its file hashes")
    for name, expected in files.items():
        if not (directory / name).is_file():
            raise PriorArtifactError(f"{directory}: missing {name}")
        actual = file_sha256(directory / name)
        if actual != expected:
            raise PriorArtifactError(
                f"{directory / name}: sha256 {actual[:16]}... does not match the manifest's "
                f"{expected[:16]}...; the artifact was modified or is incomplete"
            )
    model = _build(directory)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    model.artifact_sha256 = manifest["artifact_sha256"]
    return model
