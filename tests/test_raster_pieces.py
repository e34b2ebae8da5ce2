"""The rasterizer's named @wp.func pieces (kernels/_raster_device.py) against their torch twins (kernels/_torch_ref.py),
on Warp's cpu device in float64: values, and for the differentiable pieces Warp's generated adjoints against torch
autograd; and the contract docstring of mgwarp.splatting.rasterize against the numbers (kernels/_raster_constants.py)."""

import numpy as np
import pytest
import torch
import warp as wp

from mgwarp import splatting
from mgwarp.kernels import _raster_constants as rc
from mgwarp.kernels import _raster_device as device
from mgwarp.kernels import _torch_ref as ref
from mgwarp.kernels._bridge import init
from mgwarp.kernels.camera import PIXEL_CENTER
from mgwarp.rig import look_at

F = wp.float64
vec2, vec3, vec4 = wp.vec2d, wp.vec3d, wp.vec4d
mat33, mat44 = wp.mat33d, wp.mat44d
P = device.pieces(F)
covariance, ewa_covariance, conic_radius, sh_colour, splat_alpha = (
    P.covariance,
    P.ewa_covariance,
    P.conic_radius,
    P.sh_colour,
    P.splat_alpha,
)
pixel_of_thread, tile_key, tile_of_key = device.pixel_of_thread, device.tile_key, device.tile_of_key
MOD = "test_raster_pieces"  # one module: one compile for every kernel below


@wp.kernel(module=MOD)
def k_pixel(tiles_x: int, tiles_per_view: int, width: int, height: int, out: wp.array2d(dtype=int)):
    t = wp.tid()
    tv, v, i, j, pix = pixel_of_thread(t, tiles_x, tiles_per_view, width, height)
    out[t, 0] = tv
    out[t, 1] = v
    out[t, 2] = i
    out[t, 3] = j
    out[t, 4] = pix


@wp.kernel(module=MOD, enable_backward=False)
def k_keys(
    tile: wp.array(dtype=wp.int64), depth: wp.array(dtype=wp.int64), key: wp.array(dtype=wp.int64), back: wp.array(dtype=int)
):
    n = wp.tid()
    key[n] = tile_key(tile[n], depth[n])
    back[n] = tile_of_key(key[n])


@wp.kernel(module=MOD, enable_backward=False)
def k_alpha(
    xy: wp.array(dtype=vec2),
    conic: wp.array(dtype=vec3),
    radius: wp.array(dtype=F),
    opac: wp.array(dtype=F),
    px: wp.array(dtype=F),
    py: wp.array(dtype=F),
    out: wp.array3d(dtype=F),
):
    p, n = wp.tid()
    alpha, G, dx, dy = splat_alpha(xy, conic, radius, opac, n, n, px[p], py[p])
    out[p, n, 0] = alpha
    out[p, n, 1] = G
    out[p, n, 2] = dx
    out[p, n, 3] = dy


@wp.kernel(module=MOD)
def k_cov(q: wp.array(dtype=vec4), s: wp.array(dtype=vec3), out: wp.array(dtype=mat33)):
    n = wp.tid()
    out[n] = covariance(q[n], s[n])


@wp.kernel(module=MOD)
def k_ewa(
    Sigma: wp.array(dtype=mat33),
    pc: wp.array(dtype=vec3),
    VM: wp.array(dtype=mat44),
    fx: F,
    fy: F,
    cx: F,
    cy: F,
    width: int,
    height: int,
    out: wp.array(dtype=vec3),
):
    n = wp.tid()
    p = pc[n]
    out[n] = ewa_covariance(Sigma[n], p[0], p[1], p[2], VM[0], fx, fy, cx, cy, width, height)


@wp.kernel(module=MOD)
def k_conic(cov2: wp.array(dtype=vec3), conic: wp.array(dtype=vec3), radius: wp.array(dtype=F)):
    n = wp.tid()
    c = cov2[n]
    cn, r = conic_radius(c, c[0] * c[2] - c[1] * c[1])
    conic[n] = cn
    radius[n] = r


@wp.kernel(module=MOD)
def k_sh(sh: wp.array2d(dtype=vec3), degree: int, dirs: wp.array(dtype=vec3), out: wp.array(dtype=vec3)):
    n = wp.tid()
    out[n] = sh_colour(sh, n, degree, dirs[n])


