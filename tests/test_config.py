"""Experiment files: defaults, shipped configs, overrides, and errors that name the key and where it came from."""

import dataclasses
import os
from pathlib import Path

import pytest
import yaml

from mgwarp.config import ConfigError, absolute_paths, dump_yaml, load_experiment
from mgwarp.schema import Experiment, all_keys
from mgwarp.runs import create_run_dir, open_run_dir


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_manigaussian_yaml_spells_every_key_with_paper_values():
    from importlib import resources

    text = (resources.files("mgwarp.configs") / "manigaussian.yaml").read_text()
    assert set(_flat(yaml.safe_load(text))) == set(all_keys())
    exp = load_experiment("manigaussian")
    assert exp == Experiment()
    # The paper's and the official code's settings.
    assert exp.data.bounds == [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6] and exp.model.voxel_size == 100
    assert exp.data.image_size**2 == 16384 and exp.data.supervision_views == 20 and exp.data.input_cameras == ["front"]
    assert (exp.loss.geo, exp.loss.sem, exp.loss.dyna) == (0.01, 0.0001, 0.001)
    assert (exp.optim.name, exp.optim.lr, exp.optim.weight_decay, exp.optim.schedule, exp.optim.warmup_steps) == (
        "lamb",
        5e-4,
        1e-6,
        "cosine",
        3000,
    )
    assert (exp.train.batch_size, exp.train.steps, exp.train.dyna_warmup) == (2, 100000, 3000)
    assert (exp.data.train_episodes, exp.eval.episodes, exp.eval.max_steps) == (20, 25, 25)
    assert (exp.model.sh_degree, exp.model.semantic_channels) == (1, 3)


def test_quick_config_is_smaller_and_valid():
    q = load_experiment("quick")
    assert q.model.voxel_size < 100 and q.train.steps < 1000 and q.data.image_size < 128


def test_cpu_learn_config_loads_by_name_and_keeps_a_held_out_demo():
    c = load_experiment("cpu_learn")
    assert c.tasks == ["turn_tap"]
    assert c.data.val_episodes >= 1 and c.train.val_every >= 1  # the `best` checkpoint is chosen on a demo never trained on
    # scene groups of both instructions, validation on whole groups (load-time check), the instruction FiLM on
    assert c.data.instructions_per_scene == 2 and c.model.language_film
    assert c.data.train_episodes % 2 == 0 and c.data.val_episodes % 2 == 0
    assert c.optim.name == "adam" and (c.loss.geo, c.loss.sem, c.loss.dyna) == (0.0, 0.0, 0.0)


def test_overrides_parse_with_yaml():
    exp = load_experiment(
        "quick", ["optim.lr=1e-4", "tasks=[open_drawer,slide_block]", "train.augment.enabled=false", "eval.video=true"]
    )
    assert exp.optim.lr == 1e-4 and exp.tasks == ["open_drawer", "slide_block"]
    assert exp.train.augment.enabled is False and exp.eval.video is True
    assert load_experiment(None, ["tasks=open_drawer"]).tasks == ["open_drawer"]


def test_unknown_key_names_path_and_closest(tmp_path):
    p = tmp_path / "exp.yaml"
    p.write_text("name: x\noptim:\n  lr: 0.1\n  wieght_decay: 0.0\n")
    with pytest.raises(ConfigError, match=r"unknown key 'optim.wieght_decay' at .*exp.yaml:4; did you mean 'optim.weight_decay'"):
        load_experiment(p)
    with pytest.raises(ConfigError, match=r"unknown key 'trian'.*command line.*did you mean 'train'"):
        load_experiment(None, ["trian.steps=3"])
    p.write_text("name: x\ndata:\n  test_episodes: 5\n")  # a key that is gone says where its fact lives now
    with pytest.raises(ConfigError, match=r"unknown key 'data.test_episodes' at .*exp.yaml:3: .* is eval.episodes now"):
        load_experiment(p)


def test_wrong_type_names_key_type_value_and_line(tmp_path):
    p = tmp_path / "exp.yaml"
    p.write_text("train:\n  steps: many\n")
    with pytest.raises(ConfigError, match=r"train.steps: expected int, got 'many' \(str\) at .*exp.yaml:2"):
        load_experiment(p)
    with pytest.raises(ConfigError, match=r"train.batch_size: expected int, got 2.5"):
        load_experiment(None, ["train.batch_size=2.5"])
    with pytest.raises(ConfigError, match=r"train.augment.enabled: expected bool"):
        load_experiment(None, ["train.augment.enabled=3"])
    with pytest.raises(ConfigError, match=r"data.bounds\[1\]: expected float"):
        load_experiment(None, ["data.bounds=[0,a,0,1,1,1]"])


