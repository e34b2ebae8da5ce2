"""mgwarp.splatting.rasterize against the dense torch reference (kernels/_torch_ref.rasterize_ref), issue #3."""

import numpy as np
import pytest
import torch

from mgwarp.kernels import _raster_constants as rc
from mgwarp.kernels import rasterize as kr
from mgwarp.kernels._torch_ref import rasterize_ref
from mgwarp.kernels.camera import PIXEL_CENTER
from mgwarp.rig import intrinsics_from_fov, look_at
from mgwarp.splatting import rasterize

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA"))]
W, H = 37, 29  # not multiples of the 16-pixel tile: partial tiles on both axes


def cameras(C, dtype=torch.float64, width=W, height=H):
    eyes = [(0.0, -1.3, 0.5), (1.1, -0.7, 0.7), (-0.9, -1.0, -0.4)]
    vm = torch.tensor(np.stack([look_at(eyes[c % 3], (0.0, 0.0, 0.0)) for c in range(C)]), dtype=dtype)
    K = torch.tensor(intrinsics_from_fov(55.0, width, height), dtype=dtype)[None].repeat(C, 1, 1)
    K[:, 0, 2] += 1.3  # off-centre principal point, distinct fx/fy
    K[:, 1, 1] *= 1.1
    return vm, K


def gaussians(N, seed=0, dtype=torch.float64, F=3, K=4, opacity=(0.05, 0.95), scale=(0.01, 0.08), spread=0.9):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(N, 3, generator=g, dtype=dtype) - 0.5) * spread
    quats = torch.randn(N, 4, generator=g, dtype=dtype) * 2.0  # not unit on purpose
    scales = scale[0] + (scale[1] - scale[0]) * torch.rand(N, 3, generator=g, dtype=dtype)
    opac = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(N, generator=g, dtype=dtype)
    sh = 0.4 * torch.randn(N, K, 3, generator=g, dtype=dtype)
    feats = torch.randn(N, F, generator=g, dtype=dtype) if F else None
    return means, quats, scales, opac, sh, feats


def render_both(means, quats, scales, opac, sh, feats, vm, K, bg=None, dtype=torch.float32, device="cpu", **kw):
    """(ours in dtype on device, reference in float64 on cpu)."""

    def to(t, dt, dev):
        return None if t is None else t.to(dev, dt)

    ours = rasterize(
        *(to(t, dtype, device) for t in (means, quats, scales, opac)),
        sh=to(sh, dtype, device),
        features=to(feats, dtype, device),
        viewmats=to(vm, dtype, device),
        Ks=to(K, dtype, device),
        width=W,
        height=H,
        background=to(bg, dtype, device),
        **kw,
    )
    f64 = torch.float64
    ref = rasterize_ref(
        *(to(t, f64, "cpu") for t in (means, quats, scales, opac)),
        sh=to(sh, f64, "cpu"),
        features=to(feats, f64, "cpu"),
        viewmats=to(vm, f64, "cpu"),
        Ks=to(K, f64, "cpu"),
        width=W,
        height=H,
        background=to(bg, f64, "cpu"),
        **kw,
    )
    return ours, ref


def rel_err(a, b):
    return ((a.detach().cpu().double() - b.detach().double()).abs().max() / b.detach().abs().max().clamp_min(1e-12)).item()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mode", ["colors", "sh0", "sh1", "sh3"])
