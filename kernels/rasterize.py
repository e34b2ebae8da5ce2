"""Tile-based differentiable Gaussian splatting in Warp, the host side: plans, their pool and graphs.

A :class:`Plan` holds every buffer of one geometry (views, Gaussians, image size, dtype, device) and runs the stages on
them; the public, autograd-aware entry point is :func:`mgwarp.splatting.rasterize`, which leases pooled plans.

1. ``stage_project`` - one thread per (view, Gaussian): camera transform, near/far cull, EWA 2D covariance, conic,
   3-sigma box radius, touched-tile rectangle, SH colour. Straight-line code, so its backward
   (``stage_project_backward``) is Warp's generated adjoint, an ``adjoint=True`` launch of the same kernel.
2. ``stage_bin`` - exclusive scan of the per-Gaussian tile counts, one (view*tiles + tile, depth) 64-bit key per
   intersection into a fixed-capacity buffer padded with sentinel keys, ONE stable radix sort over all views and
   scenes, per-tile ranges of the sorted list.
3. ``stage_blend`` / ``stage_blend_backward`` - one thread per pixel walking its tile's list front to back (and back
   to front for the hand-written backward, which recovers T by division and accumulates with atomics).

The forward (1-3) and the backward each run eagerly once per plan, then as one captured graph (CUDA graph, or Warp's
CPU operation stream). The intersection count is read back at the end of the forward; an overflow grows the capacity.

Views are flattened: view ``v`` of a batch of B scenes with C views each belongs to scene ``v // C``; Gaussian ``n`` of
that scene is row ``(v // C) * N + n`` of the parameter arrays and row ``v * N + n`` of the per-view arrays.

The rest of the rasterizer, a file per kind: ``_raster_constants`` (its numbers, shared with the torch twins and the
contract), ``_raster_device`` (the ``@wp.func`` pieces both directions agree on), ``_raster_project`` (the kernels of
stages 1-2) and ``_raster_blend`` (those of stage 3).
"""

import contextlib
import warnings
from typing import NamedTuple

import torch

from ._backend import require_warp

require_warp("Gaussian splatting (mgwarp.splatting: the Gaussian losses loss.geo/sem/dyna, previews, mg render)")

import warp as wp  # noqa: E402

from . import _bridge  # noqa: E402
from ._raster_blend import blend_kernels  # noqa: E402
from ._raster_constants import TILE, TILE_KEY_BITS, TILE_KEY_SHIFT, TILE_PIXELS  # noqa: E402
from ._raster_project import pad_kernel, project_kernels, tile_ranges_kernel  # noqa: E402


