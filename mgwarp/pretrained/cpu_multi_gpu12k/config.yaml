# configs/cpu_multi.yaml as run GPU-12k (docs/results.md, issue 29) recorded it, trained on an H100; mgwarp.pretrained
name: cpu_multi
run_root: runs
device: cpu
tasks:
- open_drawer
- meat_off_grill
- turn_tap
data:
  root: data/cpu_multi
  train_episodes: 60
  val_episodes: 2
  image_size: 64
  input_cameras:
  - front
  supervision_views: 4
  bounds:
  - -0.3
  - -0.5
  - 0.6
  - 0.7
  - 0.5
  - 1.6
  sample_every: 100000
  instructions_per_scene: 2
  seed: 0
  workers: 2
  batch_worlds: 0
model:
  voxel_size: 40
  encoder_channels:
  - 8
  - 8
  - 16
  - 16
  feature_dim: 16
  language_encoder: all-minilm-l6-v2
  language_tokens: 77
  language_features: ''
  semantic_teacher: mobilenet_v2
  patch_size: 5
  num_latents: 64
  latent_dim: 64
  self_attention_layers: 1
  attention_heads: 2
  dropout: 0.1
  rotation_resolution: 5.0
  translation_offset: true
  language_tiling: false
  language_film: true
  sh_degree: 1
  semantic_channels: 3
  regressor_width: 64
  regressor_blocks: 2
  max_scale: 0.05
loss:
  geo: 0.0
  sem: 0.0
  dyna: 0.0
optim:
  name: adam
  lr: 0.001
  weight_decay: 1.0e-06
  betas:
  - 0.9
  - 0.999
  eps: 1.0e-06
  schedule: cosine
  warmup_steps: 20
train:
  seed: 0
  steps: 12000
  max_minutes: 0.0
  batch_size: 2
  dyna_warmup: 40
  checkpoint_every: 600
  keep_checkpoints: 11
  log_every: 25
  val_every: 600
  preview_every: 100000
  workers: 0
  threads: 1
  precision: fp32
  compile: false
  augment:
    enabled: false
    translation: 0.125
    yaw: 45.0
    yaw_step: 5.0
    tries: 10
eval:
  episodes: 25
  max_steps: 25
  seed: 0
  workers: 1
  video: false
  batch_worlds: 0
render:
  near: 0.1
  far: 4.0
  background:
  - 0.0
  - 0.0
  - 0.0
