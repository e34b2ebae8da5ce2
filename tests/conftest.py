"""The suite's two tiers. ``pytest -m "not slow"`` is the fast tier (unit tests of kernels, models, configs, tables and
layers; minutes on 2 cores), which .ci/run runs first; ``-m slow`` is the rest: tests that train, generate demos in
Newton or evaluate closed loop. A file is slow as a whole (measured with ``pytest --durations=0``); a single test of a
fast file can be marked ``@pytest.mark.slow`` itself."""

import pytest

SLOW_FILES = {
    "test_ablate.py",
    "test_ddp.py",
    "test_demos.py",
    "test_eval.py",
    "test_eval_batch.py",
    "test_eval_seeds.py",
    "test_gpu_lease.py",
    "test_integrity.py",
    "test_learn.py",
    "test_multicam.py",
    "test_pretrained.py",
    "test_render_cli.py",
    "test_replay.py",
    "test_tasks.py",
    "test_tasks_ii.py",
    "test_train.py",
    "test_view.py",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in SLOW_FILES:
            item.add_marker(pytest.mark.slow)
