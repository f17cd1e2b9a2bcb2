"""Planner latency: LaPla's one parallel pass vs the ar_tokens baseline's T-step decoding, and the
cost of Best-of-N (N = vla.candidates vs N = 1). Items 1 and 2 of the benchmarks.

Three configurations, the planners of each on one backbone (untrained: latency does not depend
on the weights):

* ``tiny``: the repo's default (params.yaml: ``vla`` on the ``extract`` layout, a prior of the
  ``prior`` section's shape), exported and loaded back with ``Planner.load`` exactly as the
  pipeline's artifact is;
* ``mid_short`` / ``mid_long``: a randomly initialised Emu3 text model of ~115M parameters
  (:data:`MID`), built from config in code, on the tiny default's visual context (336 visual
  tokens) and on a 2.6x longer one (80 px views: 880 visual tokens); in-memory planners on one
  shared random backbone, 4 timed runs after one warm-up (a forward takes seconds on one core);
  the long context times LaPla N = ``vla.candidates`` and ar_tokens only.

Per configuration: LaPla M3 with N = ``vla.candidates`` (20), LaPla M3 with N = 1
(``deterministic``) and ``ar_tokens`` (greedy, one prefill + T-1 KV-cached steps; K-Disk
codebook on synthetic futures) plan the same observation (8 random 128 x 128 views, the same
context for all three), round-robin after a warm-up. Timed: ``model`` (the forward on a prepared
batch: what differs between the planners; tiny: 100 runs), ``plan`` (tiny only, 30 runs: the
whole ``Planner.plan``, image tokenization included), ``batch`` (image tokenization + history,
shared), and
``ar_tokens/context`` (building the [V, A, N] embeddings: the frozen prior's history latents
included) and ``ar_tokens/prefill`` (the backbone's pass over them), which split the AR time into
context, prefill and the T-1 decoding steps; ``<lapla>/heads`` (the LaPla heads alone on the same
query states: what Best-of-N adds is the difference between N and 1); the tiny configuration also
times ar_tokens without the KV cache (T full passes: the ceiling of the ratio).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_planner_latency.py [--smoke]
"""

from __future__ import annotations

import copy
import functools
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Options, log, main_for, ratio, round_robin, stats  # noqa: E402

# The mid-size Emu3 text model: 16 layers of width 768 (~115M parameters in the text model), and
# the longer visual context: 80 px views, 10 x 11 tokens each (880 visual tokens, 2.6x the default).
MID = {"hidden_size": 768, "intermediate_size": 2048, "num_layers": 16, "num_heads": 12}
MID_LONG_IMAGE = 80
# The smoke run's backbone (the tests' tiny one).
SMOKE = {
    "hidden_size": 32,
    "intermediate_size": 64,
    "num_layers": 2,
    "num_heads": 2,
    "text_vocab_size": 300,
    "image_size": 16,
    "vq_codebook_size": 32,
    "vq_levels": 3,
}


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


def settings(params_file: str, backbone: dict | None = None, smoke: bool = False):
    """(layout, prior params, vla params) of the params file; ``backbone`` overrides
    ``vla.backbone``; the image tokenizer is never pretrained here (latency only)."""
    from lapla.config import read_params, validate_section
    from lapla.data.extract import make_layout

    raw = read_params(params_file)
    layout = make_layout(validate_section("extract", raw["extract"]))
    prior = validate_section("prior", raw["prior"])
    vla = copy.deepcopy(raw["vla"])
    vla["backbone"] = {
        **vla.get("backbone", {}),
        **(SMOKE if smoke else {}),
        **(backbone or {}),
        "vq_pretrain_steps": 0,
    }
    if smoke:
        vla["candidates"] = 4
    return layout, prior, validate_section("vla", vla)


def build_prior(tmp: Path, layout, pr) -> str:
    """An untrained frozen prior of the ``prior`` section's shape; returns its directory."""
    import torch

    from lapla.prior.frozen import export_frozen, save_prior
    from lapla.prior.rvq_vae import PriorConfig, ResidualVQVAE

    torch.manual_seed(0)
    cfg = PriorConfig.from_params(pr, layout.history_steps, layout.future_steps, layout.dt, kmeans_init=False)
    save_prior(ResidualVQVAE(cfg), tmp / "prior")
    export_frozen(tmp / "prior", tmp / "prior_frozen")
    return str(tmp / "prior_frozen")


