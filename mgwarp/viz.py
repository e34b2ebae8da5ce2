"""Small image helpers: voxel grids and depth maps as pictures (PNG via Pillow), tiled side by side, captioned."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import atomic_path


def to_uint8(img: np.ndarray) -> np.ndarray:
    """[H, W, 3] floats in [0, 1] -> uint8."""
    return (np.clip(np.nan_to_num(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def depth_to_rgb(depth: np.ndarray, far: float | None = None) -> np.ndarray:
    """Forward depth [H, W] -> grey [H, W, 3] in [0, 1], near bright, missing (<= 0) black."""
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape + (3,))
    lo = depth[valid].min()
    hi = far if far is not None else depth[valid].max()
    g = np.where(valid, 1.0 - (depth - lo) / max(hi - lo, 1e-6) * 0.8, 0.0)
    return np.repeat(g[..., None], 3, -1)


def voxel_projections(grid: np.ndarray) -> np.ndarray:
    """A [10, D, D, D] voxel grid (x, y, z axes) -> three orthographic views side by side [D, 3D, 3] in [0, 1].

    Each view shows the colour of the first occupied voxel along its axis: top (looking down -z), front (looking along
    -x, from the front camera's side) and side (looking along +y).
    """
    rgb = np.moveaxis(grid[:3], 0, -1)  # [x, y, z, 3]
    occ = grid[9] > 0

    def first_along(axis_order, flip):
        o = np.transpose(occ, axis_order)
        c = np.transpose(rgb, axis_order + (3,))
        if flip:
            o, c = o[..., ::-1], c[..., ::-1, :]
        idx = np.argmax(o, axis=-1)
        hit = o.any(-1)
        img = np.take_along_axis(c, idx[..., None, None], axis=-2)[..., 0, :]
        return np.where(hit[..., None], img, 0.12)

    top = first_along((0, 1, 2), flip=True)  # rows: x from far (small x) to near the camera, cols: y, as the front image
    front = np.transpose(first_along((1, 2, 0), flip=True), (1, 0, 2))[::-1]  # seen from the camera side: rows z top-down, cols y
    side = np.transpose(first_along((0, 2, 1), flip=False), (1, 0, 2))[::-1]  # seen from -y: rows z top-down, cols x
    return np.concatenate([top, front, side], axis=1)


def upscale(img: np.ndarray, height: int) -> np.ndarray:
    """Nearest-neighbour resize to a given height (keeps voxels crisp)."""
    k = max(1, int(round(height / img.shape[0])))
    return np.repeat(np.repeat(img, k, 0), k, 1)


GAP = 0.05  # the dark grey between panels and behind captions


def caption(img: np.ndarray, text: str, height: int = 16) -> np.ndarray:
    """``img`` [H, W, 3] in [0, 1] under a dark strip holding ``text`` (Pillow's default font), cut to fit the width with
    an ellipsis. A strip rather than text over the picture: the caption hides none of it."""
    from PIL import Image, ImageDraw, ImageFont

    w = img.shape[1]
    strip = Image.new("RGB", (w, height), (round(GAP * 255),) * 3)
    draw = ImageDraw.Draw(strip)
    font = ImageFont.load_default(size=height - 5)  # a bitmap font where Pillow lacks FreeType
    while len(text) > 1 and draw.textlength(text, font=font) > w - 4:
        text = text[:-2] + "…"
    draw.text((2, 1), text, fill=(235, 235, 235), font=font)
    return np.concatenate([np.asarray(strip, dtype=np.float64) / 255.0, img], axis=0)


def tile(images: list[np.ndarray], pad: int = 4, labels: list[str] | None = None) -> np.ndarray:
    """Images of one height (after upscale) side by side with a dark gap; ``labels``: a caption above each."""
    if labels is not None:
        if len(labels) != len(images):
            raise ValueError(f"tile: {len(labels)} labels for {len(images)} images")
        images = [caption(im, text) for im, text in zip(images, labels)]
    h = max(im.shape[0] for im in images)
    parts = []
    for im in images:
        if im.shape[0] != h:
            im = np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)))
        parts += [im, np.full((h, pad, 3), GAP)]
    return np.concatenate(parts[:-1], axis=1)


def save_png(path: str | Path, img: np.ndarray) -> Path:
    from PIL import Image

    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(to_uint8(img)).save(tmp, format="PNG")
    return path


__all__ = ["caption", "depth_to_rgb", "GAP", "save_png", "tile", "to_uint8", "upscale", "voxel_projections"]
