"""The benchmark results -> the goals rows and the Markdown table (reports/bench/table.md, and the
block of the README between the ``bench:begin`` / ``bench:end`` markers)."""

from __future__ import annotations

import re

BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def _get(d, *path):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _x(v) -> str:
    return "–" if v is None else f"{v:.2f}×"


def _ms(v) -> str:
    return "–" if v is None else (f"{v:.0f} ms" if v >= 100 else f"{v:.2f} ms")


def _s(v) -> str:
    if v is None:
        return "–"
    return f"{v / 60:.1f} min" if v >= 120 else f"{v:.1f} s"


def _p50(d: dict, key: str) -> str:
    return f"{d[key]['p50']:.2f}" if key in d and d[key].get("p50") is not None else "–"


def _met(ok) -> str:
    return "–" if ok is None else ("yes" if ok else "**no**")


def _row(key: str, item, what: str, value: str, goal: str = "–", met=None, source: str = "live") -> dict:
    return {"key": key, "item": item, "what": what, "value": value, "goal": goal, "met": met, "source": source}


def goals(results: dict, date: str | None = None) -> list[dict]:
    """One row per goal of the issue: what was measured, the goal, met or not, live or recorded
    (``date``: this run's; a live figure of an earlier run says its date)."""
    rows = []
    lat = _get(results, "planner_latency", "configs") or {}
    labels = {"tiny": "tiny default", "mid_short": "mid-size", "mid_long": "mid-size, long context"}
    for name, label in labels.items():
        c = lat.get(name)
        if not c:
            continue
        n = c["candidates"]
        r = c["ratios"].get(f"ar_over_lapla_n{n}_model_p50")
        size = f"{c['parameters']['text_model'] / 1e6:.2f}M, {c['context_tokens']} ctx tokens"
        rows.append(
            _row(
                f"latency_{name}",
                1,
                f"AR ÷ LaPla latency, {label} ({size}), model p50",
                _x(r),
                "≥ 3×",
                None if r is None else r >= 3.0,
            )
        )
        r = c["ratios"].get(f"ar_over_lapla_n{n}_plan_p50")
        if r is not None:
            rows.append(
                _row(
                    f"latency_{name}_plan",
                    1,
                    f"AR ÷ LaPla latency, {label}, whole `plan` p50 (image tokenizer incl.)",
                    _x(r),
                    "≥ 3×",
                    r >= 3.0,
                )
            )
    for name in ("tiny", "mid_short"):
        c = lat.get(name)
        if not c:
            continue
        n = c["candidates"]
        r = c["ratios"].get(f"n{n}_over_n1_model_p50")
        heads = c.get("best_of_n_heads_ms")
        extra = (
            (
                f"; the heads alone: +{heads['extra_p50']:.2f} ms = {heads['share_of_n1_model'] * 100:.1f}% of "
                "the N = 1 forward"
            )
            if heads
            else ""
        )
        rows.append(
            _row(
                f"bon_{name}",
                2,
                f"Best-of-N: N = {n} ÷ N = 1, {labels[name]}, model p50{extra}",
                _x(r),
                "≤ 1.05×",
                None if r is None else r <= 1.05,
            )
        )
    srv = results.get("serving")
    if srv and "overhead_ms" in srv:
        o = srv["overhead_ms"]
        v = o.get("grpc_step_minus_server_plan_p50", o["grpc_step_minus_plan_p50"])
        rows.append(
            _row(
                "serving",
                3,
                f"gRPC step ({srv['images_per_step']} images + egomotion + route + drive) − "
                "its planner call, p50 per step (p50 step − p50 in-process `plan`: "
                f"{_ms(o['grpc_step_minus_plan_p50'])})",
                _ms(v),
                "≤ 2 ms",
                v <= 2.0,
            )
        )
    tr = results.get("training")
    if tr and "samples_per_s" in tr:
        v, rate = tr["loader_over_step"], tr["samples_per_s"]
        rows.append(
            _row(
                "loader",
                4,
                f"loader ÷ fine-tune step, samples/s ({rate['loader']:.0f} vs {rate['step']:.1f})",
                _x(v),
                "≥ 5×",
                v >= 5.0,
            )
        )
    pipe = results.get("pipeline")
    if pipe:
        cold = pipe.get("cold")
        if cold:
            total = cold.get("total_with_install_s", cold.get("repro_s"))
            what = (
                "cold `make install` + `dvc repro`" if cold.get("install") else "cold `dvc repro` (install not timed)"
            )
            rows.append(
                _row("cold", 5, what, _s(total), "≤ 15 min", total <= 900, f"recorded {cold['date'][:10]} (`--cold`)")
            )
        rec = _get(pipe, "recorded", "summary") or {}
        if rec.get("recorded"):
            rows.append(
                _row(
                    "recorded_sum",
                    5,
                    f"sum of the stages' recorded run times ({rec['recorded']}/"
                    f"{rec['stages']} stages; start-up excluded)",
                    _s(rec["sum_s"]),
                    "≤ 15 min",
                    None if cold else rec["sum_s"] <= 900,
                    f"recorded {rec['last_end'][:10]} (MLflow)",
                )
            )
        noop = pipe.get("noop") or {}
        p50 = _get(noop, "s", "p50") if noop.get("measured") else None
        rows.append(
            _row(
                "noop",
                5,
                "no-op `dvc repro`" + (" (smoke project)" if pipe.get("smoke") else ""),
                _s(p50) if p50 is not None else f"not measured: {noop.get('reason')}",
                "≤ 10 s",
                None if p50 is None else p50 <= 10.0,
            )
        )
    rig, sim = results.get("camera_rig"), results.get("simulator")
    if rig and "ms_per_step" in rig:
        rows.append(
            _row(
                "rig",
                6,
                f"camera rig, {rig['views']} views {rig['size']}², render per step p50",
                _ms(rig["ms_per_step"]["render"]["p50"]),
            )
        )
    if sim and "metadrive" in sim:
        rows.append(
            _row(
                "metadrive", 6, "MetaDrive steps/s (0.1 s steps), p50", f"{sim['metadrive']['steps_per_s']['p50']:.0f}"
            )
        )
        cl = sim.get("closed_loop") or {}
        for name, r in (cl.get("rows") or {}).items():
            shards = "" if r["complete"] else f", {r['shards']}/{cl['shards_expected']} shards"
            rows.append(
                _row(
                    f"closed_loop_{name}",
                    6,
                    f"closed loop, row `{name}`: {r['scenarios']} scenarios{shards}, wall time (shards summed)",
                    _s(r["wall_s"]),
                    "≤ 10 min (60 scenarios)",
                    (r["wall_s"] <= 600) if r["scenarios"] == 60 else None,
                    f"recorded {r['ended'][:10]} (shard timing.json)",
                )
            )
        if not cl.get("recorded"):
            rows.append(
                _row(
                    "closed_loop",
                    6,
                    "closed loop, 60 scenarios",
                    f"not recorded: {cl.get('reason', '')}",
                    "≤ 10 min",
                    None,
                    "–",
                )
            )
    bench_of = {
        "latency": "planner_latency",
        "bon": "planner_latency",
        "serving": "serving",
        "loader": "training",
        "noop": "pipeline",
        "rig": "camera_rig",
        "metadrive": "simulator",
    }
    for row in rows:
        name = next((b for k, b in bench_of.items() if row["key"].startswith(k)), None)
        ran = _get(results, name, "run", "date") if name else None
        if row["source"] == "live" and date and ran and ran != date:
            row["source"] = f"live {ran[:10]} (earlier run)"
    for name, res in results.items():
        if "error" in res:
            rows.append(_row(f"error_{name}", "!", f"{name} failed", res["error"][:120]))
    return rows


