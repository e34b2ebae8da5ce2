# A policy that learns on 2 CPU cores (issue 16 §3): one task, a few demos, sizes measured for 2 cores.
# Keys not given here keep the paper's values (configs/manigaussian.yaml). Results: docs/results.md.
name: cpu_learn
device: cpu
tasks: [open_drawer]
data:
  root: data/cpu_learn
  train_episodes: 3
  val_episodes: 1
  test_episodes: 10
  image_size: 64
  supervision_views: 4
model:
  voxel_size: 40
  encoder_channels: [8, 8, 16, 16]
  feature_dim: 16
  patch_size: 5
  num_latents: 64
  latent_dim: 64
  self_attention_layers: 1
  attention_heads: 2
  regressor_width: 64
  regressor_blocks: 2
optim:
  warmup_steps: 20
train:
  steps: 1500
  batch_size: 2
  dyna_warmup: 40
  checkpoint_every: 250
  log_every: 25
  val_every: 250
  preview_every: 500
  workers: 0
eval:
  episodes: 10
  max_steps: 10
