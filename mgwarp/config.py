"""Typed experiment files: one YAML drives every stage (generate-demos, train, eval, ablate, render).

``load_experiment(path, overrides)`` reads a YAML file (or a shipped config by name: ``quick``, ``manigaussian``) on top of the
dataclass defaults below, applies dotted command-line overrides (``optim.lr=1e-4``, ``tasks=[open_drawer,slide_block]``, each
value parsed with ``yaml.safe_load``) and validates every key and type. Errors are :class:`ConfigError` naming the dotted key,
what was seen, what was expected and where it came from (file:line, or "command line").

The defaults are the paper's and the official code's settings; ``configs/manigaussian.yaml`` spells every one of them out.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from mgwarp.rig import FRONT, INPUT_CAMERAS

import yaml

from mgwarp.device import DEVICE_NAMES, is_device_name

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
    image_size: int = 128  # every camera renders image_size x image_size
    input_cameras: list[str] = field(default_factory=lambda: [FRONT])
    supervision_views: int = 20  # cameras on the arc around the workspace (never the front camera)
    # scene box, metres: the voxel grid's, and the box the expert planner keeps targets in (demo generation, eval and replay
    # pass it to TaskEnv; its default, tasks/sim/scene.py SCENE_BOUNDS, is this same box, the one the table covers)
    bounds: list[float] = field(default_factory=lambda: [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6])
    sample_every: int = 10  # start a training sample at every 10th frame (official demo augmentation)
    # train split: consecutive demos in groups of this many that share one scene (one seed) under different variations,
    # so the instruction, not the scene, tells them apart (at most each task's variation count); 1: a scene per demo
    instructions_per_scene: int = 1
    # the share of each batch each task gets, in `tasks` order (normalised); [] (the official sampling): uniform over tasks
    task_weights: list[float] = field(default_factory=list)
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
    # "" (the paper's way): the live encoder. A file (bench/language_features.py writes it): the encoder's precomputed
    # features of the demos' instructions, checked against the encoder and token count, so training loads no text model
    language_features: str = ""
    semantic_teacher: str = "mobilenet_v2"
    patch_size: int = 5  # voxel patches per PerceiverIO token
    num_latents: int = 2048
    latent_dim: int = 512
    self_attention_layers: int = 6
    attention_heads: int = 8
    dropout: float = 0.1
    rotation_resolution: float = 5.0  # degrees per Euler bin (72 bins per axis)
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
    max_minutes: float = 0.0  # wall-clock budget of this process's training (0: none); the LR schedule's horizon follows it
    batch_size: int = 2
    dyna_warmup: int = 3000  # deformation predictor frozen (L_dyna off) for these iterations
    checkpoint_every: int = 10000
    keep_checkpoints: int = 3
    log_every: int = 100
    val_every: int = 1000  # validation pass (data.val_episodes' keyframes) every N steps and at the end; 0: none
    preview_every: int = 1000
    workers: int = 2  # dataloader workers
    threads: int = 1  # torch's CPU threads in the training process: set by the trainer, not the environment, because the
    # reductions (and so a run's numbers) depend on it; two processes on a shared 2-core machine ran 2.5x faster at one each
    precision: str = "fp32"  # fp32 | tf32 (fp32 with TF32 matmuls, CUDA) | bf16 (autocast, CUDA only)
    compile: bool = False  # torch.compile the 3D encoder and the PerceiverIO policy (compiled at the first step)
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass
class EvalConfig:
    episodes: int = 25  # the test split's episodes per task (mg generate-demos --split test builds them), each evaluated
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


# Semantic checks beyond types. Every leaf key of the schema has one (tests/test_config.py walks them all).
_CHOICES = {"optim.name": ["lamb", "adam"], "optim.schedule": ["cosine", "constant"], "train.precision": ["fp32", "tf32", "bf16"]}

INF = float("inf")
# Numeric ranges: dotted key -> (low, high, low inclusive, high inclusive). Lists are checked element-wise.
_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "data.train_episodes": (1, INF, True, False),
    "data.val_episodes": (0, INF, True, False),
    "data.image_size": (8, 4096, True, True),
    "data.supervision_views": (0, 1000, True, True),  # 0: no supervision views (only with the render losses off, below)
    "data.sample_every": (1, INF, True, False),
    "data.instructions_per_scene": (1, 1024, True, True),
    "data.seed": (0, 2**31 - 1, True, True),
    "data.workers": (1, 1024, True, True),
    "data.batch_worlds": (0, INF, True, False),
    "model.voxel_size": (1, 1024, True, True),
    "model.encoder_channels": (1, 65536, True, True),
    "model.feature_dim": (1, 65536, True, True),
    "model.language_tokens": (1, 4096, True, True),
    "model.patch_size": (1, 1024, True, True),
    "model.num_latents": (1, INF, True, False),
    "model.latent_dim": (1, INF, True, False),
    "model.self_attention_layers": (0, 1024, True, True),
    "model.attention_heads": (1, 1024, True, True),
    "model.dropout": (0.0, 1.0, True, False),
    "model.rotation_resolution": (0.0, 360.0, False, True),
    "model.sh_degree": (0, 3, True, True),
    "model.semantic_channels": (1, 65536, True, True),
    "model.regressor_width": (1, INF, True, False),
    "model.regressor_blocks": (1, 1024, True, True),
    "model.max_scale": (0.0, INF, False, False),
    "loss.geo": (0.0, INF, True, False),
    "loss.sem": (0.0, INF, True, False),
    "loss.dyna": (0.0, INF, True, False),
    "optim.lr": (0.0, INF, False, False),
    "optim.weight_decay": (0.0, INF, True, False),
    "optim.betas": (0.0, 1.0, True, False),
    "optim.eps": (0.0, INF, False, False),
    "optim.warmup_steps": (0, INF, True, False),
    "train.augment.translation": (0.0, 1.0, True, True),
    "train.augment.yaw": (0.0, 180.0, True, True),
    "train.augment.yaw_step": (0.0, 360.0, False, True),
    "train.augment.tries": (1, 10000, True, True),
    "train.seed": (0, 2**31 - 1, True, True),
    "train.steps": (1, INF, True, False),
    "train.max_minutes": (0.0, INF, True, False),
    "train.batch_size": (1, INF, True, False),
    "train.dyna_warmup": (0, INF, True, False),
    "train.checkpoint_every": (1, INF, True, False),
    "train.keep_checkpoints": (1, INF, True, False),
    "train.log_every": (1, INF, True, False),
    "train.preview_every": (1, INF, True, False),
    "train.val_every": (0, INF, True, False),
    "train.workers": (0, 1024, True, True),
    "train.threads": (1, 1024, True, True),
    "eval.episodes": (1, INF, True, False),
    "eval.max_steps": (2, INF, True, False),  # it also scales the proprioception's time channel, which needs two ends
    "eval.seed": (0, 2**31 - 1, True, True),
    "eval.workers": (1, 1024, True, True),
    "eval.batch_worlds": (0, INF, True, False),
    "render.near": (0.0, INF, False, False),
    "render.far": (0.0, INF, False, False),
    "render.background": (0.0, 1.0, True, True),
}
# Wording of the expected value where a bare range says too little.
_EXPECT = {k: "0 (no batched worlds) or a positive number of worlds" for k in ("data.batch_worlds", "eval.batch_worlds")}
_EXPECT.update({k: "0 (no validation) or a positive integer" for k in ("data.val_episodes", "train.val_every")})
_EXPECT["train.max_minutes"] = "0 (no time budget) or a positive number of minutes"
_LENGTHS = {"data.bounds": 6, "optim.betas": 2, "render.background": 3}


# Keys that are gone, and where their fact lives now.
_MOVED = {"data.test_episodes": "the test split's size is eval.episodes now (one key: mg eval runs every stored test episode)"}


def _range_text(lo, hi, lo_in, hi_in) -> str:
    if hi == INF:
        return f"{'>=' if lo_in else '>'} {lo:g}"
    return f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"


def _get(exp, key: str):
    obj = exp
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


# ----------------------------------------------------------------------------------------------------------- loading


def _yaml_error(e: yaml.YAMLError, source: str, what: str) -> ConfigError:
    """One line: source:line:column, what was wrong (PyYAML's own message spans several lines)."""
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    at = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark is not None else source
    problem = " ".join(str(x) for x in (getattr(e, "context", None), getattr(e, "problem", None)) if x) or str(e).splitlines()[0]
    return ConfigError(f"{at}: {what}: {' '.join(problem.split())}")


def _yaml_with_lines(text: str, source: str) -> tuple[Any, dict[str, str]]:
    """Parse YAML safely and record 'file:line' for every dotted key path."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as e:
        raise _yaml_error(e, source, "invalid YAML") from None
    where: dict[str, str] = {}

    def walk(n, path):
        if isinstance(n, yaml.MappingNode):
            for k, v in n.value:
                key = f"{path}.{k.value}" if path else str(k.value)
                where[key] = f"{source}:{k.start_mark.line + 1}"
                walk(v, key)

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:  # e.g. a !!python/object tag: safe_load refuses to build arbitrary objects
        raise _yaml_error(e, source, "refused YAML (only plain mappings, lists, numbers and strings are allowed)") from None
    if node is None:
        raise ConfigError(
            f"{source}: the experiment file is empty; expected a mapping of keys (configs/manigaussian.yaml lists "
            "every key; an empty file would silently mean the full paper setup)"
        )
    if not isinstance(node, yaml.MappingNode):
        raise ConfigError(
            f"{source}:{node.start_mark.line + 1}: expected a mapping of keys at the top level, got a "
            f"{'list' if isinstance(node, yaml.SequenceNode) else 'single value'}"
        )
    walk(node, "")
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
        raise ConfigError(
            f"{prefix or 'experiment'}: expected a mapping of keys, got {data!r} at {where.get(prefix, default_where)}"
        )
    hints = typing.get_type_hints(type(obj))
    names = [f.name for f in dataclasses.fields(obj)]
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        loc = where.get(key, default_where)
        if k not in names:
            if key in _MOVED:
                raise ConfigError(f"unknown key '{key}' at {loc}: {_MOVED[key]}")
            close = difflib.get_close_matches(str(k), names, n=1)
            hint = (
                f"; did you mean '{(prefix + '.') if prefix else ''}{close[0]}'?"
                if close
                else f"; valid keys: {', '.join(names)}"
            )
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


def validate(exp: Experiment, where: dict[str, str] | None = None) -> None:
    """Every key's range and the checks across keys that types alone cannot express; ConfigError names the dotted key,
    the value, the allowed range and (``where``: dotted key -> 'file:line' or 'command line') where it was set."""
    where = where or {}

    def bad(key: str, expected: str, got) -> ConfigError:
        loc = where.get(key) or where.get(key.split("[")[0])
        return ConfigError(f"{key}: expected {expected}, got {got!r}" + (f" at {loc}" if loc else ""))

    for key, (lo, hi, lo_in, hi_in) in _RANGES.items():
        v = _get(exp, key)
        for i, x in enumerate(v if isinstance(v, list) else [v]):
            ok = math.isfinite(x) and (x >= lo if lo_in else x > lo) and (x <= hi if hi_in else x < hi)
            if not ok:
                k = f"{key}[{i}]" if isinstance(v, list) else key
                rng = _range_text(lo, hi, lo_in, hi_in)
                kind = "a number" if isinstance(x, float) else "an integer"
                raise bad(k, _EXPECT.get(key) or f"{kind}{'' if hi == INF else ' in'} {rng}", x)
    for key, n in _LENGTHS.items():
        if len(_get(exp, key)) != n:
            raise bad(key, f"a list of {n} numbers", _get(exp, key))
    for key, choices in _CHOICES.items():
        v = _get(exp, key)
        if v not in choices:
            raise bad(key, f"one of {choices}", v)
    for key in ("name", "run_root", "data.root"):
        v = _get(exp, key)
        if not v.strip():
            raise bad(key, "a non-empty " + ("name" if key == "name" else "path"), v)
    if "/" in exp.name or "\\" in exp.name or exp.name in (".", ".."):
        raise bad("name", "a plain name (it becomes the directory run_root/name)", exp.name)
    if not is_device_name(exp.device):
        raise bad("device", DEVICE_NAMES, exp.device)
    known = PAPER_TASKS
    if not exp.tasks:
        raise bad("tasks", "at least one task", exp.tasks)
    for t in exp.tasks:
        if t not in known:
            close = difflib.get_close_matches(t, known, n=1)
            raise ConfigError(
                f"tasks: unknown task {t!r}" + (f"; did you mean {close[0]!r}?" if close else f"; known: {', '.join(known)}")
            )
    if len(set(exp.tasks)) != len(exp.tasks):
        raise bad("tasks", "each task once", exp.tasks)
    for i, c in enumerate(exp.data.input_cameras):
        if c not in INPUT_CAMERAS:
            raise bad(f"data.input_cameras[{i}]", f"one of {list(INPUT_CAMERAS)}", c)
    b = exp.data.bounds
    if not all(math.isfinite(x) for x in b) or not all(b[i] < b[i + 3] for i in range(3)):
        raise bad("data.bounds", "[xmin, ymin, zmin, xmax, ymax, zmax], finite, with min < max", b)
    if not exp.model.encoder_channels:
        raise bad("model.encoder_channels", "at least one stage's channels", exp.model.encoder_channels)
    if exp.model.voxel_size % exp.model.patch_size or exp.model.patch_size % 2 == 0:  # odd: the decoder's p^3 'same' convs
        raise bad("model.patch_size", f"an odd divisor of model.voxel_size={exp.model.voxel_size}", exp.model.patch_size)
    bins = 360.0 / exp.model.rotation_resolution
    if abs(bins - round(bins)) > 1e-9:
        raise bad("model.rotation_resolution", "a divisor of 360 degrees", exp.model.rotation_resolution)
    lang = exp.model.language_encoder
    if not (lang == "all-minilm-l6-v2" or (lang.startswith("hf:") and len(lang) > 3)):
        raise bad("model.language_encoder", "'all-minilm-l6-v2' or 'hf:<directory of a saved text model>'", lang)
    feats = exp.model.language_features
    if feats and not Path(feats).expanduser().is_file():
        raise bad(
            "model.language_features",
            "'' (the live encoder) or an existing file of precomputed features (bench/language_features.py writes one)",
            feats,
        )
    teacher = exp.model.semantic_teacher
    if not (teacher == "mobilenet_v2" or any(teacher.startswith(p) and len(teacher) > len(p) for p in ("mobilenet_v2:", "hf:"))):
        raise bad("model.semantic_teacher", "'mobilenet_v2', 'mobilenet_v2:<state-dict file>' or 'hf:<directory>'", teacher)
    w = exp.data.task_weights
    if w and (len(w) != len(exp.tasks) or not all(math.isfinite(x) and x > 0 for x in w)):
        raise bad("data.task_weights", f"[] or one positive weight per task ({len(exp.tasks)}: {', '.join(exp.tasks)})", w)
    g = exp.data.instructions_per_scene
    if g > 1 and validation_enabled(exp) and exp.data.train_episodes % g:
        raise bad(
            "data.train_episodes",
            f"a multiple of data.instructions_per_scene={g} while validation is on (the "
            "validation demos must not share a training demo's scene)",
            exp.data.train_episodes,
        )
    if exp.data.supervision_views == 0 and (exp.loss.geo > 0 or exp.loss.sem > 0 or exp.loss.dyna > 0):
        raise bad("data.supervision_views", ">= 1 while loss.geo, loss.sem or loss.dyna is on (they render those views)", 0)
    if exp.render.far <= exp.render.near:
        raise bad("render.far", f"a distance > render.near={exp.render.near:g}", exp.render.far)


def load_experiment(path: str | Path | None = None, overrides: list[str] | None = None) -> Experiment:
    """Defaults <- YAML file (path or shipped name) <- dotted overrides; validated (types and every range) before returning."""
    exp = Experiment()
    where: dict[str, str] = {}
    if path is not None:
        p, source = _resolve_path(path)
        try:
            text = p.read_bytes().decode("utf-8")
        except UnicodeDecodeError as e:
            raise ConfigError(f"{source}: expected a UTF-8 YAML text file, got undecodable bytes at offset {e.start}") from None
        data, where = _yaml_with_lines(text, source)
        _apply(exp, data, "", where, source)
    for text in overrides or []:
        key, value = _parse_override(text)
        _apply(exp, _nest(key, value), "", {}, f"command line ('{text}')")
        where[key] = f"command line ('{text}')"
    validate(exp, where)
    return exp


def validation_enabled(exp: Experiment) -> bool:
    """Whether training runs validation passes: ``train.val_every`` > 0 and ``data.val_episodes`` > 0."""
    return exp.train.val_every > 0 and exp.data.val_episodes > 0


def train_split_episodes(exp: Experiment) -> int:
    """Episodes per task the train split must hold: the training demos, then the validation demos (when validating)."""
    return exp.data.train_episodes + (exp.data.val_episodes if validation_enabled(exp) else 0)


def absolute_paths(exp: Experiment) -> Experiment:
    """A copy with data.root, run_root and model.language_features (when set) made absolute (against the current
    directory): what a run's config.yaml stores, so the run is evaluated and resumed from anywhere."""
    out = copy.deepcopy(exp)
    out.data.root = str(Path(exp.data.root).expanduser().absolute())
    out.run_root = str(Path(exp.run_root).expanduser().absolute())
    if exp.model.language_features:
        out.model.language_features = str(Path(exp.model.language_features).expanduser().absolute())
    return out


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


__all__ = [
    "absolute_paths",
    "all_keys",
    "AugmentConfig",
    "ConfigError",
    "DataConfig",
    "dump_yaml",
    "EvalConfig",
    "Experiment",
    "INF",
    "load_experiment",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "PAPER_TASKS",
    "RenderConfig",
    "to_dict",
    "train_split_episodes",
    "TrainConfig",
    "validate",
    "validation_enabled",
]
