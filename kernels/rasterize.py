"""Tile-based differentiable Gaussian splatting in Warp: projection (EWA + SH), tile binning, front-to-back blending.

Stages, all torch tensors in and out (the public, autograd-aware entry point is :func:`mgwarp.render.rasterize`):

1. :func:`project` - one thread per (view, Gaussian): camera transform, near/far cull, EWA 2D covariance, conic,
   3-sigma box radius, touched-tile rectangle, SH colour. Straight-line code, so its backward is Warp's generated
   adjoint (:func:`project_backward`, an ``adjoint=True`` launch of the same kernel).
2. :func:`bin_and_sort` - exclusive scan of the per-Gaussian tile counts, one (view*tiles + tile, depth) 64-bit key per
   intersection, ONE stable radix sort over all views and scenes, per-tile ranges of the sorted list.
3. :func:`blend_forward` / :func:`blend_backward` - one thread per pixel walking its tile's list front to back (and back
   to front for the hand-written backward, which recovers T by division and accumulates with atomics).

Views are flattened: view ``v`` of a batch of B scenes with C views each belongs to scene ``v // C``; Gaussian ``n`` of
that scene is row ``(v // C) * N + n`` of the parameter arrays and row ``v * N + n`` of the per-view arrays.

Kernels are built per float type (float32 for use, float64 for gradcheck) and, for blending, per padded feature width,
by closures compiled as their own Warp modules; they are cached here.
"""

# No `from __future__ import annotations`: closure kernels need their annotations evaluated eagerly.

from typing import NamedTuple

import torch
import warp as wp