def header(summary: dict) -> str:
    m = summary["machine"]
    load = m.get("load_average") or []
    smoke = " **smoke settings: timings mean nothing**" if summary.get("smoke") else ""
    return (
        f"Run {summary['date']} on {m['cpu']}, {m['usable_cores']} usable cores ({m['logical_cores']} logical), "
        f"torch {m['torch']} with {m['torch_threads']} thread(s), Python {m['python']}; load average "
        f"{' / '.join(f'{x:.1f}' for x in load[:3]) or '?'} at the start (other processes share the cores: "
        f"absolute times are noisy, the ratios are measured side by side); "
        f"{', '.join(summary['benchmarks'])} took {_s(summary['seconds'])}.{smoke}"
    )


def goals_table(rows: list[dict]) -> str:
    out = ["| # | figure | measured | goal | met | source |", "|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['item']} | {r['what']} | {r['value']} | {r['goal']} | {_met(r['met'])} | {r['source']} |")
    return "\n".join(out)


def details(results: dict) -> str:
    parts = []
    lat = _get(results, "planner_latency", "configs")
    if lat:
        parts += [
            "### 1–2. Planner latency (ms, p50 / p99; model forward on a prepared batch)",
            "",
            "| config | text params | ctx tokens | runs | LaPla N | LaPla N = 1 | ar_tokens | AR ÷ LaPla | "
            "N ÷ 1 | AR context + prefill | AR per step |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, c in lat.items():
            n, ms = c["candidates"], c["ms"]

            def pp(k, ms=ms):
                return f"{ms[k]['p50']:.1f} / {ms[k]['p99']:.1f}" if k in ms else "–"

            runs = f"{c['runs']}" + (f" ({c['plan_runs']} plans)" if c.get("plan_runs") else "")
            parts.append(
                f"| {name} | {c['parameters']['text_model'] / 1e6:.2f}M | {c['context_tokens']} | {runs} | "
                f"{pp(f'lapla_n{n}/model')} | {pp('lapla_n1/model')} | {pp('ar_tokens/model')} | "
                f"{_x(c['ratios'].get(f'ar_over_lapla_n{n}_model_p50'))} | "
                f"{_x(c['ratios'].get(f'n{n}_over_n1_model_p50'))} | "
                f"{c['ar_split_ms'].get('context_p50', 0.0):.1f} + {c['ar_split_ms']['prefill_p50']:.1f} | "
                f"{c['ar_split_ms']['per_decoding_step_p50']:.1f} |"
            )
        tiny = lat.get("tiny")
        if tiny and "ar_tokens_no_cache/model" in tiny["ms"]:
            n = tiny["candidates"]
            parts += [
                "",
                f"Tiny default, whole `plan` (image tokenization of the 8 views included; shared `batch` "
                f"p50 {tiny['ms']['batch']['p50']:.1f} ms): LaPla {tiny['ms'][f'lapla_n{n}/plan']['p50']:.1f}, "
                f"ar_tokens {tiny['ms']['ar_tokens/plan']['p50']:.1f} ms "
                f"({_x(tiny['ratios'].get(f'ar_over_lapla_n{n}_plan_p50'))}); ar_tokens without the KV cache "
                f"(T full passes) {tiny['ms']['ar_tokens_no_cache/model']['p50']:.1f} ms "
                f"({_x(tiny['ratios'].get(f'ar_no_cache_over_lapla_n{n}_model_p50'))} LaPla).",
            ]
        parts.append("")
    srv = results.get("serving")
    if srv and "ms" in srv:
        ms, pc = srv["ms"], srv["per_call_ms"]
        parts += [
            f"### 3. Serving ({srv['planner']}, {srv['server']}, {srv['runs']} steps, ms p50 / p99)",
            "",
            "| in-process `plan` | `DriveSession` step | gRPC step | 6 submit RPCs | drive RPC | server planner | "
            "drive transport | servicer + session |",
            "|---|---|---|---|---|---|---|---|",
            f"| {ms['plan']['p50']:.1f} / {ms['plan']['p99']:.1f} | {ms['session_step']['p50']:.1f} / "
            f"{ms['session_step']['p99']:.1f} | {ms['grpc_step']['p50']:.1f} / {ms['grpc_step']['p99']:.1f} | "
            f"{_p50(pc, 'submits')} | {_p50(pc, 'drive_rpc')} | {_p50(pc, 'server_plan')} | "
            f"{_p50(pc, 'transport')} | {_p50(pc, 'servicer_minus_plan')} |",
            "",
        ]
    tr = results.get("training")
    if tr and "samples_per_s" in tr:
        r = tr["samples_per_s"]
        parts += [
            f"### 4. Training ({tr['variant']}, N = {tr['candidates']}, batch {tr['batch_size']}, "
            f"{tr['num_workers']} loader workers, {tr['data']})",
            "",
            "| loader | step (fwd + bwd + AdamW) | Lightning fit | image tokenization |",
            "|---|---|---|---|",
            f"| {r['loader']:.0f} samples/s | {r['step']:.1f} samples/s | {r['fit']:.1f} samples/s | "
            f"{r['encode_frames']:.1f} frames/s |",
            "",
        ]
        for name, c in (tr.get("thread_check") or {}).items():
            per = ", ".join(f"{k} thread(s) {v['p50']:.0f} ms" for k, v in c["ms"].items())
            parts += [
                f"- {name.replace('_', ' ')} p50: {per}; the stage's {c['stage_threads']} thread(s) ÷ this "
                f"run's: {_x(c['stage_over_this'])}"
            ]
        if tr.get("thread_check"):
            parts.append("")
    pipe = results.get("pipeline")
    if pipe:
        rec = pipe["recorded"]
        parts += [
            "### 5. Pipeline (recorded stage run times, MLflow)",
            "",
            "| stage | seconds | ended (UTC) |",
            "|---|---|---|",
        ]
        # in the order they ended (a reused JSON holds them sorted by name); stages not recorded last
        for name, row in sorted(
            rec["stages"].items(), key=lambda kv: (not kv[1].get("recorded"), kv[1].get("end", ""))
        ):
            parts.append(
                f"| {name} | {row['seconds']:.1f} | {row['end']} |"
                if row.get("recorded")
                else f"| {name} | – | {row.get('reason')} |"
            )
        s = rec["summary"]
        if s.get("recorded"):
            parts += [
                "",
                f"Sum {_s(s['sum_s'])}; first start to last end {_s(s['span_s'])} "
                f"({s['first_start']} → {s['last_end']}); slowest {s['slowest']['stage']} "
                f"({_s(s['slowest']['seconds'])}).",
            ]
        cold = pipe.get("cold")
        if cold:
            stages = ", ".join(f"{k} {v:.0f} s" for k, v in cold["stages_s"].items())
            parts += [
                "",
                f"Cold run ({cold['date']}, commit {cold['commit'][:10]}): "
                + (f"install {_s(cold['install_s'])}, " if cold.get("install") else "")
                + f"`dvc repro` {_s(cold['repro_s'])} ({stages}); no-op afterwards {_s(cold['noop_after_s'])}.",
            ]
        noop = pipe["noop"]
        parts += [
            "",
            f"No-op `dvc repro` ({noop.get('project')}): "
            + (
                f"{_s(noop['s']['p50'])} p50 of {noop['runs']}"
                if noop.get("measured")
                else f"not measured ({noop.get('reason')})"
            )
            + f"; `dvc status` {_s(noop.get('status_s'))}.",
            "",
        ]
    rig, sim = results.get("camera_rig"), results.get("simulator")
    if (rig and "ms_per_step" in rig) or (sim and "metadrive" in sim):
        parts += ["### 6. Simulator", ""]
        if rig and "ms_per_step" in rig:
            m = rig["ms_per_step"]
            parts.append(
                f"- Camera rig, synthetic town ({rig['views']} views, {rig['size']}², median "
                f"{rig['vehicles_in_range_p50']:.0f} vehicles in range, {rig['steps']} steps): render "
                f"{m['render']['p50']:.2f} ms p50 ({m['render']['p99']:.2f} p99), ground only "
                f"{m['render_ground_only']['p50']:.2f}, with colorize + PNG {m['render_colorize_png']['p50']:.2f} ms."
            )
        if sim and "metadrive" in sim:
            md = sim["metadrive"]
            parts.append(
                f"- MetaDrive ({md['map_blocks']} blocks, density {md['traffic_density']}): "
                f"{md['steps_per_s']['p50']:.0f} steps/s p50 ({md['sim_seconds_per_wall_second']:.1f}× real "
                f"time), reset {md['reset_s']:.2f} s; rig on its map {md['rig_on_map_ms']['render']['p50']:.2f} ms "
                f"render, {md['rig_on_map_ms']['render_colorize_png']['p50']:.2f} ms with colorize + PNG "
                f"({md['vehicles_in_range_p50']:.0f} vehicles in range)."
            )
        cl = (sim or {}).get("closed_loop") or {}
        for name, r in (cl.get("rows") or {}).items():
            parts.append(
                f"- Closed loop `{name}` ({r['scenarios']} scenarios, {r['shards']} shards, ended {r['ended']}): "
                f"{_s(r['wall_s'])} = physics {_s(r['sim_s'])} + rendering {_s(r['render_s'])} + replanning "
                f"RPCs {_s(r['replan_s'])} (planner {_s(r['plan_s'])}, {r['drives']} drives) + server start "
                f"{_s(r['server_start_s'])} + the rest {_s(r['other_s'])}."
            )
        parts.append("")
    up = results.get("startup")
    if up and "targets" in up:
        venv = up["venv"]
        parts += [
            f"### 7. Process start-up (a fresh `python -c`, s p50 of {up['runs']}; the venv has bytecode for "
            f"{venv['with_bytecode']:,} of {venv['modules']:,} modules)",
            "",
            "| import | with the venv's bytecode | compiled from source | source ÷ bytecode |",
            "|---|---|---|---|",
        ]
        for name, t in up["targets"].items():
            parts.append(
                f"| {name} (`{t['statement']}`) | {t['s']['bytecode']['p50']:.2f} | {t['s']['source']['p50']:.2f} | "
                f"{_x(t['source_over_bytecode_p50'])} |"
            )
        parts.append("")
    return "\n".join(parts)


def table(summary: dict) -> str:
    rows = goals(summary["results"], summary["date"])
    return "\n".join(["## Benchmarks", "", header(summary), "", goals_table(rows), "", details(summary["results"])])


def readme_block(summary: dict) -> str:
    return "\n".join(
        [
            BEGIN,
            header(summary),
            "",
            goals_table(goals(summary["results"], summary["date"])),
            "",
            "Details: `reports/bench/table.md`.",
            END,
        ]
    )


def update_readme(text: str, summary: dict) -> str:
    """``text`` with its bench block replaced; ValueError when the markers are missing."""
    pattern = re.compile(re.escape(BEGIN) + r".*?" + re.escape(END), re.S)
    if not pattern.search(text):
        raise ValueError(f"the README has no {BEGIN} ... {END} block")
    return pattern.sub(lambda _: readme_block(summary), text, count=1)
