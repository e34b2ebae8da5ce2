"""Tile-based differentiable Gaussian splatting in Warp: projection (EWA + SH), tile binning, front-to-back blending.

A :class:`Plan` holds every buffer of one geometry (views, Gaussians, image size, dtype, device) and runs the stages on
them; the public, autograd-aware entry point is :func:`mgwarp.render.rasterize`, which leases pooled plans.

1. ``stage_project`` - one thread per (view, Gaussian): camera transform, near/far cull, EWA 2D covariance, conic,
   3-sigma box radius, touched-tile rectangle, SH colour. Straight-line code, so its backward
   (``stage_project_backward``) is Warp's generated adjoint, an ``adjoint=True`` launch of the same kernel.
2. ``stage_bin`` - exclusive scan of the per-Gaussian tile counts, one (view*tiles + tile, depth) 64-bit key per
   intersection into a fixed-capacity buffer padded with sentinel keys, ONE stable radix sort over all views and
   scenes, per-tile ranges of the sorted list.
3. ``stage_blend`` / ``stage_blend_backward`` - one thread per pixel walking its tile's list front to back (and back
   to front for the hand-written backward, which recovers T by division and accumulates with atomics).

The rules both directions must agree on are named ``@wp.func`` pieces (:func:`pieces`): the pixel of a blend thread, the
alpha of a splat at a pixel with its cut-offs, the 3D covariance, the EWA projection to a 2D conic, the SH colour. Each
has a torch twin in ``kernels/_torch_ref.py`` (which ``rasterize_ref`` is built from) and a test against it.

The forward (1-3) and the backward each run eagerly once per plan, then as one captured graph (CUDA graph, or Warp's
CPU operation stream). The intersection count is read back at the end of the forward; an overflow grows the capacity.

Views are flattened: view ``v`` of a batch of B scenes with C views each belongs to scene ``v // C``; Gaussian ``n`` of
that scene is row ``(v // C) * N + n`` of the parameter arrays and row ``v * N + n`` of the per-view arrays.

Kernels and pieces are built per float type (float32 for use, float64 for gradcheck) and, for blending, per padded
feature width, by closures compiled as their own Warp modules; they are cached here.
"""

# No `from __future__ import annotations`: closure kernels need their annotations evaluated eagerly.

import contextlib
import warnings
from types import SimpleNamespace
from typing import NamedTuple

import torch

from ._backend import require_warp

require_warp("Gaussian splatting (mgwarp.render: the Gaussian losses loss.geo/sem/dyna, previews, mg render)")

import warp as wp  # noqa: E402

from . import _bridge  # noqa: E402
from .camera import PIXEL_CENTER  # noqa: E402

TILE = 16  # tile side in pixels; one tile = 256 pixels = one CUDA block of the blending kernels
TILE_PIXELS = TILE * TILE
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
COV_BLUR = 0.3  # added to the 2D covariance diagonal (low-pass filter of EWA splatting)
CLAMP_MARGIN = 0.3  # Jacobian evaluated at x/z clamped to the view frustum widened by 30 % of the half-width
SIGMA_EXTENT = 3.0
QUAT_EPS2 = 1e-30  # |q|^2 floor of the quaternion normalization (zero quaternion -> identity rotation)
DISC_EPS = 1e-12  # keeps the eigenvalue square root differentiable for isotropic splats (its adjoint is 0 * finite)
DEPTH_EPS = 1e-10  # depth = sum(w z) / max(alpha, DEPTH_EPS)
DEPTH_KEY_LEVELS = 2147483647.0  # depth quantised into 31 bits of the sort key, between near and far
# Sort key = (view * tiles_per_view + tile) * TILE_KEY_SHIFT + depth key: the tile index sits above the depth's 32 bits.
TILE_KEY_BITS = 32
TILE_KEY_SHIFT = 1 << TILE_KEY_BITS

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)
# Scalar names for use inside kernels (Warp cannot index Python tuples in kernel code).
SH_C2_0, SH_C2_1, SH_C2_2, SH_C2_3, SH_C2_4 = SH_C2
SH_C3_0, SH_C3_1, SH_C3_2, SH_C3_3, SH_C3_4, SH_C3_5, SH_C3_6 = SH_C3


