"""The frozen text encoder's features of an experiment's instructions, computed once into a small file that training reads
instead of loading the text model (``model.language_features=FILE``; format: mgwarp/models/language.py).

    python bench/language_features.py EXP [key=value ...] --out FILE [--splits train]

The instructions are those of the stored demos the run trains and validates on (the train split's first
``data.train_episodes + data.val_episodes`` demos per task; ``--splits train,test`` adds the test split's). The file is
read back through the same loader training uses and compared with the live encoder's output, instruction by instruction
(torch.equal); the last line says so. Exit 1 when they differ.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def demo_instructions(exp, splits=("train",)) -> list[str]:
    """The distinct instructions of the experiment's stored demos (sorted)."""
    from mgwarp.schema import train_split_episodes
    from mgwarp.data.episode import EpisodeFile
    from mgwarp.data.store import find_episodes

    texts = set()
    for split in splits:
        n = train_split_episodes(exp) if split == "train" else exp.eval.episodes
        for files in find_episodes(exp.data.root, split, exp.tasks, n).values():
            for p in files:
                with EpisodeFile(p) as f:
                    texts.add(f.instruction)
    return sorted(texts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment")
    ap.add_argument("overrides", nargs="*")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument(
        "--splits", default="train", help="comma-separated demo splits whose instructions are encoded (default train)"
    )
    a = ap.parse_args(argv)

    import torch

    from mgwarp.config import load_experiment
    from mgwarp.models.language import LanguageFeatures, make_language_encoder, write_language_features

    exp = load_experiment(a.experiment, a.overrides)
    m = exp.model
    texts = demo_instructions(exp, [s for s in a.splits.split(",") if s])
    t0 = time.perf_counter()
    live = make_language_encoder(m.language_encoder, m.language_tokens)
    write_language_features(a.out, live, m.language_encoder, texts)
    back = LanguageFeatures(a.out, m.language_encoder, m.language_tokens)
    fresh = make_language_encoder(m.language_encoder, m.language_tokens)  # a new encoder: no cache shared with the writer
    same = back.instructions == texts and all(torch.equal(back.encode([t])[0], fresh.encode([t])[0]) for t in texts)
    size = a.out.stat().st_size
    print(
        f"{a.out}: {len(texts)} instructions x {back.tokens} tokens x {back.dim} (float32, {size / 1024:.0f} KiB), encoder "
        f"{m.language_encoder} sha256 {back.encoder_sha256[:12]}, {time.perf_counter() - t0:.1f} s"
    )
    print(
        f"read back through model.language_features: {'identical to' if same else 'DIFFERENT from'} the live encoder "
        f"(torch.equal, {len(texts)} instructions)"
    )
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