def build_backbone(params, layout, extra_texts=()):
    """(backbone, tokenizer) of ``vla.backbone`` (random init from its seed), frozen, eval mode;
    the tokenizer is trained on the instructions and ``extra_texts``."""
    from lapla.vla.backbone import build_tiny
    from lapla.vla.sequence import COMMAND_TEXT, instruction_text

    texts = [instruction_text(params.instruction, c, layout.future_steps * layout.dt) for c in range(len(COMMAND_TEXT))]
    texts += list(extra_texts)
    model, tok = build_tiny(params.backbone, texts, None, log=lambda *a: None)
    for p in model.parameters():
        p.requires_grad_(False)
    return model.eval(), tok


def n_visual(params, layout) -> int:
    side = params.backbone.image_size // 2 ** (params.backbone.vq_levels - 1)
    return (layout.history_frames + 1) * len(layout.cameras) * side * (side + 1)


def variants(base) -> dict:
    """The compared planners' params: LaPla N = candidates, LaPla N = 1, ar_tokens."""
    return {
        f"lapla_n{base.candidates}": base.model_copy(update={"variant": "M3"}),
        "lapla_n1": base.model_copy(update={"variant": "M3", "deterministic": True}),
        "ar_tokens": base.model_copy(update={"variant": "ar_tokens"}),
    }


@functools.lru_cache(maxsize=4)
def action_codebook(size: int, future_steps: int, dt: float) -> np.ndarray:
    """ar_tokens' K-Disk codebook on 1000 synthetic futures (fitted once per process)."""
    from lapla.vla.ar_tokens import fit_codebook

    return fit_codebook(synthetic_futures(1000, future_steps, dt), size)


def make_model(params, layout, backbone, tok, prior_path: str):
    """The planner's model on a private copy of ``backbone`` (LoRA and action rows are injected in
    place), in eval mode."""
    from lapla.prior.frozen import load_frozen
    from lapla.vla.policies import policy
    from lapla.vla.train import build_module

    codebook = None
    if policy(params.variant).action_vocabulary:
        codebook = action_codebook(params.kdisk_size, layout.future_steps, layout.dt)
    bb, tk = copy.deepcopy(backbone), copy.deepcopy(tok)
    model, _ = build_module(
        params, layout, bb, tk, load_frozen(prior_path), n_visual(params, layout), 0, codebook=codebook
    )
    return model.eval()


def export_planners(tmp: Path, params_file: str, smoke: bool = False, names=None) -> dict:
    """The tiny default's planners, exported as artifacts and loaded back with ``Planner.load``:
    {"dirs": {name: dir}, "planners": {name: Planner}, "layout", "params"}. Also used by the
    serving benchmark."""
    from types import SimpleNamespace

    from lapla.prior.frozen import load_frozen
    from lapla.vla.backbone import save_backbone
    from lapla.vla.planner import Planner, export_planner

    layout, pr, base = settings(params_file, smoke=smoke)
    prior_path = build_prior(tmp, layout, pr)
    backbone, tok = build_backbone(base, layout)
    spec = {"kind": "tiny", "params": base.backbone.model_dump()}
    save_backbone(backbone, tok, tmp / "backbone", spec)
    dirs, planners = {}, {}
    for name, params in variants(base).items():
        if names is not None and name not in names:
            continue
        model = make_model(params, layout, backbone, tok, prior_path)
        result = SimpleNamespace(  # what export_planner reads of a FitResult
            model=model,
            backbone_spec=spec,
            backbone_dir=tmp / "backbone",
            prior_path=prior_path,
            prior=load_frozen(prior_path),
            config_hash=name,
            counts=model.parameter_counts(),
        )
        export_planner(result, params, layout, tmp / name)
        dirs[name] = tmp / name
        planners[name] = Planner.load(tmp / name)
    return {"dirs": dirs, "planners": planners, "layout": layout, "params": base}


