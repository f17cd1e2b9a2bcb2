"""Training throughput: samples/s of the fine-tune step, and of the data loader alone (item 4).

The tiny default (params.yaml ``vla``: LaPla M3, N = ``vla.candidates``, VQA suffix, batch
``vla.train.batch_size``) on an untrained backbone and prior of the configured shapes, fed with
the project's extracted train frames (``data/extract``, up to 128 of them) when they exist, else
with synthetic frames (camera-rig views, random futures, templated VQA). Measured, in one
process:

* ``encode``: the stage's one-off image tokenization of the frames (frames/s);
* ``loader``: the training DataLoader alone (``vla.train.num_workers``; VQA pairs drawn and
  tokenized, batches collated), samples/s = batch / p50 of the time per batch;
* ``step``: forward (Best-of-N loss, selector, VQA cross-entropy) + backward + AdamW on
  prepared batches, samples/s = batch / p50;
* ``fit``: Lightning's ``Trainer.fit`` as the stage runs it (loader included), the p50 interval
  between consecutive training batches;
* ``thread_check``: the fine-tune step and the prior's training step at this run's torch threads
  and at the stages' configured ``train.threads``, round-robin.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_training.py [--smoke]
"""

from __future__ import annotations

import itertools
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_camera_rig import png_views  # noqa: E402
from bench_planner_latency import build_backbone, build_prior, settings  # noqa: E402
from common import Options, log, main_for, stats  # noqa: E402

MAX_FRAMES = 128


def synthetic_rows(layout, n: int, seed: int = 0) -> list[dict]:
    """Frames in the shape ``lapla.vla.data.read_rows`` returns: rig views, a straight history,
    random futures, templated VQA over random vehicles."""
    from lapla.data.vqa import templated_vqa

    g = np.random.default_rng(seed)
    views = [png_views(layout.image_width, seed=s) for s in range(4)]
    p, f = layout.history_steps + 1, layout.future_steps
    rows = []
    for i in range(n):
        speed = float(g.uniform(0, 15))
        hist = np.zeros((p, 3), np.float32)
        hist[:, 0] = np.arange(-(p - 1), 1) * speed * layout.dt
        fut = np.zeros((f, 3), np.float32)
        fut[:, 0] = np.arange(1, f + 1) * speed * layout.dt
        fut[:, 1] = g.normal(0, 0.3) * np.arange(1, f + 1) ** 2
        agents = np.zeros((int(g.integers(0, 8)), 8), np.float32)
        agents[:, :2] = g.uniform(-40, 40, (len(agents), 2))
        agents[:, 3:5] = (4.5, 1.9)
        agents[:, 7] = 0  # vehicles
        command = int(g.integers(0, 3))
        rows.append(
            {
                "sample_id": f"synthetic/{i:04d}",
                "images": views[i % 4] * (layout.history_frames + 1),
                "ego_history": hist.ravel().tolist(),
                "history_valid": [True] * p,
                "ego_future": fut.ravel().tolist(),
                "future_valid": [True] * f,
                "command": command,
                "vqa": [{"question": q, "answer": a} for q, a in templated_vqa(agents, command, speed)],
                "speed": speed,
                "route": np.c_[5.0 * np.arange(1, 13), np.zeros(12)].ravel().tolist(),
                "route_valid": True,
            }
        )
    return rows


def frames(opts: Options, layout) -> tuple[list[dict], list[dict], str]:
    """(train rows, val rows, where they come from)."""
    from lapla.vla.data import read_rows

    data = Path(opts.repo) / "data" / "extract"
    n = 16 if opts.smoke else MAX_FRAMES
    if not opts.smoke and (data / "manifest.json").is_file():
        try:
            train = read_rows(str(data), "train", n)
            if len(train) >= 16:
                return train, read_rows(str(data), "val", 8), f"data/extract ({len(train)} train frames)"
        except (OSError, ValueError) as e:  # a stale or partial dataset: fall back to synthetic frames
            log(f"training: data/extract unreadable ({e}); synthetic frames instead")
    return synthetic_rows(layout, n), synthetic_rows(layout, 4, seed=1), f"synthetic ({n} frames)"


def batch_clock():
    """A Lightning callback that records when each training batch ends (``.ends``)."""
    import lightning as L

    class BatchClock(L.Callback):
        def __init__(self):
            self.ends: list[float] = []

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.ends.append(time.perf_counter())

    return BatchClock()


def prior_step(pr, layout, seed: int):
    """One training step of the prior (``prior`` section's shape and batch) on random-walk windows."""
    import torch

    from lapla.prior.features import features_from_poses
    from lapla.prior.rvq_vae import PriorConfig, ResidualVQVAE

    torch.manual_seed(seed)
    model = ResidualVQVAE(PriorConfig.from_params(pr, layout.history_steps, layout.future_steps, layout.dt)).train()
    opt = torch.optim.AdamW(model.parameters(), lr=pr.train.lr)
    g = torch.Generator().manual_seed(seed)
    windows = torch.cumsum(torch.randn(4096, layout.history_steps + layout.future_steps + 1, 3, generator=g), dim=1)

    def step():
        idx = torch.randint(len(windows), (pr.train.batch_size,), generator=g)
        loss, _ = model.loss(features_from_poses(windows[idx]))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def thread_check(steps: dict, threads: int, rounds: int) -> dict:
    """Each training step at this run's torch threads and at its stage's configured ones
    (``prior.train.threads``, ``vla.train.threads``; 0 = torch's default), round-robin: on a busy
    machine more intra-op threads than free cores make small steps much slower."""
    import torch

    default = torch.get_num_threads()
    out = {}
    try:
        for name, (fn, stage) in steps.items():
            counts = sorted({threads, stage or default})
            fn()  # warm-up (the prior's first step runs its k-means init)
            ms = {c: [] for c in counts}
            for i in range(rounds + 1):
                for c in counts:
                    torch.set_num_threads(c)
                    start = time.perf_counter()
                    fn()
                    if i:
                        ms[c].append((time.perf_counter() - start) * 1e3)
            res = {"stage_threads": stage or default, "ms": {str(c): stats(v) for c, v in ms.items()}}
            res["stage_over_this"] = res["ms"][str(stage or default)]["p50"] / res["ms"][str(threads)]["p50"]
            out[name] = res
    finally:
        torch.set_num_threads(default)
    return out


