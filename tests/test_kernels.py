"""Warp lifting and voxelization against their torch/NumPy references: random inputs, bound faces, edge cases."""

import numpy as np
import pytest
import torch

from mgwarp import rig
from mgwarp.kernels import camera, lift_points
from mgwarp.kernels._torch_ref import lift_points_ref, voxelize_ref
from mgwarp.kernels.voxelize import NUM_CHANNELS, voxelize

BOUNDS = [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6]
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def random_cameras(C, H, W, rng):
    views, Ks = [], []
    for _ in range(C):
        eye = rng.uniform([0.8, -1.0, 1.2], [1.6, 1.0, 2.0])
        views.append(rig.look_at(eye, rng.uniform([0.0, -0.2, 0.7], [0.4, 0.2, 1.0])))
        K = rig.intrinsics_from_fov(rng.uniform(30, 70), W, H)
        K[0, 2] += rng.uniform(-3, 3)  # off-centre principal point
        K[1, 1] *= rng.uniform(0.9, 1.1)  # non-square pixels
        Ks.append(K)
    c2w = camera.invert_rigid(np.stack(views))
    return torch.tensor(np.stack(Ks), dtype=torch.float32), torch.tensor(c2w, dtype=torch.float32)


def numpy_lift(depth, K, c2w):
    """Independent NumPy reference: per-pixel loop over the camera model of mgwarp.kernels.camera."""
    C, H, W = depth.shape
    out = np.zeros((C, H * W, 3))
    valid = np.zeros((C, H * W), bool)
    for c in range(C):
        for j in range(H):
            for i in range(W):
                z = depth[c, j, i]
                if not (np.isfinite(z) and z > 0):
                    continue
                p = np.array([(i + 0.5 - K[c, 0, 2]) / K[c, 0, 0] * z, (j + 0.5 - K[c, 1, 2]) / K[c, 1, 1] * z, z, 1.0])
                out[c, j * W + i] = (c2w[c] @ p)[:3]
                valid[c, j * W + i] = True
    return out, valid


def numpy_voxelize(points, colors, bounds, D, keep):
    """Independent NumPy reference with explicit loops (per-sample keep masks)."""
    B = points.shape[0]
    lo, hi = np.asarray(bounds[:3]), np.asarray(bounds[3:])
    grid = np.zeros((B, 10, D, D, D))
    cnt = np.zeros((B, D, D, D))
    for b in range(B):
        for n in range(points.shape[1]):
            p = points[b, n]
            if not keep[b, n] or not (np.all(p >= lo) and np.all(p <= hi)):
                continue
            ix, iy, iz = np.minimum(np.floor((p - lo) / (hi - lo) * D).astype(int), D - 1)
            grid[b, 0:3, ix, iy, iz] += colors[b, n]
            grid[b, 3:6, ix, iy, iz] += p
            cnt[b, ix, iy, iz] += 1
    occ = cnt > 0
    grid[:, :6] = np.where(occ[:, None], grid[:, :6] / np.maximum(cnt, 1)[:, None], 0)
    idx = np.stack(np.meshgrid(np.arange(D), np.arange(D), np.arange(D), indexing="ij")) / D
    grid[:, 6:9] = idx[None]
    grid[:, 9] = occ
    return grid