def feature_width(F: int) -> int:
    """Feature channels as compiled: at least 1, rounded up to a multiple of 4 (fewer kernel variants to build)."""
    return max(4, (F + 3) // 4 * 4)


# ------------------------------------------------------------------------------------------- the named pieces
# Integer pieces (one version for every float type).


@wp.func(module="unique", inline=True)
def pixel_of_thread(tid: int, tiles_x: int, tiles_per_view: int, width: int, height: int):
    """(tile of all views tv, view v, column i, row j, flat pixel index) of blend thread ``tid``. A thread of a partial
    tile lies outside the image (i >= width or j >= height; its index is meaningless): the kernels return on that test
    first. Threads are laid out tile-major (TILE_PIXELS consecutive threads = one tile, row-major inside it), so each
    CUDA warp walks one tile's list. Branch-free on purpose: with the index set to -1 outside in here (an ``if`` in the
    function) the forward blend ran 18-20 % slower on an H100 and an H200 (docs/benchmarks.md)."""
    tv = tid // TILE_PIXELS
    lp = tid - tv * TILE_PIXELS
    v = tv // tiles_per_view
    tile = tv - v * tiles_per_view
    tyi = tile // tiles_x
    i = (tile - tyi * tiles_x) * TILE + lp % TILE
    j = tyi * TILE + lp // TILE
    return tv, v, i, j, (v * height + j) * width + i


@wp.func(module="unique", inline=True)
def tile_key(tile: wp.int64, depth_key: wp.int64):
    """The 64-bit sort key of one (view-tile, depth) intersection."""
    return tile * wp.int64(TILE_KEY_SHIFT) + depth_key


@wp.func(module="unique", inline=True)
def tile_of_key(key: wp.int64):
    return int(key // wp.int64(TILE_KEY_SHIFT))


_pieces_cache: dict = {}


def pieces(F) -> SimpleNamespace:
    """The float-typed ``@wp.func`` pieces for float type F (wp.float32 / wp.float64), shared by the kernels:

    - ``splat_alpha(xy, conic, radius, opac, g, o_row, px, py) -> (alpha, G, dx, dy)``: splat ``g`` at pixel centre
      (px, py); alpha = min(ALPHA_MAX, opac * G), G = exp(-d^T conic d / 2), d = pixel - mean. alpha is 0 where the
      splat is skipped: outside its 3-sigma box (then G is 0 too) or alpha < ALPHA_MIN. The blend loops call its two
      halves, ``splat_offset(xy, radius, g, px, py) -> (inside box, dx, dy)`` and ``splat_gauss(conic, opac, g, o_row,
      dx, dy) -> (alpha, G)``, and skip a splat outside its box before its exp is evaluated (6 % of the forward blend on
      an H100 against one ``splat_alpha`` call per splat, docs/benchmarks.md).
    - ``covariance(q, s) -> mat33``: world covariance (R S)(R S)^T of the normalized quaternion (w, x, y, z) and scales.
    - ``ewa_covariance(Sigma, pcx, pcy, pcz, VM, fx, fy, cx, cy, width, height) -> vec3``: the blurred 2D covariance
      (a, b, c) = J W Sigma W^T J^T + COV_BLUR I of a camera-frame mean, J taken at x/z, y/z clamped to the widened frustum.
    - ``conic_radius(cov2, det) -> (conic vec3, radius)``: inverse 2D covariance and the SIGMA_EXTENT box half-size.
    - ``sh_colour(sh, row, degree, dir) -> vec3``: 3DGS colour max(SH(dir) + 0.5, 0) for a unit view direction.
    """
    if F in _pieces_cache:
        return _pieces_cache[F]
    vec2 = wp.types.vector(2, F)
    vec3 = wp.types.vector(3, F)
    vec4 = wp.types.vector(4, F)
    mat33 = wp.types.matrix((3, 3), F)
    mat44 = wp.types.matrix((4, 4), F)

    @wp.func(module="unique", inline=True)
    def splat_offset(xy: wp.array(dtype=vec2), radius: wp.array(dtype=F), g: int, px: F, py: F):
        m = xy[g]
        dx = px - m[0]
        dy = py - m[1]
        r = radius[g]
        return wp.abs(dx) <= r and wp.abs(dy) <= r, dx, dy

    @wp.func(module="unique", inline=True)
    def splat_gauss(conic: wp.array(dtype=vec3), opac: wp.array(dtype=F), g: int, o_row: int, dx: F, dy: F):
        cn = conic[g]
        G = wp.exp(F(-0.5) * (cn[0] * dx * dx + cn[2] * dy * dy) - cn[1] * dx * dy)
        alpha = wp.min(F(ALPHA_MAX), opac[o_row] * G)
        if alpha < F(ALPHA_MIN):
            alpha = F(0.0)
        return alpha, G

    @wp.func(module="unique", inline=True)
    def splat_alpha(
        xy: wp.array(dtype=vec2),
        conic: wp.array(dtype=vec3),
        radius: wp.array(dtype=F),
        opac: wp.array(dtype=F),
        g: int,
        o_row: int,
        px: F,
        py: F,
    ):
        alpha = F(0.0)
        G = F(0.0)
        inside, dx, dy = splat_offset(xy, radius, g, px, py)
        if inside:
            alpha, G = splat_gauss(conic, opac, g, o_row, dx, dy)
        return alpha, G, dx, dy

    @wp.func(module="unique", inline=True)
    def covariance(q: vec4, s: vec3):
        qn = q / wp.sqrt(wp.max(wp.dot(q, q), F(QUAT_EPS2)))
        qw = qn[0]
        qx = qn[1]
        qy = qn[2]
        qz = qn[3]
        one = F(1.0)
        two = F(2.0)
        M = mat33(
            (one - two * (qy * qy + qz * qz)) * s[0],
            two * (qx * qy - qw * qz) * s[1],
            two * (qx * qz + qw * qy) * s[2],
            two * (qx * qy + qw * qz) * s[0],
            (one - two * (qx * qx + qz * qz)) * s[1],
            two * (qy * qz - qw * qx) * s[2],
            two * (qx * qz - qw * qy) * s[0],
            two * (qy * qz + qw * qx) * s[1],
            (one - two * (qx * qx + qy * qy)) * s[2],
        )
        return M * wp.transpose(M)

    @wp.func(module="unique", inline=True)
    def ewa_covariance(
        Sigma: mat33, pcx: F, pcy: F, pcz: F, VM: mat44, fx: F, fy: F, cx: F, cy: F, width: int, height: int
    ):
        one = F(1.0)
        two = F(2.0)
        zero = F(0.0)
        Wf = F(width)
        Hf = F(height)
        mx = F(CLAMP_MARGIN) * Wf / (two * fx)
        my = F(CLAMP_MARGIN) * Hf / (two * fy)
        tx = pcz * wp.clamp(pcx / pcz, -(cx / fx + mx), (Wf - cx) / fx + mx)
        ty = pcz * wp.clamp(pcy / pcz, -(cy / fy + my), (Hf - cy) / fy + my)
        iz = one / pcz
        J = mat33(fx * iz, zero, -fx * tx * iz * iz, zero, fy * iz, -fy * ty * iz * iz, zero, zero, zero)
        Rv = mat33(VM[0, 0], VM[0, 1], VM[0, 2], VM[1, 0], VM[1, 1], VM[1, 2], VM[2, 0], VM[2, 1], VM[2, 2])
        T = J * Rv
        cov = T * Sigma * wp.transpose(T)
        return vec3(cov[0, 0] + F(COV_BLUR), cov[0, 1], cov[1, 1] + F(COV_BLUR))

    @wp.func(module="unique", inline=True)
    def conic_radius(cov2: vec3, det: F):
        a = cov2[0]
        b = cov2[1]
        c = cov2[2]
        half = F(0.5)
        d = (a - c) * half
        lam = (a + c) * half + wp.sqrt(d * d + b * b + F(DISC_EPS))
        return vec3(c / det, -b / det, a / det), F(SIGMA_EXTENT) * wp.sqrt(lam)

    @wp.func(module="unique", inline=True)
    def sh_colour(sh: wp.array2d(dtype=vec3), row: int, degree: int, dv: vec3):
        x = dv[0]
        y = dv[1]
        z = dv[2]
        two = F(2.0)
        col = F(SH_C0) * sh[row, 0]
        if degree > 0:
            col = col + F(SH_C1) * (-y * sh[row, 1] + z * sh[row, 2] - x * sh[row, 3])
            if degree > 1:
                xx = x * x
                yy = y * y
                zz = z * z
                col = col + (
                    F(SH_C2_0) * (x * y) * sh[row, 4]
                    + F(SH_C2_1) * (y * z) * sh[row, 5]
                    + F(SH_C2_2) * (two * zz - xx - yy) * sh[row, 6]
                    + F(SH_C2_3) * (x * z) * sh[row, 7]
                    + F(SH_C2_4) * (xx - yy) * sh[row, 8]
                )
                if degree > 2:
                    col = col + (
                        F(SH_C3_0) * y * (F(3.0) * xx - yy) * sh[row, 9]
                        + F(SH_C3_1) * (x * y) * z * sh[row, 10]
                        + F(SH_C3_2) * y * (F(4.0) * zz - xx - yy) * sh[row, 11]
                        + F(SH_C3_3) * z * (two * zz - F(3.0) * xx - F(3.0) * yy) * sh[row, 12]
                        + F(SH_C3_4) * x * (F(4.0) * zz - xx - yy) * sh[row, 13]
                        + F(SH_C3_5) * z * (xx - yy) * sh[row, 14]
                        + F(SH_C3_6) * x * (xx - F(3.0) * yy) * sh[row, 15]
                    )
        half = F(0.5)
        zero = F(0.0)
        return vec3(wp.max(col[0] + half, zero), wp.max(col[1] + half, zero), wp.max(col[2] + half, zero))

    _pieces_cache[F] = SimpleNamespace(splat_offset=splat_offset, splat_gauss=splat_gauss, splat_alpha=splat_alpha,
                                       covariance=covariance, ewa_covariance=ewa_covariance, conic_radius=conic_radius,
                                       sh_colour=sh_colour)
    return _pieces_cache[F]


# ------------------------------------------------------------------------------------------- kernels
_project_cache: dict = {}
_blend_cache: dict = {}


def _project_kernels(F):
    """(project, emit) kernels for float type F."""
    if F in _project_cache:
        return _project_cache[F]
    vec2 = wp.types.vector(2, F)
    vec3 = wp.types.vector(3, F)
    vec4 = wp.types.vector(4, F)
    mat33 = wp.types.matrix((3, 3), F)
    mat44 = wp.types.matrix((4, 4), F)
    TS = F(float(TILE))
    P = pieces(F)
    covariance, ewa_covariance, conic_radius, sh_colour = P.covariance, P.ewa_covariance, P.conic_radius, P.sh_colour

    @wp.kernel(module="unique")
    def project_kernel(
        means: wp.array(dtype=vec3),
        quats: wp.array(dtype=vec4),
        scales: wp.array(dtype=vec3),
        sh: wp.array2d(dtype=vec3),
        viewmats: wp.array(dtype=mat44),
        Ks: wp.array(dtype=mat33),
        N: int,
        views_per_scene: int,
        sh_degree: int,
        width: int,
        height: int,
        near: F,
        far: F,
        tiles_x: int,
        tiles_y: int,
        xy: wp.array(dtype=vec2),
        conic: wp.array(dtype=vec3),
        rgbz: wp.array(dtype=vec4),
        radius: wp.array(dtype=F),
        rect: wp.array(dtype=wp.vec4i),
        count: wp.array(dtype=wp.int32),
        stats: wp.array(dtype=wp.int32),
    ):
        v, n = wp.tid()
        g = v * N + n
        src = (v // views_per_scene) * N + n
        count[g] = 0
        rect[g] = wp.vec4i(0, 0, 0, 0)
        if n == 0:
            # Bad intrinsics are reported through stats[1] (1 + view), read with the capacity check: no extra sync.
            K0 = Ks[v]
            if not (K0[0, 0] != F(0.0) and K0[1, 1] != F(0.0) and wp.isfinite(K0[0, 0]) and wp.isfinite(K0[1, 1])):
                wp.atomic_max(stats, 1, v + 1)
        VM = viewmats[v]
        mu = means[src]
        pcx = VM[0, 0] * mu[0] + VM[0, 1] * mu[1] + VM[0, 2] * mu[2] + VM[0, 3]
        pcy = VM[1, 0] * mu[0] + VM[1, 1] * mu[1] + VM[1, 2] * mu[2] + VM[1, 3]
        pcz = VM[2, 0] * mu[0] + VM[2, 1] * mu[1] + VM[2, 2] * mu[2] + VM[2, 3]
        # Cull first, before any division by z, so neither the forward nor the replayed adjoint sees 1/0.
        if not (pcz > near and pcz < far):
            return
        K = Ks[v]
        fx = K[0, 0]
        fy = K[1, 1]
        cx = K[0, 2]
        cy = K[1, 2]
        u = fx * pcx / pcz + cx
        vv = fy * pcy / pcz + cy
        if not (wp.isfinite(u) and wp.isfinite(vv)):
            return

        Sigma = covariance(quats[src], scales[src])
        cov2 = ewa_covariance(Sigma, pcx, pcy, pcz, VM, fx, fy, cx, cy, width, height)
        a = cov2[0]
        b = cov2[1]
        c = cov2[2]
        det = a * c - b * b
        zero = F(0.0)
        if not (det > zero and wp.isfinite(det) and wp.isfinite(a) and wp.isfinite(c)):
            return
        cn, r = conic_radius(cov2, det)
        # Tile rectangle [x0, x1) x [y0, y1) of the 3-sigma box; clamped in floating point before the int cast.
        one = F(1.0)
        x0 = int(wp.clamp(wp.floor((u - r) / TS), zero, F(tiles_x)))
        x1 = int(wp.clamp(wp.floor((u + r) / TS) + one, zero, F(tiles_x)))
        y0 = int(wp.clamp(wp.floor((vv - r) / TS), zero, F(tiles_y)))
        y1 = int(wp.clamp(wp.floor((vv + r) / TS) + one, zero, F(tiles_y)))
        if x1 <= x0 or y1 <= y0:
            return

        # Colour: as given (sh_degree < 0) or 3DGS spherical harmonics along the camera-to-mean direction.
        col = sh[src, 0]
        if sh_degree >= 0:
            # camera centre = -R^T t
            ccx = -(VM[0, 0] * VM[0, 3] + VM[1, 0] * VM[1, 3] + VM[2, 0] * VM[2, 3])
            ccy = -(VM[0, 1] * VM[0, 3] + VM[1, 1] * VM[1, 3] + VM[2, 1] * VM[2, 3])
            ccz = -(VM[0, 2] * VM[0, 3] + VM[1, 2] * VM[1, 3] + VM[2, 2] * VM[2, 3])
            dv = vec3(mu[0] - ccx, mu[1] - ccy, mu[2] - ccz)
            col = sh_colour(sh, src, sh_degree, dv / wp.length(dv))

        xy[g] = vec2(u, vv)
        conic[g] = cn
        rgbz[g] = vec4(col[0], col[1], col[2], pcz)
        radius[g] = r
        rect[g] = wp.vec4i(x0, y0, x1, y1)
        count[g] = (x1 - x0) * (y1 - y0)

    @wp.kernel(module="unique", enable_backward=False)
    def emit_kernel(
        rect: wp.array(dtype=wp.vec4i),
        count: wp.array(dtype=wp.int32),
        offsets: wp.array(dtype=wp.int32),
        rgbz: wp.array(dtype=vec4),
        N: int,
        near: F,
        far: F,
        tiles_per_view: int,
        tiles_x: int,
        capacity: int,
        keys: wp.array(dtype=wp.int64),
        vals: wp.array(dtype=wp.int32),
    ):
        g = wp.tid()
        if count[g] == 0:
            return
        v = g // N
        # Depth into 31 bits: finer than float32's spacing over (near, far), so the order equals the float order.
        levels = wp.float64(DEPTH_KEY_LEVELS)
        zq = (wp.float64(rgbz[g][3]) - wp.float64(near)) / (wp.float64(far) - wp.float64(near)) * levels
        dkey = wp.int64(wp.clamp(zq, wp.float64(0.0), levels))
        rc = rect[g]
        k = offsets[g]
        for ty in range(rc[1], rc[3]):
            for tx in range(rc[0], rc[2]):
                if k < capacity:
                    keys[k] = tile_key(wp.int64(v * tiles_per_view + ty * tiles_x + tx), dkey)
                    vals[k] = g
                k += 1

    _project_cache[F] = (project_kernel, emit_kernel)
    return _project_cache[F]


@wp.kernel(enable_backward=False)
def _pad_kernel(
    offsets: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    last: int,
    sentinel: wp.int64,
    keys: wp.array(dtype=wp.int64),
    stats: wp.array(dtype=wp.int32),
):
    """Sentinel keys (tile = V * tiles, past every real tile) after the last intersection; stats[0] = intersections."""
    i = wp.tid()
    total = offsets[last] + count[last]
    if i == 0:
        stats[0] = total
    if i >= total:
        keys[i] = sentinel


@wp.kernel(enable_backward=False)
def _tile_ranges_kernel(
    keys: wp.array(dtype=wp.int64), n: int, tiles: int, start: wp.array(dtype=wp.int32), end: wp.array(dtype=wp.int32)
):
    i = wp.tid()
    t = tile_of_key(keys[i])
    if t >= tiles:  # sentinel
        return
    if i == 0:
        start[t] = i
    elif tile_of_key(keys[i - 1]) != t:
        start[t] = i
    if i == n - 1:
        end[t] = i + 1
    elif tile_of_key(keys[i + 1]) != t:
        end[t] = i + 1


def _blend_kernels(F, FP: int):
    """(forward, backward) blending kernels for float type F and FP feature channels."""
    key = (F, FP)
    if key in _blend_cache:
        return _blend_cache[key]
    vec2 = wp.types.vector(2, F)
    vec3 = wp.types.vector(3, F)
    vec4 = wp.types.vector(4, F)
    vecf = wp.types.vector(FP, F)
    splat_offset = pieces(F).splat_offset
    splat_gauss = pieces(F).splat_gauss

    @wp.kernel(module="unique", enable_backward=False)
    def blend_fwd(
        start: wp.array(dtype=wp.int32),
        end: wp.array(dtype=wp.int32),
        vals: wp.array(dtype=wp.int32),
        xy: wp.array(dtype=vec2),
        conic: wp.array(dtype=vec3),
        rgbz: wp.array(dtype=vec4),
        radius: wp.array(dtype=F),
        opac: wp.array(dtype=F),
        feats: wp.array(dtype=vecf),
        bg: wp.array(dtype=vec3),
        N: int,
        views_per_scene: int,
        width: int,
        height: int,
        tiles_x: int,
        tiles_per_view: int,
        out_rgb: wp.array(dtype=vec3),
        out_feat: wp.array(dtype=vecf),
        out_depth: wp.array(dtype=F),
        out_alpha: wp.array(dtype=F),
        out_T: wp.array(dtype=F),
        out_last: wp.array(dtype=wp.int32),
    ):
        tv, v, i, j, pix = pixel_of_thread(wp.tid(), tiles_x, tiles_per_view, width, height)
        if i >= width or j >= height:
            return
        px = F(i) + F(PIXEL_CENTER)
        py = F(j) + F(PIXEL_CENTER)
        src_shift = (v // views_per_scene) * N - v * N
        s = start[tv]
        e = end[tv]
        T = F(1.0)
        acc_c = vec3()
        acc_f = vecf()
        acc_z = F(0.0)
        acc_a = F(0.0)
        last = s
        for k in range(s, e):
            g = vals[k]
            inside, dx, dy = splat_offset(xy, radius, g, px, py)
            if not inside:
                continue
            alpha, G = splat_gauss(conic, opac, g, g + src_shift, dx, dy)
            if alpha == F(0.0):
                continue
            Tn = T * (F(1.0) - alpha)
            if Tn < F(T_MIN):
                break
            w = alpha * T
            cz = rgbz[g]
            acc_c = acc_c + w * vec3(cz[0], cz[1], cz[2])
            acc_z = acc_z + w * cz[3]
            acc_a = acc_a + w
            acc_f = acc_f + w * feats[g + src_shift]
            T = Tn
            last = k + 1
        out_rgb[pix] = acc_c + T * bg[v]
        out_feat[pix] = acc_f
        out_alpha[pix] = acc_a
        out_depth[pix] = acc_z / wp.max(acc_a, F(DEPTH_EPS))
        out_T[pix] = T
        out_last[pix] = last

    @wp.kernel(module="unique", enable_backward=False)
    def blend_bwd(
        start: wp.array(dtype=wp.int32),
        vals: wp.array(dtype=wp.int32),
        xy: wp.array(dtype=vec2),
        conic: wp.array(dtype=vec3),
        rgbz: wp.array(dtype=vec4),
        radius: wp.array(dtype=F),
        opac: wp.array(dtype=F),
        feats: wp.array(dtype=vecf),
        bg: wp.array(dtype=vec3),
        N: int,
        views_per_scene: int,
        width: int,
        height: int,
        tiles_x: int,
        tiles_per_view: int,
        out_depth: wp.array(dtype=F),
        out_alpha: wp.array(dtype=F),
        out_T: wp.array(dtype=F),
        out_last: wp.array(dtype=wp.int32),
        g_rgb: wp.array(dtype=vec3),
        g_feat: wp.array(dtype=vecf),
        g_depth: wp.array(dtype=F),
        g_alpha: wp.array(dtype=F),
        d_xy: wp.array(dtype=vec2),
        d_conic: wp.array(dtype=vec3),
        d_rgbz: wp.array(dtype=vec4),
        d_opac: wp.array(dtype=F),
        d_feat: wp.array(dtype=vecf),
    ):
        tv, v, i, j, pix = pixel_of_thread(wp.tid(), tiles_x, tiles_per_view, width, height)
        if i >= width or j >= height:
            return
        px = F(i) + F(PIXEL_CENTER)
        py = F(j) + F(PIXEL_CENTER)
        src_shift = (v // views_per_scene) * N - v * N
        s = start[tv]
        last = out_last[pix]
        T = out_T[pix]
        A = out_alpha[pix]
        gc = g_rgb[pix]
        gf = g_feat[pix]
        # depth = Z / max(A, eps): Z gets gd / max(A, eps), A gets -gd * depth / A where A > eps.
        gd = g_depth[pix]
        gz = gd / wp.max(A, F(DEPTH_EPS))
        ga = g_alpha[pix]
        if A > F(DEPTH_EPS):
            ga = ga - gd * out_depth[pix] / A
        # Suffix sums S of what lies behind the current splat (background for rgb, 0 for the rest).
        S_c = bg[v]
        S_f = vecf()
        S_z = F(0.0)
        S_a = F(0.0)
        one = F(1.0)
        for kk in range(last - s):
            k = last - 1 - kk
            g = vals[k]
            inside, dx, dy = splat_offset(xy, radius, g, px, py)
            if not inside:
                continue
            alpha, G = splat_gauss(conic, opac, g, g + src_shift, dx, dy)
            if alpha == F(0.0):
                continue
            T = T / (one - alpha)  # transmittance in front of this splat
            w = alpha * T
            cz = rgbz[g]
            c = vec3(cz[0], cz[1], cz[2])
            f = feats[g + src_shift]
            wp.atomic_add(d_rgbz, g, vec4(w * gc[0], w * gc[1], w * gc[2], w * gz))
            wp.atomic_add(d_feat, g + src_shift, w * gf)
            dalpha = T * (wp.dot(c - S_c, gc) + wp.dot(f - S_f, gf) + (cz[3] - S_z) * gz + (one - S_a) * ga)
            S_c = alpha * c + (one - alpha) * S_c
            S_f = alpha * f + (one - alpha) * S_f
            S_z = alpha * cz[3] + (one - alpha) * S_z
            S_a = alpha + (one - alpha) * S_a
            o = opac[g + src_shift]
            if o * G < F(ALPHA_MAX):  # alpha not clamped: it depends on o and the Gaussian
                wp.atomic_add(d_opac, g + src_shift, dalpha * G)
                dp = dalpha * o * G
                cn = conic[g]
                wp.atomic_add(d_conic, g, vec3(F(-0.5) * dx * dx * dp, -dx * dy * dp, F(-0.5) * dy * dy * dp))
                # d = pixel - mean, so d/dmean = -d/dd
                wp.atomic_add(d_xy, g, vec2(dp * (cn[0] * dx + cn[1] * dy), dp * (cn[1] * dx + cn[2] * dy)))

    _blend_cache[key] = (blend_fwd, blend_bwd)
    return _blend_cache[key]


def wp_float(dtype: torch.dtype):
    if dtype == torch.float64:
        return wp.float64
    if dtype == torch.float32:
        return wp.float32
    raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")


def _vec(n, dt):
    return wp.types.vector(n, dt)


class Geometry(NamedTuple):
    V: int  # views, all scenes together
    N: int  # Gaussians per scene
    views_per_scene: int
    width: int
    height: int
    tiles_x: int
    tiles_y: int
    near: float
    far: float

    @property
    def tiles_per_view(self) -> int:
        return self.tiles_x * self.tiles_y


def make_geometry(V, N, views_per_scene, width, height, near, far) -> Geometry:
    return Geometry(V, N, views_per_scene, width, height, -(-width // TILE), -(-height // TILE), float(near), float(far))


#: Capture each plan's forward and backward into a graph (CUDA graph / Warp's CPU op stream) after one eager run.
#: Tests switch it off to compare the two paths.
CAPTURE = True
#: Pooled plans per geometry; a forward that finds all of them leased (awaiting their backward) gets a throwaway one.
POOL_SIZE = 8

_plans: dict = {}


def clear_plans() -> None:
    """Free every pooled plan (their buffers and graphs)."""
    _plans.clear()


class Plan:
    """Everything one render and its backward need, allocated once per geometry and reused.

    Inputs are copied into the plan's own buffers, so every launch sees the same pointers: the forward (project, scan,
    emit, pad, one sort, tile ranges, blend) and the backward (blend backward, projection adjoint) are each captured
    into one graph after a first eager run and replayed afterwards. The intersection buffers have a fixed capacity;
    the count is read back once at the end of the forward (after all of its work is queued) and a forward that
    overflowed grows the capacity and runs again, so results are always exact.
    """

    def __init__(self, geo: Geometry, dtype, device, K: int, sh_degree: int, FP: int, capacity: int | None = None,
                 capture: bool = True):
        self.geo, self.dtype, self.device = geo, dtype, torch.device(device)
        self.K, self.sh_degree, self.FP = K, int(sh_degree), FP
        self.F = F = wp_float(dtype)
        self.capture = capture
        self.busy = False
        self._feat_cols = self._gfeat_cols = 0  # feature channels the last render wrote (the rest are zero)
        V, N, H, W = geo.V, geo.N, geo.height, geo.width
        BN, VN, VT = (V // geo.views_per_scene) * N, V * N, V * geo.tiles_per_view
        self.VT = VT

        def z(*shape, dt=dtype):
            return torch.zeros(*shape, dtype=dt, device=self.device)

        i32 = torch.int32
        # inputs
        self.means, self.quats, self.scales, self.opac = z(BN, 3), z(BN, 4), z(BN, 3), z(BN)
        self.sh, self.feats, self.bg = z(BN, K, 3), z(BN, FP), z(V, 3)
        self.viewmats, self.Ks = z(V, 4, 4), z(V, 3, 3)
        # projection (per view and Gaussian) and binning
        self.xy, self.conic, self.rgbz, self.radius = z(VN, 2), z(VN, 3), z(VN, 4), z(VN)
        self.rect, self.count, self.offsets = z(VN, 4, dt=i32), z(VN, dt=i32), z(VN, dt=i32)
        self.start, self.end = z(VT, dt=i32), z(VT, dt=i32)
        self.stats = z(2, dt=i32)  # [intersections, 1 + a view with bad intrinsics (0: none)]
        # outputs
        self.rgb, self.feat = z(V, H, W, 3), z(V, H, W, FP)
        self.depth, self.alpha, self.T, self.last = z(V, H, W, 1), z(V, H, W, 1), z(V, H, W), z(V, H, W, dt=i32)
        # backward: upstream gradients in, per-view gradients, parameter gradients out
        self.g_rgb, self.g_feat, self.g_depth, self.g_alpha = z(V, H, W, 3), z(V, H, W, FP), z(V, H, W, 1), z(V, H, W, 1)
        self.d_xy, self.d_conic, self.d_rgbz, self.d_radius = z(VN, 2), z(VN, 3), z(VN, 4), z(VN)
        self.d_opac, self.d_feat = z(BN), z(BN, FP)
        self.d_means, self.d_quats, self.d_scales, self.d_sh = z(BN, 3), z(BN, 4), z(BN, 3), z(BN, K, 3)

        _bridge.init()
        self.wdev = wp.device_from_torch(self.device)
        self._cap_stream = wp.Stream(self.wdev) if self.wdev.is_cuda else None
        self._build_args()
        self._alloc_sort(capacity or max(1024, 4 * VN))

    # ------------------------------------------------------------------ buffers and launch arguments (built once)
    def _build_args(self):
        F, FP, geo = self.F, self.FP, self.geo
        w = _bridge.to_wp
        v2, v3, v4, vf = _vec(2, F), _vec(3, F), _vec(4, F), _vec(FP, F)
        self.w_count, self.w_offsets, self.w_stats = w(self.count), w(self.offsets), w(self.stats)
        self.w_start, self.w_end = w(self.start), w(self.end)
        proj_in = [w(self.means, v3), w(self.quats, v4), w(self.scales, v3), w(self.sh, v3),
                   w(self.viewmats, wp.types.matrix((4, 4), F)), w(self.Ks, wp.types.matrix((3, 3), F)),
                   geo.N, geo.views_per_scene, self.sh_degree, geo.width, geo.height, geo.near, geo.far,
                   geo.tiles_x, geo.tiles_y]
        proj_out = [w(self.xy, v2), w(self.conic, v3), w(self.rgbz, v4), w(self.radius), w(self.rect, wp.vec4i),
                    self.w_count, self.w_stats]
        self.proj_in, self.proj_out = proj_in, proj_out
        self.proj_adj_in = [w(self.d_means, v3), w(self.d_quats, v4), w(self.d_scales, v3), w(self.d_sh, v3),
                            None, None, 0, 0, 0, 0, 0, 0.0, 0.0, 0, 0]
        # The adjoint replays the forward, which rewrites its outputs with the same values (each thread its own entry).
        self.proj_adj_out = [w(self.d_xy, v2), w(self.d_conic, v3), w(self.d_rgbz, v4), w(self.d_radius), None, None,
                             None]
        blend_common = [w(self.opac), w(self.feats, vf), w(self.bg, v3), geo.N, geo.views_per_scene, geo.width,
                        geo.height, geo.tiles_x, geo.tiles_per_view]
        self.blend_geom = [proj_out[0], proj_out[1], proj_out[2], proj_out[3]] + blend_common
        self.fwd_out = [w(self.rgb.view(-1, 3), v3), w(self.feat.view(-1, FP), vf), w(self.depth.view(-1)),
                        w(self.alpha.view(-1)), w(self.T.view(-1)), w(self.last.view(-1))]
        self.bwd_in = [w(self.depth.view(-1)), w(self.alpha.view(-1)), w(self.T.view(-1)), w(self.last.view(-1)),
                       w(self.g_rgb.view(-1, 3), v3), w(self.g_feat.view(-1, FP), vf), w(self.g_depth.view(-1)),
                       w(self.g_alpha.view(-1))]
        self.bwd_out = [self.proj_adj_out[0], self.proj_adj_out[1], self.proj_adj_out[2], w(self.d_opac),
                        w(self.d_feat, vf)]
        self.zero_fwd = [self.w_stats, self.w_start, self.w_end]
        self.zero_bwd = self.bwd_out + [self.proj_adj_out[3]] + self.proj_adj_in[:4]

    def _alloc_sort(self, capacity: int):
        self.capacity = int(capacity)
        # radix_sort_pairs needs room for 2 * count elements
        self.keys = torch.empty(2 * self.capacity, dtype=torch.int64, device=self.device)
        self.vals = torch.empty(2 * self.capacity, dtype=torch.int32, device=self.device)
        self.w_keys, self.w_vals = _bridge.to_wp(self.keys), _bridge.to_wp(self.vals)
        # Sort only the bits in use: the depth's and enough for the (view, tile) index up to the sentinel.
        self.end_bit = min(TILE_KEY_BITS + max(1, self.VT.bit_length()), 63)
        self.graphs, self.warm = {}, set()

    # ------------------------------------------------------------------ stages (launched on the current Warp stream)
    def _launch(self, kernel, dim, inputs, outputs=()):
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=list(outputs), device=self.wdev)

    def stage_project(self):
        for a in self.zero_fwd:
            a.zero_()
        project_kernel, _ = _project_kernels(self.F)
        self._launch(project_kernel, (self.geo.V, self.geo.N), self.proj_in, self.proj_out)

    def stage_bin(self):
        geo, VN = self.geo, self.geo.V * self.geo.N
        _, emit_kernel = _project_kernels(self.F)
        wp.utils.array_scan(self.w_count, self.w_offsets, inclusive=False)
        self._launch(emit_kernel, VN, [self.proj_out[4], self.w_count, self.w_offsets, self.proj_out[2], geo.N, geo.near,
                                       geo.far, geo.tiles_per_view, geo.tiles_x, self.capacity], [self.w_keys, self.w_vals])
        sentinel = self.VT * TILE_KEY_SHIFT
        self._launch(_pad_kernel, self.capacity, [self.w_offsets, self.w_count, VN - 1, sentinel], [self.w_keys, self.w_stats])
        wp.utils.radix_sort_pairs(self.w_keys, self.w_vals, self.capacity, 0, self.end_bit)
        self._launch(_tile_ranges_kernel, self.capacity, [self.w_keys, self.capacity, self.VT], [self.w_start, self.w_end])

    def stage_blend(self):
        fwd = _blend_kernels(self.F, self.FP)[0]
        n = self.geo.V * self.geo.tiles_per_view * TILE_PIXELS
        self._launch(fwd, n, [self.w_start, self.w_end, self.w_vals] + self.blend_geom, self.fwd_out)

    def stage_blend_backward(self):
        for a in self.zero_bwd:
            a.zero_()
        bwd = _blend_kernels(self.F, self.FP)[1]
        n = self.geo.V * self.geo.tiles_per_view * TILE_PIXELS
        # Per-pixel atomics (docs/benchmarks.md: a block-reduced backward measured slower).
        self._launch(bwd, n, [self.w_start, self.w_vals] + self.blend_geom + self.bwd_in, self.bwd_out)

    def stage_project_backward(self):
        project_kernel, _ = _project_kernels(self.F)
        wp.launch(project_kernel, dim=(self.geo.V, self.geo.N), inputs=self.proj_in, outputs=self.proj_out,
                  adj_inputs=self.proj_adj_in, adj_outputs=self.proj_adj_out, adjoint=True, device=self.wdev)

    def _ops(self, which):
        if which == "fwd":
            self.stage_project()
            self.stage_bin()
            self.stage_blend()
        else:
            self.stage_blend_backward()
            self.stage_project_backward()

    def current_stream(self):
        """Warp's view of torch's current stream on this plan's device (None on CPU)."""
        return wp.stream_from_torch(torch.cuda.current_stream(self.device)) if self.wdev.is_cuda else None

    def run(self, which: str):
        """Run the forward ("fwd") or backward ("bwd") program on torch's current stream: eagerly the first time,
        then as a captured graph (when capture is on and the capture succeeds)."""
        stream = self.current_stream()
        graph = self.graphs.get(which)
        if graph is None and self.capture and CAPTURE and which in self.warm:
            try:
                # CUDA cannot capture on the legacy default stream: record on a side stream (recording executes
                # nothing) made current before the capture begins (a switch inside it is rejected), replay on ours.
                with _stream_scope(self._cap_stream, sync=False):
                    with wp.ScopedCapture(device=self.wdev, stream=self._cap_stream) as cap:
                        self._ops(which)
                graph = self.graphs[which] = cap.graph
            except Exception as e:  # an unsupported capture: stay eager for this plan
                self.capture = False
                warnings.warn(f"mgwarp.render: graph capture failed ({type(e).__name__}: {e}); running eagerly")
        if graph is not None:
            wp.capture_launch(graph, stream=stream)
            return
        with _stream_scope(stream):
            self._ops(which)
        self.warm.add(which)

    # ------------------------------------------------------------------ forward / backward with torch tensors
    def load(self, means, quats, scales, opac, sh, feats, bg, viewmats, Ks):
        """Copy one render's inputs in. feats [B*N, F] with F <= FP fills the first F channels (the padding stays
        zero); bg None means black."""
        for dst, src in ((self.means, means), (self.quats, quats), (self.scales, scales), (self.opac, opac),
                         (self.sh, sh), (self.viewmats, viewmats), (self.Ks, Ks)):
            dst.copy_(src.detach().reshape(dst.shape))
        F = feats.shape[1]
        if F:
            self.feats[:, :F].copy_(feats.detach())
        if self._feat_cols > F:  # a render with fewer channels: clear what an earlier one left in the padding
            self.feats[:, F : self._feat_cols].zero_()
        self._feat_cols = F
        if bg is None:
            self.bg.zero_()
        else:
            self.bg.copy_(bg.detach())

    def forward(self) -> int:
        """Run the forward; returns the intersection count. One host sync (the count and the intrinsics check)."""
        while True:
            self.run("fwd")
            total, bad = self.stats.tolist()
            if bad:
                v = bad - 1
                fx, fy = float(self.Ks[v, 0, 0]), float(self.Ks[v, 1, 1])
                raise ValueError(f"Ks: expected non-zero finite focal lengths, got fx={fx}, fy={fy} for camera {v}")
            if total <= self.capacity:
                self.total = total
                return total
            self._alloc_sort(int(total * 1.5) + 1024)  # new buffers: graphs are recaptured

    def backward(self, g_rgb, g_feat, g_depth, g_alpha):
        """Upstream gradients in (g_feat [V, H, W, F], F <= FP); parameter gradients land in d_means ... d_sh."""
        for dst, src in ((self.g_rgb, g_rgb), (self.g_depth, g_depth), (self.g_alpha, g_alpha)):
            dst.copy_(src.reshape(dst.shape))
        F = g_feat.shape[-1]
        if F:
            self.g_feat[..., :F].copy_(g_feat)
        if self._gfeat_cols > F:  # stale upstream feature gradients would leak into d(alpha)
            self.g_feat[..., F : self._gfeat_cols].zero_()
        self._gfeat_cols = F
        self.run("bwd")


def _stream_scope(stream, sync: bool = True):
    """wp.ScopedStream for a CUDA stream, nothing on CPU."""
    return wp.ScopedStream(stream, sync_enter=sync) if stream is not None else contextlib.nullcontext()


class Lease:
    """A plan held by one forward until its autograd context is freed (after its backward, or with it)."""

    def __init__(self, plan: Plan):
        self.plan = plan
        plan.busy = True

    def __del__(self):
        self.plan.busy = False


def lease(geo: Geometry, dtype, device, K: int, sh_degree: int, FP: int) -> Lease:
    """A free plan for this geometry from the pool (a new one when all are leased)."""
    key = (geo, dtype, str(torch.device(device)), K, int(sh_degree), FP)
    pool = _plans.setdefault(key, [])
    for p in pool:
        if not p.busy:
            return Lease(p)
    cap = max((p.capacity for p in pool), default=None)
    p = Plan(geo, dtype, device, K, sh_degree, FP, capacity=cap, capture=len(pool) < POOL_SIZE)
    if len(pool) < POOL_SIZE:
        pool.append(p)
    return Lease(p)


class Projected(NamedTuple):
    """Per-view, per-Gaussian outputs of the projection (flattened [V*N, ...])."""

    xy: torch.Tensor  # [V*N, 2] pixel-space mean
    conic: torch.Tensor  # [V*N, 3] (a, b, c) of the inverse 2D covariance
    rgbz: torch.Tensor  # [V*N, 4] colour and camera z
    radius: torch.Tensor  # [V*N] 3-sigma half-extent (pixels)
    rect: torch.Tensor  # [V*N, 4] int32 touched tiles [x0, y0, x1, y1)
    count: torch.Tensor  # [V*N] int32 tiles touched (0: culled)


def project(geo: Geometry, means, quats, scales, sh, sh_degree, viewmats, Ks) -> Projected:
    """The projection stage alone (for tests and tools): parameters flattened over scenes, sh [B*N, K, 3]."""
    plan = Plan(geo, means.dtype, means.device, sh.shape[1], sh_degree, 4, capacity=1, capture=False)
    BN = means.shape[0]
    plan.load(means, quats, scales, torch.zeros(BN), sh, torch.zeros(BN, 0), None, viewmats, Ks)
    with _stream_scope(plan.current_stream()):
        plan.stage_project()
    return Projected(plan.xy, plan.conic, plan.rgbz, plan.radius, plan.rect, plan.count)