def test_forward_matches_dense_reference(device, mode):
    N = 150
    means, quats, scales, opac, sh, feats = gaussians(N, seed=1, K=16)
    vm, K = cameras(2)
    bg = torch.tensor([[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]], dtype=torch.float64)
    if mode == "colors":
        kw = dict(colors=torch.rand(N, 3, dtype=torch.float64))
        sh = None
    else:
        deg = int(mode[2])
        sh = sh[:, : (deg + 1) ** 2].contiguous()
        kw = {}

    def run(m, q, s, o, sh_, f, v, k, bg):
        return render_both(m, q, s, o, sh_, f, v, k, bg=bg, device=device, **kw)

    if mode == "colors":
        ours = rasterize(
            means.float().to(device),
            quats.float().to(device),
            scales.float().to(device),
            opac.float().to(device),
            colors=kw["colors"].float().to(device),
            features=feats.float().to(device),
            viewmats=vm.float().to(device),
            Ks=K.float().to(device),
            width=W,
            height=H,
            background=bg.float().to(device),
        )
        ref = rasterize_ref(
            means, quats, scales, opac, colors=kw["colors"], features=feats, viewmats=vm, Ks=K, width=W, height=H, background=bg
        )
    else:
        ours, ref = run(means, quats, scales, opac, sh, feats, vm, K, bg)
    assert ref[3].max() > 0.5 and (ref[3] == 0).any()  # the scene covers part of each view, not all of it
    for name, a, b in zip(("rgb", "features", "depth", "alpha"), ours, ref):
        assert a.shape == b.shape, name
        assert a.dtype == torch.float32
        assert rel_err(a, b) <= 1e-5, (name, rel_err(a, b))


@pytest.mark.parametrize("device", DEVICES)
def test_forward_float64_is_exact_and_early_stop_is_hit(device):
    # Dense, nearly opaque Gaussians: many pixels stop on T (1 - alpha) < 1e-4 and alpha hits the 0.99 clamp.
    means, quats, scales, opac, sh, feats = gaussians(300, seed=2, opacity=(0.6, 1.5), scale=(0.03, 0.1), spread=0.6)
    vm, K = cameras(2)
    ours, ref = render_both(means, quats, scales, opac, sh[:, :4], feats, vm, K, dtype=torch.float64, device=device)
    assert (1 - ref[3]).min() < 1e-3  # transmittance driven to the stopping threshold
    for a, b in zip(ours, ref):
        assert rel_err(a, b) <= 1e-12


def _upstream(outs, seed=3):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(o.shape, generator=g, dtype=torch.float64) for o in outs]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dense", [False, True])
def test_gradients_match_dense_reference(device, dense):
    N = 120
    kw = dict(opacity=(0.5, 1.2), scale=(0.03, 0.09), spread=0.6) if dense else {}
    means, quats, scales, opac, sh, feats = gaussians(N, seed=4, **kw)
    sh = sh[:, :4].contiguous()
    vm, K = cameras(2)
    bg = torch.tensor([[0.3, 0.1, 0.7], [0.0, 0.8, 0.2]], dtype=torch.float64)
    names = ("means", "quats", "scales", "opacities", "sh", "features", "background")
    base = (means, quats, scales, opac, sh, feats, bg)
    ours_in = [t.float().to(device).requires_grad_(True) for t in base]
    ref_in = [t.clone().requires_grad_(True) for t in base]
    o = rasterize(
        *ours_in[:4],
        sh=ours_in[4],
        features=ours_in[5],
        viewmats=vm.float().to(device),
        Ks=K.float().to(device),
        width=W,
        height=H,
        background=ours_in[6],
    )
    r = rasterize_ref(*ref_in[:4], sh=ref_in[4], features=ref_in[5], viewmats=vm, Ks=K, width=W, height=H, background=ref_in[6])
    ups = _upstream(r)
    torch.autograd.backward(list(o), [u.float().to(device) for u in ups])
    torch.autograd.backward(list(r), ups)
    for name, a, b in zip(names, ours_in, ref_in):
        assert torch.isfinite(a.grad).all(), name
        assert b.grad.abs().max() > 0, name
        assert rel_err(a.grad, b.grad) <= 1e-3, (name, rel_err(a.grad, b.grad))