def memory_planners(tmp: Path, params_file: str, backbone: dict, smoke: bool = False, shared=None, skip=()) -> dict:
    """Planners on a backbone built from config in code, in memory (no artifact). ``shared``: the
    (backbone, tokenizer) of an earlier call to reuse (the image size does not change the
    backbone's weights, only the number of visual tokens); ``skip``: variants left out."""
    from lapla.vla.planner import Planner

    layout, pr, base = settings(params_file, backbone, smoke=smoke)
    prior_path = build_prior(tmp, layout, pr)
    bb, tok = shared or build_backbone(base, layout)
    planners = {}
    for name, params in variants(base).items():
        if name not in skip:
            model = make_model(params, layout, bb, tok, prior_path)
            planners[name] = Planner(model, params, layout, model.emu, {})
    return {"planners": planners, "layout": layout, "params": base, "backbone": (bb, tok)}


def observation(layout, seed: int = 0, encoded: bool = False) -> dict:
    """(H+1) x C random views of the layout's size (uint8 arrays, or PNG bytes), a 5 m/s straight
    history, command straight."""
    from lapla.data.images import encode_png

    g = np.random.default_rng(seed)
    n = (layout.history_frames + 1) * len(layout.cameras)
    images = [g.integers(0, 256, (layout.image_height, layout.image_width, 3), dtype=np.uint8) for _ in range(n)]
    if encoded:
        images = [encode_png(im) for im in images]
    p = layout.history_steps + 1
    hist = np.zeros((p, 3), np.float32)
    hist[:, 0] = np.arange(-(p - 1), 1) * 5.0 * layout.dt  # 5 m/s straight, current pose at the origin
    return {"images": images, "ego_history": hist, "command": "straight", "speed": 5.0}


