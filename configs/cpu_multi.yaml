# Issue 26 §1: one policy for three tasks (open_drawer, meat_off_grill, turn_tap: gpu_budget.yaml's) on 2 CPU cores.
# configs/cpu_learn.yaml's sizes and switches (scene groups, FiLM, the offset head, Adam, no augmentation, Gaussian losses
# off); what differs is the data (60 demos per task = 30 scenes under two instructions each, keyframe states only) and
# the budget. Keys not given keep the paper's values (configs/manigaussian.yaml). Measured (docs/results.md, "Three tasks,
# one policy"): these settings, 60 min, 3,533 steps: 42/75 test episodes (56.0 % [44.7, 66.7]); 30 min: 32/75; with the
# official sampling (data.sample_every: 10) and 60 min: 15/75. Issue 26's goal (>= 60 % per task) is not reached yet.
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
  translation_offset: true   # not in the paper: the target's place inside its 2.5 cm voxel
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
