"""Differentiable Gaussian splatting (Warp kernels in :mod:`mgwarp.kernels.rasterize`, gradients into torch)."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch.autograd.function import once_differentiable

from mgwarp.kernels import rasterize as kr
from mgwarp.kernels import check_float_tensor
from mgwarp.kernels._raster_constants import SH_COEFF_COUNTS, SH_DEGREE_MAX, sh_coeff_count, sh_degree_of
from mgwarp.kernels.camera import check_intrinsics

__all__ = ["RenderResult", "rasterize"]


class RenderResult(NamedTuple):
    """Rendered views; leading dims are [C] (or [B, C] for the batched form)."""

    rgb: torch.Tensor  # [..., H, W, 3]
    features: torch.Tensor  # [..., H, W, F]
    depth: torch.Tensor  # [..., H, W, 1]
    alpha: torch.Tensor  # [..., H, W, 1]


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opac, sh, feats, bg, viewmats, Ks, geo, sh_degree):
        F = feats.shape[1]
        lease = kr.lease(geo, means.dtype, means.device, sh.shape[1], sh_degree, kr.feature_width(F))
        plan = lease.plan
        plan.load(means, quats, scales, opac, sh, feats, bg, viewmats, Ks)
        plan.forward()
        if any(ctx.needs_input_grad):
            ctx.lease = lease  # the plan's buffers stay this forward's until the context is freed
        ctx.F = F
        return plan.rgb.clone(), plan.feat[..., :F].clone(), plan.depth.clone(), plan.alpha.clone()

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rgb, g_feat, g_depth, g_alpha):
        plan = ctx.lease.plan
        plan.backward(g_rgb, g_feat, g_depth, g_alpha)
        d_bg = (plan.T.unsqueeze(-1) * g_rgb).sum((1, 2)) if ctx.needs_input_grad[6] else None  # bg None: False
        return (
            plan.d_means.clone(),
            plan.d_quats.clone(),
            plan.d_scales.clone(),
            plan.d_opac.clone(),
            plan.d_sh.clone(),
            plan.d_feat[:, : ctx.F].clone(),
            d_bg,
            None,
            None,
            None,
            None,
        )


def _empty_render(B, C, N, H, W, F, bg, params):
    """N = 0 or C = 0: background only; the empty parameters still get (empty) gradients."""
    dtype, dev = params[0].dtype, params[0].device
    zero = sum(p.sum() for p in params if p is not None) * 0  # keeps the graph connected to every input
    if bg is None:
        bg = torch.zeros(B * C, 3, dtype=dtype, device=dev)
    rgb = bg.reshape(B * C, 1, 1, 3).expand(B * C, H, W, 3) + zero
    return (
        rgb,
        torch.zeros(B * C, H, W, F, dtype=dtype, device=dev) + zero,
        torch.zeros(B * C, H, W, 1, dtype=dtype, device=dev),
        torch.zeros(B * C, H, W, 1, dtype=dtype, device=dev),
    )


def rasterize(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    *,
    colors: torch.Tensor | None = None,
    sh: torch.Tensor | None = None,
    sh_degree: int | None = None,
    features: torch.Tensor | None = None,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    near: float = 0.1,
    far: float = 4.0,
    background: torch.Tensor | None = None,
) -> RenderResult:
    """Render Gaussians into C views (or B scenes into their own C views each) with exact gradients.

    Shapes, single scene: means [N,3], quats [N,4] (w,x,y,z; need not be unit), scales [N,3] (linear), opacities [N],
    exactly one of colors [N,3] or sh [N,K,3] (K = (d+1)^2 coefficients, sh_degree d in 0..3, inferred from K when
    None), features [N,F] or None (F <= 32), viewmats [C,4,4] world-to-camera (OpenCV), Ks [C,3,3], background [C,3]
    or None (black). Returns rgb [C,H,W,3], features [C,H,W,F] (F = 0 without features), depth [C,H,W,1],
    alpha [C,H,W,1], differentiable w.r.t. means, quats, scales, opacities, colors/sh, features (and background).
    Batched form: every Gaussian argument gets a leading B (means [B,N,3] ...), viewmats [B,C,4,4], Ks [B,C,3,3],
    background [B,C,3]; outputs are [B,C,H,W,...]. All views of all scenes go through one projection, one sort and
    one blending launch. float64 inputs run float64 kernels (for gradcheck); anything else runs in float32.

    The contract (tests pin it against the dense reference ``mgwarp.kernels._torch_ref.rasterize_ref``; the numbers
    below are defined once, in ``mgwarp.kernels._raster_constants``):

    - Camera-space mean p = R mu + t; a Gaussian is culled unless near < z < far (and its projection is finite).
    - 2D covariance by EWA: S' = J R S R^T J^T + 0.3 I with S = (R_q diag(s))(R_q diag(s))^T from the normalized
      quaternion (|q|^2 floored at 1e-30, so q = 0 gives the identity), J evaluated at the clamped point
      tx = z clamp(x/z, -(cx/fx + 0.3 W/(2 fx)), (W - cx)/fx + 0.3 W/(2 fx)), likewise ty with cy, fy, H.
      Culled unless det S' > 0 and finite.
    - Projected mean (fx x/z + cx, fy y/z + cy); pixel (i, j) is sampled at its centre (i + 0.5, j + 0.5).
    - Extent: r = 3 sqrt(lambda_max), lambda_max = (a + c)/2 + sqrt(((a - c)/2)^2 + b^2 + 1e-12) for S' = [[a, b],
      [b, c]]. A Gaussian reaches a pixel only when |px - u| <= r and |py - v| <= r; tile binning (16x16 tiles)
      with one depth sort for all views and scenes only accelerates that test.
    - Front to back in increasing z (ties by Gaussian index): alpha_i = min(0.99, o_i exp(-1/2 d^T S'^-1 d)) with
      d = pixel - mean; skip alpha_i < 1/255; stop before a Gaussian when T (1 - alpha_i) < 1e-4; w_i = alpha_i T.
    - rgb = sum w_i c_i + T_final background; features = sum w_i f_i (no background); alpha = sum w_i;
      depth = sum w_i z_i / max(alpha, 1e-10).
    - SH as in 3DGS (C0 = 0.28209479..., direction from the camera centre to the mean, colour = SH . dir + 0.5,
      clamped at 0) when ``sh`` is given; ``colors`` are used as they are.
    - Degenerate input (behind the camera, zero or huge scale, zero opacity, NaN-free extreme values, N = 0) is culled
      or handled: outputs and gradients never contain NaN or Inf.
    - Gradients are exact for this forward function, including the quaternion normalization and the Jacobian clamp
      (thresholds - culling, the box, 1/255, 0.99, T < 1e-4, the colour clamp - have zero derivative).

    Each geometry (sizes, dtype, device) gets a pooled plan: fixed buffers whose forward and backward are captured
    into graphs after a first eager run. The intersection count is read back once at the end of each forward (the
    only host sync, after all its work is queued); an overflow of the plan's capacity grows it and renders again.
    """
    batched = isinstance(means, torch.Tensor) and means.ndim == 3
    lead = 1 if batched else 0
    check_float_tensor(means, "means", (3,), ndim=2 + lead)
    B = means.shape[0] if batched else 1
    N = means.shape[lead]
    pre = list(means.shape[: lead + 1])  # [N] or [B, N]

    def _check(t, name, tail):
        check_float_tensor(t, name)
        want = pre + list(tail)
        if list(t.shape) != want:
            raise ValueError(f"{name}: expected shape {want} to match means, got {list(t.shape)}")

    _check(quats, "quats", (4,))
    _check(scales, "scales", (3,))
    _check(opacities, "opacities", ())
    if (colors is None) == (sh is None):
        raise ValueError(
            "colors/sh: expected exactly one of colors [N,3] or sh [N,K,3], got " + ("both" if colors is not None else "neither")
        )
    if colors is not None:
        _check(colors, "colors", (3,))
        deg = -1
        shc = colors.unsqueeze(-2)
    else:
        assert sh is not None  # exactly one of colors and sh, checked above
        check_float_tensor(sh, "sh")
        if sh.ndim != 3 + lead or list(sh.shape[: lead + 1]) != pre or sh.shape[-1] != 3:
            raise ValueError(f"sh: expected shape {pre + ['K', 3]} to match means, got {list(sh.shape)}")
        num_sh_coeffs = sh.shape[-2]
        if sh_degree is None:
            if num_sh_coeffs not in SH_COEFF_COUNTS:
                raise ValueError(f"sh: expected K in {SH_COEFF_COUNTS} coefficients to infer sh_degree, got K={num_sh_coeffs}")
            sh_degree = sh_degree_of(num_sh_coeffs)
        if not (0 <= sh_degree <= SH_DEGREE_MAX) or sh_coeff_count(sh_degree) > num_sh_coeffs:
            raise ValueError(f"sh_degree: expected 0..{SH_DEGREE_MAX} with (sh_degree+1)^2 <= K={num_sh_coeffs}, got {sh_degree}")
        deg = sh_degree
        shc = sh
    F = 0
    if features is not None:
        check_float_tensor(features, "features", ndim=2 + lead)
        if list(features.shape[: lead + 1]) != pre:
            raise ValueError(f"features: expected shape {pre + ['F']} to match means, got {list(features.shape)}")
        F = features.shape[-1]
        if F > 32:
            raise ValueError(f"features: expected at most 32 channels, got {F}")
    vpre = [B] if batched else []
    check_float_tensor(viewmats, "viewmats")
    if viewmats.ndim != 3 + lead or list(viewmats.shape[:lead]) != vpre or tuple(viewmats.shape[-2:]) != (4, 4):
        raise ValueError(f"viewmats: expected shape {vpre + ['C', 4, 4]}, got {list(viewmats.shape)}")
    C = viewmats.shape[lead]
    check_float_tensor(Ks, "Ks")
    if list(Ks.shape) != vpre + [C, 3, 3]:
        raise ValueError(f"Ks: expected shape {vpre + [C, 3, 3]} to match viewmats, got {list(Ks.shape)}")
    if N == 0:  # otherwise the projection kernel checks them, read back with the intersection count (no extra sync)
        check_intrinsics(Ks.reshape(-1, 3, 3), "Ks")
    if background is not None:
        check_float_tensor(background, "background")
        if list(background.shape) != vpre + [C, 3]:
            raise ValueError(f"background: expected shape {vpre + [C, 3]}, got {list(background.shape)}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width/height: expected positive sizes, got {width}x{height}")
    if not (0.0 < near < far):
        raise ValueError(f"near/far: expected 0 < near < far, got near={near}, far={far}")

    dev = means.device
    dtype = torch.float64 if means.dtype == torch.float64 else torch.float32  # the kernels' two float types
    V = B * C

    def flat(t, tail):
        return t.to(dev, dtype).reshape([B * N] + list(tail)).contiguous()

    # Features go into the plan's padded buffer as they are; F = 0 (None) leaves it zero.
    feats = torch.zeros(B * N, 0, dtype=dtype, device=dev) if features is None else flat(features, (F,))
    bg = None if background is None else background.to(dev, dtype).reshape(V, 3)
    geo = kr.make_geometry(V, N, C, int(width), int(height), near, far)
    H, W = int(height), int(width)
    params = (
        flat(means, (3,)),
        flat(quats, (4,)),
        flat(scales, (3,)),
        flat(opacities, ()),
        flat(shc, tuple(shc.shape[-2:])),
        feats,
        bg,
    )
    if V == 0 or N == 0:
        rgb, feat, depth, alpha = _empty_render(B, C, N, H, W, F, bg, params)
    else:
        rgb, feat, depth, alpha = _Rasterize.apply(
            *params, viewmats.detach().to(dev, dtype).reshape(V, 4, 4), Ks.detach().to(dev, dtype).reshape(V, 3, 3), geo, deg
        )
    shape = ([B, C] if batched else [C]) + [H, W]
    return RenderResult(
        rgb.reshape(shape + [3]), feat.reshape(shape + [F]), depth.reshape(shape + [1]), alpha.reshape(shape + [1])
    )
