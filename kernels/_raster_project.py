"""The rasterizer's kernels of stages 1 and 2 (see ``kernels/rasterize.py``): projection, and binning (emit, pad,
tile ranges).

``project_kernels(float_type)`` builds the per-(view, Gaussian) projection kernel and the intersection emitter for one
float type, as closures compiled as their own Warp modules, and caches them. The projection is straight-line code, so
its backward is Warp's generated adjoint (an ``adjoint=True`` launch of the same kernel). Imported through
``kernels/rasterize.py``, which checks for Warp first.
"""

# No `from __future__ import annotations`: closure kernels need their annotations evaluated eagerly.

import warp as wp

from ._raster_constants import DEPTH_KEY_LEVELS, TILE
from ._raster_device import pieces, tile_key, tile_of_key

_project_cache: dict = {}


def project_kernels(float_type):
    """(project, emit) kernels for ``float_type`` (wp.float32 / wp.float64)."""
    if float_type in _project_cache:
        return _project_cache[float_type]
    F = float_type  # short: the arithmetic below casts every literal to it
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
def pad_kernel(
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
def tile_ranges_kernel(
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
