# The one source of settings. This default is the embedded tiny profile: it runs on a laptop CPU.
# Scale-up profiles: configs/profiles/*.yaml (see README).
base:
  seed: 0
  device: cpu                      # cpu | cuda | npu | auto
  launcher: local                  # training stages: local | torchrun | deepspeed | slurm (README: Scaling out)
  launch:                          # processes per node: vla.devices
    nnodes: 1
    master_addr: 127.0.0.1         # MASTER_ADDR, MASTER_PORT, NODE_RANK in the environment win
    master_port: 29500
  tracking_uri: sqlite:///mlflow.db  # MLFLOW_TRACKING_URI overrides (a team server)
  experiment: lapla
  data_dir: data
  reports_dir: reports

extract:
  source: metadrive                # metadrive (embedded simulator) | nuscenes
  output: data/extract
  layout:
    history_frames: 1              # camera frames before the current one (H)
    history_steps: 4               # past ego poses (P), 2 s at 2 Hz
    future_steps: 6                # future waypoints (F), 3 s at 2 Hz as nuScenes
    dt: 0.5
    image_width: 128
    image_height: 128
  cameras:                         # pinhole cameras in the ego frame (x forward, y left, z up)
    - {name: CAM_FRONT, fov_deg: 70, x: 1.5, y: 0.0, z: 1.5, yaw_deg: 0, pitch_deg: 12}
    - {name: CAM_FRONT_LEFT, fov_deg: 70, x: 1.3, y: 0.5, z: 1.5, yaw_deg: 55, pitch_deg: 12}
    - {name: CAM_FRONT_RIGHT, fov_deg: 70, x: 1.3, y: -0.5, z: 1.5, yaw_deg: -55, pitch_deg: 12}
    - {name: CAM_BACK, fov_deg: 110, x: -1.0, y: 0.0, z: 1.5, yaw_deg: 180, pitch_deg: 12}
  metadrive:
    train_maps: 60
    val_maps: 8
    start_seed: 1000
    episode_seconds: 40
    map_blocks: 4
    map_kinds: random                # random (MetaDrive's own block mix, map_blocks blocks) | scenario_pool (the closed-loop generator's map kinds, other seeds)
    traffic_density: 0.2
    lane_line_width: 0.15
    recovery_share: 0.5              # DART-style recovery data: episodes with steering-noise bursts
    noise_steer: 0.3                 # largest offset of the normalised steering
    noise_rate_hz: 0.1               # bursts per second; frames whose future holds one are dropped
    noise_burst_s: [0.5, 1.5]
    route_anchor: lane               # where the frames' route starts: lane (its lane's centre, as a map route; README) | ego (the ego)
    expert_lane_change: false        # the IDM expert keeps its lane (true: MetaDrive's IDM, which changes lanes to pass)
    workers: 2                       # processes over the maps (the output depends on this number)
  nuscenes:
    dataroot: null                 # a local nuScenes root; set with source: nuscenes
    version: v1.0-trainval
    vqa_json: null                 # optional DriveLM-format QA JSON
  bicycle:
    trajectories: 4000
    steps: 40
    wheelbase: 2.8
    max_speed: 20.0
    max_accel: 3.0
    max_steer_deg: 30.0
    val_share: 0.1
  shard_frames: 256
  max_rejected_share: 0.05
  grid_views: 4

prior:                             # the residual VQ-VAE trajectory prior
  corpus: data/extract/trajectories
  output: models/prior
  codebook_sizes: [64, 64, 128, 128]   # K_l of the L = 4 residual layers
  history_window: 4                # omega: steps pooled into c_t (1 = no history)
  hidden_dim: 64
  latent_dim: 8                    # d_z, the frozen decoder's input size
  commitment_weight: 0.25          # beta
  ema_decay: 0.95
  kmeans_init: true
  dead_code_threshold: 0.05        # revive codes used less than this share of the mean
  train:
    steps: 3000
    batch_size: 256
    lr: 0.003
    weight_decay: 0.0
    val_every: 500
    val_windows: 8192
    threads: 1                     # torch threads, fixed (results do not depend on OMP_NUM_THREADS); 1 is fastest for these tiny batches

quantizers:                        # the paper's quantization table, regenerated
  steps: 500
  flat_sizes: [96, 192, 384]       # K-Disk and flat VQ
  residual_sizes: [[16, 16, 32, 32], [32, 32, 64, 64], [64, 64, 128, 128]]
  kdisk_samples: 8000
  spiral_steps: 40
  workers: 2                       # processes over the 12 fits (the results do not depend on it)

freeze:
  output: models/prior_frozen
  registered_model: lapla-prior
  alias: candidate

