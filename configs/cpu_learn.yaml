# A policy that learns on 2 CPU cores (issue 16 §3): turn_tap, 40 demos as 20 scenes x both taps + 2 held out for
# validation, the quick.yaml sizes, a 30-minute wall-clock budget, and the settings that the measurements in docs/results.md
# ("A policy that learns on 2 CPU cores") found to learn fastest per CPU second. Keys not given here keep the paper's values
# (configs/manigaussian.yaml), so `mg train configs/manigaussian.yaml` is still the paper's method; everything here is a
# config-level switch. Measured (session 9, run T40): 3,114 steps in 30 min at load ~2, 40/40 training seeds, 9/10 test
# episodes. Two switches are not in the paper and made the difference: demos in scene groups (data.instructions_per_scene)
# and a FiLM of the final volume by the instruction (model.language_film). Without them the policy ignores the instruction
# (open_drawer, 7 demos: 6/7 training seeds, 1/10 test; docs/results.md, "Why the test episodes fail").
name: cpu_learn
device: cpu
tasks: [turn_tap]             # open_drawer with the same switches (30 demos): 20 % test (docs/results.md)
data:
  root: data/cpu_learn
  train_episodes: 40         # 364 samples, 20 scenes; 20 demos (10 scenes) gave 19/20 training seeds but 4/10 test
  val_episodes: 2            # episodes 40-41 (one scene, both taps): validation only, picks the `best` checkpoint
  instructions_per_scene: 2  # not in the paper: each scene recorded under both instructions, so only the instruction tells
                             # the two demos apart (with one instruction per scene the policy learned to ignore it)
  image_size: 64
  supervision_views: 4
model:
  voxel_size: 40             # 2.5 cm voxels; `mg replay` ceiling at 40^3: open_drawer 10/10 decoded (seeds 100-109)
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
  language_film: true        # not in the paper: a FiLM of the final volume by the instruction's mean feature; the plain
                             # policy's logits differed by 3e-4 between instructions (docs/results.md)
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
    enabled: false           # the paper's (±12.5 %, ±45°), 20 such demos: 1/10 test, 27 % batch action accuracy at
                             # 30 min (run TA); mild (±6 cm, ±20°) on open_drawer halved training-seed success (runs A/B)
eval:
  episodes: 10
  max_steps: 10
