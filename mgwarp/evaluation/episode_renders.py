"""``mg render``: the paper's Fig. 5 for one demo. For each keyframe transition of the episode, from supervision views:
ground truth of the current scene | render of the current Gaussians | ground truth at the next keyframe | render of the
Gaussians deformed with the action taken | the current Gaussians' semantic features as false colour, with PSNR per view.

**Transitions** are those of the dataset's walk from frame 0 (:func:`mgwarp.data.dataset.build_samples`): the observation frame
(frame 0, then each keyframe), the keyframe whose action is taken, and the next observation frame (that keyframe; for the last
keyframe, the frame just before it), with the walk step as the proprioception's time channel (``eval.max_steps``). Only transitions
whose observation and next-observation frames both have recorded supervision views are rendered.

**Inputs** are built by the function training uses (:func:`mgwarp.observation.policy_inputs`), without augmentation:
every input camera of the run lifted and fused into the voxel grid, the Gaussians regressed at the front camera's points; the
future Gaussians are deformed with the demo's keyframe action (xyz, quaternion, gripper open), the action the paper's world model
is trained with (:meth:`~mgwarp.models.agent.ManiGaussianAgent.world_model`, through the agent's forward). The policy's own
predicted action is recorded beside it. The model runs in eval mode under ``torch.no_grad``, so the same checkpoint gives the
same pictures and numbers.

**PSNR** (dB) is ``-10 log10(MSE)`` of the render clipped to [0, 1] against the ground truth in [0, 1], over every pixel of the view;
an exact match (MSE < 1e-10) is reported as 100 dB.

**Semantic false colour**: the rendered per-pixel features (unit per-Gaussian features, alpha-blended), reduced to 3 channels
(the channels themselves when there are 3, else their first 3 principal components), each channel min-max normalised to [0, 1]
over the pixels the Gaussians cover (alpha > 0.05); uncovered pixels are black.

Outputs in ``out_dir`` (default ``<run>/render/<episode stem>/``): ``keyframe_XX.png`` (rows: views; columns as above),
``contact_sheet.png`` (every keyframe image, top to bottom), ``psnr.json`` and ``psnr.csv``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import torch

from mgwarp.config import load_experiment
from mgwarp.runs import config_path
from mgwarp.data.dataset import build_samples
from mgwarp.rig import camera_order
from mgwarp.data.episode import read_episode
from mgwarp.io import atomic_path, atomic_write_text
from mgwarp.models.actions import ActionSpace
from mgwarp.models.agent import Branches
from mgwarp.observation import episode_frames, episode_proprio
from mgwarp.viz import tile, to_uint8, upscale

from .policy import Policy

COLUMNS = ["GT current", "render current", "GT next", "render future", "semantic (current)"]
DEFAULT_MAX_VIEWS = 4
PSNR_CAP_DB = 100.0


def psnr(pred: np.ndarray, gt: np.ndarray) -> float:
    """PSNR in dB of images in [0, 1] (pred is clipped first); capped at 100 dB for an exact match."""
    mse = float(np.mean((np.clip(pred, 0.0, 1.0).astype(np.float64) - gt.astype(np.float64)) ** 2))
    return PSNR_CAP_DB if mse < 1e-10 else -10.0 * math.log10(mse)


def false_colour(features: np.ndarray, alpha: np.ndarray, threshold: float = 0.05) -> np.ndarray:
    """Rendered features [H, W, F] and alpha [H, W] -> [H, W, 3] in [0, 1] (see the module docstring)."""
    H, W, F = features.shape
    x: np.ndarray = features.reshape(-1, F).astype(np.float64)
    covered = alpha.reshape(-1) > threshold
    if F == 0 or not covered.any():
        return np.zeros((H, W, 3))
    if F == 3:
        y = x
    else:
        sel = x[covered]
        mu = sel.mean(0)
        _, _, vt = np.linalg.svd(sel - mu, full_matrices=False)
        comps = vt[: min(3, vt.shape[0])]
        y = (x - mu) @ comps.T
        if y.shape[1] < 3:
            y = np.concatenate([y, np.zeros((y.shape[0], 3 - y.shape[1]))], 1)
    lo, hi = y[covered].min(0), y[covered].max(0)
    y = (y - lo) / np.maximum(hi - lo, 1e-8)
    y = np.where(covered[:, None], np.clip(y, 0.0, 1.0), 0.0)
    return y.reshape(H, W, 3)


def keyframe_transitions(ep) -> list[dict]:
    """The walk from frame 0 (obs frame, keyframe position, next-obs frame, step), only where both frames have views."""
    kf = np.asarray(ep.keyframes)
    if kf[-1] <= 0:
        return []
    have = {int(f): i for i, f in enumerate(ep.view_frames)}
    out = []
    for obs, pos, nxt, step in build_samples(kf, ep.num_frames, int(kf[-1])):  # one start: frame 0
        if obs in have and nxt in have:
            out.append(
                {
                    "keyframe": pos,
                    "keyframe_frame": int(kf[pos]),
                    "obs_frame": obs,
                    "next_frame": nxt,
                    "step": step,
                    "obs_view_row": have[obs],
                    "next_view_row": have[nxt],
                }
            )
    return out


def _choose_views(views, num_views: int) -> list[int]:
    if views is None:
        n = min(num_views, DEFAULT_MAX_VIEWS)
        return sorted({int(round(x)) for x in np.linspace(0, num_views - 1, n)})
    views = [int(v) for v in views]
    if not views:
        raise ValueError("--views: expected at least one supervision view index")
    bad = [v for v in views if not 0 <= v < num_views]
    if bad:
        raise ValueError(
            f"--views: index {bad[0]} out of range; the episode has {num_views} supervision views (0..{num_views - 1})"
        )
    if len(set(views)) != len(views):
        raise ValueError(f"--views: repeated view index in {views}")
    return views


def _label(img: np.ndarray, corner: str, header: list[str], row_labels: list[str], col_w: int, pad: int) -> np.ndarray:
    """A float sheet [H, W, 3] -> uint8 with a header band (``corner`` text, then column titles) and a left band of row labels."""
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default()
    band_h, left_w = 16, 150
    rows = len(row_labels)
    row_h = (img.shape[0] - pad * (rows - 1)) // rows
    canvas = Image.new("RGB", (img.shape[1] + left_w, img.shape[0] + band_h), (13, 13, 13))
    canvas.paste(Image.fromarray(to_uint8(img)), (left_w, band_h))
    d = ImageDraw.Draw(canvas)
    d.text((4, 2), corner, fill=(255, 210, 90), font=font)
    for c, text in enumerate(header):
        d.text((left_w + c * (col_w + pad) + 2, 2), text, fill=(230, 230, 230), font=font)
    for r, text in enumerate(row_labels):
        y = band_h + r * (row_h + pad) + 2
        for k, line in enumerate(text.split("\n")):
            d.text((4, y + 12 * k), line, fill=(230, 230, 230), font=font)
    return np.asarray(canvas)


def _save_uint8_png(path: Path, img: np.ndarray) -> Path:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(img).save(tmp, format="PNG")
    return path


@torch.no_grad()
def render_episode(run_dir, episode_path, ckpt: str = "last", views=None, out_dir=None, device: str | None = None) -> dict:
    """Render every keyframe transition of one episode (see the module docstring); returns the table written to psnr.json."""
    run_dir, episode_path = Path(run_dir), Path(episode_path)
    if not episode_path.is_file():
        raise FileNotFoundError(f"--episode: episode file not found: {episode_path}")
    exp = load_experiment(config_path(run_dir))
    size = exp.data.image_size
    ep = read_episode(episode_path)
    for name in camera_order(exp.data.input_cameras):
        if name not in ep.cameras:
            raise ValueError(f"--episode: {episode_path} has no {name!r} input camera (found {sorted(ep.cameras)})")
        cam = ep.cameras[name]
        if tuple(cam.rgb.shape[1:3]) != (size, size):
            raise ValueError(
                f"--episode: {name} camera of {episode_path} is {cam.rgb.shape[1]}x{cam.rgb.shape[2]}, the run was trained "
                f"at data.image_size={size}"
            )
    if ep.view_rgb is None or ep.view_rgb.shape[1] == 0:
        raise ValueError(f"--episode: {episode_path} has no recorded supervision views")
    if tuple(ep.view_rgb.shape[2:4]) != (size, size):
        raise ValueError(
            f"--episode: supervision views of {episode_path} are {ep.view_rgb.shape[2]}x{ep.view_rgb.shape[3]}, the run was "
            f"trained at data.image_size={size}"
        )
    chosen = _choose_views(views, int(ep.view_rgb.shape[1]))
    assert ep.view_viewmat is not None and ep.view_K is not None  # an episode's views come whole (episode.validate)
    transitions = keyframe_transitions(ep)
    if not transitions:
        raise ValueError(
            f"--episode: no keyframe transition of {episode_path} has supervision views at both its observation and "
            f"next-keyframe frames (views recorded at frames {[int(f) for f in ep.view_frames]})"
        )

    policy = Policy(run_dir, ckpt, device or exp.device, exp)
    model, dev = policy.model, policy.device
    model.eval()
    exp = policy.exp
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "render" / episode_path.stem
    f32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32, device=dev)  # noqa: E731
    vms, Ks = f32(ep.view_viewmat[chosen])[None], f32(ep.view_K[chosen])[None]  # [1, C, ...]
    h = max(128, size)
    pad = 4

    records, sheets = [], []
    for t in transitions:
        obs = t["obs_frame"]
        action = np.asarray(ep.actions[t["keyframe"]], np.float64)
        inputs = policy.inputs(
            episode_frames(ep, obs, policy.cameras), episode_proprio(ep, obs, t["step"], exp.eval.max_steps), ep.instruction
        )
        inputs |= {"cur_viewmat": vms, "cur_K": Ks, "next_viewmat": vms, "next_K": Ks, "action": f32(action[:8])[None]}
        out = model(inputs, Branches(current=True, semantic=True, future=True))
        predicted = ActionSpace.of(exp).predicted(out)
        r_cur, r_fut = out["render"], out["future_render"]

        rows, labels, per_view = [], [], {}
        for c, v in enumerate(chosen):
            gt_cur = ep.view_rgb[t["obs_view_row"], v].astype(np.float64) / 255.0
            gt_next = ep.view_rgb[t["next_view_row"], v].astype(np.float64) / 255.0
            img_cur = r_cur.rgb[0, c].float().cpu().numpy()
            img_fut = r_fut.rgb[0, c].float().cpu().numpy()
            sem = false_colour(r_cur.features[0, c].float().cpu().numpy(), r_cur.alpha[0, c, ..., 0].float().cpu().numpy())
            p_cur, p_fut = psnr(img_cur, gt_cur), psnr(img_fut, gt_next)
            per_view[str(v)] = {"current": round(p_cur, 4), "future": round(p_fut, 4)}
            rows.append(tile([upscale(np.clip(x, 0, 1), h) for x in (gt_cur, img_cur, gt_next, img_fut, sem)], pad))
            labels.append(f"view {v}\ncurrent {p_cur:.2f} dB\nfuture  {p_fut:.2f} dB")
        body = np.concatenate([x for r in rows for x in (r, np.full((pad, r.shape[1], 3), 0.05))][:-1], 0)
        col_w = upscale(gt_cur, h).shape[1]
        title = [f"{COLUMNS[0]} (frame {obs})", COLUMNS[1], f"{COLUMNS[2]} (frame {t['next_frame']})", COLUMNS[3], COLUMNS[4]]
        corner = f"keyframe {t['keyframe']} (frame {t['keyframe_frame']})"
        img = _label(body, corner, title, labels, col_w, pad)
        name = f"keyframe_{t['keyframe']:02d}.png"
        _save_uint8_png(out_dir / name, img)
        sheets.append(img)
        rec = {k: t[k] for k in ("keyframe", "keyframe_frame", "obs_frame", "next_frame", "step")}
        rec.update(
            image=name,
            action=[round(float(x), 6) for x in action],
            predicted_action=[round(float(x), 6) for x in predicted],
            psnr=per_view,
        )
        records.append(rec)

    width = max(s.shape[1] for s in sheets)
    gap = np.full((8, width, 3), 60, np.uint8)
    sheet = np.concatenate([x for s in sheets for x in (np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0))), gap)][:-1], 0)
    _save_uint8_png(out_dir / "contact_sheet.png", sheet)

    mean = {k: round(float(np.mean([r["psnr"][str(v)][k] for r in records for v in chosen])), 4) for k in ("current", "future")}
    table = {
        "run": str(run_dir),
        "checkpoint": str(policy.path),
        "checkpoint_step": policy.step,
        "episode": str(episode_path),
        "task": ep.task,
        "instruction": ep.instruction,
        "views": chosen,
        "image_size": size,
        "out_dir": str(out_dir),
        "contact_sheet": "contact_sheet.png",
        "keyframes": records,
        "mean_psnr": mean,
    }
    atomic_write_text(out_dir / "psnr.json", json.dumps(table, indent=2) + "\n")
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["keyframe", "obs_frame", "next_frame", "view", "psnr_current_db", "psnr_future_db"])
    for r in records:
        for v in chosen:
            w.writerow(
                [r["keyframe"], r["obs_frame"], r["next_frame"], v, r["psnr"][str(v)]["current"], r["psnr"][str(v)]["future"]]
            )
    atomic_write_text(out_dir / "psnr.csv", buf.getvalue())
    return table


__all__ = ["false_colour", "keyframe_transitions", "psnr", "render_episode"]