def _wp(x, dtype=None, grad=False):
    init()
    return wp.array(np.ascontiguousarray(x), dtype=dtype, device="cpu", requires_grad=grad)


def _launch_with_grads(kernel, dim, inputs, outputs, upstream):
    """Launch on a tape and backpropagate ``upstream`` (one array per output); the inputs' .grad hold the adjoints."""
    tape = wp.Tape()
    with tape:
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device="cpu")
    tape.backward(grads={o: _wp(u, o.dtype) for o, u in zip(outputs, upstream)})


def _torch_grads(fn, inputs, upstream):
    leaves = [torch.tensor(x, requires_grad=True) for x in inputs]
    outs = fn(*leaves)
    outs = outs if isinstance(outs, tuple) else (outs,)
    torch.autograd.backward(list(outs), [torch.tensor(u) for u in upstream])
    return [o.detach().numpy() for o in outs], [np.zeros(t.shape) if t.grad is None else t.grad.numpy() for t in leaves]


def test_pixel_of_thread_matches_reference_and_covers_each_pixel_once():
    V, W, H = 2, 37, 29  # partial tiles on both axes
    tiles_x, tiles_y = -(-W // rc.TILE), -(-H // rc.TILE)
    n = V * tiles_x * tiles_y * rc.TILE_PIXELS
    out = _wp(np.zeros((n, 5), np.int32), int)
    wp.launch(k_pixel, n, inputs=[tiles_x, tiles_x * tiles_y, W, H], outputs=[out], device="cpu")
    got = out.numpy()
    want = ref.pixel_of_thread_ref(torch.arange(n), tiles_x, tiles_x * tiles_y, W, H)
    for c, w in enumerate(want):
        np.testing.assert_array_equal(got[:, c], w.numpy())
    inside = (got[:, 2] < W) & (got[:, 3] < H)  # the kernels' test: the other threads return at once
    assert (~inside).sum() == n - V * H * W
    assert np.array_equal(np.sort(got[inside, 4]), np.arange(V * H * W))  # every pixel of every view exactly once
    # a tile's threads share its tile index and lie inside its 16x16 square
    tv, i, j = got[:, 0], got[:, 2], got[:, 3]
    t = tv % (tiles_x * tiles_y)
    assert ((i // rc.TILE == t % tiles_x) & (j // rc.TILE == t // tiles_x)).all()


def test_tile_key_orders_by_tile_then_depth_and_round_trips():
    g = np.random.default_rng(0)
    tile = g.integers(0, 1 << 20, 200, dtype=np.int64)
    depth = g.integers(0, int(rc.DEPTH_KEY_LEVELS) + 1, 200, dtype=np.int64)
    key, back = _wp(np.zeros(200, np.int64), wp.int64), _wp(np.zeros(200, np.int32), int)
    wp.launch(k_keys, 200, inputs=[_wp(tile, wp.int64), _wp(depth, wp.int64)], outputs=[key, back], device="cpu")
    k = key.numpy()
    np.testing.assert_array_equal(back.numpy(), tile)
    np.testing.assert_array_equal(k % rc.TILE_KEY_SHIFT, depth)
    assert np.array_equal(np.argsort(k, kind="stable"), np.lexsort((depth, tile)))
    assert int(rc.DEPTH_KEY_LEVELS) < rc.TILE_KEY_SHIFT  # a depth key never spills into the tile bits


def test_splat_alpha_matches_reference_with_its_cutoffs():
    g = torch.Generator().manual_seed(1)
    N = 64
    xy = torch.rand(N, 2, generator=g, dtype=torch.float64) * 20
    L = torch.randn(N, 2, 2, generator=g, dtype=torch.float64) * 2.0
    cov = L @ L.transpose(1, 2) + 0.3 * torch.eye(2, dtype=torch.float64)
    inv = torch.linalg.inv(cov)
    conic = torch.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1)
    radius = torch.rand(N, generator=g, dtype=torch.float64) * 8
    opac = torch.exp(torch.rand(N, generator=g, dtype=torch.float64) * 8 - 7)  # 1e-3 .. 2.7: both clamps are met
    jj, ii = torch.meshgrid(torch.arange(20.0, dtype=torch.float64), torch.arange(20.0, dtype=torch.float64), indexing="ij")
    px, py = ii.reshape(-1) + PIXEL_CENTER, jj.reshape(-1) + PIXEL_CENTER
    out = _wp(np.zeros((px.shape[0], N, 4)), F)
    wp.launch(
        k_alpha,
        (px.shape[0], N),
        inputs=[_wp(xy, vec2), _wp(conic, vec3), _wp(radius, F), _wp(opac, F), _wp(px, F), _wp(py, F)],
        outputs=[out],
        device="cpu",
    )
    got = out.numpy()
    alpha, G = ref.splat_alpha_ref(px[:, None], py[:, None], xy[None], conic[None], radius[None], opac[None])
    np.testing.assert_array_equal(got[..., 0] == 0, alpha.numpy() == 0)
    np.testing.assert_allclose(got[..., 0], alpha.numpy(), rtol=1e-13, atol=0)
    np.testing.assert_allclose(got[..., 1], G.numpy(), rtol=1e-13, atol=0)
    np.testing.assert_allclose(got[..., 2], (px[:, None] - xy[None, :, 0]).numpy(), rtol=0, atol=0)
    np.testing.assert_allclose(got[..., 3], (py[:, None] - xy[None, :, 1]).numpy(), rtol=0, atol=0)
    inside = G.numpy() > 0
    low = inside & (got[..., 0] == 0)
    assert (~inside).any() and low.any() and (got[..., 0] == rc.ALPHA_MAX).any() and (got[..., 0] > 0).any()
    assert (opac.numpy()[None] * G.numpy())[low].max() < rc.ALPHA_MIN  # skipped inside the box: below the cut-off


def _quats_scales(N, seed):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(N, 4, generator=g, dtype=torch.float64) * 2.0  # not unit on purpose
    q[0] = 0.0  # the zero quaternion: identity rotation
    s = 0.01 + 0.2 * torch.rand(N, 3, generator=g, dtype=torch.float64)
    return q.numpy(), s.numpy()


def test_covariance_matches_reference_values_and_adjoint():
    N = 40
    q, s = _quats_scales(N, 2)
    up = np.random.default_rng(3).standard_normal((N, 3, 3))
    qa, sa, out = _wp(q, vec4, True), _wp(s, vec3, True), _wp(np.zeros((N, 3, 3)), mat33, True)
    _launch_with_grads(k_cov, N, [qa, sa], [out], [up])
    (want,), (gq, gs) = _torch_grads(ref.covariance_ref, [q, s], [up])
    np.testing.assert_allclose(out.numpy(), want, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out.numpy()[0], np.diag(s[0] ** 2), rtol=1e-12)
    np.testing.assert_allclose(qa.grad.numpy(), gq, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(sa.grad.numpy(), gs, rtol=1e-10, atol=1e-13)


def test_ewa_covariance_matches_reference_values_and_adjoint_with_the_frustum_clamp():
    N, W, H = 60, 37, 29
    g = torch.Generator().manual_seed(4)
    q, s = _quats_scales(N, 5)
    Sigma = ref.covariance_ref(torch.tensor(q), torch.tensor(s)).numpy()
    z = 0.3 + 2.5 * torch.rand(N, generator=g, dtype=torch.float64)
    xz = (torch.rand(N, 2, generator=g, dtype=torch.float64) - 0.5) * 4.0  # |x/z| up to 2: past the widened frustum
    pc = torch.stack([xz[:, 0] * z, xz[:, 1] * z, z], -1).numpy()
    VM = look_at((0.4, -1.2, 0.7), (0.0, 0.1, 0.0))
    VM[:3, 3] += (0.1, -0.2, 0.3)
    fx, fy, cx, cy = 40.0, 47.0, 19.8, 13.9
    mx = rc.CLAMP_MARGIN * W / (2 * fx)
    clamped = (xz[:, 0] < -(cx / fx + mx)) | (xz[:, 0] > (W - cx) / fx + mx)
    assert clamped.any() and (~clamped).any()
    up = np.random.default_rng(6).standard_normal((N, 3))
    Sa, pa = _wp(Sigma, mat33, True), _wp(pc, vec3, True)
    out = _wp(np.zeros((N, 3)), vec3, True)
    _launch_with_grads(k_ewa, N, [Sa, pa, _wp(VM[None], mat44), fx, fy, cx, cy, W, H], [out], [up])
    R = torch.tensor(VM[:3, :3])
    (want,), (gS, gp) = _torch_grads(lambda S_, p_: ref.ewa_covariance_ref(S_, p_, R, fx, fy, cx, cy, W, H), [Sigma, pc], [up])
    np.testing.assert_allclose(out.numpy(), want, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(Sa.grad.numpy(), gS, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(pa.grad.numpy(), gp, rtol=1e-9, atol=1e-9)


def test_conic_radius_matches_reference_values_and_adjoint():
    N = 50
    g = np.random.default_rng(7)
    L = g.standard_normal((N, 2, 2)) * 3.0
    cov = L @ L.transpose(0, 2, 1) + rc.COV_BLUR * np.eye(2)
    cov[0] = np.diag([2.0, 2.0])  # isotropic: the DISC_EPS case
    cov2 = np.stack([cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]], -1)
    up_c, up_r = g.standard_normal((N, 3)), g.standard_normal(N)
    ca = _wp(cov2, vec3, True)
    conic, radius = _wp(np.zeros((N, 3)), vec3, True), _wp(np.zeros(N), F, True)
    _launch_with_grads(k_conic, N, [ca], [conic, radius], [up_c, up_r])
    (wc, wr), (gc,) = _torch_grads(ref.conic_radius_ref, [cov2], [up_c, up_r])
    np.testing.assert_allclose(conic.numpy(), wc, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(radius.numpy(), wr, rtol=1e-12)
    inv = np.linalg.inv(cov)
    np.testing.assert_allclose(conic.numpy(), np.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1), rtol=1e-10, atol=1e-12)
    r_eig = rc.SIGMA_EXTENT * np.sqrt(np.linalg.eigvalsh(cov)[:, -1])
    np.testing.assert_allclose(radius.numpy()[1:], r_eig[1:], rtol=1e-9)
    np.testing.assert_allclose(radius.numpy()[0], r_eig[0], rtol=1e-6)  # sqrt(DISC_EPS) more than the eigenvalue's
    np.testing.assert_allclose(ca.grad.numpy(), gc, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_colour_matches_reference_values_and_adjoint(degree):
    N = 48
    g = np.random.default_rng(8 + degree)
    # wide enough that some colours clamp at 0 at every degree
    sh = 2.0 * g.standard_normal((N, rc.sh_coeff_count(degree), 3))
    d = g.standard_normal((N, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    up = g.standard_normal((N, 3))
    sa, da = _wp(sh, vec3, True), _wp(d, vec3, True)
    out = _wp(np.zeros((N, 3)), vec3, True)
    _launch_with_grads(k_sh, N, [sa, degree, da], [out], [up])
    (want,), (gs, gd) = _torch_grads(lambda s_, d_: ref.sh_colour_ref(s_, degree, d_), [sh, d], [up])
    assert (want == 0).any() and (want > 0).any()  # the clamp at 0 is met
    np.testing.assert_allclose(out.numpy(), want, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(sa.grad.numpy(), gs, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(da.grad.numpy(), gd, rtol=1e-10, atol=1e-13)


def _number(x: float) -> str:
    """How the contract docstring writes a number: 0.3, 3, 1e-4, 1e-30."""
    return f"{x:g}" if x >= 1e-3 else f"{x:.0e}".replace("e-0", "e-")


def test_the_contract_docstring_states_the_constants():
    doc = " ".join(splatting.rasterize.__doc__.split())
    stated = [
        f"+ {_number(rc.COV_BLUR)} I",
        f"floored at {_number(rc.QUAT_EPS2)}",
        f"+ {_number(rc.CLAMP_MARGIN)} W/(2 fx)",
        f"r = {_number(rc.SIGMA_EXTENT)} sqrt(lambda_max)",
        f"b^2 + {_number(rc.DISC_EPS)})",
        f"({rc.TILE}x{rc.TILE} tiles)",
        f"alpha_i = min({_number(rc.ALPHA_MAX)},",
        f"skip alpha_i < 1/{round(1 / rc.ALPHA_MIN)};",
        f"< {_number(rc.T_MIN)}; w_i",
        f"max(alpha, {_number(rc.DEPTH_EPS)})",
        f"C0 = {str(rc.SH_C0)[:10]}...",
        f"SH . dir + {_number(rc.SH_COLOUR_OFFSET)}",
        f"sh_degree d in 0..{rc.SH_DEGREE_MAX}",
        f"centre (i + {_number(PIXEL_CENTER)}, j + {_number(PIXEL_CENTER)})",
    ]
    missing = [t for t in stated if t not in doc]
    assert not missing, missing
    assert rc.ALPHA_MIN == 1.0 / round(1 / rc.ALPHA_MIN)  # a unit fraction, as the docstring writes it