@pytest.mark.parametrize("dense", [False, True])
def test_gradients_float64_match_dense_reference_to_rounding(dense):
    """In float64 the hand-written blend backward and the generated projection adjoint equal autograd through the dense
    reference to rounding (1e-15 measured): pins every gradient rule, which the float32 test above bounds only to 1e-3."""
    kw = dict(opacity=(0.6, 1.5), scale=(0.03, 0.1), spread=0.6) if dense else {}
    means, quats, scales, opac, sh, feats = gaussians(120, seed=4, **kw)
    sh = sh[:, :4].contiguous()
    vm, K = cameras(2)
    bg = torch.tensor([[0.3, 0.1, 0.7], [0.0, 0.8, 0.2]], dtype=torch.float64)
    base = (means, quats, scales, opac, sh, feats, bg)
    ours_in, ref_in = ([t.clone().requires_grad_(True) for t in base] for _ in range(2))
    o = rasterize(*ours_in[:4], sh=ours_in[4], features=ours_in[5], viewmats=vm, Ks=K, width=W, height=H, background=ours_in[6])
    r = rasterize_ref(*ref_in[:4], sh=ref_in[4], features=ref_in[5], viewmats=vm, Ks=K, width=W, height=H, background=ref_in[6])
    if dense:
        assert (1 - r[3]).min() < 1e-3  # the early stop on T is exercised
    ups = _upstream(r)
    torch.autograd.backward(list(o), ups)
    torch.autograd.backward(list(r), ups)
    for name, a, b in zip(("means", "quats", "scales", "opacities", "sh", "features", "background"), ours_in, ref_in):
        assert b.grad.abs().max() > 0, name
        assert rel_err(a.grad, b.grad) <= 1e-11, (name, rel_err(a.grad, b.grad))


def _margins(means, quats, scales, opac, sh, vm, K):
    """Smallest distances of the tiny gradcheck scene to the forward's thresholds (so finite differences are valid)."""
    geo = kr.make_geometry(vm.shape[0], means.shape[0], vm.shape[0], W, H, 0.1, 4.0)
    p = kr.project(geo, means, quats, scales, sh, 1, vm, K)
    jj, ii = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    px, py = ii.reshape(-1, 1) + PIXEL_CENTER, jj.reshape(-1, 1) + PIXEL_CENTER
    out = []
    for v in range(vm.shape[0]):
        sl = slice(v * geo.N, (v + 1) * geo.N)
        ok = p.count[sl] > 0
        xy, cn, r, o = p.xy[sl][ok], p.conic[sl][ok], p.radius[sl][ok], opac[ok]
        dx, dy = px - xy[:, 0], py - xy[:, 1]
        box = torch.minimum((dx.abs() - r).abs(), (dy.abs() - r).abs())
        a = o * torch.exp(-0.5 * (cn[:, 0] * dx * dx + cn[:, 2] * dy * dy) - cn[:, 1] * dx * dy)
        out.append((box.min().item(), (a - rc.ALPHA_MIN).abs().min().item(), (a - rc.ALPHA_MAX).abs().min().item()))
    return out