@pytest.mark.parametrize("device", DEVICES)
def test_lift_matches_references_with_invalid_depths(device):
    rng = np.random.default_rng(0)
    C, H, W = 3, 12, 17
    K, c2w = random_cameras(C, H, W, rng)
    depth = torch.tensor(rng.uniform(0.2, 2.4, (C, H, W)), dtype=torch.float32)
    depth[0, 0, 0] = 0.0
    depth[0, 1, 2] = -1.0
    depth[1, 3, 4] = float("nan")
    depth[2, 5, 6] = float("inf")
    depth[2, 7, 8] = 2.9  # beyond max_depth below
    rgb = torch.rand(C, H, W, 3, generator=torch.Generator().manual_seed(1))
    res = lift_points(depth.to(device), K.to(device), c2w.to(device), rgb=rgb.to(device), max_depth=2.5)
    ref_p, ref_c, ref_v = lift_points_ref(depth.double(), K.double(), c2w.double(), rgb.double(), max_depth=2.5)
    np_p, np_v = numpy_lift(np.where(depth.numpy() <= 2.5, depth.numpy(), np.nan), K.double().numpy(), c2w.double().numpy())
    assert res.points.shape == (C, H * W, 3) and res.valid.shape == (C, H * W) and res.colors.shape == (C, H * W, 3)
    assert torch.equal(res.valid.cpu(), ref_v) and np.array_equal(ref_v.numpy(), np_v)
    assert int((~res.valid).sum()) == 5
    torch.testing.assert_close(res.points.cpu().double(), ref_p, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(res.points.cpu().numpy(), np_p, atol=1e-5)
    torch.testing.assert_close(res.colors.cpu().double(), ref_c)
    assert torch.all(res.points[~res.valid] == 0)


def test_lift_round_trip_recovers_points():
    """Project known world points into a depth image, lift it back: the same points come out."""
    rng = np.random.default_rng(2)
    H = W = 24
    K, c2w = random_cameras(1, H, W, rng)
    view = torch.linalg.inv(c2w.double())
    # One point per pixel centre at a random forward depth, built through the camera model in reverse.
    j, i = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    z = rng.uniform(0.5, 2.0, (H, W))
    Kd = K[0].double().numpy()
    pc = np.stack([(i + 0.5 - Kd[0, 2]) / Kd[0, 0] * z, (j + 0.5 - Kd[1, 2]) / Kd[1, 1] * z, z], -1).reshape(-1, 3)
    world = (c2w[0].double().numpy() @ np.c_[pc, np.ones(len(pc))].T).T[:, :3]
    # Re-project the world points with camera.project and rasterize depth at the pixel they land on.
    uv, depth_z = camera.project(torch.tensor(world)[None], view, K.double())
    cols, rows = torch.floor(uv[0, :, 0]).long(), torch.floor(uv[0, :, 1]).long()
    depth = torch.zeros(1, H, W, dtype=torch.float64)
    depth[0, rows, cols] = depth_z[0]
    res = lift_points(depth.float(), K, c2w)
    assert bool(res.valid.all())
    np.testing.assert_allclose(res.points[0].numpy(), world, atol=2e-5)


def test_lift_bad_input_names_argument():
    K = torch.eye(3)[None]
    T = torch.eye(4)[None]
    with pytest.raises(ValueError, match="depth"):
        lift_points(torch.ones(4, 4), K, T)
    with pytest.raises(ValueError, match="depth"):
        lift_points(torch.ones(1, 4, 4, dtype=torch.int32), K, T)
    with pytest.raises(ValueError, match="K.*focal"):
        lift_points(torch.ones(1, 4, 4), torch.zeros(1, 3, 3), T)
    with pytest.raises(ValueError, match="K: expected shape"):
        lift_points(torch.ones(1, 4, 4), torch.eye(4)[None], T)
    with pytest.raises(ValueError, match="cam_to_world"):
        lift_points(torch.ones(2, 4, 4), K.repeat(2, 1, 1), T)
    with pytest.raises(ValueError, match="rgb"):
        lift_points(torch.ones(1, 4, 4), K, T, rgb=torch.ones(1, 4, 4))
    with pytest.raises(ValueError, match="max_depth"):
        lift_points(torch.ones(1, 4, 4), K, T, max_depth=0.0)


def _cloud(rng, B, N):
    lo, hi = np.array(BOUNDS[:3]), np.array(BOUNDS[3:])
    pts = rng.uniform(lo - 0.2, hi + 0.2, (B, N, 3))  # some outside the box
    # Points exactly on the faces: min faces go into voxel 0, max faces into the last voxel.
    pts[:, 0] = lo
    pts[:, 1] = hi
    pts[:, 2] = [lo[0], hi[1], 1.0]
    pts[:, 3] = [hi[0] + 1e-3, 0.0, 1.0]  # just outside
    return pts.astype(np.float32), rng.uniform(-1, 1, (B, N, 3)).astype(np.float32)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("D", [1, 7, 16])
def test_voxelize_matches_references(device, D):
    rng = np.random.default_rng(D)
    B, N = 3, 500
    pts, cols = _cloud(rng, B, N)
    counts = torch.tensor([N, 321, 0])
    valid = torch.tensor(rng.uniform(size=(B, N)) > 0.1)
    out = voxelize(
        torch.tensor(pts, device=device),
        torch.tensor(cols, device=device),
        BOUNDS,
        D,
        counts=counts.to(device),
        valid=valid.to(device),
    )
    assert out.shape == (B, NUM_CHANNELS, D, D, D) and out.dtype == torch.float32
    keep = valid.numpy() & (np.arange(N)[None] < counts.numpy()[:, None])
    # The kernel compares float32 points with float32 bounds: give the float64 references the same bound values.
    b32 = np.float32(BOUNDS).astype(np.float64).tolist()
    ref_np = numpy_voxelize(pts.astype(np.float64), cols.astype(np.float64), b32, D, keep)
    ref_t = voxelize_ref(torch.tensor(pts).double(), torch.tensor(cols).double(), b32, D, counts=counts, valid=valid)
    np.testing.assert_allclose(out.cpu().numpy(), ref_np, atol=2e-6)
    np.testing.assert_allclose(ref_t.numpy(), ref_np, atol=1e-12)
    # The empty third sample: no occupancy, only the index channels.
    assert float(out[2, 9].sum()) == 0.0 and float(out[2, :6].abs().sum()) == 0.0


def test_voxelize_bound_faces_and_outside():
    D = 10
    lo, hi = np.array(BOUNDS[:3]), np.array(BOUNDS[3:])
    pts = torch.tensor(np.array([lo, hi, [hi[0], lo[1], 1.05], [lo[0] - 1e-4, 0, 1], [0, 0, hi[2] + 1e-4]]), dtype=torch.float32)
    g = voxelize(pts, torch.ones_like(pts), BOUNDS, D)[0]
    occ = g[9].nonzero().tolist()
    z_mid = int((1.05 - lo[2]) / (hi[2] - lo[2]) * D)  # 4.5: away from a voxel edge, where float32 rounding decides
    assert sorted(occ) == sorted([[0, 0, 0], [D - 1, D - 1, D - 1], [D - 1, 0, z_mid]])


def test_voxelize_empty_input_and_per_sample_bounds():
    g = voxelize(torch.zeros(2, 0, 3), torch.zeros(2, 0, 3), BOUNDS, 4)
    assert g.shape == (2, 10, 4, 4, 4) and float(g[:, 9].sum()) == 0
    np.testing.assert_allclose(g[0, 6, 3, 0, 0].item(), 0.75)
    b = torch.tensor([[0.0, 0, 0, 1, 1, 1], [1.0, 1, 1, 2, 2, 2]])
    p = torch.tensor([[[0.5, 0.5, 0.5]], [[0.5, 0.5, 0.5]]])
    g = voxelize(p, p, b, 2)
    assert g[0, 9].sum() == 1 and g[1, 9].sum() == 0


def test_voxelize_nonfinite_points_ignored():
    p = torch.tensor([[0.0, 0.0, 1.0], [float("nan"), 0.0, 1.0], [float("inf"), 0, 1]])
    g = voxelize(p, torch.ones_like(p), BOUNDS, 5)
    assert g[0, 9].sum() == 1 and torch.isfinite(g).all()


def test_voxelize_bad_input_names_argument():
    p = torch.zeros(1, 4, 3)
    with pytest.raises(ValueError, match="bounds.*min < max"):
        voxelize(p, p, [0, 0, 0, 0, 1, 1], 4)
    with pytest.raises(ValueError, match="bounds"):
        voxelize(p, p, [0, 0, 0, 1], 4)
    with pytest.raises(ValueError, match="resolution"):
        voxelize(p, p, BOUNDS, 0)
    with pytest.raises(ValueError, match="resolution"):
        voxelize(p, p, BOUNDS, 2.5)
    with pytest.raises(ValueError, match="points"):
        voxelize(torch.zeros(1, 4, 2), p, BOUNDS, 4)
    with pytest.raises(ValueError, match="colors"):
        voxelize(p, torch.zeros(1, 5, 3), BOUNDS, 4)
    with pytest.raises(ValueError, match="counts"):
        voxelize(p, p, BOUNDS, 4, counts=torch.tensor([5]))
    with pytest.raises(ValueError, match="valid"):
        voxelize(p, p, BOUNDS, 4, valid=torch.ones(1, 3, dtype=torch.bool))


def test_lift_then_voxelize_synthetic_view():
    """The quickstart's pipeline: every valid point of the synthetic tabletop lands inside the paper's bounds."""
    from mgwarp.synthetic import render_view

    v = render_view(32)
    res = lift_points(
        torch.from_numpy(v.depth)[None],
        torch.tensor(v.K).float()[None],
        torch.tensor(camera.invert_rigid(v.viewmat)).float()[None],
        rgb=torch.from_numpy(v.rgb)[None],
    )
    g = voxelize(res.points, res.colors, BOUNDS, 20, valid=res.valid)
    assert 0 < float(g[0, 9].sum()) <= int(res.valid.sum())
    # Occupied voxels' mean xyz lies inside their own voxel.
    occ = g[0, 9] > 0
    idx = torch.stack(torch.nonzero(occ, as_tuple=True), -1).float()
    lo, hi = torch.tensor(BOUNDS[:3]), torch.tensor(BOUNDS[3:])
    xyz = g[0, 3:6][:, occ].T
    cell = (xyz - lo) / (hi - lo) * 20
    assert bool(((cell >= idx - 1e-4) & (cell <= idx + 1 + 1e-4)).all())


def test_voxelize_into_reused_buffer():
    rng = np.random.default_rng(5)
    pts, cols = _cloud(rng, 2, 300)
    p, c = torch.tensor(pts), torch.tensor(cols)
    fresh = voxelize(p, c, BOUNDS, 8)
    buf = torch.full((2, 10, 8, 8, 8), 7.0)  # stale contents must not leak into the result
    same = voxelize(p, c, BOUNDS, 8, out=buf)
    assert same.data_ptr() == buf.data_ptr()
    torch.testing.assert_close(same, fresh, rtol=0, atol=0)
    with pytest.raises(ValueError, match="out: expected"):
        voxelize(p, c, BOUNDS, 8, out=torch.zeros(2, 10, 8, 8, 7))


@pytest.mark.parametrize("D", [1, 3, 7])
def test_grid_init_kernel_matches_index_grid(D):
    """The GPU path's grid-init kernel (run here on Warp's CPU device): zeros plus PerAct's voxel-index channels."""
    import warp as wp

    from mgwarp.kernels import voxelize as vx

    grid = torch.full((2, NUM_CHANNELS, D**3), 7.0)
    wp.launch(vx._init_kernel, dim=(2, D**3), inputs=[D], outputs=[wp.from_torch(grid)], device="cpu")
    ar = np.arange(D) / D
    ix, iy, iz = np.meshgrid(ar, ar, ar, indexing="ij")
    want = np.zeros((NUM_CHANNELS, D**3))
    want[6], want[7], want[8] = ix.ravel(), iy.ravel(), iz.ravel()
    for b in range(2):
        np.testing.assert_allclose(grid[b].numpy(), want, rtol=0, atol=1e-7)


@pytest.mark.parametrize("device", DEVICES)
def test_lift_host_K_matches_device_K(device):
    """Images on the device with K on the host (the no-sync path) lift exactly as with K beside them; a bad host K is
    still rejected by name."""
    from mgwarp.synthetic import render_view

    v = render_view(16)
    depth = torch.from_numpy(v.depth)[None].to(device)
    c2w = torch.tensor(camera.invert_rigid(v.viewmat)).float()[None].to(device)
    K = torch.tensor(v.K).float()[None]
    a = lift_points(depth, K, c2w)
    b = lift_points(depth, K.to(device), c2w)
    torch.testing.assert_close(a.points, b.points, rtol=0, atol=0)
    assert a.points.device == depth.device
    with pytest.raises(ValueError, match="K: expected non-zero"):
        lift_points(depth, torch.zeros(1, 3, 3), c2w)