def feature_width(channels: int) -> int:
    """Feature channels as compiled: at least 1, rounded up to a multiple of 4 (fewer kernel variants to build)."""
    return max(4, (channels + 3) // 4 * 4)


def warp_float(dtype: torch.dtype):
    """The Warp float type the kernels run in for torch ``dtype`` (float32 or float64, nothing else)."""
    if dtype == torch.float64:
        return wp.float64
    if dtype == torch.float32:
        return wp.float32
    raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")


def _vec(n, float_type):
    return wp.types.vector(n, float_type)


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

    ``dtype`` is the torch float type of every buffer (its Warp twin is ``float_type``), ``num_sh_coeffs`` the SH
    coefficients per colour channel the ``sh`` buffer holds (K of ``sh [B*N, K, 3]``; ``sh_degree`` reads the first
    (sh_degree + 1)^2, and -1 means colours as given in coefficient 0), ``feat_width`` the feature channels as compiled
    (:func:`feature_width`).
    """

    def __init__(
        self,
        geo: Geometry,
        dtype: torch.dtype,
        device,
        num_sh_coeffs: int,
        sh_degree: int,
        feat_width: int,
        capacity: int | None = None,
        capture: bool = True,
    ):
        self.geo, self.dtype, self.device = geo, dtype, torch.device(device)
        self.num_sh_coeffs, self.sh_degree, self.feat_width = num_sh_coeffs, int(sh_degree), feat_width
        self.float_type = warp_float(dtype)
        self.capture = capture
        self.busy = False
        self._feat_cols = self._gfeat_cols = 0  # feature channels the last render wrote (the rest are zero)
        V, N, H, W = geo.V, geo.N, geo.height, geo.width
        BN, VN, VT = (V // geo.views_per_scene) * N, V * N, V * geo.tiles_per_view
        self.VT = VT

        def z(*shape, dtype=dtype):
            return torch.zeros(*shape, dtype=dtype, device=self.device)

        i32 = torch.int32
        # inputs
        self.means, self.quats, self.scales, self.opac = z(BN, 3), z(BN, 4), z(BN, 3), z(BN)
        self.sh, self.feats, self.bg = z(BN, num_sh_coeffs, 3), z(BN, feat_width), z(V, 3)
        self.viewmats, self.Ks = z(V, 4, 4), z(V, 3, 3)
        # projection (per view and Gaussian) and binning
        self.xy, self.conic, self.rgbz, self.radius = z(VN, 2), z(VN, 3), z(VN, 4), z(VN)
        self.rect, self.count, self.offsets = z(VN, 4, dtype=i32), z(VN, dtype=i32), z(VN, dtype=i32)
        self.start, self.end = z(VT, dtype=i32), z(VT, dtype=i32)
        self.stats = z(2, dtype=i32)  # [intersections, 1 + a view with bad intrinsics (0: none)]
        # outputs
        self.rgb, self.feat = z(V, H, W, 3), z(V, H, W, feat_width)
        self.depth, self.alpha, self.T, self.last = z(V, H, W, 1), z(V, H, W, 1), z(V, H, W), z(V, H, W, dtype=i32)
        # backward: upstream gradients in, per-view gradients, parameter gradients out
        self.g_rgb, self.g_feat = z(V, H, W, 3), z(V, H, W, feat_width)
        self.g_depth, self.g_alpha = z(V, H, W, 1), z(V, H, W, 1)
        self.d_xy, self.d_conic, self.d_rgbz, self.d_radius = z(VN, 2), z(VN, 3), z(VN, 4), z(VN)
        self.d_opac, self.d_feat = z(BN), z(BN, feat_width)
        self.d_means, self.d_quats, self.d_scales, self.d_sh = z(BN, 3), z(BN, 4), z(BN, 3), z(BN, num_sh_coeffs, 3)

        _bridge.init()
        self.wdev = wp.device_from_torch(self.device)
        self._cap_stream = wp.Stream(self.wdev) if self.wdev.is_cuda else None
        self._build_args()
        self._alloc_sort(capacity or max(1024, 4 * VN))

    # ------------------------------------------------------------------ buffers and launch arguments (built once)
    def _build_args(self):
        float_type, feat_width, geo = self.float_type, self.feat_width, self.geo
        w = _bridge.to_wp
        v2, v3, v4 = _vec(2, float_type), _vec(3, float_type), _vec(4, float_type)
        vf = _vec(feat_width, float_type)
        m44, m33 = wp.types.matrix((4, 4), float_type), wp.types.matrix((3, 3), float_type)
        self.w_count, self.w_offsets, self.w_stats = w(self.count), w(self.offsets), w(self.stats)
        self.w_start, self.w_end = w(self.start), w(self.end)
        # The launch arguments in the kernels' parameter order, grouped as the kernels read them.
        # fmt: off
        proj_in = [w(self.means, v3), w(self.quats, v4), w(self.scales, v3), w(self.sh, v3), w(self.viewmats, m44),
                   w(self.Ks, m33),
                   geo.N, geo.views_per_scene, self.sh_degree, geo.width, geo.height, geo.near, geo.far, geo.tiles_x, geo.tiles_y]
        proj_out = [w(self.xy, v2), w(self.conic, v3), w(self.rgbz, v4), w(self.radius), w(self.rect, wp.vec4i), self.w_count,
                    self.w_stats]
        self.proj_in, self.proj_out = proj_in, proj_out
        self.proj_adj_in = [w(self.d_means, v3), w(self.d_quats, v4), w(self.d_scales, v3), w(self.d_sh, v3), None, None,
                            0, 0, 0, 0, 0, 0.0, 0.0, 0, 0]
        # The adjoint replays the forward, which rewrites its outputs with the same values (each thread its own entry).
        self.proj_adj_out = [w(self.d_xy, v2), w(self.d_conic, v3), w(self.d_rgbz, v4), w(self.d_radius), None, None, None]
        blend_common = [w(self.opac), w(self.feats, vf), w(self.bg, v3),
                        geo.N, geo.views_per_scene, geo.width, geo.height, geo.tiles_x, geo.tiles_per_view]
        self.blend_geom = [proj_out[0], proj_out[1], proj_out[2], proj_out[3]] + blend_common
        self.fwd_out = [w(self.rgb.view(-1, 3), v3), w(self.feat.view(-1, feat_width), vf), w(self.depth.view(-1)),
                        w(self.alpha.view(-1)), w(self.T.view(-1)), w(self.last.view(-1))]
        self.bwd_in = [w(self.depth.view(-1)), w(self.alpha.view(-1)), w(self.T.view(-1)), w(self.last.view(-1)),
                       w(self.g_rgb.view(-1, 3), v3), w(self.g_feat.view(-1, feat_width), vf), w(self.g_depth.view(-1)),
                       w(self.g_alpha.view(-1))]
        # fmt: on
        self.bwd_out = [self.proj_adj_out[0], self.proj_adj_out[1], self.proj_adj_out[2], w(self.d_opac), w(self.d_feat, vf)]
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
        self.graphs: dict = {}  # captured CUDA graphs of this plan's stages
        self.warm: set = set()

    # ------------------------------------------------------------------ stages (launched on the current Warp stream)
    def _launch(self, kernel, dim, inputs, outputs=()):
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=list(outputs), device=self.wdev)

    def stage_project(self):
        for a in self.zero_fwd:
            a.zero_()
        project_kernel, _ = project_kernels(self.float_type)
        self._launch(project_kernel, (self.geo.V, self.geo.N), self.proj_in, self.proj_out)

    def stage_bin(self):
        geo, VN = self.geo, self.geo.V * self.geo.N
        _, emit_kernel = project_kernels(self.float_type)
        wp.utils.array_scan(self.w_count, self.w_offsets, inclusive=False)
        # fmt: off
        self._launch(emit_kernel, VN, [self.proj_out[4], self.w_count, self.w_offsets, self.proj_out[2], geo.N, geo.near,
                                       geo.far, geo.tiles_per_view, geo.tiles_x, self.capacity], [self.w_keys, self.w_vals])
        # fmt: on
        sentinel = self.VT * TILE_KEY_SHIFT
        self._launch(pad_kernel, self.capacity, [self.w_offsets, self.w_count, VN - 1, sentinel], [self.w_keys, self.w_stats])
        wp.utils.radix_sort_pairs(self.w_keys, self.w_vals, self.capacity, 0, self.end_bit)
        self._launch(tile_ranges_kernel, self.capacity, [self.w_keys, self.capacity, self.VT], [self.w_start, self.w_end])

    def stage_blend(self):
        fwd = blend_kernels(self.float_type, self.feat_width)[0]
        n = self.geo.V * self.geo.tiles_per_view * TILE_PIXELS
        self._launch(fwd, n, [self.w_start, self.w_end, self.w_vals] + self.blend_geom, self.fwd_out)

    def stage_blend_backward(self):
        for a in self.zero_bwd:
            a.zero_()
        bwd = blend_kernels(self.float_type, self.feat_width)[1]
        n = self.geo.V * self.geo.tiles_per_view * TILE_PIXELS
        # Per-pixel atomics (docs/benchmarks.md: a block-reduced backward measured slower).
        self._launch(bwd, n, [self.w_start, self.w_vals] + self.blend_geom + self.bwd_in, self.bwd_out)

    def stage_project_backward(self):
        project_kernel, _ = project_kernels(self.float_type)
        wp.launch(
            project_kernel,
            dim=(self.geo.V, self.geo.N),
            inputs=self.proj_in,
            outputs=self.proj_out,
            adj_inputs=self.proj_adj_in,
            adj_outputs=self.proj_adj_out,
            adjoint=True,
            device=self.wdev,
        )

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
                warnings.warn(f"mgwarp.splatting: graph capture failed ({type(e).__name__}: {e}); running eagerly", stacklevel=2)
        if graph is not None:
            wp.capture_launch(graph, stream=stream)
            return
        with _stream_scope(stream):
            self._ops(which)
        self.warm.add(which)

    # ------------------------------------------------------------------ forward / backward with torch tensors
    def load(self, means, quats, scales, opac, sh, feats, bg, viewmats, Ks):
        """Copy one render's inputs in. feats [B*N, F] with F <= feat_width fills the first F channels (the padding
        stays zero); bg None means black."""
        for dst, src in (
            (self.means, means),
            (self.quats, quats),
            (self.scales, scales),
            (self.opac, opac),
            (self.sh, sh),
            (self.viewmats, viewmats),
            (self.Ks, Ks),
        ):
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
        """Upstream gradients in (g_feat [V, H, W, F], F <= feat_width); parameter gradients land in d_means ...
        d_sh."""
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


def lease(geo: Geometry, dtype: torch.dtype, device, num_sh_coeffs: int, sh_degree: int, feat_width: int) -> Lease:
    """A free plan for this geometry from the pool (a new one when all are leased); arguments as :class:`Plan`'s."""
    key = (geo, dtype, str(torch.device(device)), num_sh_coeffs, int(sh_degree), feat_width)
    pool = _plans.setdefault(key, [])
    for p in pool:
        if not p.busy:
            return Lease(p)
    cap = max((p.capacity for p in pool), default=None)
    p = Plan(geo, dtype, device, num_sh_coeffs, sh_degree, feat_width, capacity=cap, capture=len(pool) < POOL_SIZE)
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
    plan = Plan(geo, means.dtype, means.device, sh.shape[1], sh_degree, feature_width(0), capacity=1, capture=False)
    BN = means.shape[0]
    plan.load(means, quats, scales, torch.zeros(BN), sh, torch.zeros(BN, 0), None, viewmats, Ks)
    with _stream_scope(plan.current_stream()):
        plan.stage_project()
    return Projected(plan.xy, plan.conic, plan.rgbz, plan.radius, plan.rect, plan.count)
