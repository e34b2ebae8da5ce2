"""Train a tiny ManiGaussian agent for ten steps on synthetic fixture demos, on the CPU.

What it shows: the training pipeline end to end, as ``mg train`` runs it, through the library's own calls.
``write_fixture_demos`` writes a tiny synthetic episode in the real HDF5 demo format (no Newton needed: a NumPy ray-cast of
two boxes and a moving sphere), ``load_experiment`` builds and checks an experiment from a shipped config plus dotted
overrides (a much smaller model than the paper's), ``create_run_dir`` makes the run directory (config.yaml, command.txt,
git.txt) and ``Trainer.run`` trains: the action losses of the policy and the Gaussian world model's losses (geo: the
current scene rendered from the supervision views, sem: its semantic features, dyna: the future scene after the action),
logged to the run's metrics.csv. The text and semantic encoders are the default ones, loaded from local files.

Run it from the repository root (a few seconds of training on one core once the models are loaded):

    python examples/train_ten_steps.py                    # everything under a new temporary directory
    python examples/train_ten_steps.py --out out/ --steps 20
"""

from __future__ import annotations

import argparse
import csv
import tempfile
from pathlib import Path

from mgwarp.config import load_experiment
from mgwarp.data.fixture import write_fixture_demos
from mgwarp.runs import create_run_dir
from mgwarp.training.trainer import Trainer

TASK = "open_drawer"  # only a name here: the fixture's scene is the same for every task
IMAGE_SIZE = 16  # the front image (one Gaussian per pixel: 256) and the supervision views
VIEWS = 2  # supervision cameras per frame

# Overrides of configs/quick.yaml, the same tiny sizes the tests train with (tests/tiny.py).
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
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--out", type=Path, default=None, help="output directory for the demos and the run (default: a temporary one)"
    )
    ap.add_argument("--steps", type=int, default=10, help="training steps")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="mgwarp_train_"))

    # 1. Demos: <out>/data/train/open_drawer/episode_0000.h5
    write_fixture_demos(out / "data", [TASK], episodes=1, image_size=IMAGE_SIZE, views=VIEWS)

    # 2. The experiment: configs/quick.yaml, then these overrides (each checked; a typo or a bad value is refused here).
    exp = load_experiment(
        "quick",
        TINY_MODEL
        + [
            f"device={args.device}",
            f"tasks=[{TASK}]",
            f"data.root={out / 'data'}",
            f"run_root={out / 'runs'}",
            f"data.image_size={IMAGE_SIZE}",
            f"data.supervision_views={VIEWS}",
            "data.train_episodes=1",
            "data.val_episodes=0",  # the fixture holds training episodes only: no validation passes
            f"train.steps={args.steps}",
            "train.batch_size=2",
            "train.workers=0",
            "train.log_every=1",
            f"train.checkpoint_every={args.steps}",
            f"train.preview_every={args.steps}",
            "optim.warmup_steps=2",
            "train.dyna_warmup=0",  # all three Gaussian losses from the first step (the paper waits 3000 steps for dyna)
        ],
    )

    # 3. A fresh run directory <out>/runs/quick/<timestamp>/ and the training loop.
    run = create_run_dir(exp, ["examples/train_ten_steps.py"])
    summary = Trainer(exp, run).run()

    # 4. What it logged: one metrics.csv row per train.log_every steps (interval means of every loss term).
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    first, last = rows[0], rows[-1]
    for name, row in (("first", first), ("last", last)):
        terms = " ".join(f"{k}={float(row[k]):.4g}" for k in ("act", "geo", "sem", "dyna"))
        print(f"{name} log row: step {row['step']} loss {float(row['loss']):.6g} ({terms})")
    print(f"status: {summary['status']} after {summary['step']} steps")
    print(f"checkpoints: {sorted(p.name for p in (run / 'checkpoints').glob('*.safetensors'))}")
    print(f"previews: {sorted(p.name for p in (run / 'previews').glob('*.png'))}")
    print(f"run directory: {run}")


if __name__ == "__main__":
    main()