def test_gradcheck_float64_tiny():
    N = 7
    means, quats, scales, opac, sh, feats = gaussians(N, seed=12, F=2, opacity=(0.3, 0.8), scale=(0.05, 0.12), spread=0.5)
    sh = sh[:, :4].contiguous()
    vm, K = cameras(2)
    bg = torch.tensor([[0.3, 0.1, 0.7], [0.0, 0.8, 0.2]], dtype=torch.float64)
    for box, amin, amax in _margins(means, quats, scales, opac, sh, vm, K):
        assert box > 1e-4 and amin > 1e-5 and amax > 1e-5  # samples are off the thresholds

    def fn(m, q, s, o, c, f, b):
        out = rasterize(m, q, s, o, sh=c, features=f, viewmats=vm, Ks=K, width=W, height=H, background=b)
        return torch.cat([t.reshape(-1) for t in out])

    inputs = tuple(t.clone().requires_grad_(True) for t in (means, quats, scales, opac, sh, feats, bg))
    assert fn(*inputs).abs().max() > 0.1
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_gradcheck_float64_through_jacobian_clamp():
    # Means outside the widened frustum (x/z clamped in J) but with splats large enough to reach the image.
    vm, K = cameras(1)
    means, quats, scales, opac, sh, feats = gaussians(4, seed=15, F=1, opacity=(0.5, 0.9), scale=(0.3, 0.5))
    cam = torch.tensor([[1.1, 0.05, 1.2], [-1.2, -0.1, 1.3], [0.05, 0.95, 1.1], [0.1, 0.1, 1.0]], dtype=torch.float64)
    cw = torch.linalg.inv(vm[0])
    means = cam @ cw[:3, :3].T + cw[:3, 3]
    fx, fy, cx, cy = K[0, 0, 0], K[0, 1, 1], K[0, 0, 2], K[0, 1, 2]
    tx, ty = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
    mx, my = 0.3 * W / (2 * fx), 0.3 * H / (2 * fy)
    clamped_x = (tx < -(cx / fx + mx)) | (tx > (W - cx) / fx + mx)
    clamped_y = (ty < -(cy / fy + my)) | (ty > (H - cy) / fy + my)
    assert clamped_x.sum() >= 2 and clamped_y.sum() >= 1  # the clamp is active on both axes
    for box, amin, amax in _margins(means, quats, scales, opac, sh[:, :4], vm, K):
        assert box > 1e-4 and amin > 1e-5 and amax > 1e-5

    def fn(m, q, s, o, c):
        out = rasterize(m, q, s, o, sh=c, viewmats=vm, Ks=K, width=W, height=H)
        return torch.cat([out.rgb.reshape(-1), out.depth.reshape(-1), out.alpha.reshape(-1)])

    inputs = tuple(t.clone().requires_grad_(True) for t in (means, quats, scales, opac, sh[:, :4].contiguous()))
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def _degenerate(dtype):
    """A normal scene plus Gaussians that must be culled or handled without NaN/Inf."""
    means, quats, scales, opac, sh, feats = gaussians(40, seed=6, dtype=dtype)
    vm, K = cameras(2, dtype)
    cw = torch.linalg.inv(vm[0])

    def world(p):
        p = torch.tensor(p, dtype=dtype)
        return p @ cw[:3, :3].T + cw[:3, 3]

    bad_means = torch.stack(
        [
            world([0.0, 0.0, -1.0]),  # behind the camera
            world([0.0, 0.0, 0.0]),  # at the camera centre
            world([0.1, 0.0, 0.05]),  # nearer than near
            world([0.0, 0.0, 10.0]),  # beyond far
            world([0.0, 0.0, 1.3]),  # zero scale
            world([0.02, 0.0, 1.3]),  # huge scale
            world([0.0, 0.03, 1.3]),  # zero opacity
            world([1e6, 0.0, 1.3]),  # far off to the side
            world([0.0, 0.0, 1.3]),  # zero quaternion
            world([0.01, 0.01, 1.2]),  # huge quaternion, huge opacity, extreme colour/feature
            torch.full((3,), 1e30, dtype=dtype),  # extreme position
            world([0.0, 0.0, 0.1000001]),  # just beyond near: enormous projected size
        ]
    )
    nb = bad_means.shape[0]
    bad_q = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * nb, dtype=dtype)
    bad_q[8] = 0.0
    bad_q[9] = torch.tensor([1e20, -3e19, 2e19, 1e19], dtype=dtype)
    bad_s = torch.full((nb, 3), 0.02, dtype=dtype)
    bad_s[4] = 0.0
    bad_s[5] = 1e8
    bad_o = torch.full((nb,), 0.7, dtype=dtype)
    bad_o[6] = 0.0
    bad_o[9] = 1e6
    bad_sh = torch.zeros(nb, sh.shape[1], 3, dtype=dtype)
    bad_sh[9] = 1e4
    bad_f = torch.zeros(nb, feats.shape[1], dtype=dtype)
    bad_f[9] = -1e4
    cat = lambda a, b: torch.cat([a, b])  # noqa: E731
    return (
        cat(means, bad_means),
        cat(quats, bad_q),
        cat(scales, bad_s),
        cat(opac, bad_o),
        cat(sh, bad_sh),
        cat(feats, bad_f),
        vm,
        K,
    )


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_inputs_give_finite_outputs_and_gradients(device, dtype):
    means, quats, scales, opac, sh, feats, vm, K = (t.to(device) for t in _degenerate(dtype))
    leaves = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, sh, feats)]
    out = rasterize(*leaves[:4], sh=leaves[4], features=leaves[5], viewmats=vm, Ks=K, width=W, height=H)
    for t in out:
        assert torch.isfinite(t).all()
    assert out.alpha.max() > 0.5
    g = torch.Generator().manual_seed(7)
    torch.autograd.backward(list(out), [torch.randn(t.shape, generator=g, dtype=dtype).to(device) for t in out])
    for t in leaves:
        assert torch.isfinite(t.grad).all()