from . import _bridge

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
    ):
        v, n = wp.tid()
        g = v * N + n
        src = (v // views_per_scene) * N + n
        count[g] = 0
        rect[g] = wp.vec4i(0, 0, 0, 0)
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

        # World covariance from the normalized quaternion (w, x, y, z) and linear scales: Sigma = (R S)(R S)^T.
        q = quats[src]
        q = q / wp.sqrt(wp.max(wp.dot(q, q), F(QUAT_EPS2)))
        qw = q[0]
        qx = q[1]
        qy = q[2]
        qz = q[3]
        one = F(1.0)
        two = F(2.0)
        s = scales[src]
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
        Sigma = M * wp.transpose(M)

        # EWA: Jacobian of the perspective map at the point clamped to the (widened) frustum.
        Wf = F(width)
        Hf = F(height)
        mx = F(CLAMP_MARGIN) * Wf / (two * fx)
        my = F(CLAMP_MARGIN) * Hf / (two * fy)
        tx = pcz * wp.clamp(pcx / pcz, -(cx / fx + mx), (Wf - cx) / fx + mx)
        ty = pcz * wp.clamp(pcy / pcz, -(cy / fy + my), (Hf - cy) / fy + my)
        zero = F(0.0)
        iz = one / pcz
        J = mat33(fx * iz, zero, -fx * tx * iz * iz, zero, fy * iz, -fy * ty * iz * iz, zero, zero, zero)
        Rv = mat33(VM[0, 0], VM[0, 1], VM[0, 2], VM[1, 0], VM[1, 1], VM[1, 2], VM[2, 0], VM[2, 1], VM[2, 2])
        T = J * Rv
        cov = T * Sigma * wp.transpose(T)
        a = cov[0, 0] + F(COV_BLUR)
        b = cov[0, 1]
        c = cov[1, 1] + F(COV_BLUR)
        det = a * c - b * b
        if not (det > zero and wp.isfinite(det) and wp.isfinite(a) and wp.isfinite(c)):
            return
        half = F(0.5)
        d = (a - c) * half
        lam = (a + c) * half + wp.sqrt(d * d + b * b + F(DISC_EPS))
        r = F(SIGMA_EXTENT) * wp.sqrt(lam)
        # Tile rectangle [x0, x1) x [y0, y1) of the 3-sigma box; clamped in floating point before the int cast.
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
            dv = dv / wp.length(dv)
            x = dv[0]
            y = dv[1]
            z = dv[2]
            col = F(SH_C0) * sh[src, 0]
            if sh_degree > 0:
                col = col + F(SH_C1) * (-y * sh[src, 1] + z * sh[src, 2] - x * sh[src, 3])
                if sh_degree > 1:
                    xx = x * x
                    yy = y * y
                    zz = z * z
                    col = col + (
                        F(SH_C2_0) * (x * y) * sh[src, 4]
                        + F(SH_C2_1) * (y * z) * sh[src, 5]
                        + F(SH_C2_2) * (two * zz - xx - yy) * sh[src, 6]
                        + F(SH_C2_3) * (x * z) * sh[src, 7]
                        + F(SH_C2_4) * (xx - yy) * sh[src, 8]
                    )
                    if sh_degree > 2:
                        col = col + (
                            F(SH_C3_0) * y * (F(3.0) * xx - yy) * sh[src, 9]
                            + F(SH_C3_1) * (x * y) * z * sh[src, 10]
                            + F(SH_C3_2) * y * (F(4.0) * zz - xx - yy) * sh[src, 11]
                            + F(SH_C3_3) * z * (two * zz - F(3.0) * xx - F(3.0) * yy) * sh[src, 12]
                            + F(SH_C3_4) * x * (F(4.0) * zz - xx - yy) * sh[src, 13]
                            + F(SH_C3_5) * z * (xx - yy) * sh[src, 14]
                            + F(SH_C3_6) * x * (xx - F(3.0) * yy) * sh[src, 15]
                        )
            col = vec3(wp.max(col[0] + half, zero), wp.max(col[1] + half, zero), wp.max(col[2] + half, zero))

        xy[g] = vec2(u, vv)
        conic[g] = vec3(c / det, -b / det, a / det)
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
                    tile = wp.int64(v * tiles_per_view + ty * tiles_x + tx)
                    keys[k] = tile * wp.int64(4294967296) + dkey
                    vals[k] = g
                k += 1

    _project_cache[F] = (project_kernel, emit_kernel)
    return _project_cache[F]


@wp.kernel(enable_backward=False)
def _tile_ranges_kernel(
    keys: wp.array(dtype=wp.int64), total: int, start: wp.array(dtype=wp.int32), end: wp.array(dtype=wp.int32)
):
    i = wp.tid()
    t = int(keys[i] // wp.int64(4294967296))
    if i == 0:
        start[t] = i
    elif int(keys[i - 1] // wp.int64(4294967296)) != t:
        start[t] = i
    if i == total - 1:
        end[t] = i + 1
    elif int(keys[i + 1] // wp.int64(4294967296)) != t:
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

    # Threads are laid out tile-major (256 consecutive threads = one 16x16 tile), so each CUDA warp walks one list.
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
        tid = wp.tid()
        tv = tid // 256
        lp = tid - tv * 256
        v = tv // tiles_per_view
        tile = tv - v * tiles_per_view
        tyi = tile // tiles_x
        i = (tile - tyi * tiles_x) * 16 + lp % 16
        j = tyi * 16 + lp // 16
        if i >= width or j >= height:
            return
        pix = (v * height + j) * width + i
        px = F(i) + F(0.5)
        py = F(j) + F(0.5)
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
            m = xy[g]
            dx = px - m[0]
            dy = py - m[1]
            r = radius[g]
            if wp.abs(dx) > r or wp.abs(dy) > r:
                continue
            cn = conic[g]
            power = F(-0.5) * (cn[0] * dx * dx + cn[2] * dy * dy) - cn[1] * dx * dy
            alpha = wp.min(F(ALPHA_MAX), opac[g + src_shift] * wp.exp(power))
            if alpha < F(ALPHA_MIN):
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
        tid = wp.tid()
        tv = tid // 256
        lp = tid - tv * 256
        v = tv // tiles_per_view
        tile = tv - v * tiles_per_view
        tyi = tile // tiles_x
        i = (tile - tyi * tiles_x) * 16 + lp % 16
        j = tyi * 16 + lp // 16
        if i >= width or j >= height:
            return
        pix = (v * height + j) * width + i
        px = F(i) + F(0.5)
        py = F(j) + F(0.5)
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
            m = xy[g]
            dx = px - m[0]
            dy = py - m[1]
            r = radius[g]
            if wp.abs(dx) > r or wp.abs(dy) > r:
                continue
            cn = conic[g]
            power = F(-0.5) * (cn[0] * dx * dx + cn[2] * dy * dy) - cn[1] * dx * dy
            G = wp.exp(power)
            o = opac[g + src_shift]
            ag = o * G
            alpha = wp.min(F(ALPHA_MAX), ag)
            if alpha < F(ALPHA_MIN):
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
            if ag < F(ALPHA_MAX):  # alpha not clamped: it depends on o and the Gaussian
                wp.atomic_add(d_opac, g + src_shift, dalpha * G)
                dp = dalpha * o * G
                wp.atomic_add(d_conic, g, vec3(F(-0.5) * dx * dx * dp, -dx * dy * dp, F(-0.5) * dy * dy * dp))
                # d = pixel - mean, so d/dmean = -d/dd
                wp.atomic_add(d_xy, g, vec2(dp * (cn[0] * dx + cn[1] * dy), dp * (cn[1] * dx + cn[2] * dy)))

    _blend_cache[key] = (blend_fwd, blend_bwd)
    return _blend_cache[key]


class WpViews:
    """Memo of zero-copy Warp views for one forward/backward: building a wp.array costs ~10-40 us of Python, and the
    same buffers go to several launches. Entries keep their tensors alive, so a data pointer cannot be reused."""

    def __init__(self):
        self._d = {}

    def __call__(self, t: torch.Tensor, dtype=None):
        key = (t.data_ptr(), tuple(t.shape), t.dtype, dtype)
        a = self._d.get(key)
        if a is None:
            a = self._d[key] = _bridge.to_wp(t, dtype)
        return a


def wp_float(dtype: torch.dtype):
    if dtype == torch.float64:
        return wp.float64
    if dtype == torch.float32:
        return wp.float32
    raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")


class Projected(NamedTuple):
    """Per-view, per-Gaussian outputs of :func:`project` (flattened [V*N, ...])."""

    xy: torch.Tensor  # [V*N, 2] pixel-space mean
    conic: torch.Tensor  # [V*N, 3] (a, b, c) of the inverse 2D covariance
    rgbz: torch.Tensor  # [V*N, 4] colour and camera z
    radius: torch.Tensor  # [V*N] 3-sigma half-extent (pixels)
    rect: torch.Tensor  # [V*N, 4] int32 touched tiles [x0, y0, x1, y1)
    count: torch.Tensor  # [V*N] int32 tiles touched (0: culled)


class Binned(NamedTuple):
    start: torch.Tensor  # [V*tiles] int32 first sorted intersection of each tile
    end: torch.Tensor  # [V*tiles] int32 one past the last
    vals: torch.Tensor  # [>= total] int32 per-view Gaussian index g of each sorted intersection
    total: int


class Geometry(NamedTuple):
    V: int
    N: int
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


def _vec(n, dt):
    return wp.types.vector(n, dt)


def project(geo: Geometry, means, quats, scales, sh, sh_degree, viewmats, Ks, tw=None) -> Projected:
    """Stage 1. Parameters are flattened over scenes ([B*N, ...]); sh is [B*N, K, 3] (K = 1 with sh_degree -1)."""
    F = wp_float(means.dtype)
    project_kernel, _ = _project_kernels(F)
    dev, dt = means.device, means.dtype
    VN = geo.V * geo.N
    out = Projected(
        torch.zeros(VN, 2, dtype=dt, device=dev),
        torch.zeros(VN, 3, dtype=dt, device=dev),
        torch.zeros(VN, 4, dtype=dt, device=dev),
        torch.zeros(VN, dtype=dt, device=dev),
        torch.empty(VN, 4, dtype=torch.int32, device=dev),
        torch.empty(VN, dtype=torch.int32, device=dev),
    )
    if VN == 0:
        return out
    tw = tw or WpViews()
    _bridge.launch(
        project_kernel,
        (geo.V, geo.N),
        inputs=_project_inputs(geo, F, means, quats, scales, sh, sh_degree, viewmats, Ks, tw),
        outputs=_project_outputs(F, out, tw),
        like=means,
    )
    return out


def _project_inputs(geo, F, means, quats, scales, sh, sh_degree, viewmats, Ks, tw):
    return [
        tw(means, _vec(3, F)),
        tw(quats, _vec(4, F)),
        tw(scales, _vec(3, F)),
        tw(sh, _vec(3, F)),
        tw(viewmats, wp.types.matrix((4, 4), F)),
        tw(Ks, wp.types.matrix((3, 3), F)),
        geo.N,
        geo.views_per_scene,
        int(sh_degree),
        geo.width,
        geo.height,
        geo.near,
        geo.far,
        geo.tiles_x,
        geo.tiles_y,
    ]


def _project_outputs(F, p: Projected, tw):
    return [
        tw(p.xy, _vec(2, F)),
        tw(p.conic, _vec(3, F)),
        tw(p.rgbz, _vec(4, F)),
        tw(p.radius),
        tw(p.rect, wp.vec4i),
        tw(p.count),
    ]


def project_backward(geo, means, quats, scales, sh, sh_degree, viewmats, Ks, proj: Projected, d_xy, d_conic, d_rgbz, tw=None):
    """Warp's generated adjoint of the projection kernel: grads of (means, quats, scales, sh) from the per-view ones."""
    F = wp_float(means.dtype)
    project_kernel, _ = _project_kernels(F)
    grads = [torch.zeros_like(t) for t in (means, quats, scales, sh)]
    if geo.V * geo.N == 0:
        return grads
    tw = tw or WpViews()
    inputs = _project_inputs(geo, F, means, quats, scales, sh, sh_degree, viewmats, Ks, tw)
    adj_inputs = [
        tw(grads[0], _vec(3, F)),
        tw(grads[1], _vec(4, F)),
        tw(grads[2], _vec(3, F)),
        tw(grads[3], _vec(3, F)),
        None,  # no gradients for cameras
        None,
        0,
        0,
        0,
        0,
        0,
        0.0,
        0.0,
        0,
        0,
    ]
    # The adjoint replays the forward, which rewrites these outputs with the same values (each thread its own entry).
    adj_outputs = [
        tw(d_xy.contiguous(), _vec(2, F)),
        tw(d_conic.contiguous(), _vec(3, F)),
        tw(d_rgbz.contiguous(), _vec(4, F)),
        tw(torch.zeros_like(proj.radius)),
        None,
        None,
    ]
    wp.launch(
        project_kernel,
        dim=(geo.V, geo.N),
        inputs=inputs,
        outputs=_project_outputs(F, proj, tw),
        adj_inputs=adj_inputs,
        adj_outputs=adj_outputs,
        adjoint=True,
        device=_bridge.device_of(means),
        stream=_bridge.stream_of(means),
    )
    return grads


def bin_and_sort(geo: Geometry, proj: Projected, tw=None) -> Binned:
    """Stage 2: one key per (Gaussian, touched tile), one stable radix sort for all views, per-tile ranges.

    The total intersection count is read back to size the sort (one host sync per call on CUDA).
    """
    dev = proj.count.device
    F = wp_float(proj.rgbz.dtype)
    _, emit_kernel = _project_kernels(F)
    VT = geo.V * geo.tiles_per_view
    start = torch.zeros(VT, dtype=torch.int32, device=dev)
    end = torch.zeros(VT, dtype=torch.int32, device=dev)
    VN = geo.V * geo.N
    if VN == 0:
        return Binned(start, end, torch.zeros(1, dtype=torch.int32, device=dev), 0)
    offsets = torch.empty(VN, dtype=torch.int32, device=dev)
    tw = tw or WpViews()
    with wp.ScopedStream(_bridge.stream_of(proj.count)) if dev.type == "cuda" else _nullctx():
        wp.utils.array_scan(tw(proj.count), tw(offsets), inclusive=False)
    total = int((offsets[-1] + proj.count[-1]).item())
    n = max(total, 1)
    keys = torch.empty(2 * n, dtype=torch.int64, device=dev)
    vals = torch.empty(2 * n, dtype=torch.int32, device=dev)
    if total == 0:
        return Binned(start, end, vals, 0)
    _bridge.launch(
        emit_kernel,
        VN,
        inputs=[
            tw(proj.rect, wp.vec4i),
            tw(proj.count),
            tw(offsets),
            tw(proj.rgbz, _vec(4, F)),
            geo.N,
            geo.near,
            geo.far,
            geo.tiles_per_view,
            geo.tiles_x,
            total,
        ],
        outputs=[tw(keys), tw(vals)],
        like=proj.count,
    )
    # Only the bits in use are sorted: 32 of depth plus enough for the (view, tile) index.
    end_bit = 32 + max(1, int(VT - 1).bit_length())
    wk, wv = tw(keys), tw(vals)
    with wp.ScopedStream(_bridge.stream_of(keys)) if dev.type == "cuda" else _nullctx():
        wp.utils.radix_sort_pairs(wk, wv, total, 0, min(end_bit, 63))
    _bridge.launch(_tile_ranges_kernel, total, inputs=[wk, total], outputs=[tw(start), tw(end)], like=keys)
    return Binned(start, end, vals, total)


class _nullctx:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


class Blended(NamedTuple):
    rgb: torch.Tensor  # [V, H, W, 3]
    features: torch.Tensor  # [V, H, W, FP]
    depth: torch.Tensor  # [V, H, W, 1]
    alpha: torch.Tensor  # [V, H, W, 1]
    T: torch.Tensor  # [V, H, W] final transmittance
    last: torch.Tensor  # [V, H, W] int32 one past the last blended intersection


def _common_blend_inputs(geo, F, FP, binned, proj, opac, feats, bg, tw):
    return [
        tw(binned.vals),
        tw(proj.xy, _vec(2, F)),
        tw(proj.conic, _vec(3, F)),
        tw(proj.rgbz, _vec(4, F)),
        tw(proj.radius),
        tw(opac),
        tw(feats, _vec(FP, F)),
        tw(bg, _vec(3, F)),
        geo.N,
        geo.views_per_scene,
        geo.width,
        geo.height,
        geo.tiles_x,
        geo.tiles_per_view,
    ]


def blend_forward(geo: Geometry, proj: Projected, binned: Binned, opac, feats, bg, tw=None) -> Blended:
    """Stage 3. opac [B*N], feats [B*N, FP] (FP = feature_width), bg [V, 3]."""
    F = wp_float(proj.rgbz.dtype)
    FP = feats.shape[1]
    fwd = _blend_kernels(F, FP)[0]
    dev, dt = proj.rgbz.device, proj.rgbz.dtype
    V, H, W = geo.V, geo.height, geo.width
    out = Blended(
        torch.empty(V, H, W, 3, dtype=dt, device=dev),
        torch.empty(V, H, W, FP, dtype=dt, device=dev),
        torch.empty(V, H, W, 1, dtype=dt, device=dev),
        torch.empty(V, H, W, 1, dtype=dt, device=dev),
        torch.empty(V, H, W, dtype=dt, device=dev),
        torch.empty(V, H, W, dtype=torch.int32, device=dev),
    )
    tw = tw or WpViews()
    common = _common_blend_inputs(geo, F, FP, binned, proj, opac, feats, bg, tw)
    _bridge.launch(
        fwd,
        V * geo.tiles_per_view * TILE_PIXELS,
        inputs=[tw(binned.start), tw(binned.end)] + common,
        outputs=[
            tw(out.rgb.view(-1, 3), _vec(3, F)),
            tw(out.features.view(-1, FP), _vec(FP, F)),
            tw(out.depth.view(-1)),
            tw(out.alpha.view(-1)),
            tw(out.T.view(-1)),
            tw(out.last.view(-1)),
        ],
        like=proj.rgbz,
    )
    return out


def blend_backward(geo, proj, binned, opac, feats, bg, out: Blended, g_rgb, g_feat, g_depth, g_alpha, tw=None):
    """Hand-written backward of :func:`blend_forward`: grads of xy, conic, rgbz (per view), opac and feats (per scene)."""
    F = wp_float(proj.rgbz.dtype)
    FP = feats.shape[1]
    _, bwd = _blend_kernels(F, FP)
    d_xy = torch.zeros_like(proj.xy)
    d_conic = torch.zeros_like(proj.conic)
    d_rgbz = torch.zeros_like(proj.rgbz)
    d_opac = torch.zeros_like(opac)
    d_feat = torch.zeros_like(feats)
    tw = tw or WpViews()
    common = _common_blend_inputs(geo, F, FP, binned, proj, opac, feats, bg, tw)
    inputs = (
        [tw(binned.start)]
        + common
        + [
            tw(out.depth.view(-1)),
            tw(out.alpha.view(-1)),
            tw(out.T.view(-1)),
            tw(out.last.view(-1)),
            tw(g_rgb.contiguous().view(-1, 3), _vec(3, F)),
            tw(g_feat.contiguous().view(-1, FP), _vec(FP, F)),
            tw(g_depth.contiguous().view(-1)),
            tw(g_alpha.contiguous().view(-1)),
        ]
    )
    outputs = [tw(d_xy, _vec(2, F)), tw(d_conic, _vec(3, F)), tw(d_rgbz, _vec(4, F)), tw(d_opac), tw(d_feat, _vec(FP, F))]
    n = geo.V * geo.tiles_per_view * TILE_PIXELS
    # Per-pixel atomics. A block-reduced variant (wp.tile_sum per splat before one atomic) was slower on an H100
    # (3.47 against 2.55 ms forward+backward at the ManiGaussian workload, docs/benchmarks.md) and was removed.
    _bridge.launch(bwd, n, inputs=inputs, outputs=outputs, like=proj.rgbz)
    return d_xy, d_conic, d_rgbz, d_opac, d_feat
