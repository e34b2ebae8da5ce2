"""The rasterizer's numbers: one definition for the Warp kernels (``_raster_device``, ``_raster_project``,
``_raster_blend``), the host plan (``rasterize``), the torch twins (``_torch_ref``) and the contract that
:func:`mgwarp.splatting.rasterize`'s docstring states (tests/test_raster_pieces.py checks that it states these values).

Imports neither Warp nor torch, so the torch references and the viewer read it where Warp is missing.

The contract, in these names: a splat's alpha at a pixel is min(ALPHA_MAX, o G), skipped below ALPHA_MIN; blending
stops before a splat that would take the transmittance below T_MIN; depth = sum(w z) / max(alpha, DEPTH_EPS). The 2D
covariance gets COV_BLUR on its diagonal, its Jacobian is taken at x/z, y/z clamped to the frustum widened by
CLAMP_MARGIN, its box half-size is SIGMA_EXTENT sqrt(largest eigenvalue). Colour is 3DGS's SH (SH_C0..SH_C3) plus
SH_COLOUR_OFFSET, clamped at 0. Tiles are TILE x TILE pixels.
"""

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

SH_DEGREE_MAX = 3  # the kernels evaluate SH bands 0..3
SH_COLOUR_OFFSET = 0.5  # 3DGS: colour = SH(dir) + 0.5, clamped at 0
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


def sh_coeff_count(sh_degree: int) -> int:
    """SH coefficients per colour channel that degree ``sh_degree`` reads: (sh_degree + 1)^2."""
    return (sh_degree + 1) ** 2


def sh_degree_of(num_sh_coeffs: int) -> int:
    """The degree whose full set is ``num_sh_coeffs`` coefficients (1, 4, 9, 16 -> 0..3; other counts round)."""
    return int(round(num_sh_coeffs**0.5)) - 1


#: Coefficient counts with a degree of their own: the counts from which a degree can be inferred.
SH_COEFF_COUNTS = tuple(sh_coeff_count(d) for d in range(SH_DEGREE_MAX + 1))