vla:                               # the LaPla VLA fine-tuning (finetune stage); see src/lapla/config/vla.py
  variant: M3                      # M3 (LaPla) | M3_no_vqa | M2 (trainable decoder) | M1 (MLP head) | ar_tokens
  data: data/extract
  checkpoints: models/finetune     # persist: last.ckpt resumes a killed run when the config hash matches
  output: models/planner
  candidates: 20                   # N (with deterministic: false)
  deterministic: true              # N = 1, zero perturbation: the paper's closed-loop deployment
  tune: full                       # full (the embedded random backbone) | lora (the paper's recipe, a real checkpoint)
  route_tokens: 8                  # beyond the paper: route points 5..40 m ahead as tokens; 0 = command only
  plan_frame: route                # beyond the paper: the decoded plan read as (arc length, left offset) along the route; ego = the paper
  select: score                    # score (learned selector) | medoid | mean | first: the candidate Planner.plan returns
  smooth_l1_beta: 0.5
  vqa_weight: 0.1                  # lambda
  strategy: auto                   # auto (CPU; DDP over gloo when devices > 1) | ddp | deepspeed (ZeRO on CPU/gloo or CUDA)
  zero_stage: 2                    # deepspeed only: ZeRO stage 2 or 3
  devices: 1
  backbone:
    path: null                     # a local Emu3 checkpoint (local_files_only); null = the embedded tiny Emu3
    seed: 0
    hidden_size: 64
    num_layers: 2
    image_size: 48
    vq_pretrain_steps: 200
    vq_rare_power: 1.0             # the tiny image tokenizer's MSE weighted by colour rarity: keeps vehicles (README)
  lora:
    r: 8
    alpha: 16.0
  train:
    steps: 4000                    # 2000 before: at 4 seeds on the tuning set 4000 drives better at every seed (README)
    batch_size: 8
    lr: 0.005
    lora_lr: 0.002                 # tune: lora
    backbone_lr: 0.001             # tune: full
    num_workers: 0
    deterministic: true
    threads: 1                     # torch threads, fixed (results do not depend on OMP_NUM_THREADS); 1 is fastest for these tiny batches

eval_open:                         # open-loop L2 / collision, ST-P3 and UniAD conventions
  planner: models/planner          # the finetune artifact; null scores the baselines only
  baselines: [constant_velocity, ego_mlp]
  ego_mlp: {hidden: 64, steps: 400, lr: 0.003}
  blank_cameras: true              # also score the planner with black camera views: the camera-use check
  plot_frames: 6
  output: reports/eval_open
  baselines_output: models/baselines  # both baselines as planner artifacts, for the closed-loop rows
  threads: 1                       # torch threads, fixed (the planner's rows move by ~1e-8 with the thread count)

eval_closed:                       # closed loop: MetaDrive + rig, the planner through `lapla serve` (see README)
  scenarios: configs/scenarios/closed_loop_v1.yaml  # the 60 versioned scenarios
  planners:                        # row name -> planner (path or models:/ URI); the IDM expert row is added
    lapla: models/planner
    ar_tokens: models/planner_ar_tokens
    constant_velocity: models/baselines/constant_velocity  # the floor (eval_open's baselines, exported)
    ego_mlp: models/baselines/ego_mlp
  default: lapla                   # its aggregate is metrics.json's closed_loop
  shards: 1                        # must match dvc.yaml's eval_closed matrix (shard: [0]); more shards: each a stage a run can redo alone, ~16 s more per row on 2 cores
  workers: 2                       # processes per shard, each its own MetaDrive env and planner server (same rows for any number)
  replan_hz: 2.0                   # drive calls per simulated second (divides 10 Hz)
  controller:                      # pure pursuit + speed PID (lapla.closed_loop.controller)
    lookahead_min_m: 4.0
    lookahead_s: 0.6
    wheelbase_m: 2.47              # MetaDrive's default car
    max_steer_deg: 40.0
    kp: 0.4
    ki: 0.1
    kd: 0.0
    integral_limit: 3.0
    speed_preview_s: 0.3
    stop_speed: 0.3
    track: path                    # path: follow the plan's positions; pose: also its yaws (AlpaSim's controllers do)
    heading_gain: 0.5              # pose only: steering += heading_gain * wrap(plan yaw - ego yaw), rad/rad
  gif_scenarios: [cl_000, cl_001, cl_002]
  gif_every: 2
  server_timeout_s: 30.0
  output: reports/eval_closed

register:                          # a lapla-planner version per evaluated planner (alias `candidate`)
  planner: models/planner          # its artifact: the exported planner (large weights stay in DVC)
  eval_open: reports/eval_open/metrics.json
  eval_closed: reports/eval_closed/metrics.json
  registered_model: lapla-planner
  alias: candidate
  output: reports/register         # candidate.json: the version this run registered

promote:                           # the champion gate (promote stage and `lapla promote`)
  registered_model: lapla-planner
  candidate: reports/register/candidate.json
  candidate_alias: candidate
  champion_alias: champion
  gates:
    sr_margin: 0.0                 # closed-loop success rate >= champion's + margin (percentage points)
    max_fault_collision_rate: 10.0 # closed-loop fault-collision rate <= limit (%)
    max_open_l2_3s: 3.0            # open-loop UniAD L2 at 3 s <= limit (m)
  dry_run: false                   # true: judge and write the decision, move no alias
  decision: reports/register/decision.json
