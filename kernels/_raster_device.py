"""The rasterizer's device pieces: the ``@wp.func`` rules that the projection and blending kernels (and their
backward) must agree on, each with a torch twin in ``kernels/_torch_ref.py`` and a test against it
(tests/test_raster_pieces.py).

Integer pieces (pixel of a blend thread, the sort key) are one version for every float type; the float-typed ones are
built per float type by :func:`pieces` (float32 for use, float64 for gradcheck) and cached. Imported through
``kernels/rasterize.py``, which checks for Warp first.
"""

# No `from __future__ import annotations`: closure functions need their annotations evaluated eagerly.

from types import SimpleNamespace

import warp as wp

from ._raster_constants import (
    ALPHA_MAX,
    ALPHA_MIN,
    CLAMP_MARGIN,
    COV_BLUR,
    DISC_EPS,
    QUAT_EPS2,
    SH_C0,
    SH_C1,
    SH_C2_0,
    SH_C2_1,
    SH_C2_2,
    SH_C2_3,
    SH_C2_4,
    SH_C3_0,
    SH_C3_1,
    SH_C3_2,
    SH_C3_3,
    SH_C3_4,
    SH_C3_5,
    SH_C3_6,
    SH_COLOUR_OFFSET,
    SIGMA_EXTENT,
    TILE,
    TILE_KEY_SHIFT,
    TILE_PIXELS,
)

# ------------------------------------------------------------------------------------------- integer pieces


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


# ------------------------------------------------------------------------------------------- float-typed pieces
_pieces_cache: dict = {}


def pieces(float_type) -> SimpleNamespace:
    """The float-typed ``@wp.func`` pieces for ``float_type`` (wp.float32 / wp.float64), shared by the kernels:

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
    - ``sh_colour(sh, row, degree, dir) -> vec3``: 3DGS colour max(SH(dir) + SH_COLOUR_OFFSET, 0) for a unit view
      direction.
    """
    if float_type in _pieces_cache:
        return _pieces_cache[float_type]
    F = float_type  # short: the arithmetic below casts every literal to it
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
    def ewa_covariance(Sigma: mat33, pcx: F, pcy: F, pcz: F, VM: mat44, fx: F, fy: F, cx: F, cy: F, width: int, height: int):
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
        offset = F(SH_COLOUR_OFFSET)
        zero = F(0.0)
        return vec3(wp.max(col[0] + offset, zero), wp.max(col[1] + offset, zero), wp.max(col[2] + offset, zero))

    _pieces_cache[F] = SimpleNamespace(
        splat_offset=splat_offset,
        splat_gauss=splat_gauss,
        splat_alpha=splat_alpha,
        covariance=covariance,
        ewa_covariance=ewa_covariance,
        conic_radius=conic_radius,
        sh_colour=sh_colour,
    )
    return _pieces_cache[F]
