"""Typed experiment files: one YAML drives every stage (generate-demos, train, eval, ablate, render).

``load_experiment(path, overrides)`` reads a YAML file (or a shipped config by name: ``quick``, ``manigaussian``) on top of the
dataclass defaults below, applies dotted command-line overrides (``optim.lr=1e-4``, ``tasks=[open_drawer,slide_block]``, each
value parsed with ``yaml.safe_load``) and validates every key and type. Errors are :class:`ConfigError` naming the dotted key,
what was seen, what was expected and where it came from (file:line, or "command line").

The defaults are the paper's and the official code's settings; ``configs/manigaussian.yaml`` spells every one of them out.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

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


class ConfigError(ValueError):
    """A bad experiment file or override; the message names the key and where it came from."""


@dataclass
class DataConfig:
    root: str = "data"  # demos live in <root>/<split>/<task>/episode_XXXX.h5
    train_episodes: int = 20  # demos per task for training
    val_episodes: int = 2  # per task, the train split's next demos after train_episodes: validation only, never trained on
    test_episodes: int = 25  # stored test episodes per task for evaluation
    image_size: int = 128  # every camera renders image_size x image_size
    input_cameras: list[str] = field(default_factory=lambda: ["front"])
    supervision_views: int = 20  # cameras on the arc around the workspace (never the front camera)
    bounds: list[float] = field(default_factory=lambda: [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6])  # scene box, metres
    sample_every: int = 10  # start a training sample at every 10th frame (official demo augmentation)
    seed: int = 0
    workers: int = 1  # processes for demo generation
    batch_worlds: int = 0  # missing demos made by train/eval: 0 CPU processes; K > 0 waves of K mujoco_warp worlds on `device`


@dataclass
class ModelConfig:
    voxel_size: int = 100  # D of the D^3 grid
    encoder_channels: list[int] = field(default_factory=lambda: [8, 16, 32, 64])
    feature_dim: int = 128  # representation volume channels
    language_encoder: str = "all-minilm-l6-v2"
    language_tokens: int = 77
    semantic_teacher: str = "mobilenet_v2"
    patch_size: int = 5  # voxel patches per PerceiverIO token
    num_latents: int = 2048
    latent_dim: int = 512
    self_attention_layers: int = 6
    attention_heads: int = 8
    dropout: float = 0.1
    rotation_resolution: float = 5.0  # degrees per Euler bin (72 bins per axis)
    sh_degree: int = 1
    semantic_channels: int = 3
    regressor_width: int = 512
    regressor_blocks: int = 5
    max_scale: float = 0.05  # metres


@dataclass
class LossConfig:
    geo: float = 0.01  # lambda_geo: current-scene RGB consistency
    sem: float = 0.0001  # lambda_sem: semantic feature consistency
    dyna: float = 0.001  # lambda_dyna: future-scene consistency


@dataclass
class OptimConfig:
    name: str = "lamb"
    lr: float = 5e-4
    weight_decay: float = 1e-6
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    eps: float = 1e-6
    schedule: str = "cosine"  # cosine | constant
    warmup_steps: int = 3000


@dataclass
class AugmentConfig:
    enabled: bool = True
    translation: float = 0.125  # fraction of the bounds' extent, per axis
    yaw: float = 45.0  # degrees, +-
    yaw_step: float = 5.0  # degrees
    tries: int = 10  # resample until the action stays inside the bounds


@dataclass
class TrainConfig:
    seed: int = 0  # initialisation, sample order and augmentation (demos use data.seed); mg ablate --seeds sets it
    steps: int = 100000
    batch_size: int = 2
    dyna_warmup: int = 3000  # deformation predictor frozen (L_dyna off) for these iterations
    checkpoint_every: int = 10000
    keep_checkpoints: int = 3
    log_every: int = 100
    val_every: int = 1000  # validation pass (data.val_episodes' keyframes) every N steps and at the end; 0: none
    preview_every: int = 1000
    workers: int = 2  # dataloader workers
    precision: str = "fp32"  # fp32 | tf32 (fp32 with TF32 matmuls, CUDA) | bf16 (autocast, CUDA only)
    compile: bool = False  # torch.compile the 3D encoder and the PerceiverIO policy (compiled at the first step)
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass
class EvalConfig:
    episodes: int = 25
    max_steps: int = 25
    seed: int = 0
    workers: int = 1
    video: bool = False
    batch_worlds: int = 0  # 0: episodes one by one (CPU MuJoCo); K > 0: waves of K mujoco_warp worlds on the policy's device


@dataclass
class RenderConfig:
    near: float = 0.1
    far: float = 4.0
    background: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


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


# Semantic checks beyond types: (dotted key, predicate, what is expected).
_CHOICES = {
    "optim.name": ["lamb", "adam"],
    "optim.schedule": ["cosine", "constant"],
    "train.precision": ["fp32", "tf32", "bf16"],
}


# ----------------------------------------------------------------------------------------------------------- loading


def _yaml_with_lines(text: str, source: str) -> tuple[Any, dict[str, str]]:
    """Parse YAML safely and record 'file:line' for every dotted key path."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as e:
        raise ConfigError(f"{source}: invalid YAML: {e}") from None
    where: dict[str, str] = {}

    def walk(n, path):
        if isinstance(n, yaml.MappingNode):
            for k, v in n.value:
                key = f"{path}.{k.value}" if path else str(k.value)
                where[key] = f"{source}:{k.start_mark.line + 1}"
                walk(v, key)

    if node is not None:
        walk(node, "")
    data = yaml.safe_load(text)
    return data, where


