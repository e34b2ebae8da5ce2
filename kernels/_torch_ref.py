"""Plain torch references of the Warp kernels, for tests and benchmarks (same contract, no Warp). Lifting's and voxelization's
also run where Warp is not (MGWARP_KERNELS=torch, kernels/_backend.py): training on a machine without warp-lang."""

from __future__ import annotations

import torch

from . import _raster_constants as rc
from .camera import PIXEL_CENTER


def lift_points_ref(depth, K, cam_to_world, rgb=None, max_depth=None):
    """Torch version of :func:`mgwarp.kernels.lifting.lift_points` (what it runs under ``MGWARP_KERNELS=torch``), with the
    kernel's arithmetic: the rigid transform as sums of products, left to right, not a matrix product."""
    C, H, W = depth.shape
    dev = depth.device
    j, i = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
    u = (i.to(depth.dtype) + PIXEL_CENTER)[None]
    v = (j.to(depth.dtype) + PIXEL_CENTER)[None]
    z = depth
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    x, y = (u - cx) / fx * z, (v - cy) / fy * z
    T = cam_to_world[:, :3, :, None, None]  # [C, 3, 4, 1, 1]
    pw = torch.stack([T[:, r, 0] * x + T[:, r, 1] * y + T[:, r, 2] * z + T[:, r, 3] for r in range(3)], -1).reshape(C, H * W, 3)
    limit = float("inf") if max_depth is None else max_depth
    valid = ((z > 0) & (z <= limit) & torch.isfinite(z)).reshape(C, H * W)
    pw = torch.where(valid[..., None], pw, torch.zeros_like(pw))
    colors = None if rgb is None else rgb.reshape(C, H * W, 3) * valid[..., None]
    return pw, colors, valid


def voxelize_ref(points, colors, bounds, resolution, counts=None, valid=None):
    """Torch ``index_add`` version of :func:`mgwarp.kernels.voxelize.voxelize` (points [B, N, 3]); what ``voxelize`` runs
    under ``MGWARP_KERNELS=torch``. Without a host sync (no boolean indexing: a dropped point's sums go to a discarded row),
    and with the Warp kernels' arithmetic (sums in point order on the CPU, means as sum * (1 / count))."""
    B, N, _ = points.shape
    D = resolution
    dev = points.device
    b = torch.as_tensor(bounds, dtype=points.dtype, device=dev)
    if b.ndim == 1:
        b = b[None].expand(B, 6)
    lo, hi = b[:, None, :3], b[:, None, 3:]
    keep = ((points >= lo) & (points <= hi)).all(-1)
    if counts is not None:
        keep &= torch.arange(N, device=dev)[None] < torch.as_tensor(counts, device=dev)[:, None]
    if valid is not None:
        keep &= valid.bool()
    idx = torch.floor((points - lo) / (hi - lo) * D).clamp(0, D - 1).long()
    flat = (idx[..., 0] * D + idx[..., 1]) * D + idx[..., 2]
    flat = flat + torch.arange(B, device=dev)[:, None] * D**3
    flat = torch.where(keep, flat, torch.full_like(flat, B * D**3))  # the discarded row
    feats = torch.cat([colors, points, torch.ones_like(points[..., :1])], -1)
    sums = torch.zeros(B * D**3 + 1, 7, dtype=points.dtype, device=dev)
    sums.index_add_(0, flat.reshape(-1), feats.reshape(-1, 7))
    sums = sums[:-1]
    count = sums[:, 6:]
    occ = count > 0
    mean = torch.where(occ, sums[:, :6] * (1.0 / torch.where(occ, count, torch.ones_like(count))), torch.zeros_like(sums[:, :6]))
    ar = torch.arange(D, device=dev, dtype=points.dtype) / D
    gx, gy, gz = torch.meshgrid(ar, ar, ar, indexing="ij")
    index = torch.stack([gx, gy, gz]).reshape(1, 3, D**3).expand(B, 3, D**3)
    mean = mean.view(B, D**3, 6).transpose(1, 2)
    occ = occ.to(points.dtype).view(B, D**3, 1).transpose(1, 2)
    return torch.cat([mean, index, occ], 1).reshape(B, 10, D, D, D)


# ---------------------------------------------------------------- the rasterizer's pieces (kernels/_raster_device.py)


