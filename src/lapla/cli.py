"""The ``lapla`` command line.

    lapla params check [--params params.yaml]
    lapla params profile configs/profiles/NAME.yaml   (overrides for `dvc exp run -S`)
    lapla prior reconstruct --prior PATH_OR_MODELS_URI --input traj.npy --output recon.npy
    lapla eval metrics --input FILE.npz --output FILE.json   (see lapla.eval.metrics_cli)
    lapla promote [--model lapla-planner] [--version N] [--rollback] [--dry-run]   (lapla.tracking.promote)
    lapla serve --planner PATH_OR_MODELS_URI [--host 127.0.0.1] [--port 6789]   (see lapla.serve.server)

``prior reconstruct`` reads ``[N, L, 3]`` poses (x, y, heading; metres, radians) in an ego frame,
sampled every ``dt`` seconds of the prior (0.5 s by default: see the artifact's config.json), and
writes the same shape reconstructed by encode -> quantize -> decode -> cumulative sum from each
sequence's first pose. A ``models:/`` URI is resolved against ``MLFLOW_TRACKING_URI``, else
``base.tracking_uri`` of params.yaml.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _params_check(args) -> int:
    from lapla.config import ParamsError, read_params, validate_section

    try:
        data = read_params(args.params)
        for name, raw in data.items():
            validate_section(name, raw)
            print(f"{name}: ok")
    except ParamsError as e:
        print(f"lapla: {e}", file=sys.stderr)
        return 2
    return 0


def profile_overrides(profile: dict, prefix: str = "") -> list[str]:
    """A nested profile -> ["key.path=value", ...] for ``dvc exp run -S`` (YAML flow values)."""
    import yaml

    out = []
    for key, value in profile.items():
        if isinstance(value, dict):
            out.extend(profile_overrides(value, f"{prefix}{key}."))
        else:
            out.append(
                f"{prefix}{key}={yaml.safe_dump(value, default_flow_style=True).strip().removesuffix(chr(10) + '...')}"
            )
    return out


def _params_profile(args) -> int:
    """Validate params.yaml with the profile applied, then print one override per line."""
    import copy

    import yaml

    from lapla.config import ParamsError, read_params, validate_section

    try:
        profile = read_params(args.profile)
        merged = copy.deepcopy(read_params(args.params))
        for item in profile_overrides(profile):
            key, value = item.split("=", 1)
            *parents, leaf = key.split(".")
            node = merged
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = yaml.safe_load(value)
        for name, raw in merged.items():
            validate_section(name, raw)
    except ParamsError as e:
        print(f"lapla: {args.profile}: {e}", file=sys.stderr)
        return 2
    print("\n".join(profile_overrides(profile)))
    return 0


def load_poses(path: str):
    """A validated [N, L, 3] float32 array of poses; raises ValueError naming the problem."""
    import numpy as np

    try:
        poses = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot read a .npy array ({e})") from None
    if not isinstance(poses, np.ndarray):  # an .npz archive loads as a mapping of arrays
        raise ValueError(f"{path}: expected a single .npy array, got an .npz archive")
    if poses.ndim != 3 or poses.shape[-1] != 3:
        raise ValueError(f"{path}: expected shape [N, L, 3] (x, y, heading), got {list(poses.shape)}")
    if poses.shape[0] == 0:
        raise ValueError(f"{path}: no sequences (N = 0)")
    if poses.shape[1] < 2:
        raise ValueError(f"{path}: sequences of {poses.shape[1]} pose(s) are too short; at least 2 are needed")
    if not np.issubdtype(poses.dtype, np.number):
        raise ValueError(f"{path}: dtype {poses.dtype} is not numeric")
    bad = ~np.isfinite(poses)
    if bad.any():
        n, t, c = np.argwhere(bad)[0]
        raise ValueError(f"{path}: {int(bad.sum())} non-finite values (NaN/inf), first at [{n}, {t}, {c}]")
    return poses.astype(np.float32)


def _prior_reconstruct(args) -> int:
    import numpy as np
    import torch

    from lapla.io import atomic_file
    from lapla.prior.features import reconstruct_trajectories
    from lapla.prior.frozen import PriorArtifactError, load_frozen

    try:
        poses = load_poses(args.input)
    except ValueError as e:
        print(f"lapla: {e}", file=sys.stderr)
        return 2
    if str(args.prior).startswith(("models:/", "runs:/")):
        _set_tracking(args.params)
    try:
        model = load_frozen(args.prior)
    except PriorArtifactError as e:
        print(f"lapla: {e}", file=sys.stderr)
        return 1
    recon = reconstruct_trajectories(model, torch.from_numpy(poses)).numpy()
    with atomic_file(args.output, "wb") as f:
        np.save(f, recon)
    error = np.linalg.norm(recon[..., :2] - poses[..., :2], axis=-1)
    print(
        f"reconstructed {poses.shape[0]} x {poses.shape[1]} poses (prior dt {model.config.dt} s): "
        f"mean position error {error.mean():.4f} m, final {error[:, -1].mean():.4f} m -> {args.output}"
    )
    return 0


def _serve(args) -> int:
    from lapla.serve.server import run

    if str(args.planner).startswith(("models:/", "runs:/")):
        _set_tracking(args.params)
    return run(args)


def _eval_metrics(args) -> int:
    from lapla.eval.metrics_cli import run

    return run(args.input, args.output)


def _promote(args) -> int:
    from lapla.tracking.promote import cli

    return cli(args)


def _eval_closed(args) -> int:
    from lapla.closed_loop.score import score
    from lapla.config import load_section

    planners = {}
    for item in args.planner:
        row, _, path = item.partition("=")
        if row == "expert" and not path:
            planners["expert"] = ""
            continue
        if not row or not path:
            print(f"lapla eval closed: --planner {item!r}: expected ROW=PATH", file=sys.stderr)
            return 2
        planners[row] = path
    params = load_section("eval_closed", args.params)
    try:
        summary = score(params, planners, args.scenarios, args.output, args.workers, args.gif)
    except ValueError as e:
        print(f"lapla eval closed: {e}", file=sys.stderr)
        return 2
    for row, agg in summary["rows"].items():
        print(
            f"{row}: SR {agg['success_rate']:.1f} FC {agg['fault_collision_rate']:.1f} OR {agg['offroad_rate']:.1f} "
            f"RC {agg['route_completion']:.1f} ({agg['scenarios']} scenarios; failed {agg['failed']})"
        )
    return 0


def _set_tracking(params_path: str) -> None:
    import os

    import mlflow

    from lapla.tracking import tracking_uri

    configured = "sqlite:///mlflow.db"
    if not os.environ.get("MLFLOW_TRACKING_URI") and Path(params_path).is_file():
        from lapla.config import load_section

        configured = load_section("base", params_path).tracking_uri
    mlflow.set_tracking_uri(tracking_uri(configured))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lapla", description="The LaPla pipeline's command line.")
    sub = parser.add_subparsers(dest="command", required=True)

    params = sub.add_parser("params", help="params.yaml tools").add_subparsers(dest="action", required=True)
    check = params.add_parser("check", help="validate every section of params.yaml")
    check.add_argument("--params", default="params.yaml")
    check.set_defaults(func=_params_check)

    prof = params.add_parser("profile", help="print a profile's overrides (validated) for `dvc exp run -S`")
    prof.add_argument("profile")
    prof.add_argument("--params", default="params.yaml")
    prof.set_defaults(func=_params_profile)

    prior = sub.add_parser("prior", help="the trajectory prior").add_subparsers(dest="action", required=True)
    rec = prior.add_parser("reconstruct", help="reconstruct trajectories through the frozen prior")
    rec.add_argument("--prior", required=True, help="a frozen prior directory or an MLflow models:/ or runs:/ URI")
    rec.add_argument("--input", required=True, help=".npy of [N, L, 3] poses (x, y, heading) at the prior's dt")
    rec.add_argument("--output", required=True, help=".npy to write, same shape")
    rec.add_argument("--params", default="params.yaml", help="for base.tracking_uri when resolving models:/ URIs")
    rec.set_defaults(func=_prior_reconstruct)

    ev = sub.add_parser("eval", help="evaluation").add_subparsers(dest="action", required=True)
    metrics = ev.add_parser("metrics", help="open-loop L2/collision (ST-P3 and UniAD) for arrays of any planner")
    metrics.add_argument("--input", required=True, help=".npz with pred_xy, gt_xy, gt_mask, occupancy [, candidates]")
    metrics.add_argument("--output", required=True, help="JSON to write")
    metrics.set_defaults(func=_eval_metrics)

    closed = ev.add_parser("closed", help="score planners closed-loop on a scenario file (tuning: not closed_loop_v1)")
    closed.add_argument(
        "--planner",
        action="append",
        required=True,
        metavar="ROW=PATH",
        help="a row name and its planner (directory or baseline artifact); 'expert' for the IDM expert",
    )
    closed.add_argument("--scenarios", required=True, help="a scenario file (python -m lapla.closed_loop.scenarios)")
    closed.add_argument("--output", required=True, help="folder for the rows' scenarios.csv and summary.json")
    closed.add_argument("--workers", type=int, default=2, help="shards driven at once (one process each)")
    closed.add_argument("--params", default="params.yaml", help="for the eval_closed section (controller, rate)")
    closed.add_argument(
        "--gif",
        action="append",
        default=[],
        metavar="SCENARIO",
        help="also write each row's rollout GIF of this scenario id (<output>/<row>/gifs/; repeatable)",
    )
    closed.set_defaults(func=_eval_closed)

    srv = sub.add_parser("serve", help="the AlpaSim-compatible gRPC driver service (egodriver.EgodriverService)")
    srv.add_argument("--planner", required=True, help="a planner directory or an MLflow models:/ or runs:/ URI")
    srv.add_argument("--host", default="127.0.0.1", help="address to bind (loopback by default)")
    srv.add_argument("--port", type=int, default=6789, help="port to bind (0 picks a free one)")
    srv.add_argument("--workers", type=int, default=16, help="RPC worker threads")
    srv.add_argument("--max-message-mb", type=float, default=16.0, help="largest request/response (MiB)")
    srv.add_argument("--max-sessions", type=int, default=256, help="open sessions at most")
    srv.add_argument("--max-image-pixels", type=int, default=4096 * 4096, help="largest image (width x height)")
    srv.add_argument("--frame-tolerance-s", type=float, default=None, help="frame time tolerance (default dt/2)")
    srv.add_argument("--output-rate-hz", type=float, default=None, help="rate of returned poses (default 1/dt)")
    srv.add_argument("--grace-s", type=float, default=10.0, help="on SIGTERM/SIGINT, time for in-flight calls")
    srv.add_argument("--allow-shutdown", action="store_true", help="honour the shut_down RPC")
    srv.add_argument(
        "--camera-map",
        default="",
        metavar="ROLE=ID,...",
        help="the session camera feeding each planner view (default: same name, else AlpaSim's rig)",
    )
    srv.add_argument(
        "--allow-missing-cameras",
        action="store_true",
        help="a planner view without a session camera is black (flagged in the debug info), not refused",
    )
    srv.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    srv.add_argument("--params", default="params.yaml", help="for base.tracking_uri when resolving models:/ URIs")
    srv.set_defaults(func=_serve)

    pro = sub.add_parser("promote", help="move lapla-planner@champion to a version when the gates pass (or roll back)")
    pro.add_argument("--model", default=None, help="registered model (default promote.registered_model)")
    pro.add_argument("--version", type=int, default=None, help="the version to judge (default: the @candidate one)")
    pro.add_argument("--rollback", action="store_true", help="restore the previous champion")
    pro.add_argument("--dry-run", action="store_true", help="judge and write the decision, move nothing")
    pro.add_argument("--params", default="params.yaml", help="for the gates (promote) and base.tracking_uri")
    pro.set_defaults(func=_promote)

    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
