# A policy that learns on 2 CPU cores (issue 16 §3): open_drawer, 7 demos (all 3 drawers) + 1 held out for validation,
# the quick.yaml sizes, and the settings that the measurements in docs/results.md ("A policy that learns on 2 CPU cores")
# found to learn fastest per CPU second. Keys not given here keep the paper's values (configs/manigaussian.yaml), so
# `mg train configs/manigaussian.yaml` is still the paper's method; everything here is a config-level switch.
name: cpu_learn
device: cpu
tasks: [open_drawer]
data:
  root: data/cpu_learn
  train_episodes: 7          # at data.seed 0 demos 0-2 are drawers 2, 2, 1: the first top-drawer demo is episode_0006 (the runs in
                             # docs/results.md used data.train_episodes=3, 54 samples; 7 is not yet measured)
  val_episodes: 1            # episode_0007: validation only (keyframe walk from frame 0), picks the `best` checkpoint
  image_size: 64
  supervision_views: 4
model:
  voxel_size: 40             # 2.5 cm voxels; `mg replay` ceiling on open_drawer at 40^3: 10/10 decoded (seeds 100-109)
  encoder_channels: [8, 8, 16, 16]
  feature_dim: 16
  patch_size: 5
  num_latents: 64
  latent_dim: 64
  self_attention_layers: 1
  attention_heads: 2
  regressor_width: 64
  regressor_blocks: 2
loss:                        # the Gaussian world model off: same L_act at step 25 with it, about 1.5x the CPU per step
  geo: 0.0
  sem: 0.0
  dyna: 0.0
optim:
  name: adam                 # LAMB at 5e-4 (the paper's) left L_act at 25.4 after 25 steps; Adam at 1e-3 14.6
  lr: 1.0e-3
  warmup_steps: 20
  schedule: cosine
train:
  steps: 1800                # 30 minutes at <= 1.0 CPU-s per step (single thread; measured under load, see docs/results.md)
  batch_size: 2
  dyna_warmup: 40
  checkpoint_every: 200
  log_every: 25
  val_every: 200
  preview_every: 1000
  workers: 0
  augment:
    enabled: false           # memorising 3 demos: L_act 5.2 at step 50 without, 11.3-11.5 with (mild or the paper's range);
                             # without it the rotation did not generalise to a held-out cabinet yaw (docs/results.md)
eval:
  episodes: 10
  max_steps: 10
