# ManiGaussian (ECCV 2024) as in the paper (where the official code differs, e.g. its constant learning rate, the paper's
# value is kept: docs/fidelity.md). Every key of the schema is spelled out here.
name: manigaussian
run_root: runs
device: auto
tasks: [close_jar, open_drawer, sweep_to_dustpan, meat_off_grill, turn_tap, slide_block, put_in_drawer, drag_stick, push_buttons, stack_blocks]
data:
  root: data
  train_episodes: 20          # demos per task
  val_episodes: 2             # per task, the train split's next 2 demos: validation only (not in the paper; never trained on)
  image_size: 128            # 16,384 Gaussians: one per front pixel
  input_cameras: [front]      # single front RGB-D view
  supervision_views: 20       # GNFactor's 20 extra cameras
  bounds: [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6]
  sample_every: 10
  instructions_per_scene: 1   # train demos of one scene under this many instructions (not in the paper: 1, a scene each)
  task_weights: []            # each task's share of a batch, in tasks order (not in the paper: [], uniform over tasks)
  seed: 0
  workers: 1
  batch_worlds: 0             # demos made by train/eval: 0 CPU processes; K > 0 batches of K mujoco_warp worlds on `device`
model:
  voxel_size: 100
  encoder_channels: [8, 16, 32, 64]
  feature_dim: 128
  language_encoder: all-minilm-l6-v2   # CLIP in the official code (weights not available offline)
  language_tokens: 77
  language_features: ""               # not in the paper: precomputed features of the instructions (bench/language_features.py)
  semantic_teacher: mobilenet_v2       # Stable Diffusion in the official code (weights not available offline)
  patch_size: 5
  num_latents: 2048
  latent_dim: 512
  self_attention_layers: 6
  attention_heads: 8
  dropout: 0.1
  rotation_resolution: 5.0
  sh_degree: 1
  semantic_channels: 3
  regressor_width: 512
  regressor_blocks: 5
  max_scale: 0.05
  translation_offset: false  # not in the paper: a sub-voxel offset head (decoded target = voxel centre + offset)
  language_tiling: false     # not in the paper: the instruction's mean token feature tiled onto every voxel token
  language_film: false       # not in the paper: FiLM of the final volume by the instruction's mean token feature
loss:
  geo: 0.01
  sem: 0.0001
  dyna: 0.001
optim:
  name: lamb
  lr: 5.0e-4
  weight_decay: 1.0e-6
  betas: [0.9, 0.999]
  eps: 1.0e-6
  schedule: cosine
  warmup_steps: 3000
train:
  seed: 0
  steps: 100000
  max_minutes: 0              # wall-clock budget of the training (0: none); with one, the LR schedule ends when it does
  batch_size: 2
  dyna_warmup: 3000
  checkpoint_every: 10000
  keep_checkpoints: 3
  log_every: 100
  val_every: 1000             # validation pass on data.val_episodes' keyframes (and at the end); picks the `best` checkpoint
  preview_every: 1000
  workers: 2
  threads: 1                  # torch's CPU threads (set by the trainer: a run's numbers depend on it)
  precision: fp32  # fp32 | tf32 | bf16 (CUDA)
  compile: false  # torch.compile the encoder and policy (fuses the 100^3 elementwise ops; compiled at the first step)
  augment:
    enabled: true
    translation: 0.125
    yaw: 45.0
    yaw_step: 5.0
    tries: 10
eval:
  episodes: 25                # stored test episodes per task (the test split), each evaluated
  max_steps: 25
  seed: 0
  workers: 1
  video: false
  batch_worlds: 0             # 0: episodes one by one on CPU MuJoCo; K > 0: waves of K mujoco_warp worlds on the policy's device
render:
  near: 0.1
  far: 4.0
  background: [0.0, 0.0, 0.0]