def time_config(built: dict, runs: int, warmup: int, plan_runs: int = 0, no_cache: bool = False) -> dict:
    """Round-robin timings of one configuration's planners (see the module docstring): the model
    forwards (and ar_tokens' prefill) ``runs`` times; with ``plan_runs``, the whole ``plan`` calls
    (and the shared ``batch``) in a second round-robin."""
    import torch

    planners, layout = built["planners"], built["layout"]
    obs = observation(layout)
    batches = {k: p.batch(obs) for k, p in planners.items()}
    ref = batches["ar_tokens"]
    for k, b in batches.items():  # the same context for every planner
        assert all(torch.equal(b[f], ref[f]) for f in b), k
    ar = planners["ar_tokens"].model
    emb, mask, _ = ar.context(ref)
    fns = {f"{k}/model": (lambda p=p, b=batches[k]: p.model(b)) for k, p in planners.items()}
    lap_models = {k: p.model for k, p in planners.items() if k != "ar_tokens"}
    if lap_models:  # the heads alone (phi_fut, perturbations, prior decoder, selector) on the same query states
        m = next(iter(lap_models.values()))
        emb0, mask0 = m.prefix_embeddings(ref)
        hq = (
            m.text_model(inputs_embeds=emb0, attention_mask=mask0)
            .last_hidden_state[:, m.seq.query_start : m.seq.query_start + m.T]
            .float()
        )
        for k, lm in lap_models.items():
            fns[f"{k}/heads"] = lambda lm=lm: (
                lm.decode(hq),
                lm.phi_score(hq.mean(1)) if hasattr(lm, "phi_score") else None,
            )
    fns["ar_tokens/context"] = lambda: ar.context(ref)
    fns["ar_tokens/prefill"] = lambda: ar.text_model(inputs_embeds=emb, attention_mask=mask, use_cache=True)
    if no_cache:
        fns["ar_tokens_no_cache/model"] = lambda: ar.generate(ref, use_cache=False)
    plan_fns = {f"{k}/plan": (lambda p=p: p.plan(obs)) for k, p in planners.items()}
    plan_fns["batch"] = lambda: planners["ar_tokens"].batch(obs)
    with torch.no_grad():
        for k, p in planners.items():  # every planner answers in the right shape
            out = p.plan(obs)
            assert out["plan"].shape == (layout.future_steps, 3), k
        times = round_robin(fns, runs, warmup)
        if plan_runs:
            times.update(round_robin(plan_fns, plan_runs, warmup))
        else:
            times["batch"] = round_robin({"batch": plan_fns["batch"]}, max(1, runs), 1)["batch"]
    timed = {k: stats(v) for k, v in times.items()}
    seq = ar.seq
    counts = {
        "text_model": sum(
            p.numel() for n, p in ar.text_model.named_parameters() if "lora_" not in n and "new_rows" not in n
        ),
        "backbone": ar.parameter_counts()["backbone"],
    }
    n = built["params"].candidates
    lap, one = f"lapla_n{n}", "lapla_n1"
    out = {
        "runs": runs,
        "plan_runs": plan_runs,
        "warmup": warmup,
        "planners": sorted(planners),
        "candidates": n,
        "future_steps": layout.future_steps,
        "sequence_tokens": seq.prefix_length,
        "visual_tokens": seq.n_visual,
        "context_tokens": seq.query_start,
        "parameters": counts,
        "backbone": built["params"].backbone.model_dump(
            include={"hidden_size", "intermediate_size", "num_layers", "num_heads", "image_size", "vq_levels"}
        ),
        "ms": timed,
        "ratios": {},
    }
    r, ms = out["ratios"], timed

    def put(key, a, b, q):
        if a in ms and b in ms:
            r[key] = ratio(ms[a], ms[b], q)

    for q in ("p50", "p99"):
        put(f"ar_over_lapla_n{n}_model_{q}", "ar_tokens/model", f"{lap}/model", q)
        put(f"ar_over_lapla_n1_model_{q}", "ar_tokens/model", f"{one}/model", q)
        put(f"n{n}_over_n1_model_{q}", f"{lap}/model", f"{one}/model", q)
        put(f"ar_over_lapla_n{n}_plan_{q}", "ar_tokens/plan", f"{lap}/plan", q)
        put(f"n{n}_over_n1_plan_{q}", f"{lap}/plan", f"{one}/plan", q)
        put(f"ar_no_cache_over_lapla_n{n}_model_{q}", "ar_tokens_no_cache/model", f"{lap}/model", q)
    if f"{lap}/heads" in ms and f"{one}/heads" in ms:
        extra = ms[f"{lap}/heads"]["p50"] - ms[f"{one}/heads"]["p50"]
        out["best_of_n_heads_ms"] = {"extra_p50": extra, "share_of_n1_model": extra / ms[f"{one}/model"]["p50"]}
    ctx, pre, arm = (ms[f"ar_tokens/{k}"]["p50"] for k in ("context", "prefill", "model"))
    out["ar_split_ms"] = {
        "context_p50": ctx,
        "prefill_p50": pre,
        "per_decoding_step_p50": (arm - ctx - pre) / max(1, layout.future_steps - 1),
    }
    return out


def run(opts: Options) -> dict:
    import torch

    # tiny: model forwards 100 times, whole plans 30 times; mid-size: a forward takes seconds
    runs, plan_runs, warmup = (3, 2, 1) if opts.smoke else (100, 30, 5)
    mid = (
        {"mid_short": (2, ()), "mid_long": (2, ())}
        if opts.smoke
        else {"mid_short": (4, ()), "mid_long": (4, ("lapla_n1",))}
    )  # (runs, variants left out)
    configs = {}
    with tempfile.TemporaryDirectory(prefix="bench_planner_", dir=opts.workdir) as d:
        tmp = Path(d)
        log("planner latency: tiny default")
        with torch.no_grad():
            configs["tiny"] = time_config(
                export_planners(tmp / "tiny", opts.params, opts.smoke), runs, warmup, plan_runs=plan_runs, no_cache=True
            )
        shared = None
        for name, extra in (("mid_short", {}), ("mid_long", {"image_size": 32 if opts.smoke else MID_LONG_IMAGE})):
            log(f"planner latency: {name}")
            n_runs, skip = mid[name]
            built = memory_planners(
                tmp / name, opts.params, {**({} if opts.smoke else MID), **extra}, opts.smoke, shared=shared, skip=skip
            )
            shared = built.pop("backbone")
            with torch.no_grad():
                configs[name] = time_config(built, n_runs, 1)
            del built
    return {"benchmark": "planner_latency", "smoke": opts.smoke, "threads": torch.get_num_threads(), "configs": configs}


if __name__ == "__main__":
    main_for(run, __doc__)
