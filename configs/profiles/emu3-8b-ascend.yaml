# Scale-up profile: nuScenes on an Ascend 910B cluster (torch_npu). Apply with
#   make exp PROFILE=configs/profiles/emu3-8b-ascend.yaml
# (= `dvc exp run` with one `-S key=value` per leaf below). Set the dataroot to your local copy.
base:
  device: npu
  launcher: torchrun               # 2 nodes x 8 NPUs; NODE_RANK/MASTER_ADDR per node (README: Scaling out)
  launch:
    nnodes: 2
extract:
  source: nuscenes
  layout:
    image_width: 448
    image_height: 256
  nuscenes:
    dataroot: /datasets/nuscenes
    version: v1.0-trainval
  shard_frames: 512
prior:
  hidden_dim: 256
  latent_dim: 16
  train:
    steps: 20000
    batch_size: 1024
vla:                               # settings chosen from docs/memory-plan.md (64 GiB Ascend 910B3)
  tune: lora                       # the paper's recipe on a real checkpoint (the embedded default tunes it all)
  deterministic: false             # nuScenes open loop: Best-of-N, N = 20 with the oracle row (the paper's)
  route_tokens: 0                  # nuScenes frames carry no route: the paper's command only
  strategy: deepspeed
  zero_stage: 2                    # LoRA: the frozen bf16 backbone (16.3 GiB) fits replicated
  devices: 8                       # processes per node
  backbone:
    path: /models/emu3-8b          # a local Emu3-8B checkpoint (never downloaded)
    image_size: 192                # 24 x 25 visual tokens a view: a 4,892-token sequence
  lora:
    r: 16
    alpha: 32.0
  train:
    batch_size: 1                 # per device; global batch 16 (2 node(s) x 8 x 1)
    precision: bf16-true           # DeepSpeed's bf16 mode (fp32 master weights of the trained tensors)
