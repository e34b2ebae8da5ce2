"""Model sizes shared by the tests that train or run a tiny agent (each test adds its own data/train/eval overrides).

``data.val_episodes=0``: the fixture demos hold training episodes only; tests of validation set it back (test_learn.py)."""

TINY_MODEL = [
    "model.voxel_size=10",
    "model.patch_size=5",
    "model.encoder_channels=[4,4]",
    "model.feature_dim=8",
    "model.num_latents=8",
    "model.latent_dim=16",
    "model.self_attention_layers=1",
    "model.attention_heads=1",
    "model.regressor_width=16",
    "model.regressor_blocks=1",
    "data.val_episodes=0",
]

# A one-task agent trained 2 steps on fixture demos: what the evaluation tests evaluate.
TINY_EVAL = TINY_MODEL + [
    "data.image_size=16",
    "data.supervision_views=2",
    "data.train_episodes=1",
    "train.workers=0",
    "train.batch_size=2",
    "train.steps=2",
    "train.checkpoint_every=1",
    "tasks=[open_drawer]",
    "eval.episodes=1",
    "eval.max_steps=2",
]


def train_tiny_run(root, extra=()):
    """Fixture demos under ``root/data``, then :data:`TINY_EVAL` (+ ``extra``) trained into a run under ``root/runs``."""
    from mgwarp.config import load_experiment
    from mgwarp.data.fixture import write_fixture_demos
    from mgwarp.runs import create_run_dir
    from mgwarp.training.trainer import Trainer

    write_fixture_demos(root / "data", ["open_drawer"], episodes=1, image_size=16, views=2)  # training data only
    exp = load_experiment("quick", TINY_EVAL + list(extra) + [f"data.root={root / 'data'}", f"run_root={root / 'runs'}"])
    run = create_run_dir(exp, ["test"])
    assert Trainer(exp, run).run()["status"] == "finished"
    return run
