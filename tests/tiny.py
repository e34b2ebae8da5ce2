"""Model sizes shared by the tests that train or run a tiny agent (each test adds its own data/train/eval overrides).

``data.val_episodes=0``: the fixture demos hold training episodes only; tests of validation set it back (test_learn.py)."""

TINY_MODEL = [
    "model.voxel_size=10", "model.patch_size=5", "model.encoder_channels=[4,4]", "model.feature_dim=8", "model.num_latents=8",
    "model.latent_dim=16", "model.self_attention_layers=1", "model.attention_heads=1", "model.regressor_width=16",
    "model.regressor_blocks=1", "data.val_episodes=0",
]
