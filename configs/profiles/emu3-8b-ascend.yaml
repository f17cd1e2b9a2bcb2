# Scale-up profile: nuScenes on an Ascend 910B cluster (torch_npu). Apply with
#   make exp PROFILE=configs/profiles/emu3-8b-ascend.yaml
# (= `dvc exp run` with one `-S key=value` per leaf below). Set the dataroot to your local copy.
base:
  device: npu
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
