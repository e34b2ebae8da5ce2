"""Action decoder: PerAct's PerceiverIO over voxel-patch tokens, language tokens and proprioception.

Tokens: the encoder volume [B, C, D^3] is cut into ``patch``^3 patches by a strided Conv3d, run as a matmul (C channels, (D/patch)^3 tokens), the
proprioception is projected to C and tiled onto every patch token (2C-d tokens), the instruction's language tokens are projected to
2C and prepended, and a learned position encoding is added. ``num_latents`` latents of ``latent_dim`` read the tokens with one
cross-attention (1 head of 64), go through ``layers`` self-attention blocks (``heads`` x 64, GEGLU feed-forward x4, dropout), and
are read back by a decoder cross-attention whose queries are the tokens.

Heads: the patch tokens, reshaped to a (D/patch)^3 volume, are upsampled to D^3 (a learned transposed conv of stride ``patch``, run as a matmul),
concatenated with the encoder volume and mapped by a 3^3 conv to one translation logit per voxel. Rotation/gripper/collision logits
come from an MLP (-> 256 -> 128 -> 3*bins + 2 + 2) over pooled features (channel max-pool and 3D spatial-softmax keypoints) of the
encoder volume, the decoder's token volume and the final volume.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

DIM_HEAD = 64
CROSS_HEADS = 1
FF_MULT = 4


class Attention(nn.Module):
    def __init__(self, q_dim: int, kv_dim: int | None, heads: int, dim_head: int, dropout: float):
        """Cross-attention of q_dim queries over kv_dim context; ``kv_dim=None`` makes it self-attention."""
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dim_head, self.dropout = heads, dim_head, dropout
        self.norm_q = nn.LayerNorm(q_dim)
        self.norm_kv = nn.LayerNorm(kv_dim) if kv_dim is not None else None
        self.to_q = nn.Linear(q_dim, inner, bias=False)
        self.to_kv = nn.Linear(kv_dim if kv_dim is not None else q_dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, q_dim)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        """Pre-norm attention of x over ctx (self-attention when ctx is None); returns the update (no residual)."""
        xq = self.norm_q(x)
        c = xq if ctx is None else self.norm_kv(ctx)
        B, N, _ = x.shape
        q = self.to_q(xq).view(B, N, self.heads, self.dim_head).transpose(1, 2)
        k, v = self.to_kv(c).view(B, c.shape[1], 2, self.heads, self.dim_head).permute(2, 0, 3, 1, 4)
        o = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.to_out(o.transpose(1, 2).reshape(B, N, -1))


class GEGLUFeedForward(nn.Module):
    def __init__(self, dim: int, mult: int, dropout: float):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, dim * mult * 2)
        self.fc2 = nn.Linear(dim * mult, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, g = self.fc1(self.norm(x)).chunk(2, -1)
        return self.drop(self.fc2(a * F.gelu(g)))


def _coordinate_grid(shape, device) -> torch.Tensor:
    """[D*H*W, 3] (d, h, w) coordinates in [-1, 1] of a volume's voxels in flatten order."""
    axes = [torch.linspace(-1.0, 1.0, n, device=device) for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def spatial_softmax_3d(x: torch.Tensor) -> torch.Tensor:
    """[B, C, D, H, W] -> [B, 3C] expected (d, h, w) coordinates in [-1, 1] of each channel's softmax over space
    (all d's, then all h's, then all w's). One matmul of the softmax with the voxels' coordinates: a single pass over the
    (large: 2 x 128 x 100^3 at full size) probabilities forward and backward, where summing marginals takes one per axis."""
    B, C = x.shape[:2]
    with torch.autocast(x.device.type, enabled=False):  # fp32 under bf16 autocast too: a mean over 10^6 small weights
        p = torch.softmax(x.flatten(2).float(), -1)  # [B, C, N]
        e = p @ _coordinate_grid(x.shape[2:], x.device)  # [B, C, 3]
    return e.transpose(1, 2).reshape(B, 3 * C).to(x.dtype)


def patchify_tokens(x: torch.Tensor, conv: nn.Conv3d) -> torch.Tensor:
    """``conv`` (kernel = stride = p, no padding) applied to x [B, C, D, D, D] as one matmul: -> tokens [B, (D/p)^3, C_out] in
    the conv's output flatten order. Non-overlapping patches make the conv a linear map per patch, so one GEMM replaces cuDNN's
    strided 3D conv and its weight gradient (the step rates in docs/benchmarks.md include it; the two forms were not timed apart)."""
    B, C, D = x.shape[:3]
    p = conv.kernel_size[0]
    g = D // p
    cols = x.reshape(B, C, g, p, g, p, g, p).permute(0, 2, 4, 6, 1, 3, 5, 7).reshape(B, g**3, C * p**3)
    return F.linear(cols, conv.weight.reshape(conv.out_channels, -1), conv.bias)


def unpatchify_volume(tokens: torch.Tensor, deconv: nn.ConvTranspose3d, grid: int) -> torch.Tensor:
    """``deconv`` (kernel = stride = p, no padding) applied to the token volume [B, g^3, C_in] as one matmul: -> [B, C_out, gp, gp, gp].
    Each token writes its own p^3 block, so the transposed conv is a per-token linear map (see :func:`patchify_tokens`)."""
    B = tokens.shape[0]
    p = deconv.kernel_size[0]
    cout = deconv.out_channels
    blocks = tokens @ deconv.weight.reshape(deconv.in_channels, cout * p**3)  # [B, g^3, C_out p^3]
    vol = blocks.reshape(B, grid, grid, grid, cout, p, p, p).permute(0, 4, 1, 5, 2, 6, 3, 7).reshape(B, cout, grid * p, grid * p, grid * p)
    return vol + deconv.bias.view(1, cout, 1, 1, 1) if deconv.bias is not None else vol


def pool_features(x: torch.Tensor) -> torch.Tensor:
    """Channel max-pool + spatial-softmax keypoints: [B, C, ...] -> [B, 4C]."""
    return torch.cat([x.flatten(2).amax(-1), spatial_softmax_3d(x)], -1)


class PerceiverIOPolicy(nn.Module):
    def __init__(
        self,
        voxel_size: int,
        feature_dim: int,
        language_dim: int,
        language_tokens: int,
        patch_size: int,
        num_latents: int,
        latent_dim: int,
        layers: int,
        heads: int,
        dropout: float,
        rotation_bins: int,
        proprio_dim: int = 4,
    ):
        super().__init__()
        if voxel_size % patch_size:
            raise ValueError(f"model.patch_size: expected a divisor of model.voxel_size={voxel_size}, got {patch_size}")
        for key, v in [("model.num_latents", num_latents), ("model.latent_dim", latent_dim), ("model.attention_heads", heads)]:
            if v < 1:
                raise ValueError(f"{key}: expected >= 1, got {v}")
        if layers < 0:
            raise ValueError(f"model.self_attention_layers: expected >= 0, got {layers}")
        C = feature_dim
        tok = 2 * C
        self.voxel_size, self.patch, self.grid = voxel_size, patch_size, voxel_size // patch_size
        self.language_tokens, self.language_dim, self.rotation_bins = language_tokens, language_dim, rotation_bins
        # conv modules hold the weights (and checkpoint names); forward runs them as matmuls (patchify_tokens, unpatchify_volume)
        self.patchify = nn.Sequential(nn.Conv3d(C, C, patch_size, patch_size), nn.LeakyReLU(0.02, inplace=True))
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, C), nn.LeakyReLU(0.02, inplace=True))
        self.lang = nn.Linear(language_dim, tok)
        self.pos = nn.Parameter(torch.randn(1, language_tokens + self.grid**3, tok) * 0.02)
        self.latents = nn.Parameter(torch.randn(num_latents, latent_dim) * 0.02)
        self.cross_attn = Attention(latent_dim, tok, CROSS_HEADS, DIM_HEAD, 0.0)
        self.cross_ff = GEGLUFeedForward(latent_dim, FF_MULT, dropout)
        self.self_attn = nn.ModuleList(
            [nn.ModuleList([Attention(latent_dim, None, heads, DIM_HEAD, dropout), GEGLUFeedForward(latent_dim, FF_MULT, dropout)]) for _ in range(layers)]
        )
        self.decoder_attn = Attention(tok, latent_dim, CROSS_HEADS, DIM_HEAD, 0.0)
        self.up = nn.Sequential(nn.ConvTranspose3d(tok, C, patch_size, patch_size), nn.LeakyReLU(0.02, inplace=True))
        self.trans_head = nn.Conv3d(2 * C, 1, 3, padding=1)
        self.final = nn.Sequential(nn.Conv3d(2 * C, C, 1), nn.LeakyReLU(0.02, inplace=True))
        pooled = 4 * C + 4 * tok + 4 * C
        self.rot_mlp = nn.Sequential(
            nn.Linear(pooled, 256), nn.LeakyReLU(0.02, inplace=True), nn.Linear(256, 128), nn.LeakyReLU(0.02, inplace=True), nn.Linear(128, 3 * rotation_bins + 4)
        )

    def forward(self, volume: torch.Tensor, proprio: torch.Tensor, lang: torch.Tensor) -> dict[str, torch.Tensor]:
        """volume [B, C, D^3 grid], proprio [B, 4], lang [B, L, language_dim] -> logits trans [B, D^3], rot [B, 3, bins], grip [B, 2], collide [B, 2]."""
        B = volume.shape[0]
        if lang.shape[1:] != (self.language_tokens, self.language_dim):
            raise ValueError(f"lang: expected [B, {self.language_tokens}, {self.language_dim}], got {list(lang.shape)}")
        g = self.grid
        p = self.patchify[1](patchify_tokens(volume, self.patchify[0]))  # [B, g^3, C]
        pr = self.proprio(proprio)[:, None, :].expand(-1, p.shape[1], -1)
        vox_tok = torch.cat([p, pr], -1)  # [B, g^3, 2C]
        tokens = torch.cat([self.lang(lang), vox_tok], 1) + self.pos
        x = self.latents[None].expand(B, -1, -1)
        x = x + self.cross_attn(x, tokens)
        x = x + self.cross_ff(x)
        for attn, ff in self.self_attn:
            x = x + attn(x)
            x = x + ff(x)
        out = self.decoder_attn(tokens, x)[:, self.language_tokens :]  # [B, g^3, 2C]
        out_vol = out.transpose(1, 2).reshape(B, -1, g, g, g)
        u = torch.cat([self.up[1](unpatchify_volume(out, self.up[0], g)), volume], 1)
        trans = self.trans_head(u).flatten(1)
        final = self.final(u)
        rg = self.rot_mlp(torch.cat([pool_features(volume), pool_features(out_vol), pool_features(final)], -1))
        nb = self.rotation_bins
        return {"trans": trans, "rot": rg[:, : 3 * nb].view(B, 3, nb), "grip": rg[:, 3 * nb : 3 * nb + 2], "collide": rg[:, 3 * nb + 2 :]}
