# The ManiGaussian pipeline scaled to finish on 2 CPU cores in minutes: same stages and losses, smaller everything.
# Keys not given here keep the paper's values (configs/manigaussian.yaml).
name: quick
device: cpu
tasks: [open_drawer, slide_block]
data:
  root: data/quick
  train_episodes: 2
  val_episodes: 1            # per task: episode_0002, held out of training (validation, `best` checkpoint)
  image_size: 64             # 4,096 Gaussians (one per front pixel)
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
  steps: 120                  # 0.08-0.13 it/s measured on 2 shared CPU cores at load average ~20 (whole quickstart: 37 min there)
  batch_size: 2
  dyna_warmup: 40
  checkpoint_every: 40
  log_every: 10
  val_every: 40
  preview_every: 40
  workers: 0
eval:
  episodes: 2
  max_steps: 10
