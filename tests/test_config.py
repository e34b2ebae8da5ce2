"""Experiment files: defaults, shipped configs, overrides, and errors that name the key and where it came from."""

import dataclasses

import pytest
import yaml

from mgwarp.config import ConfigError, Experiment, all_keys, dump_yaml, load_experiment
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
    assert (exp.optim.name, exp.optim.lr, exp.optim.weight_decay, exp.optim.schedule, exp.optim.warmup_steps) == ("lamb", 5e-4, 1e-6, "cosine", 3000)
    assert (exp.train.batch_size, exp.train.steps, exp.train.dyna_warmup) == (2, 100000, 3000)
    assert (exp.data.train_episodes, exp.eval.episodes, exp.eval.max_steps) == (20, 25, 25)
    assert (exp.model.sh_degree, exp.model.semantic_channels) == (1, 3)


def test_quick_config_is_smaller_and_valid():
    q = load_experiment("quick")
    assert q.model.voxel_size < 100 and q.train.steps < 1000 and q.data.image_size < 128
    assert q.model.voxel_size % q.model.patch_size == 0


def test_cpu_learn_config_loads_by_name_and_keeps_a_held_out_demo():
    c = load_experiment("cpu_learn")
    assert c.tasks == ["open_drawer"] and c.model.voxel_size % c.model.patch_size == 0
    assert c.data.val_episodes >= 1 and c.train.val_every >= 1  # the `best` checkpoint is chosen on a demo never trained on
    assert c.optim.name == "adam" and (c.loss.geo, c.loss.sem, c.loss.dyna) == (0.0, 0.0, 0.0)


def test_overrides_parse_with_yaml():
    exp = load_experiment("quick", ["optim.lr=1e-4", "tasks=[open_drawer,slide_block]", "train.augment.enabled=false", "eval.video=true"])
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
    with pytest.raises(ConfigError, match="bad.yaml: invalid YAML"):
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
    assert yaml.safe_load((a / "config.yaml").read_text()) == dataclasses.asdict(exp)
    assert (a / "command.txt").read_text().strip() == "mg train quick"
    assert (a / "git.txt").read_text().strip()
    assert open_run_dir(a) == a
    with pytest.raises(ConfigError, match="not a run directory"):
        open_run_dir(tmp_path)
    # The saved config loads back as an experiment file and reproduces the run's settings.
    assert load_experiment(a / "config.yaml") == exp
    assert dump_yaml(exp) == (a / "config.yaml").read_text()