def _resolve_path(path: str | Path) -> tuple[Path, str]:
    p = Path(path)
    if p.is_file():
        return p, str(p)
    if p.suffix == "" and "/" not in str(path):  # a shipped config by name
        shipped = resources.files("mgwarp.configs") / f"{path}.yaml"
        if shipped.is_file():
            return Path(str(shipped)), f"{path}.yaml"
    shipped_names = sorted(x.name[:-5] for x in resources.files("mgwarp.configs").iterdir() if x.name.endswith(".yaml"))
    raise ConfigError(f"experiment file not found: {path} (give a path to a YAML file, or one of: {', '.join(shipped_names)})")


def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is list:
        (arg,) = typing.get_args(tp)
        return f"list of {_type_name(arg)}"
    return getattr(tp, "__name__", str(tp))


def _coerce(value, tp, key: str, where: str):
    """Check value against the annotated type (int is accepted for float); return the value to store."""
    origin = typing.get_origin(tp)
    bad = ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__}) at {where}")
    if origin is list:
        (arg,) = typing.get_args(tp)
        if isinstance(value, (str, int, float)) and not isinstance(value, bool) and arg is str:
            value = [value]  # tasks=open_drawer means a one-task list
        if not isinstance(value, list):
            raise bad
        return [_coerce(v, arg, f"{key}[{i}]", where) for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 5e-4 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise bad from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad
        return value
    raise TypeError(f"unsupported config type {tp} for {key}")  # a schema bug, not a user error


def _apply(obj, data: dict, prefix: str, where: dict[str, str], default_where: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'experiment'}: expected a mapping of keys, got {data!r} at {where.get(prefix, default_where)}")
    hints = typing.get_type_hints(type(obj))
    names = [f.name for f in dataclasses.fields(obj)]
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        loc = where.get(key, default_where)
        if k not in names:
            close = difflib.get_close_matches(str(k), names, n=1)
            hint = f"; did you mean '{(prefix + '.') if prefix else ''}{close[0]}'?" if close else f"; valid keys: {', '.join(names)}"
            raise ConfigError(f"unknown key '{key}' at {loc}{hint}")
        tp = hints[k]
        current = getattr(obj, k)
        if dataclasses.is_dataclass(current):
            _apply(current, v, key, where, default_where)
        else:
            setattr(obj, k, _coerce(v, tp, key, loc))


def _parse_override(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise ConfigError(f"override '{text}': expected key=value, e.g. optim.lr=1e-4")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"override '{text}': empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"override '{text}': value is not valid YAML: {e}") from None
    return key, value


def _nest(key: str, value) -> dict:
    out: dict = {}
    cur = out
    parts = key.split(".")
    for p in parts[:-1]:
        cur[p] = {}
        cur = cur[p]
    cur[parts[-1]] = value
    return out


def validate(exp: Experiment) -> None:
    """Checks across keys and value ranges that types alone cannot express."""
    for key, choices in _CHOICES.items():
        sect, name = key.split(".")
        v = getattr(getattr(exp, sect), name)
        if v not in choices:
            raise ConfigError(f"{key}: expected one of {choices}, got {v!r}")
    known = PAPER_TASKS
    for t in exp.tasks:
        if t not in known:
            close = difflib.get_close_matches(t, known, n=1)
            raise ConfigError(f"tasks: unknown task {t!r}" + (f"; did you mean {close[0]!r}?" if close else f"; known: {', '.join(known)}"))
    b = exp.data.bounds
    if len(b) != 6 or not all(b[i] < b[i + 3] for i in range(3)):
        raise ConfigError(f"data.bounds: expected [xmin, ymin, zmin, xmax, ymax, zmax] with min < max, got {b}")
    for key, v in [
        ("model.voxel_size", exp.model.voxel_size),
        ("data.image_size", exp.data.image_size),
        ("train.steps", exp.train.steps),
        ("train.batch_size", exp.train.batch_size),
        ("eval.episodes", exp.eval.episodes),
    ]:
        if v < 1:
            raise ConfigError(f"{key}: expected an integer >= 1, got {v}")
    for key, v in [("data.val_episodes", exp.data.val_episodes), ("train.val_every", exp.train.val_every)]:
        if v < 0:
            raise ConfigError(f"{key}: expected an integer >= 0 (0: no validation), got {v}")
    for key, v in [("data.batch_worlds", exp.data.batch_worlds), ("eval.batch_worlds", exp.eval.batch_worlds)]:
        if v < 0:
            raise ConfigError(f"{key}: expected 0 (no batched worlds) or a positive number of worlds, got {v}")
    if exp.eval.max_steps < 2:  # it also scales the proprioception's time channel, which needs two ends
        raise ConfigError(f"eval.max_steps: expected an integer >= 2, got {exp.eval.max_steps}")
    if exp.model.voxel_size % exp.model.patch_size:
        raise ConfigError(f"model.patch_size: expected a divisor of model.voxel_size={exp.model.voxel_size}, got {exp.model.patch_size}")
    for key in ("geo", "sem", "dyna"):
        if getattr(exp.loss, key) < 0:
            raise ConfigError(f"loss.{key}: expected a weight >= 0, got {getattr(exp.loss, key)}")
    if not 0 <= exp.model.sh_degree <= 3:
        raise ConfigError(f"model.sh_degree: expected 0..3, got {exp.model.sh_degree}")


def load_experiment(path: str | Path | None = None, overrides: list[str] | None = None) -> Experiment:
    """Defaults <- YAML file (path or shipped name) <- dotted overrides; validated."""
    exp = Experiment()
    if path is not None:
        p, source = _resolve_path(path)
        data, where = _yaml_with_lines(p.read_text(), source)
        if data is not None:
            _apply(exp, data, "", where, source)
    for text in overrides or []:
        key, value = _parse_override(text)
        _apply(exp, _nest(key, value), "", {}, f"command line ('{text}')")
    validate(exp)
    return exp


def to_dict(exp: Experiment) -> dict:
    return dataclasses.asdict(exp)


def dump_yaml(exp: Experiment) -> str:
    return yaml.safe_dump(to_dict(exp), sort_keys=False)


def all_keys(obj=None, prefix: str = "") -> list[str]:
    """Every dotted leaf key of the schema."""
    obj = Experiment() if obj is None else obj
    out = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        key = f"{prefix}{f.name}"
        out += all_keys(v, key + ".") if dataclasses.is_dataclass(v) else [key]
    return out

