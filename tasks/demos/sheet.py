"""``mg inspect``: a text summary and a contact sheet of an episode's keyframes (front RGB + depth, three views + depth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mgwarp.viz import depth_to_rgb, save_png, tile
from mgwarp.rig import FRONT


def summary(ep) -> str:
    lines = [
        f"task {ep.task}  variation {ep.variation}  seed {ep.seed}  split {ep.split}  success {ep.success}",
        f"instruction: {ep.instruction!r}",
        f"frames {ep.num_frames} ({ep.num_frames * ep.dt:.2f} s)  keyframes {len(ep.keyframes)}: {ep.keyframes.tolist()}",
        "cameras: " + ", ".join(f"{n} {c.rgb.shape[1]}x{c.rgb.shape[2]}" for n, c in ep.cameras.items()),
        f"supervision views: {0 if ep.view_rgb is None else ep.view_rgb.shape[1]} at {len(ep.view_frames)} frames",
    ]
    for k, a in zip(ep.keyframes, ep.actions):
        lines.append(
            f"  kf {int(k):4d}: xyz {np.round(a[:3].astype(float), 3).tolist()}  quat {np.round(a[3:7].astype(float), 3).tolist()}  open {int(a[7])}  ignore_collisions {int(a[8])}"
        )
    return "\n".join(lines)


def contact_sheet(ep, out: str | Path, views=(0, None, -1)) -> Path:
    """One row per keyframe (plus frame 0): front RGB, front depth, then three supervision views (first, middle, last) and their depth."""
    front = ep.cameras[FRONT]
    rows = []
    V = 0 if ep.view_rgb is None else ep.view_rgb.shape[1]
    sel = sorted({0 if v == 0 else (V // 2 if v is None else V - 1) for v in views}) if V else []
    for t in [0] + [int(k) for k in ep.keyframes]:
        cells = [front.rgb[t] / 255.0, depth_to_rgb(front.depth[t])]
        if V:
            hit = np.nonzero(ep.view_frames == t)[0]
            for v in sel:
                if len(hit):
                    cells += [ep.view_rgb[hit[0], v] / 255.0, depth_to_rgb(ep.view_depth[hit[0], v])]
                else:
                    z = np.zeros_like(cells[0])
                    cells += [z, z]
        rows.append(tile(cells, pad=2))
    sheet = np.concatenate([np.concatenate([r, np.full((2, r.shape[1], 3), 0.05)], 0) for r in rows], 0)
    return save_png(out, sheet)
