"""The rasterizer's kernels of stage 3 (see ``kernels/rasterize.py``): front-to-back blending and its hand-written
backward, one thread per pixel.

``blend_kernels(float_type, feat_width)`` builds the (forward, backward) pair for one float type and padded feature
width, as closures compiled as their own Warp modules, and caches them. Imported through ``kernels/rasterize.py``, which
checks for Warp first.
"""

# No `from __future__ import annotations`: closure kernels need their annotations evaluated eagerly.

import warp as wp

from ._raster_constants import ALPHA_MAX, DEPTH_EPS, T_MIN
from ._raster_device import pieces, pixel_of_thread
from .camera import PIXEL_CENTER

_blend_cache: dict = {}


def blend_kernels(float_type, feat_width: int):
    """(forward, backward) blending kernels for ``float_type`` (wp.float32 / wp.float64) and ``feat_width`` feature
    channels (padded, :func:`mgwarp.kernels.rasterize.feature_width`)."""
    key = (float_type, feat_width)
    if key in _blend_cache:
        return _blend_cache[key]
    F = float_type  # short: the arithmetic below casts every literal to it
    vec2 = wp.types.vector(2, F)
    vec3 = wp.types.vector(3, F)
    vec4 = wp.types.vector(4, F)
    vecf = wp.types.vector(feat_width, F)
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