def test_missing_file_invalid_yaml_and_values(tmp_path):
    with pytest.raises(ConfigError, match="experiment file not found: nope.yaml"):
        load_experiment("nope.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("train: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml:2:1: invalid YAML"):
        load_experiment(p)
    with pytest.raises(ConfigError, match="tasks: unknown task 'open_drawr'; did you mean 'open_drawer'"):
        load_experiment(None, ["tasks=[open_drawr]"])
    with pytest.raises(ConfigError, match="data.bounds"):
        load_experiment(None, ["data.bounds=[0,0,0,0,1,1]"])
    with pytest.raises(ConfigError, match="optim.schedule: expected one of"):
        load_experiment(None, ["optim.schedule=step"])
    with pytest.raises(ConfigError, match="override 'lr': expected key=value"):
        load_experiment(None, ["lr"])


def test_run_dir_records_config_and_never_overwrites(tmp_path):
    exp = load_experiment("quick", [f"run_root={tmp_path}"])
    a = create_run_dir(exp, ["mg", "train", "quick"])
    b = create_run_dir(exp, ["mg", "train", "quick"])
    assert a != b and a.parent == b.parent == tmp_path / "quick"
    saved = absolute_paths(exp)  # data.root and run_root are stored absolute: the run works from any directory
    assert saved.data.root == str(Path.cwd() / exp.data.root) and yaml.safe_load(
        (a / "config.yaml").read_text()
    ) == dataclasses.asdict(saved)
    assert (a / "command.txt").read_text().strip() == "mg train quick"
    assert (a / "git.txt").read_text().strip()
    assert open_run_dir(a) == a
    with pytest.raises(ConfigError, match="not a run directory"):
        open_run_dir(tmp_path)
    # The saved config loads back as an experiment file and reproduces the run's settings.
    assert load_experiment(a / "config.yaml") == saved
    assert dump_yaml(saved) == (a / "config.yaml").read_text()


# An out-of-range (or, for strings and booleans, invalid) value for every leaf key of the schema; a new key without a check
# fails test_every_key_out_of_range_exits_2_before_any_work until it gets one here.
BAD_VALUES = {
    "name": "a/b",
    "run_root": "' '",
    "device": "gpu",
    "tasks": "[]",
    "data.root": "''",
    "data.train_episodes": "-1",
    "data.image_size": "0",
    "data.input_cameras": "[front,top]",
    "data.supervision_views": "-1",
    "data.bounds": "[0,0,0,1,1]",
    "data.sample_every": "0",
    "data.instructions_per_scene": "0",
    "data.task_weights": "[1,-1]",
    "data.seed": "-1",
    "data.workers": "0",
    "data.batch_worlds": "-1",
    "data.val_episodes": "-1",
    "model.voxel_size": "0",
    "model.encoder_channels": "[8,0]",
    "model.feature_dim": "0",
    "model.language_encoder": "bert",
    "model.language_tokens": "0",
    "model.language_features": "/nonexistent/features.safetensors",
    "model.semantic_teacher": "dino",
    "model.patch_size": "0",
    "model.num_latents": "0",
    "model.latent_dim": "0",
    "model.self_attention_layers": "-1",
    "model.attention_heads": "0",
    "model.dropout": "1.0",
    "model.rotation_resolution": "7",
    "model.translation_offset": "sometimes",
    "model.language_tiling": "often",
    "model.language_film": "maybe",
    "model.sh_degree": "4",
    "model.semantic_channels": "0",
    "model.regressor_width": "0",
    "model.regressor_blocks": "0",
    "model.max_scale": "0",
    "loss.geo": "-0.1",
    "loss.sem": ".nan",
    "loss.dyna": "-1",
    "optim.name": "sgd",
    "optim.lr": "0",
    "optim.weight_decay": "-1",
    "optim.betas": "[0.9,1.0]",
    "optim.eps": "0",
    "optim.schedule": "step",
    "optim.warmup_steps": "-1",
    "train.seed": "-1",
    "train.steps": "0",
    "train.max_minutes": "-1",
    "train.batch_size": "0",
    "train.dyna_warmup": "-1",
    "train.checkpoint_every": "0",
    "train.keep_checkpoints": "0",
    "train.log_every": "0",
    "train.preview_every": "0",
    "train.val_every": "-2",
    "train.workers": "-1",
    "train.threads": "0",
    "train.precision": "fp8",
    "train.compile": "3",
    "train.augment.enabled": "maybe",
    "train.augment.translation": "1.5",
    "train.augment.yaw": "-1",
    "train.augment.yaw_step": "0",
    "train.augment.tries": "0",
    "eval.episodes": "0",
    "eval.max_steps": "1",
    "eval.seed": "-1",
    "eval.workers": "0",
    "eval.video": "2",
    "eval.batch_worlds": "-1",
    "render.near": "0",
    "render.far": ".inf",
    "render.background": "[0,0,2]",
}


def test_bad_values_cover_every_key():
    assert sorted(BAD_VALUES) == sorted(all_keys())


def test_every_key_out_of_range_exits_2_before_any_work(tmp_path, monkeypatch):
    """mg train with each bad value: exit 2, one line naming the key, the value and where it was set; no demo generated, no
    directory created (data.root and run_root point into an empty directory that must stay empty)."""
    from typer.testing import CliRunner

    from mgwarp.cli.app import app

    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    base = ["train", "quick", f"data.root={tmp_path}/data", f"run_root={tmp_path}/runs"]
    for key, value in BAD_VALUES.items():
        r = runner.invoke(app, base + [f"{key}={value}"])
        lines = r.stderr.strip().splitlines()
        assert r.exit_code == 2 and len(lines) == 1, (key, r.exit_code, r.stderr, r.exception)
        assert key.split("[")[0] in lines[0] or (key == "tasks" and "tasks" in lines[0]), (key, lines[0])
        assert "command line" in lines[0] or "expected" in lines[0], (key, lines[0])
        assert os.listdir(tmp_path) == [], (key, os.listdir(tmp_path))


def test_range_errors_name_value_range_and_line(tmp_path):
    p = tmp_path / "exp.yaml"
    p.write_text("data:\n  root: d\n  train_episodes: -1\n")
    with pytest.raises(ConfigError, match=r"^data.train_episodes: expected an integer >= 1, got -1 at .*exp.yaml:3$"):
        load_experiment(p)
    with pytest.raises(ConfigError, match=r"model.dropout: expected a number in \[0, 1\), got 1.5 at command line"):
        load_experiment(None, ["model.dropout=1.5"])
    with pytest.raises(
        ConfigError, match=r"data.task_weights: expected \[\] or one positive weight per task \(2: open_drawer, turn_tap\)"
    ):
        load_experiment(None, ["tasks=[open_drawer,turn_tap]", "data.task_weights=[1,2,3]"])
    with pytest.raises(ConfigError, match="data.task_weights"):
        load_experiment(None, ["tasks=[open_drawer,turn_tap]", "data.task_weights=[1,0]"])
    assert load_experiment(None, ["tasks=[open_drawer,turn_tap]", "data.task_weights=[2,1]"]).data.task_weights == [2.0, 1.0]
    # the constraints across keys the model's layers need, at load time too (the decoder's 'same' convs need an odd patch)
    with pytest.raises(ConfigError, match=r"model.patch_size: expected an odd divisor of model.voxel_size=100, got 4"):
        load_experiment(None, ["model.patch_size=4"])


@pytest.mark.parametrize(
    "text, match",
    [
        ("", r"e.yaml: the experiment file is empty"),
        ("# only a comment\n", r"e.yaml: the experiment file is empty"),
        ("- a\n- b\n", r"e.yaml:1: expected a mapping of keys at the top level, got a list"),
        ("3\n", r"e.yaml:1: expected a mapping of keys at the top level, got a single value"),
        ("train:\n  steps: !!python/object/apply:os.system [echo hi]\n", r"e.yaml:2:\d+: refused YAML .*python/object/apply"),
        ("!!python/object/apply:os.system [echo hi]\n", r"e.yaml:1:\d+: refused YAML"),
        ("train:\n  steps: 3\n bad: [\n", r"e.yaml:3:\d+: invalid YAML"),
    ],
)
def test_bad_yaml_is_one_line_with_file_and_line(tmp_path, text, match):
    from typer.testing import CliRunner

    from mgwarp.cli.app import app

    p = tmp_path / "e.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match) as e:
        load_experiment(p)
    assert "\n" not in str(e.value)
    r = CliRunner().invoke(app, ["train", str(p), f"run_root={tmp_path}/runs", f"data.root={tmp_path}/data"])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert sorted(os.listdir(tmp_path)) == ["e.yaml"]
