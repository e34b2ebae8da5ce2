# A policy that learns on 2 CPU cores (issue 16 §3): open_drawer, 7 demos (all 3 drawers) + 1 held out for validation,
# the quick.yaml sizes, a 30-minute wall-clock budget, and the settings that the measurements in docs/results.md ("A policy
# that learns on 2 CPU cores") found to learn fastest per CPU second. Keys not given here keep the paper's values
# (configs/manigaussian.yaml), so `mg train configs/manigaussian.yaml` is still the paper's method; everything here is a
# config-level switch. Measured (session 7, run A): 3,062 steps in 30 min at load 5-6, 6/7 training seeds, 2/10 test episodes.
# Session 8, demos made with the joint-target ramp: 6/7 and 1/10 (with model.language_tiling, run R2). The test episodes fail
# because the trained policy ignores the instruction and opens the drawer its scene suggests (docs/results.md, "Why the test
# episodes fail").
name: cpu_learn
device: cpu
tasks: [open_drawer]
data:
  root: data/cpu_learn
  train_episodes: 7          # 126 samples; 20 demos (run C) did not raise test success in the same 30 minutes (docs/results.md)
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
  translation_offset: true   # not in the paper: without it the policy reaches the handle's voxel centre (1-2 cm off the demo's
                             # pose) and never closes the gripper there (0/7 training seeds at 1,800 steps; 6/7 with it)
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
  steps: 6000                # a cap: the 30-minute budget ends the run (about 3,000 steps at 1.7 it/s, one thread, load 5-6)
  max_minutes: 30            # wall clock of the training, validation passes included; the cosine schedule ends with it
  batch_size: 2
  dyna_warmup: 40
  checkpoint_every: 300
  keep_checkpoints: 11       # every 300-step checkpoint of the run stays, for the success-against-minutes curve
  log_every: 25
  val_every: 300
  preview_every: 1000
  workers: 0
  augment:
    enabled: false           # mild augmentation (±6 cm, ±20°) halved training-seed success in 30 min (3/7 vs 6/7) for the
                             # same 2/10 test episodes (docs/results.md, runs A/B)
eval:
  episodes: 10
  max_steps: 10
