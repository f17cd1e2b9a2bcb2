# The LaPla pipeline. Each stage: one entry point in pipeline/, logic in src/lapla/,
# params from its own params.yaml section, metrics and plots declared here.
stages:
  extract:
    cmd: python pipeline/extract.py
    deps:
      - src/lapla/__init__.py        # pins the CPU kernels (reproducible across CPU models)
      - pipeline/extract.py
      - src/lapla/data
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - src/lapla/config/__init__.py
      - src/lapla/config/extract.py
    params:
      - base.seed
      - extract
    outs:
      - ${extract.output}:
          persist: true
    metrics:
      - reports/extract/metrics.json:
          persist: true
          cache: false
      - reports/extract/mlflow_run.json:
          persist: true
          cache: false
    plots:
      - reports/extract/samples.png:
          persist: true
          cache: false

  prior:
    cmd: python pipeline/prior.py
    deps:
      - src/lapla/__init__.py
      - pipeline/prior.py
      - src/lapla/prior/rvq_vae.py
      - src/lapla/prior/features.py
      - src/lapla/prior/data.py
      - src/lapla/prior/module.py
      - src/lapla/prior/train.py
      - src/lapla/prior/frozen.py
      - src/lapla/prior/kdisk.py
      - src/lapla/data/bev.py
      - src/lapla/data/route.py
      - src/lapla/data/schema.py
      - src/lapla/data/shards.py
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - src/lapla/config/__init__.py
      - src/lapla/config/extract.py
      - src/lapla/config/prior.py
      - ${prior.corpus}
    params:
      - base.seed
      - extract.layout
      - prior
    outs:
      - ${prior.output}:
          persist: true
    metrics:
      - reports/prior/metrics.json:
          persist: true
          cache: false
      - reports/prior/mlflow_run.json:
          persist: true
          cache: false
    plots:
      - reports/prior/curve.csv:
          persist: true
          cache: false

  quantizers:                      # the paper's quantization table: 12 quantizers in one stage (quantizers.workers processes)
    cmd: python pipeline/quantizers.py
    deps:
      - src/lapla/__init__.py
      - pipeline/quantizers.py
      - src/lapla/prior/rvq_vae.py
      - src/lapla/prior/features.py
      - src/lapla/prior/data.py
      - src/lapla/prior/module.py
      - src/lapla/prior/train.py
      - src/lapla/prior/kdisk.py
      - src/lapla/data/bev.py
      - src/lapla/data/route.py
      - src/lapla/data/schema.py
      - src/lapla/data/sources/bicycle.py
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - src/lapla/config/__init__.py
      - src/lapla/config/extract.py
      - src/lapla/config/prior.py
      - src/lapla/config/quantizers.py
      - ${prior.corpus}
    params:
      - base.seed
      - extract.layout
      - prior
      - quantizers
    outs:
      - reports/quantizers:        # <method>-<size>/result.json for the 12, and mlflow_run.json
          persist: true
          cache: false

  quantization_report:
    cmd: python pipeline/quantization_report.py
    deps:
      - src/lapla/__init__.py
      - pipeline/quantization_report.py
      - src/lapla/prior/report.py
      - src/lapla/config/quantizers.py
      - src/lapla/config/prior.py
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - src/lapla/config/__init__.py
      - reports/quantizers
    outs:
      - reports/prior/quantization.md:
          persist: true
          cache: false
    metrics:
      - reports/prior/quantization.json:
          persist: true
          cache: false
      - reports/quantization_report/mlflow_run.json:
          persist: true
          cache: false
    plots:
      - reports/prior/quantization.png:
          persist: true
          cache: false
      - reports/prior/spiral.png:
          persist: true
          cache: false

  freeze:
    cmd: python pipeline/freeze.py
    deps:
      - src/lapla/__init__.py
      - pipeline/freeze.py
      - src/lapla/prior/frozen.py
      - src/lapla/prior/rvq_vae.py
      - src/lapla/data/route.py
      - src/lapla/data/schema.py
      - src/lapla/data/shards.py
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - src/lapla/tracking/registry.py
      - src/lapla/config/__init__.py
      - src/lapla/config/freeze.py
      - src/lapla/config/prior.py
      - ${prior.output}
    params:
      - prior.output
      - freeze
    outs:
      - ${freeze.output}:
          persist: true
    metrics:
      - reports/freeze/metrics.json:
          persist: true
          cache: false
      - reports/freeze/mlflow_run.json:
          persist: true
          cache: false

  finetune:                        # LaPla (vla.variant) and, beside it, the AutoVLA-style baseline: same vla settings, variant ar_tokens
    cmd: python -m lapla.launch pipeline/finetune.py --beside ar_tokens   # base.launcher: local | torchrun | deepspeed | slurm
    deps:
      - src/lapla/__init__.py
      - pipeline/finetune.py
      - src/lapla/launch.py
      - src/lapla/distributed
      - src/lapla/vla
      - src/lapla/prior/frozen.py
      - src/lapla/prior/rvq_vae.py
      - src/lapla/prior/kdisk.py
      - src/lapla/prior/data.py
      - src/lapla/prior/features.py
      - src/lapla/data/bev.py
      - src/lapla/data/images.py
      - src/lapla/data/route.py
      - src/lapla/data/schema.py
      - src/lapla/data/shards.py
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - src/lapla/config/__init__.py
      - src/lapla/config/extract.py
      - src/lapla/config/freeze.py
      - src/lapla/config/vla.py
      - ${vla.data}
      - ${freeze.output}
    params:
      - base
      - extract.layout
      - freeze.output
      - vla
    outs:
      - ${vla.checkpoints}:
          persist: true
      - ${vla.output}:
          persist: true
      - ${vla.checkpoints}_ar_tokens:
          persist: true
      - ${vla.output}_ar_tokens:
          persist: true
    metrics:
      - reports/finetune/metrics.json:
          persist: true
          cache: false
      - reports/finetune/mlflow_run.json:
          persist: true
          cache: false
      - reports/finetune_ar_tokens/metrics.json:
          persist: true
          cache: false
      - reports/finetune_ar_tokens/mlflow_run.json:
          persist: true
          cache: false

  eval_open:
    cmd: python pipeline/eval_open.py
    deps:
      - src/lapla/__init__.py
      - pipeline/eval_open.py
      - src/lapla/eval
      - src/lapla/config/__init__.py
      - src/lapla/config/eval_open.py
      - src/lapla/config/extract.py
      - src/lapla/config/vla.py
      - src/lapla/vla
      - src/lapla/prior/features.py
      - src/lapla/prior/frozen.py
      - src/lapla/prior/rvq_vae.py
      - src/lapla/prior/kdisk.py
      - src/lapla/data/bev.py
      - src/lapla/data/images.py
      - src/lapla/data/route.py
      - src/lapla/data/schema.py
      - src/lapla/data/shards.py
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - ${extract.output}
      - models/planner                # eval_open.planner (a literal: the param may be null, which DVC cannot interpolate)
    params:
      - base.seed
      - extract.output
      - eval_open
    metrics:
      - ${eval_open.output}/metrics.json:
          persist: true
          cache: false
      - reports/eval_open/mlflow_run.json:
          persist: true
          cache: false
    outs:
      - reports/eval_open/table.md:
          persist: true
          cache: false
      - models/baselines:            # eval_open.baselines_output (a literal: it may be null): constant_velocity/, ego_mlp/ (closed-loop rows)
          persist: true
    plots:
      - reports/eval_open/bev:
          persist: true
          cache: false

  eval_closed:                     # closed loop: one shard of one row (a planner through `lapla serve`, or the IDM expert)
    matrix:
      planner: [lapla, ar_tokens, constant_velocity, ego_mlp, expert]   # the keys of eval_closed.planners, then expert
      shard: [0]                            # 0 .. eval_closed.shards - 1 (the merge checks every one)
    cmd: python pipeline/eval_closed.py ${item.planner} ${item.shard}
    deps:
      - src/lapla/__init__.py
      - pipeline/eval_closed.py
      - src/lapla/closed_loop
      - src/lapla/serve
      - src/lapla/vla
      - src/lapla/prior/features.py
      - src/lapla/eval/baseline_planner.py
      - src/lapla/eval/baselines.py
      - src/lapla/data/bev.py
      - src/lapla/data/camera_rig.py
      - src/lapla/data/images.py
      - src/lapla/data/route.py
      - src/lapla/data/schema.py
      - src/lapla/data/sources/metadrive.py
      - src/lapla/data/vqa.py
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - src/lapla/config/__init__.py
      - src/lapla/config/eval_closed.py
      - ${eval_closed.scenarios}
      - ${eval_closed.planners.lapla}
      - ${eval_closed.planners.ar_tokens}
      - ${eval_closed.planners.constant_velocity}   # eval_open's outs
      - ${eval_closed.planners.ego_mlp}
    params:
      - eval_closed
    outs:
      - reports/eval_closed/shards/${item.planner}-${item.shard}:
          persist: true
          cache: false
      - reports/eval_closed/gifs/${item.planner}-${item.shard}:   # rollout GIFs: DVC cache, not git
          persist: true

  eval_closed_report:              # merge the shards; fails naming any missing shard or scenario
    cmd: python pipeline/eval_closed_report.py
    deps:
      - src/lapla/__init__.py
      - pipeline/eval_closed_report.py
      - src/lapla/closed_loop
      - src/lapla/serve
      - src/lapla/vla/heads.py
      - src/lapla/vla/planner.py
      - src/lapla/vla/policies.py
      - src/lapla/prior/features.py
      - src/lapla/eval/baseline_planner.py
      - src/lapla/data/bev.py
      - src/lapla/data/camera_rig.py
      - src/lapla/data/images.py
      - src/lapla/data/route.py
      - src/lapla/data/schema.py
      - src/lapla/data/sources/metadrive.py
      - src/lapla/data/vqa.py
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - src/lapla/config/__init__.py
      - src/lapla/config/eval_closed.py
      - ${eval_closed.scenarios}
      - ${eval_closed.planners.lapla}
      - reports/eval_closed/shards
    params:
      - eval_closed
    metrics:
      - ${eval_closed.output}/metrics.json:
          persist: true
          cache: false
      - reports/eval_closed/mlflow_run.json:
          persist: true
          cache: false
    outs:
      - reports/eval_closed/table.md:
          persist: true
          cache: false
      - reports/eval_closed/scenarios.csv:
          persist: true
          cache: false

  register:                        # lapla-planner version @candidate, after both evaluations
    cmd: python pipeline/register.py
    deps:
      - src/lapla/__init__.py
      - pipeline/register.py
      - src/lapla/tracking
      - src/lapla/vla/planner.py
      - src/lapla/vla/policies.py
      - src/lapla/eval/open_loop.py
      - src/lapla/data/images.py
      - src/lapla/data/route.py
      - src/lapla/data/schema.py
      - src/lapla/io.py
      - src/lapla/config/__init__.py
      - src/lapla/config/register.py
      - ${register.planner}
      - ${register.eval_open}
      - ${register.eval_closed}
    params:
      - register
    metrics:
      - ${register.output}/candidate.json:
          persist: true
          cache: false
      - reports/register/mlflow_run.json:
          persist: true
          cache: false

  promote:                         # the last stage: @champion moves only when the gates pass
    cmd: python pipeline/promote.py
    deps:
      - src/lapla/__init__.py
      - pipeline/promote.py
      - src/lapla/io.py
      - src/lapla/tracking/__init__.py
      - src/lapla/tracking/lineage.py
      - src/lapla/tracking/logger.py
      - src/lapla/tracking/pipeline.py
      - src/lapla/tracking/promote.py
      - src/lapla/config/__init__.py
      - src/lapla/config/promote.py
      - src/lapla/config/register.py
      - ${promote.candidate}
    params:
      - promote
    metrics:
      - ${promote.decision}:
          persist: true
          cache: false
      - reports/promote/mlflow_run.json:
          persist: true
          cache: false

plots:
  - prior held-out ADE/FDE (m):
      x: step
      y:
        reports/prior/curve.csv: [val/ade, val/fde]
  - prior codebook usage (%):
      x: step
      y:
        reports/prior/curve.csv: [val/usage_l0, val/usage_l1, val/usage_l2, val/usage_l3]
  - reports/extract/samples.png
  - reports/prior/spiral.png
