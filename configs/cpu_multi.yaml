# Issue 26 §1: one policy for three tasks (open_drawer, meat_off_grill, turn_tap: gpu_budget.yaml's) on 2 CPU cores.
# configs/cpu_learn.yaml's sizes and switches (scene groups, FiLM, the offset head, Adam, no augmentation, Gaussian losses
# off); what differs is the data (60 demos per task = 30 scenes under two instructions each, keyframe states only), a
# coarser grid (30^3: 2.2x the steps of 40^3; the offset head keeps the decoded ceiling at 30/30) and the budget. Keys not
# given keep the paper's values (configs/manigaussian.yaml). Measured (docs/results.md, session 12, run S12-v30fid): these
# settings with the official PerceiverIO dropout and init, 60 min, 12,506 steps: 70/75 test episodes (93.3 % [85.3, 97.1];
# open_drawer 23, meat_off_grill 22, turn_tap 25 of 25). Re-run at the session-14 tree: train.seed 0 48/75, seed 1 42/75
# (90/150, 60 %). With the earlier init and dropout: 44/75 (60 demos), 48/75 (100).
name: cpu_multi
device: cpu
tasks: [open_drawer, meat_off_grill, turn_tap]
data:
  root: data/cpu_multi
  train_episodes: 60         # per task: 30 scenes x 2 instructions
  val_episodes: 2            # per task, one scene under two instructions; validation only
  instructions_per_scene: 2  # not in the paper (docs/results.md: without it the policy ignored the instruction)
  image_size: 64
  supervision_views: 4
  sample_every: 100000       # not the official 10: one walk per demo from frame 0, so the samples are the keyframe states the
                             # policy meets in closed loop (720 samples, not 3,845); 42.7 % against 20.0 % (p = 0.003)
  workers: 2
model:
  voxel_size: 30             # 3.3 cm voxels, 6^3 tokens of patch 5 (40: 1.2 it/s here, 30: 2.7 it/s)
  encoder_channels: [8, 8, 16, 16]
  feature_dim: 16
  patch_size: 5
  num_latents: 64
  latent_dim: 64
  self_attention_layers: 1
  attention_heads: 2
  regressor_width: 64
  regressor_blocks: 2
  translation_offset: true   # not in the paper: the target's place inside its 3.3 cm voxel
  language_film: true        # not in the paper: a FiLM of the final volume by the instruction
loss:                        # the Gaussian world model off (its effect: mg ablate, docs/results.md)
  geo: 0.0
  sem: 0.0
  dyna: 0.0
optim:
  name: adam
  lr: 1.0e-3
  warmup_steps: 20
  schedule: cosine
train:
  steps: 20000               # a cap: the time budget ends the run, and the cosine schedule with it
  max_minutes: 60            # issue 26's budget: 42/75 (30 minutes: 32/75)
  batch_size: 2
  dyna_warmup: 40
  checkpoint_every: 600
  keep_checkpoints: 11
  log_every: 25
  val_every: 600
  preview_every: 100000
  workers: 0
  augment:
    enabled: false
eval:
  episodes: 25
  max_steps: 25