def pixel_of_thread_ref(tid, tiles_x, tiles_per_view, width, height):
    """Torch version of :func:`mgwarp.kernels._raster_device.pixel_of_thread`: (tv, v, i, j, pix) of int64 thread ids
    (pix is meaningful only inside the image, i < width and j < height)."""
    tv, lp = tid // rc.TILE_PIXELS, tid % rc.TILE_PIXELS
    v, tile = tv // tiles_per_view, tv % tiles_per_view
    i = (tile % tiles_x) * rc.TILE + lp % rc.TILE
    j = (tile // tiles_x) * rc.TILE + lp // rc.TILE
    return tv, v, i, j, (v * height + j) * width + i


def splat_alpha_ref(px, py, xy, conic, radius, opac):
    """Torch version of ``pieces(F).splat_alpha`` (broadcasting): (alpha, G) of splats with 2D means xy [..., 2], conics
    [..., 3], box half-sizes and opacities at pixel centres (px, py); alpha is 0 where the splat is skipped (outside its
    box, or below ALPHA_MIN), G is 0 outside the box."""
    dx, dy = px - xy[..., 0], py - xy[..., 1]
    box = (dx.abs() <= radius) & (dy.abs() <= radius)
    G = torch.exp(-0.5 * (conic[..., 0] * dx * dx + conic[..., 2] * dy * dy) - conic[..., 1] * dx * dy)
    alpha = torch.clamp_max(opac * G, rc.ALPHA_MAX)
    keep = box & (alpha >= rc.ALPHA_MIN)
    return torch.where(keep, alpha, torch.zeros_like(alpha)), torch.where(box, G, torch.zeros_like(G))


def covariance_ref(quats, scales):
    """Torch version of ``pieces(F).covariance``: world covariances (R S)(R S)^T [N, 3, 3] of quaternions (w, x, y, z),
    normalized here, and linear scales."""
    q = quats / torch.sqrt(torch.clamp_min((quats * quats).sum(-1, keepdim=True), rc.QUAT_EPS2))
    qw, qx, qy, qz = q.unbind(-1)
    Rq = torch.stack(
        [
            1 - 2 * (qy * qy + qz * qz),
            2 * (qx * qy - qw * qz),
            2 * (qx * qz + qw * qy),
            2 * (qx * qy + qw * qz),
            1 - 2 * (qx * qx + qz * qz),
            2 * (qy * qz - qw * qx),
            2 * (qx * qz - qw * qy),
            2 * (qy * qz + qw * qx),
            1 - 2 * (qx * qx + qy * qy),
        ],
        -1,
    ).reshape(-1, 3, 3)
    M = Rq * scales[:, None, :]
    return M @ M.transpose(1, 2)


def ewa_covariance_ref(Sigma, p, R, fx, fy, cx, cy, width, height):
    """Torch version of ``pieces(F).ewa_covariance``: blurred 2D covariances (a, b, c) [N, 3] of world covariances Sigma
    [N, 3, 3] at camera-frame means p [N, 3] seen by a camera with rotation R [3, 3] and pinhole (fx, fy, cx, cy)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    mx = rc.CLAMP_MARGIN * width / (2 * fx)
    my = rc.CLAMP_MARGIN * height / (2 * fy)
    tx = z * torch.clamp(x / z, -(cx / fx + mx), (width - cx) / fx + mx)
    ty = z * torch.clamp(y / z, -(cy / fy + my), (height - cy) / fy + my)
    zero = torch.zeros_like(z)
    J = torch.stack([fx / z, zero, -fx * tx / (z * z), zero, fy / z, -fy * ty / (z * z)], -1).reshape(-1, 2, 3)
    Tm = J @ R
    cov = Tm @ Sigma @ Tm.transpose(1, 2)
    return torch.stack([cov[:, 0, 0] + rc.COV_BLUR, cov[:, 0, 1], cov[:, 1, 1] + rc.COV_BLUR], -1)


def conic_radius_ref(cov2):
    """Torch version of ``pieces(F).conic_radius``: (conics [N, 3], radii [N]) of 2D covariances (a, b, c) [N, 3]."""
    a, b, c = cov2.unbind(-1)
    det = a * c - b * b
    d = (a - c) * 0.5
    r = rc.SIGMA_EXTENT * torch.sqrt((a + c) * 0.5 + torch.sqrt(d * d + b * b + rc.DISC_EPS))
    return torch.stack([c / det, -b / det, a / det], -1), r


def sh_colour_ref(sh, deg, dirs):
    """Torch version of ``pieces(F).sh_colour``: 3DGS colour max(SH(dirs) + SH_COLOUR_OFFSET, 0) [N, 3] of sh [N, K, 3],
    unit dirs [N, 3]."""
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    col = rc.SH_C0 * sh[:, 0]
    if deg > 0:
        col = col + rc.SH_C1 * (-y * sh[:, 1] + z * sh[:, 2] - x * sh[:, 3])
    if deg > 1:
        xx, yy, zz = x * x, y * y, z * z
        col = col + (
            rc.SH_C2[0] * x * y * sh[:, 4]
            + rc.SH_C2[1] * y * z * sh[:, 5]
            + rc.SH_C2[2] * (2 * zz - xx - yy) * sh[:, 6]
            + rc.SH_C2[3] * x * z * sh[:, 7]
            + rc.SH_C2[4] * (xx - yy) * sh[:, 8]
        )
    if deg > 2:
        col = col + (
            rc.SH_C3[0] * y * (3 * xx - yy) * sh[:, 9]
            + rc.SH_C3[1] * x * y * z * sh[:, 10]
            + rc.SH_C3[2] * y * (4 * zz - xx - yy) * sh[:, 11]
            + rc.SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
            + rc.SH_C3[4] * x * (4 * zz - xx - yy) * sh[:, 13]
            + rc.SH_C3[5] * z * (xx - yy) * sh[:, 14]
            + rc.SH_C3[6] * x * (xx - 3 * yy) * sh[:, 15]
        )
    return torch.clamp_min(col + rc.SH_COLOUR_OFFSET, 0.0)


def rasterize_ref(
    means,
    quats,
    scales,
    opacities,
    *,
    colors=None,
    sh=None,
    sh_degree=None,
    features=None,
    viewmats,
    Ks,
    width,
    height,
    near=0.1,
    far=4.0,
    background=None,
    chunk=1024,
):
    """Dense torch version of :func:`mgwarp.splatting.rasterize` (single scene): every Gaussian tested at every pixel.

    Same constants and rules as the Warp kernels but no tiles: the 3-sigma box is tested per pixel, the front-to-back
    stop is an inclusive cumulative product. Differentiable by torch autograd. Returns (rgb, features, depth, alpha).
    """
    dev, dt = means.device, means.dtype
    C = viewmats.shape[0]
    H, W = int(height), int(width)
    F = 0 if features is None else features.shape[1]
    if colors is not None:
        deg, shc = -1, colors[:, None]
    else:
        deg = sh_degree if sh_degree is not None else rc.sh_degree_of(sh.shape[1])
        shc = sh
    feats = features if features is not None else torch.zeros(means.shape[0], 0, dtype=dt, device=dev)
    jj, ii = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
    px = (ii.reshape(-1).to(dt) + PIXEL_CENTER)[:, None]
    py = (jj.reshape(-1).to(dt) + PIXEL_CENTER)[:, None]
    outs = []
    for c in range(C):
        R, t = viewmats[c, :3, :3].to(dt), viewmats[c, :3, 3].to(dt)
        fx, fy, cx, cy = (Ks[c, 0, 0].item(), Ks[c, 1, 1].item(), Ks[c, 0, 2].item(), Ks[c, 1, 2].item())
        p_all = means @ R.T + t
        # Culled Gaussians are dropped by index (not masked) so no inf/NaN reaches autograd.
        keep = torch.nonzero((p_all[:, 2] > near) & (p_all[:, 2] < far)).squeeze(1)
        p = p_all[keep]
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        u = fx * x / z + cx
        v = fy * y / z + cy
        Sig = covariance_ref(quats[keep], scales[keep])
        cov2 = ewa_covariance_ref(Sig, p, R, fx, fy, cx, cy, W, H)
        a, b, cc = cov2.unbind(-1)
        det = a * cc - b * b
        ok = (det > 0) & torch.isfinite(det) & torch.isfinite(a) & torch.isfinite(cc) & torch.isfinite(u) & torch.isfinite(v)
        sel = torch.nonzero(ok).squeeze(1)
        idx = keep[sel]
        u, v, z = u[sel], v[sel], z[sel]
        cn, r = conic_radius_ref(cov2[sel])
        ca, cb, cc2 = cn.unbind(-1)
        if deg < 0:
            col = shc[idx, 0]
        else:
            campos = -R.T @ t
            dirs = means[idx] - campos
            dirs = dirs / dirs.norm(dim=-1, keepdim=True)
            col = sh_colour_ref(shc[idx], deg, dirs)
        order = torch.argsort(z, stable=True)
        u, v, z, r, ca, cb, cc2, col = (t_[order] for t_ in (u, v, z, r, ca, cb, cc2, col))
        o = opacities[idx[order]]
        mean2d, conic = torch.stack([u, v], -1), torch.stack([ca, cb, cc2], -1)
        f = feats[idx[order]]
        rgbs, fs, zs, As = [], [], [], []
        bgc = background[c].to(dt) if background is not None else torch.zeros(3, dtype=dt, device=dev)
        for s0 in range(0, H * W, chunk):
            X, Y = px[s0 : s0 + chunk], py[s0 : s0 + chunk]
            am, _ = splat_alpha_ref(X, Y, mean2d[None], conic[None], r[None], o[None])
            pas = am > 0
            after = torch.cumprod(1 - am, dim=1)
            incl = pas & (after >= rc.T_MIN)
            e = torch.where(incl, am, torch.zeros_like(am))
            Tc = torch.cumprod(1 - e, dim=1)
            Tb = torch.cat([torch.ones_like(Tc[:, :1]), Tc[:, :-1]], 1)
            w = e * Tb
            Tf = Tc[:, -1:] if Tc.shape[1] else torch.ones_like(X)
            rgbs.append(w @ col + Tf * bgc)
            fs.append(w @ f)
            zs.append(w @ z[:, None])
            As.append(w.sum(1, keepdim=True))
        A = torch.cat(As)
        outs.append(
            (
                torch.cat(rgbs).reshape(H, W, 3),
                torch.cat(fs).reshape(H, W, F),
                (torch.cat(zs) / torch.clamp_min(A, rc.DEPTH_EPS)).reshape(H, W, 1),
                A.reshape(H, W, 1),
            )
        )
    return tuple(torch.stack([o_[k] for o_ in outs]) for k in range(4))
