"""Latency of ``Planner.plan``: LaPla's one parallel pass vs the ar_tokens baseline's T-step decoding.

Builds the tiny default planner (the repo's params.yaml: ``vla`` on the ``extract`` layout, a
prior of the ``prior`` section's shape) three times on the same saved tiny backbone, untrained
(latency does not depend on the weights): LaPla M3 with N = ``vla.candidates`` (20), LaPla M3
with N = 1 (``deterministic``), and ``ar_tokens`` (greedy, one prefill + T-1 KV-cached steps; its
K-Disk codebook fitted on synthetic bicycle futures). Each is exported and loaded back with
``Planner.load``, then all three plan the same observation in one process, round-robin, after a
warm-up: the whole ``plan`` (image tokenization of the (H+1) x C views included, which is the same
for all three) and the model's forward alone (``plan`` minus building the batch). Prints p50/p99
per planner and one JSON line with the ratios. With 30 runs p99 is close to the slowest run.

    OMP_NUM_THREADS=1 PYTHONPATH=src python benchmarks/bench_planner_latency.py --runs 30
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before torch starts its thread pool

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402


def synthetic_futures(n: int, f: int, dt: float, seed: int = 0) -> np.ndarray:
    """(n, f, 3) constant speed / yaw-rate futures in the current ego frame."""
    g = np.random.default_rng(seed)
    speed, yaw_rate = g.uniform(0, 15, n), g.uniform(-0.3, 0.3, n)
    poses, x, y, h = np.zeros((n, f, 3)), np.zeros(n), np.zeros(n), np.zeros(n)
    for t in range(f):
        h = h + yaw_rate * dt
        x, y = x + speed * dt * np.cos(h), y + speed * dt * np.sin(h)
        poses[:, t] = np.stack([x, y, h], -1)
    return poses


def build_planners(tmp: Path, params_file: str, log=print) -> dict:
    from lapla.config import read_params, validate_section
    from lapla.data.extract import make_layout
    from lapla.prior.frozen import export_frozen, load_frozen, save_prior
    from lapla.prior.rvq_vae import PriorConfig, ResidualVQVAE
    from lapla.vla.ar_tokens import fit_codebook, set_codebook
    from lapla.vla.backbone import build_tiny, load_backbone, save_backbone
    from lapla.vla.module import build_module
    from lapla.vla.planner import Planner, export_planner
    from lapla.vla.sequence import COMMAND_TEXT, instruction_text

    raw = read_params(params_file)
    layout = make_layout(validate_section("extract", raw["extract"]))
    pr = validate_section("prior", raw["prior"])
    vla = dict(raw["vla"])
    vla["backbone"] = {**vla.get("backbone", {}), "vq_pretrain_steps": 0}  # latency only: no pretraining
    base = validate_section("vla", vla)

    torch.manual_seed(0)
    prior_cfg = PriorConfig(codebook_sizes=tuple(pr.codebook_sizes), history_window=pr.history_window,
                            hidden_dim=pr.hidden_dim, latent_dim=pr.latent_dim, kmeans_init=False,
                            history_steps=layout.history_steps, future_steps=layout.future_steps, dt=layout.dt)
    save_prior(ResidualVQVAE(prior_cfg), tmp / "prior")
    export_frozen(tmp / "prior", tmp / "prior_frozen")
    prior_path = str(tmp / "prior_frozen")

    texts = [instruction_text(base.instruction, c, layout.future_steps * layout.dt) for c in range(len(COMMAND_TEXT))]
    backbone, tok = build_tiny(base.backbone, texts, None, log=log)
    spec = {"kind": "tiny", "params": base.backbone.model_dump()}
    save_backbone(backbone, tok, tmp / "backbone", spec)
    side = base.backbone.image_size // 2 ** (base.backbone.vq_levels - 1)
    n_visual = (layout.history_frames + 1) * len(layout.cameras) * side * (side + 1)

    variants = {"lapla_n%d" % base.candidates: base.model_copy(update={"variant": "M3"}),
                "lapla_n1": base.model_copy(update={"variant": "M3", "deterministic": True}),
                "ar_tokens": base.model_copy(update={"variant": "ar_tokens"})}
    planners = {}
    for name, params in variants.items():
        bb, tk = load_backbone(tmp / "backbone")
        prior = load_frozen(prior_path)
        if params.variant == "ar_tokens":
            set_codebook(fit_codebook(synthetic_futures(4000, layout.future_steps, layout.dt), params.kdisk_size))
        model, _ = build_module(params, layout, bb, tk, prior, n_visual, 0)
        result = {"model": model, "backbone_spec": spec, "backbone_dir": tmp / "backbone", "prior_path": prior_path,
                  "prior": prior, "config_hash": name, "counts": model.parameter_counts()}
        export_planner(result, params, layout, tmp / name)
        planners[name] = Planner.load(tmp / name)
    return {"planners": planners, "layout": layout, "n_visual": n_visual, "params": base}


def observation(layout, seed: int = 0) -> dict:
    g = np.random.default_rng(seed)
    n = (layout.history_frames + 1) * len(layout.cameras)
    images = [g.integers(0, 256, (layout.image_height, layout.image_width, 3), dtype=np.uint8) for _ in range(n)]
    p = layout.history_steps + 1
    hist = np.zeros((p, 3), np.float32)
    hist[:, 0] = np.arange(-(p - 1), 1) * 5.0 * layout.dt  # 5 m/s straight, current pose at the origin
    return {"images": images, "ego_history": hist, "command": "straight", "speed": 5.0}


def stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=30, help="timed plans per planner")
    parser.add_argument("--warmup", type=int, default=5, help="untimed plans per planner first")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--params", default="params.yaml", help="the params file (read only)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory(prefix="bench_planner_") as d:
        run(build_planners(Path(d), args.params, log=lambda *a: None), args)


def run(built: dict, args) -> None:
    planners, layout = built["planners"], built["layout"]
    obs = observation(layout)
    batches = {k: p.batch(obs) for k, p in planners.items()}
    for k in planners:  # the same context for all three
        assert all(torch.equal(batches[k][f], batches["ar_tokens"][f]) for f in batches[k])

    plan_ms = {k: [] for k in planners}
    model_ms = {k: [] for k in planners}
    batch_ms = []
    with torch.no_grad():
        for i in range(args.warmup + args.runs):
            for k, p in planners.items():  # round-robin: drift hits all planners alike
                t0 = time.perf_counter()
                out = p.plan(obs)
                t1 = time.perf_counter()
                p.model(batches[k])
                t2 = time.perf_counter()
                if i >= args.warmup:
                    plan_ms[k].append((t1 - t0) * 1e3)
                    model_ms[k].append((t2 - t1) * 1e3)
                assert out["plan"].shape == (layout.future_steps, 3)
            t0 = time.perf_counter()
            planners["ar_tokens"].batch(obs)
            if i >= args.warmup:
                batch_ms.append((time.perf_counter() - t0) * 1e3)

    n = built["params"].candidates
    lap, one, ar = f"lapla_n{n}", "lapla_n1", "ar_tokens"
    plan = {k: stats(v) for k, v in plan_ms.items()}
    model = {k: stats(v) for k, v in model_ms.items()}
    seq = planners[lap].model.seq
    print(f"planner latency, {args.runs} runs after {args.warmup} warm-up, {args.threads} thread(s); sequence "
          f"{seq.prefix_length} tokens ({seq.n_visual} visual), T = {layout.future_steps}")
    print(f"{'planner':<12} {'plan p50':>9} {'plan p99':>9} {'model p50':>10} {'model p99':>10}  (ms)")
    for k in planners:
        print(f"{k:<12} {plan[k]['p50']:9.2f} {plan[k]['p99']:9.2f} {model[k]['p50']:10.2f} {model[k]['p99']:10.2f}")
    print(f"batch (image tokenization + history, shared): p50 {stats(batch_ms)['p50']:.2f} ms")
    ratios = {}
    for what, d in (("plan", plan), ("model", model)):
        for q in ("p50", "p99"):
            ratios[f"ar_over_lapla_n{n}_{what}_{q}"] = d[ar][q] / d[lap][q]
            ratios[f"ar_over_lapla_n1_{what}_{q}"] = d[ar][q] / d[one][q]
            ratios[f"n{n}_over_n1_{what}_{q}"] = d[lap][q] / d[one][q]
    print(json.dumps({"benchmark": "planner_latency", "runs": args.runs, "warmup": args.warmup,
                      "threads": args.threads, "future_steps": layout.future_steps, "candidates": n,
                      "sequence_tokens": seq.prefix_length, "plan_ms": plan, "model_ms": model,
                      "batch_ms": stats(batch_ms), "ratios": {k: round(v, 3) for k, v in ratios.items()}},
                     sort_keys=True))


if __name__ == "__main__":
    main()