@pytest.mark.parametrize("device", DEVICES)
def test_culled_gaussians_change_nothing(device):
    # Behind the camera, beyond far and zero opacity: rendering with them equals rendering without them.
    means, quats, scales, opac, sh, feats = gaussians(60, seed=8)
    vm, K = cameras(1)
    cw = torch.linalg.inv(vm[0])
    extra = torch.tensor([[0.0, 0.0, -0.5], [0.1, 0.1, 6.0], [0.0, 0.0, 0.05]], dtype=torch.float64)
    extra = torch.cat([extra @ cw[:3, :3].T + cw[:3, 3], means[:2]])
    eo = torch.tensor([0.9, 0.9, 0.9, 0.0, 0.0], dtype=torch.float64)
    args = dict(viewmats=vm.to(device), Ks=K.to(device), width=W, height=H)
    a = rasterize(
        means.to(device),
        quats.to(device),
        scales.to(device),
        opac.to(device),
        sh=sh.to(device),
        features=feats.to(device),
        **args,
    )
    b = rasterize(
        torch.cat([means, extra]).to(device),
        torch.cat([quats, quats[:5]]).to(device),
        torch.cat([scales, scales[:5]]).to(device),
        torch.cat([opac, eo]).to(device),
        sh=torch.cat([sh, sh[:5]]).to(device),
        features=torch.cat([feats, feats[:5]]).to(device),
        **args,
    )
    for x, y in zip(a, b):
        assert torch.equal(x, y)


@pytest.mark.parametrize("device", DEVICES)
def test_empty_scene(device):
    vm, K = cameras(2)
    bg = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], dtype=torch.float64, device=device)
    z = lambda *s: torch.zeros(*s, dtype=torch.float64, device=device, requires_grad=True)  # noqa: E731
    leaves = [z(0, 3), z(0, 4), z(0, 3), z(0), z(0, 3), z(0, 5)]
    out = rasterize(
        *leaves[:4],
        colors=leaves[4],
        features=leaves[5],
        viewmats=vm.to(device),
        Ks=K.to(device),
        width=W,
        height=H,
        background=bg,
    )
    assert out.features.shape == (2, H, W, 5)
    assert torch.equal(out.rgb, bg[:, None, None].expand(2, H, W, 3))
    assert (out.alpha == 0).all() and (out.depth == 0).all() and (out.features == 0).all()
    sum(t.sum() for t in out).backward()
    assert all(t.grad is not None and t.grad.shape == t.shape for t in leaves)


@pytest.mark.parametrize("device", DEVICES)
def test_batched_scenes_match_separate_calls(device):
    B, C = 2, 2
    scenes = [gaussians(50 + 0, seed=20 + b) for b in range(B)]
    vms, Ks = zip(*[cameras(C) for _ in range(B)])
    vms = torch.stack(vms)
    vms[1, :, :3, 3] += torch.tensor([0.05, -0.02, 0.1], dtype=torch.float64)  # scene 1 has its own cameras
    Ks = torch.stack(Ks)
    stack = [torch.stack([s[k] for s in scenes]).float().to(device).requires_grad_(True) for k in range(6)]
    out = rasterize(
        *stack[:4], sh=stack[4], features=stack[5], viewmats=vms.float().to(device), Ks=Ks.float().to(device), width=W, height=H
    )
    assert out.rgb.shape == (B, C, H, W, 3) and out.features.shape == (B, C, H, W, 3)
    ups = [torch.randn(t.shape, generator=torch.Generator().manual_seed(9)).to(device) for t in out]
    torch.autograd.backward(list(out), ups)
    for b in range(B):
        single = [scenes[b][k].float().to(device).requires_grad_(True) for k in range(6)]
        o = rasterize(
            *single[:4],
            sh=single[4],
            features=single[5],
            viewmats=vms[b].float().to(device),
            Ks=Ks[b].float().to(device),
            width=W,
            height=H,
        )
        torch.autograd.backward(list(o), [u[b] for u in ups])
        for x, y in zip(o, out):
            assert torch.allclose(x, y[b], atol=1e-6)
        for k in range(6):
            assert torch.allclose(single[k].grad, stack[k].grad[b], rtol=1e-4, atol=1e-5)


