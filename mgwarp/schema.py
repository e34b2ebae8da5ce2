"""The experiment's schema: every key of an experiment file, its default (the paper's and the official code's settings;
``configs/manigaussian.yaml`` spells every one out) and, beside it, the range or choices it must take. :mod:`mgwarp.config`
loads YAML onto these dataclasses and checks them with :func:`rules`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from mgwarp.rig import FRONT

# RLBench tasks of the paper (supplementary table); the Newton versions live in mgwarp.tasks.
PAPER_TASKS = [
    "close_jar",
    "open_drawer",
    "sweep_to_dustpan",
    "meat_off_grill",
    "turn_tap",
    "slide_block",
    "put_in_drawer",
    "drag_stick",
    "push_buttons",
    "stack_blocks",
]

INF = float("inf")


def setting(
    default: Any = dataclasses.MISSING,
    *,
    factory=None,
    ge=None,
    gt=None,
    le=None,
    lt=None,
    length: int | None = None,
    choices: list | None = None,
    expect: str | None = None,
) -> Any:
    """A schema field with its rule beside it: a numeric range (``ge``/``gt`` and ``le``/``lt``; lists are checked element-wise),
    a list ``length``, ``choices``, and ``expect``, the wording of the expected value where a bare range says too little."""
    meta: dict[str, Any] = {}
    if ge is not None or gt is not None:
        lo, lo_in = (ge, True) if ge is not None else (gt, False)
        hi, hi_in = (le, True) if le is not None else ((lt, False) if lt is not None else (INF, False))
        meta["range"] = (lo, hi, lo_in, hi_in)
    if length is not None:
        meta["length"] = length
    if choices is not None:
        meta["choices"] = list(choices)
    if expect is not None:
        meta["expect"] = expect
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class DataConfig:
    root: str = "data"  # demos live in <root>/<split>/<task>/episode_XXXX.h5
    train_episodes: int = setting(20, ge=1)  # demos per task for training
    val_episodes: int = setting(
        2, ge=0, expect="0 (no validation) or a positive integer"
    )  # per task, the train split's next demos after train_episodes: validation only, never trained on
    image_size: int = setting(128, ge=8, le=4096)  # every camera renders image_size x image_size
    input_cameras: list[str] = field(default_factory=lambda: [FRONT])
    supervision_views: int = setting(20, ge=0, le=1000)  # cameras on the arc around the workspace (never the front camera)
    # scene box, metres: the voxel grid's, and the box the expert planner keeps targets in (demo generation, eval and replay
    # pass it to TaskEnv; its default, tasks/sim/scene.py SCENE_BOUNDS, is this same box, the one the table covers)
    bounds: list[float] = setting(factory=lambda: [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6], length=6)
    sample_every: int = setting(10, ge=1)  # start a training sample at every 10th frame (official demo augmentation)
    # train split: consecutive demos in groups of this many that share one scene (one seed) under different variations,
    # so the instruction, not the scene, tells them apart (at most each task's variation count); 1: a scene per demo
    instructions_per_scene: int = setting(1, ge=1, le=1024)
    # the share of each batch each task gets, in `tasks` order (normalised); [] (the official sampling): uniform over tasks
    task_weights: list[float] = field(default_factory=list)
    seed: int = setting(0, ge=0, le=2**31 - 1)
    workers: int = setting(1, ge=1, le=1024)  # processes for demo generation
    batch_worlds: int = setting(
        0, ge=0, expect="0 (no batched worlds) or a positive number of worlds"
    )  # missing demos made by train/eval: 0 CPU processes; K > 0 waves of K mujoco_warp worlds on `device`


@dataclass
class ModelConfig:
    voxel_size: int = setting(100, ge=1, le=1024)  # D of the D^3 grid
    encoder_channels: list[int] = setting(factory=lambda: [8, 16, 32, 64], ge=1, le=65536)
    feature_dim: int = setting(128, ge=1, le=65536)  # representation volume channels
    language_encoder: str = "all-minilm-l6-v2"
    language_tokens: int = setting(77, ge=1, le=4096)
    # "" (the paper's way): the live encoder. A file (bench/language_features.py writes it): the encoder's precomputed
    # features of the demos' instructions, checked against the encoder and token count, so training loads no text model
    language_features: str = ""
    semantic_teacher: str = "mobilenet_v2"
    patch_size: int = setting(5, ge=1, le=1024)  # voxel patches per PerceiverIO token
    num_latents: int = setting(2048, ge=1)
    latent_dim: int = setting(512, ge=1)
    self_attention_layers: int = setting(6, ge=0, le=1024)
    attention_heads: int = setting(8, ge=1, le=1024)
    dropout: float = setting(0.1, ge=0.0, lt=1.0)
    rotation_resolution: float = setting(5.0, gt=0.0, le=360.0)  # degrees per Euler bin (72 bins per axis)
    # not in the paper: a head that places the translation inside its voxel (decoded target = centre + offset), so a coarse
    # grid does not move every target by up to half a voxel; false is PerAct's and ManiGaussian's voxel-centre decoding
    translation_offset: bool = False
    # not in the paper: the instruction's mean token feature, projected to C, is added to the proprioception that is tiled
    # onto every voxel token, so each token (and the translation decoder's queries) carries the instruction directly; without
    # it the instruction reaches the policy only through the latents' cross-attention over 77 language + g^3 voxel tokens
    # (30-minute CPU runs ignored the instruction with and without this: docs/results.md); false is PerAct's and
    # ManiGaussian's input
    language_tiling: bool = False
    # not in the paper: FiLM of the final volume (the translation heatmap's input) by the instruction's mean token feature,
    # a per-channel scale and shift, so the instruction can select which of the scene's candidates the heatmap marks
    language_film: bool = False
    sh_degree: int = setting(1, ge=0, le=3)
    semantic_channels: int = setting(3, ge=1, le=65536)
    regressor_width: int = setting(512, ge=1)
    regressor_blocks: int = setting(5, ge=1, le=1024)
    max_scale: float = setting(0.05, gt=0.0)  # metres


@dataclass
class LossConfig:
    geo: float = setting(0.01, ge=0.0)  # lambda_geo: current-scene RGB consistency
    sem: float = setting(0.0001, ge=0.0)  # lambda_sem: semantic feature consistency
    dyna: float = setting(0.001, ge=0.0)  # lambda_dyna: future-scene consistency


@dataclass
class OptimConfig:
    name: str = setting("lamb", choices=["lamb", "adam"])
    lr: float = setting(5e-4, gt=0.0)
    weight_decay: float = setting(1e-6, ge=0.0)
    betas: list[float] = setting(factory=lambda: [0.9, 0.999], ge=0.0, lt=1.0, length=2)
    eps: float = setting(1e-6, gt=0.0)
    schedule: str = setting("cosine", choices=["cosine", "constant"])  # cosine | constant
    warmup_steps: int = setting(3000, ge=0)


@dataclass
class AugmentConfig:
    enabled: bool = True
    translation: float = setting(0.125, ge=0.0, le=1.0)  # fraction of the bounds' extent, per axis
    yaw: float = setting(45.0, ge=0.0, le=180.0)  # degrees, +-
    yaw_step: float = setting(5.0, gt=0.0, le=360.0)  # degrees
    tries: int = setting(10, ge=1, le=10000)  # resample until the action stays inside the bounds


@dataclass
class TrainConfig:
    seed: int = setting(
        0, ge=0, le=2**31 - 1
    )  # initialisation, sample order and augmentation (demos use data.seed); mg ablate --seeds sets it
    steps: int = setting(100000, ge=1)
    max_minutes: float = setting(
        0.0, ge=0.0, expect="0 (no time budget) or a positive number of minutes"
    )  # wall-clock budget of this process's training (0: none); the LR schedule's horizon follows it
    batch_size: int = setting(2, ge=1)
    dyna_warmup: int = setting(3000, ge=0)  # deformation predictor frozen (L_dyna off) for these iterations
    checkpoint_every: int = setting(10000, ge=1)
    keep_checkpoints: int = setting(3, ge=1)
    log_every: int = setting(100, ge=1)
    val_every: int = setting(
        1000, ge=0, expect="0 (no validation) or a positive integer"
    )  # validation pass (data.val_episodes' keyframes) every N steps and at the end; 0: none
    preview_every: int = setting(1000, ge=1)
    workers: int = setting(2, ge=0, le=1024)  # dataloader workers
    threads: int = setting(
        1, ge=1, le=1024
    )  # torch's CPU threads in the training process: set by the trainer, not the environment, because the
    # reductions (and so a run's numbers) depend on it; two processes on a shared 2-core machine ran 2.5x faster at one each
    precision: str = setting(
        "fp32", choices=["fp32", "tf32", "bf16"]
    )  # fp32 | tf32 (fp32 with TF32 matmuls, CUDA) | bf16 (autocast, CUDA only)
    compile: bool = False  # torch.compile the 3D encoder and the PerceiverIO policy (compiled at the first step)
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass
class EvalConfig:
    episodes: int = setting(
        25, ge=1
    )  # the test split's episodes per task (mg generate-demos --split test builds them), each evaluated
    max_steps: int = setting(25, ge=2)
    seed: int = setting(0, ge=0, le=2**31 - 1)
    workers: int = setting(1, ge=1, le=1024)
    video: bool = False
    batch_worlds: int = setting(
        0, ge=0, expect="0 (no batched worlds) or a positive number of worlds"
    )  # 0: episodes one by one (CPU MuJoCo); K > 0: waves of K mujoco_warp worlds on the policy's device


@dataclass
class RenderConfig:
    near: float = setting(0.1, gt=0.0)
    far: float = setting(4.0, gt=0.0)
    background: list[float] = setting(factory=lambda: [0.0, 0.0, 0.0], ge=0.0, le=1.0, length=3)


@dataclass
class Experiment:
    name: str = "manigaussian"
    run_root: str = "runs"
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    tasks: list[str] = field(default_factory=lambda: list(PAPER_TASKS))
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


def _leaves(obj: Any, prefix: str = "") -> Iterator[tuple[str, dataclasses.Field]]:
    """(dotted key, its field) of every leaf key under ``obj``, in the schema's order."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            yield from _leaves(v, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f


def rules(obj: Any = None) -> Iterator[tuple[str, dict]]:
    """(dotted key, its rule) of every leaf key that has one, in the schema's order."""
    for key, f in _leaves(Experiment() if obj is None else obj):
        if f.metadata:
            yield key, dict(f.metadata)


def all_keys(obj: Any = None) -> list[str]:
    """Every dotted leaf key of the schema."""
    return [key for key, _ in _leaves(Experiment() if obj is None else obj)]


def validation_enabled(exp: Experiment) -> bool:
    """Whether training runs validation passes: ``train.val_every`` > 0 and ``data.val_episodes`` > 0."""
    return exp.train.val_every > 0 and exp.data.val_episodes > 0


def train_split_episodes(exp: Experiment) -> int:
    """Episodes per task the train split must hold: the training demos, then the validation demos (when validating)."""
    return exp.data.train_episodes + (exp.data.val_episodes if validation_enabled(exp) else 0)


__all__ = [
    "all_keys",
    "AugmentConfig",
    "DataConfig",
    "EvalConfig",
    "Experiment",
    "INF",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "PAPER_TASKS",
    "RenderConfig",
    "rules",
    "setting",
    "train_split_episodes",
    "TrainConfig",
    "validation_enabled",
]
