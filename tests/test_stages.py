"""mgwarp.stages: which run directory a command trains in, and when a run is trained, resumed or left as it is."""

from mgwarp import stages
from mgwarp.config import load_experiment
from mgwarp.runs import read_trained, write_trained


def _exp(tmp_path, *more):
    return load_experiment("quick", [f"run_root={tmp_path / 'runs'}", f"data.root={tmp_path / 'data'}", *more])


def test_run_directory_reuses_only_a_run_of_the_same_settings(tmp_path):
    exp = _exp(tmp_path)
    first = stages.run_directory(exp, ["test"])
    assert stages.run_directory(exp, ["test"], reuse_latest=True) == first
    other = _exp(tmp_path, "train.steps=7")
    assert stages.run_directory(other, ["test"], reuse_latest=True) != first  # never a directory of other settings
    fresh = stages.run_directory(exp, ["test"])
    assert fresh != first and (fresh / "config.yaml").is_file()
    at = tmp_path / "sweep" / "none-s0"
    assert stages.run_directory(exp, ["test"], at=at) == at and (at / "config.yaml").is_file()
    assert stages.run_directory(exp, ["test"], at=at) == at  # an existing one is taken as it is


def test_a_run_that_ended_by_its_budget_is_not_trained_again(tmp_path):
    exp = _exp(tmp_path, "train.max_minutes=1")
    run = stages.run_directory(exp, ["test"])
    write_trained(run, "time budget (1 min) reached", 0)
    out = stages.train(exp, run)  # no checkpoint: step 0, the recorded end: nothing to do (no trainer built)
    assert out["trained_before"] and out["status"] == "time budget (1 min) reached" and stages.ended(out)
    assert read_trained(run) == {"status": "time budget (1 min) reached", "step": 0}
    (run / "trained.json").write_text("{not json")
    assert read_trained(run) is None  # unreadable: the run is trained again, never skipped on a guess
    assert not stages.ended({"status": "interrupted", "step": 3})
