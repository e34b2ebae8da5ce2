"""Typed experiment files: one YAML drives every stage (generate-demos, train, eval, ablate, render).

``load_experiment(path, overrides)`` reads a YAML file (or a shipped config by name: ``quick``, ``manigaussian``) on top of the
schema's defaults (:mod:`mgwarp.schema`, each key's range beside its field), applies dotted command-line overrides
(``optim.lr=1e-4``, ``tasks=[open_drawer,slide_block]``, each value parsed with ``yaml.safe_load``) and validates every key
and type. Errors are :class:`ConfigError` naming the dotted key,
what was seen, what was expected and where it came from (file:line, or "command line").
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import typing
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from mgwarp.device import DEVICE_NAMES, is_device_name
from mgwarp.rig import INPUT_CAMERAS
from mgwarp.schema import INF, PAPER_TASKS, Experiment, rules, validation_enabled


class ConfigError(ValueError):
    """A bad experiment file or override; the message names the key and where it came from."""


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

    checked = list(rules(exp))
    for key, rule in checked:
        if "range" not in rule:
            continue
        lo, hi, lo_in, hi_in = rule["range"]
        v = _get(exp, key)
        for i, x in enumerate(v if isinstance(v, list) else [v]):
            ok = math.isfinite(x) and (x >= lo if lo_in else x > lo) and (x <= hi if hi_in else x < hi)
            if not ok:
                k = f"{key}[{i}]" if isinstance(v, list) else key
                rng = _range_text(lo, hi, lo_in, hi_in)
                kind = "a number" if isinstance(x, float) else "an integer"
                raise bad(k, rule.get("expect") or f"{kind}{'' if hi == INF else ' in'} {rng}", x)
    for key, rule in checked:
        if "length" in rule and len(_get(exp, key)) != rule["length"]:
            raise bad(key, f"a list of {rule['length']} numbers", _get(exp, key))
    for key, rule in checked:
        if "choices" in rule and _get(exp, key) not in rule["choices"]:
            raise bad(key, f"one of {rule['choices']}", _get(exp, key))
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


__all__ = ["absolute_paths", "ConfigError", "dump_yaml", "load_experiment", "to_dict", "validate"]