def test_wide_features_and_none():
    means, quats, scales, opac, sh, feats = gaussians(80, seed=12, F=6)
    vm, K = cameras(1)
    ours, ref = render_both(means, quats, scales, opac, sh, feats, vm, K)
    assert ours.features.shape == (1, H, W, 6)
    assert rel_err(ours.features, ref[1]) <= 1e-5
    none = rasterize(
        means.float(),
        quats.float(),
        scales.float(),
        opac.float(),
        sh=sh.float(),
        viewmats=vm.float(),
        Ks=K.float(),
        width=W,
        height=H,
    )
    assert none.features.shape == (1, H, W, 0)
    assert torch.equal(none.rgb, ours.rgb) and torch.equal(none.alpha, ours.alpha)


def test_errors_name_the_argument():
    means, quats, scales, opac, sh, feats = gaussians(5)
    vm, K = cameras(1)
    args = dict(viewmats=vm, Ks=K, width=W, height=H)
    with pytest.raises(ValueError, match="quats"):
        rasterize(means, quats[:, :3], scales, opac, sh=sh, **args)
    with pytest.raises(ValueError, match="colors/sh"):
        rasterize(means, quats, scales, opac, **args)
    with pytest.raises(ValueError, match="sh"):
        rasterize(means, quats, scales, opac, sh=sh[:, :3], **args)
    with pytest.raises(ValueError, match="Ks"):
        rasterize(means, quats, scales, opac, sh=sh, viewmats=vm, Ks=K[:, :2], width=W, height=H)
    with pytest.raises(ValueError, match="features"):
        rasterize(means, quats, scales, opac, sh=sh, features=torch.zeros(5, 33, dtype=torch.float64), **args)
    with pytest.raises(ValueError, match="near/far"):
        rasterize(means, quats, scales, opac, sh=sh, near=1.0, far=0.5, **args)
    bad = K.clone()
    bad[0, 1, 1] = 0.0
    with pytest.raises(ValueError, match=r"Ks: expected non-zero finite focal lengths, got fx=.*fy=0.0 for camera 0"):
        rasterize(means, quats, scales, opac, sh=sh, viewmats=vm, Ks=bad, width=W, height=H)


def _render_and_grads(inputs, vm, K, ups, device):
    leaves = [t.float().to(device).requires_grad_(True) for t in inputs]
    out = rasterize(
        *leaves[:4], sh=leaves[4], features=leaves[5], viewmats=vm.float().to(device), Ks=K.float().to(device), width=W, height=H
    )
    torch.autograd.backward(list(out), [u.to(device) for u in ups])
    return [o.detach() for o in out], [p.grad for p in leaves]


def assert_same_grad(a, b, device):
    """Bit-equal on the CPU (serial launches); on CUDA the backward's atomic adds land in a run-dependent order, so two
    runs of the same kernels differ in the last bits of the float32 sums."""
    if torch.device(device).type == "cpu":
        assert torch.equal(a, b)
    else:
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * float(b.abs().max().clamp(min=1.0)))


@pytest.mark.parametrize("device", DEVICES)
def test_graph_replay_matches_eager_runs(device, monkeypatch):
    """Pooled plans replay captured graphs from their second call; results equal eager runs of fresh plans."""
    vm, K = cameras(2)
    scenes = [gaussians(60, seed=40 + i) for i in range(4)]
    g = torch.Generator().manual_seed(3)
    ups = [torch.randn(2, H, W, k, generator=g) for k in (3, 3, 1, 1)]
    kr.clear_plans()
    replayed = [_render_and_grads(s, vm, K, ups, device) for s in scenes]
    (plan,) = next(v for k, v in kr._plans.items() if k[0].N == 60)
    assert set(plan.graphs) == {"fwd", "bwd"}  # calls 3 and 4 ran from graphs
    monkeypatch.setattr(kr, "CAPTURE", False)
    for s, (out_r, grads_r) in zip(scenes, replayed):
        kr.clear_plans()
        out_e, grads_e = _render_and_grads(s, vm, K, ups, device)
        for a, b in zip(out_r, out_e):
            assert torch.equal(a, b)
        for a, b in zip(grads_r, grads_e):
            assert_same_grad(a, b, device)