def run(opts: Options) -> dict:
    import lightning as L
    import torch

    from lapla.prior.frozen import load_frozen
    from lapla.vla.data import VLADataModule, encode_rows
    from lapla.vla.train import build_module

    layout, pr, params = settings(opts.params, smoke=opts.smoke)
    t = params.train
    loader_batches, step_runs, warmup = (6, 3, 1) if opts.smoke else (60, 20, 3)
    fit_steps = 6 if opts.smoke else 30
    with tempfile.TemporaryDirectory(prefix="bench_training_", dir=opts.workdir) as d:
        train_rows, val_rows, source = frames(opts, layout)
        vqa_texts = [f" Question: {x['question']} Answer: {x['answer']}" for r in train_rows for x in r["vqa"]]
        backbone, tok = build_backbone(params, layout, vqa_texts)
        prior = load_frozen(build_prior(Path(d), layout, pr))
        args = (backbone, params.backbone.image_size, layout.history_steps, layout.future_steps)
        start = time.perf_counter()
        train_enc = encode_rows(train_rows, *args)
        encode_s = time.perf_counter() - start
        val_enc = encode_rows(val_rows, *args)
        model, module = build_module(params, layout, backbone, tok, prior, train_enc.visual_ids.shape[1], opts.seed)
        dm = VLADataModule(train_enc, val_enc, tok, params, opts.seed)

        log("training: loader")
        loader_ms, batches = [], []
        while len(loader_ms) < warmup + loader_batches:  # as many epochs as it takes
            it = iter(dm.train_dataloader())
            while len(loader_ms) < warmup + loader_batches:
                s = time.perf_counter()
                try:
                    b = next(it)
                except StopIteration:
                    break
                loader_ms.append((time.perf_counter() - s) * 1e3)
                batches.append(b)
        loader_ms = loader_ms[warmup:]

        log("training: step")
        module.train()
        opt = module.configure_optimizers()["optimizer"]
        step_ms = []
        for i in range(warmup + step_runs):
            batch = batches[i % len(batches)]
            s = time.perf_counter()
            loss = module.losses(batch)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if i >= warmup:
                step_ms.append((time.perf_counter() - s) * 1e3)
            if not torch.isfinite(loss):
                raise RuntimeError(f"training step {i}: loss is {float(loss)}")

        log("training: thread counts")
        cycle = itertools.cycle(batches)

        def vla_step():
            loss = module.losses(next(cycle))["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        threads = thread_check(
            {"prior_step": (prior_step(pr, layout, opts.seed), pr.train.threads), "vla_step": (vla_step, t.threads)},
            opts.threads,
            1 if opts.smoke else 10,
        )

        log("training: Lightning fit")  # the same module, trained on (its weights do not change the timing)
        clock = batch_clock()
        trainer = L.Trainer(
            max_steps=fit_steps,
            accelerator="cpu",
            devices=1,
            logger=False,
            callbacks=[clock],
            deterministic=t.deterministic,
            limit_val_batches=0,
            num_sanity_val_steps=0,
            enable_model_summary=False,
            enable_progress_bar=False,
            enable_checkpointing=False,
            default_root_dir=d,
        )
        trainer.fit(module, datamodule=VLADataModule(train_enc, val_enc, tok, params, opts.seed))
        fit_ms = (np.diff(clock.ends) * 1e3).tolist()[warmup:]

    b = t.batch_size
    loader, step, fit = stats(loader_ms), stats(step_ms), stats(fit_ms)
    rate = {
        "loader": b / loader["p50"] * 1e3,
        "step": b / step["p50"] * 1e3,
        "fit": b / fit["p50"] * 1e3,
        "encode_frames": len(train_rows) / encode_s,
    }
    return {
        "benchmark": "training",
        "smoke": opts.smoke,
        "threads": torch.get_num_threads(),
        "data": source,
        "batch_size": b,
        "num_workers": t.num_workers,
        "variant": params.variant,
        "candidates": params.num_candidates,
        "visual_tokens": int(train_enc.visual_ids.shape[1]),
        "parameters": model.parameter_counts(),
        "ms_per_batch": {"loader": loader, "step": step, "fit": fit},
        "samples_per_s": rate,
        "loader_over_step": rate["loader"] / rate["step"],
        "runs": {"loader": len(loader_ms), "step": len(step_ms), "fit": len(fit_ms), "warmup": warmup},
        "thread_check": threads,
    }


if __name__ == "__main__":
    main_for(run, __doc__)
