# Issue #20: the paper's model and losses, trained within 20 minutes of wall time on one H100 (demos included when they are
# missing), evaluated closed-loop on 25 test episodes per task. Keys not given here keep configs/manigaussian.yaml's (the
# paper's) values; what differs is the budget and what makes a short run learn (docs/results.md, "The paper's model in 20
# minutes of one H100"):
# - tasks: open_drawer, meat_off_grill, turn_tap, the three tasks the paper reports ManiGaussian's 64 % on (one each of the
#   Occlusion, Long and Motion categories), so the number compares directly;
# - Adam instead of LAMB: LAMB at the paper's 5e-4 left L_act at its initial value after 25 steps on the CPU, Adam 1e-3 took it
#   to 14.6 (docs/results.md, issue 16 runs B/C); lr 3e-4 (not 1e-3) at the paper's width, where no run has yet shown Adam stable;
# - batch 4 (the paper's 2 is a 24 GB-card limit; batch 8 stopped at the first backward on the H100 with "output gradient
#   tensor must fit into 32-bit index math", probably the replicate-padded input of the decoder's final 3^3 conv:
#   8 x 256 x 102^3 > 2^31 elements; batch 4 ran at 24.6 GB; the policy's final convs now run in batch slices past that
#   limit, models/perceiver.py conv_in_slices, not yet run on a GPU), bf16 autocast (5.76 it/s at batch 2, docs/benchmarks.md);
# - the paper's augmentation (±12.5 cm, ±45° yaw), kept although it slows memorisation 2-4x: without it a 7-demo CPU run
#   memorised its demos (96 % batch action accuracy) and got 0 % of a held-out demo's keyframes (docs/results.md);
# - train.max_minutes: 16 of training (validation passes included) after about 2 minutes of demos; the cosine schedule ends
#   when the budget does (train.steps only caps it).
name: gpu_budget
device: auto
tasks: [open_drawer, meat_off_grill, turn_tap]
data:
  root: data/gpu_budget
  train_episodes: 20
  val_episodes: 2
  workers: 14                # demo generation: one CPU MuJoCo process per core of the lent host (16)
model:
  language_encoder: all-minilm-l6-v2
optim:
  name: adam
  lr: 3.0e-4
  warmup_steps: 100
  schedule: cosine
train:
  steps: 20000               # a cap: the time budget ends the run and the schedule first
  max_minutes: 16
  batch_size: 4
  precision: bf16
  dyna_warmup: 300
  checkpoint_every: 500
  keep_checkpoints: 2
  log_every: 50
  val_every: 250
  preview_every: 100000
  workers: 6
eval:
  episodes: 25
  max_steps: 25
  workers: 8