@pytest.mark.parametrize("device", DEVICES)
def test_capacity_overflow_grows_and_stays_exact(device):
    vm, K = cameras(1)
    small = gaussians(40, seed=5, scale=(0.005, 0.01))
    big = gaussians(40, seed=6, scale=(0.2, 0.4))
    kr.clear_plans()
    _render_and_grads(small, vm, K, [torch.zeros(1, H, W, k) for k in (3, 3, 1, 1)], device)
    (plan,) = next(v for k, v in kr._plans.items() if k[0].N == 40)
    cap = plan.capacity
    plan._alloc_sort(8)  # far below what the big splats touch
    ours, ref = render_both(*big, vm, K, device=device)
    assert plan.capacity > 8 and plan.total > 8
    for a, b in zip(ours, ref):
        assert rel_err(a, b) <= 1e-5
    assert cap >= 1024


@pytest.mark.parametrize("device", DEVICES)
def test_renders_held_for_backward_keep_their_own_buffers(device):
    """Two forwards of one geometry before either backward (ManiGaussian's current and future renders)."""
    vm, K = cameras(2)
    a, b = gaussians(50, seed=50), gaussians(50, seed=51)
    g = torch.Generator().manual_seed(4)
    ups = [[torch.randn(2, H, W, k, generator=g) for k in (3, 3, 1, 1)] for _ in range(2)]
    want = [_render_and_grads(s, vm, K, u, device) for s, u in ((a, ups[0]), (b, ups[1]))]
    kr.clear_plans()
    la = [t.float().to(device).requires_grad_(True) for t in a]
    lb = [t.float().to(device).requires_grad_(True) for t in b]
    args = dict(viewmats=vm.float().to(device), Ks=K.float().to(device), width=W, height=H)
    oa = rasterize(*la[:4], sh=la[4], features=la[5], **args)
    ob = rasterize(*lb[:4], sh=lb[4], features=lb[5], **args)
    assert len(next(v for k, v in kr._plans.items() if k[0].N == 50)) == 2
    torch.autograd.backward(list(ob), [u.to(device) for u in ups[1]])
    torch.autograd.backward(list(oa), [u.to(device) for u in ups[0]])
    for (out_w, grads_w), out, leaves in zip(want, (oa, ob), (la, lb)):
        for x, y in zip(out, out_w):
            assert torch.equal(x.detach(), y)
        for p, gw in zip(leaves, grads_w):
            assert_same_grad(p.grad, gw, device)


@pytest.mark.parametrize("device", DEVICES)
def test_fewer_feature_channels_after_more_on_one_plan(device):
    """A featureless render after one with features (same padded width, so the same pooled plan) must not see the
    earlier render's features or upstream feature gradients."""
    vm, K = cameras(1)
    a, b = gaussians(30, seed=60, F=3), gaussians(30, seed=61, F=0)
    g = torch.Generator().manual_seed(5)
    ups3 = [torch.randn(1, H, W, k, generator=g) for k in (3, 3, 1, 1)]
    ups0 = [ups3[0], torch.zeros(1, H, W, 0), ups3[2], ups3[3]]
    kr.clear_plans()
    _render_and_grads(a, vm, K, ups3, device)
    leaves = [t.float().to(device).requires_grad_(True) for t in b[:5]]
    out = rasterize(*leaves[:4], sh=leaves[4], viewmats=vm.float().to(device), Ks=K.float().to(device), width=W, height=H)
    torch.autograd.backward(list(out), [u.to(device) for u in ups0])
    ref = rasterize_ref(*b[:4], sh=b[4], viewmats=vm, Ks=K, width=W, height=H)
    ref_leaves = [t.clone().requires_grad_(True) for t in b[:5]]
    ref = rasterize_ref(*ref_leaves[:4], sh=ref_leaves[4], viewmats=vm, Ks=K, width=W, height=H)
    torch.autograd.backward([ref[0], ref[2], ref[3]], [ups0[0], ups0[2], ups0[3]])
    assert rel_err(out.rgb, ref[0]) <= 1e-5
    for p, q in zip(leaves, ref_leaves):
        assert rel_err(p.grad, q.grad) <= 1e-3
