"""Action decoder: PerAct's PerceiverIO over voxel-patch tokens, language tokens and proprioception.

Tokens: the encoder volume [B, C, D^3] is cut into ``patch``^3 patches by a strided Conv3d, run as a matmul (C channels, (D/patch)^3 tokens;
unpadded, unlike the official conv, so that every voxel reaches a token and the upsampling puts each token back at its patch's centre:
docs/benchmarks.md), the
proprioception is projected to C and tiled onto every patch token (2C-d tokens; with ``language_tiling``, not in the paper, the
instruction's mean token feature projected to C is added to it), the instruction's language tokens are projected to
2C and prepended, and a learned position encoding is added. ``num_latents`` latents of ``latent_dim`` read the tokens with one
cross-attention (1 head of 64), go through ``layers`` self-attention blocks (``heads`` x 64, GEGLU feed-forward x4), and
are read back by a decoder cross-attention whose queries are the tokens. ``dropout`` acts on the attention weights of the
encoder cross-attention and the self-attentions (the official code's; none in the feed-forwards or the decoder); the
latents and the position encoding start at sigma 1, as the official ``torch.randn``.

Heads, as the official ManiGaussian/PerAct code builds them (``Conv3DUpsampleBlock``, ``final``, ``trans_decoder``; C = feature_dim,
128 in the paper): the decoder's token volume [2C, g^3] goes through a p^3 conv to C (LeakyReLU), trilinear x p upsampling to D^3
and a p^3 conv (LeakyReLU); that is concatenated with the encoder volume and mapped by a 3^3 conv 2C -> C (LeakyReLU), the final
volume (with ``language_film``, not in the paper, scaled and shifted per channel by the instruction's mean token feature), and a
linear 3^3 conv to one translation logit per voxel. All of them pad by replication, as PerAct's ``Conv3DBlock``. The
upsample-then-conv pair runs on the token grid (:func:`upsample_conv`: the same numbers, 4.6x fewer multiply-adds). Rotation/gripper/
collision logits come from an MLP (-> 256 -> 128 -> 3*bins + 2 + 2) over pooled features (channel max-pool and 3D spatial-softmax
keypoints at temperature 0.01) of the encoder volume, the decoder's token volume and the final volume. Convs and dense layers are
initialised as PerAct's blocks (Kaiming for LeakyReLU layers, Xavier for linear ones, zero biases).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

DIM_HEAD = 64
CROSS_HEADS = 1
FF_MULT = 4
SLOPE = 0.02  # PerAct's LRELU_SLOPE
TEMPERATURE = 0.01  # the official SpatialSoftmax3D's: at 1, a softmax over 10^6 voxels of O(1) features is nearly uniform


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
        c = xq if ctx is None or self.norm_kv is None else self.norm_kv(ctx)
        B, N, _ = x.shape
        q = self.to_q(xq).view(B, N, self.heads, self.dim_head).transpose(1, 2)
        k, v = self.to_kv(c).view(B, c.shape[1], 2, self.heads, self.dim_head).permute(2, 0, 3, 1, 4)
        o = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.to_out(o.transpose(1, 2).reshape(B, N, -1))


class GEGLUFeedForward(nn.Module):
    """Pre-norm GEGLU feed-forward; no dropout (the official ``FeedForward`` has none: dropout acts on attention weights)."""

    def __init__(self, dim: int, mult: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, dim * mult * 2)
        self.fc2 = nn.Linear(dim * mult, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, g = self.fc1(self.norm(x)).chunk(2, -1)
        return self.fc2(a * F.gelu(g))


def _coordinate_grid(shape, device) -> torch.Tensor:
    """[D*H*W, 3] (d, h, w) coordinates in [-1, 1] of a volume's voxels in flatten order."""
    axes = [torch.linspace(-1.0, 1.0, n, device=device) for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def spatial_softmax_3d(x: torch.Tensor, temperature: float = TEMPERATURE) -> torch.Tensor:
    """[B, C, D, H, W] -> [B, 3C] expected (d, h, w) coordinates in [-1, 1] of each channel's softmax(x / temperature) over space
    (all d's, then all h's, then all w's). One matmul of the softmax with the voxels' coordinates: a single pass over the
    (large: 2 x 128 x 100^3 at full size) probabilities forward and backward, where summing marginals takes one per axis."""
    B, C = x.shape[:2]
    with torch.autocast(x.device.type, enabled=False):  # fp32 under bf16 autocast too: a mean over 10^6 small weights
        p = torch.softmax(x.flatten(2).float() / temperature, -1)  # [B, C, N]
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


def _upsample_taps(p: int) -> tuple:
    """[p][p][3]: for output phase r (voxel p*i + r) and conv tap k (voxel p*i + r + k - p//2), the weights of tokens i-1, i, i+1
    in PyTorch's trilinear x p upsampling (align_corners=False) of the replicate-extended token grid. Plain Python numbers (2 p^2
    of them, rebuilt per call): a constant under torch.compile."""
    P = p // 2
    taps = []
    for r in range(p):
        row = []
        for k in range(p):
            s = (r + k - P + 0.5) / p - 0.5  # source coordinate relative to token i, in (-1, 1) for odd p
            i0 = math.floor(s)
            w = [0.0, 0.0, 0.0]
            w[i0 + 1] += 1.0 - (s - i0)
            w[i0 + 2] += s - i0
            row.append(tuple(w))
        taps.append(tuple(row))
    return tuple(taps)


def upsample_conv(x: torch.Tensor, conv: nn.Conv3d) -> torch.Tensor:
    """``conv`` (p^3 kernel, replicate padding p//2) applied to ``F.interpolate(x, scale_factor=p, mode="trilinear")``, computed
    on the token grid: x [B, C_in, g, g, g] -> [B, C_out, gp, gp, gp].

    Each output voxel p*i + r reads, through the interpolation, only tokens i-1..i+1 of the replicate-padded grid, with weights
    that depend on its phase r alone; so the pair is one 3^3 conv from C_in to p^3 * C_out channels on the token grid (the
    conv's weight folded with the interpolation taps), then a pixel shuffle. At the paper's size (128 -> 128, 20^3 -> 100^3)
    that is 0.44 instead of 2.05 T multiply-adds per sample; replication padding at D^3 equals replication at the token grid,
    so the borders match too."""
    B, _, g = x.shape[:3]
    p = conv.kernel_size[0]
    cout = conv.out_channels
    dt = torch.promote_types(conv.weight.dtype, torch.float32)
    A = torch.tensor(_upsample_taps(p), dtype=dt, device=x.device)
    with torch.autocast(x.device.type, enabled=False):  # fold in (at least) fp32; the conv below runs at the autocast precision
        w = torch.einsum("oiabc,rad,sbe,tcf->rstoidef", conv.weight.to(dt), A, A, A).reshape(
            p**3 * cout, conv.in_channels, 3, 3, 3
        )
    bias = conv.bias.repeat(p**3) if conv.bias is not None else None
    y = F.conv3d(F.pad(x, (1,) * 6, mode="replicate"), w.to(conv.weight.dtype), bias)  # [B, (r1 r2 r3 C_out), g, g, g]
    return y.view(B, p, p, p, cout, g, g, g).permute(0, 4, 5, 1, 6, 2, 7, 3).reshape(B, cout, g * p, g * p, g * p)


class UpsampleConv(nn.Module):
    """PerAct's ``Conv3DUpsampleBlock``: p^3 conv + LeakyReLU on the token grid, trilinear x p, p^3 conv + LeakyReLU."""

    def __init__(self, cin: int, cout: int, p: int):
        super().__init__()
        self.conv0 = nn.Conv3d(cin, cout, p, padding=p // 2, padding_mode="replicate")
        self.conv1 = nn.Conv3d(cout, cout, p, padding=p // 2, padding_mode="replicate")  # run by upsample_conv

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(upsample_conv(F.leaky_relu(self.conv0(x), SLOPE), self.conv1), SLOPE, inplace=True)


def _init_like_peract(layer: nn.Module, activation: bool) -> None:
    """PerAct's Conv3DBlock/DenseBlock initialisation: Kaiming-uniform for LeakyReLU layers, Xavier-uniform for linear ones."""
    if activation:
        nn.init.kaiming_uniform_(layer.weight, a=SLOPE, nonlinearity="leaky_relu")
    else:
        nn.init.xavier_uniform_(layer.weight)
    nn.init.zeros_(layer.bias)


# PyTorch's CUDA convolutions index their tensors with 32 bits: a conv whose (replicate-padded) input holds more than
# 2^31 - 1 elements stops in its backward ("output gradient tensor must fit into 32-bit index math"). At 100^3 the final
# conv's 2C = 256 input channels pass that at batch 8 (8 x 256 x 102^3); such a conv runs on slices of the batch.
MAX_CONV_ELEMENTS = 2**31 - 1


def conv_in_slices(
    conv: nn.Conv3d,
    x: torch.Tensor,
    limit: int | None = None,
    weight: torch.Tensor | None = None,
    bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """``conv(x)``, on slices of the batch whose padded input stays within ``limit`` (default MAX_CONV_ELEMENTS) elements
    each; the same numbers as one call (the batch's samples are independent). ``weight``/``bias``: run conv's geometry
    (kernel, padding and its mode) with these instead of its own (several heads over one volume as one conv)."""
    limit = MAX_CONV_ELEMENTS if limit is None else limit
    per_sample = x.shape[1] * math.prod(d + 2 * p for d, p in zip(x.shape[2:], conv.padding))
    n = max(1, limit // per_sample)
    run = conv if weight is None else (lambda t: conv._conv_forward(t, weight, bias))  # the module itself: its hooks fire
    if n >= x.shape[0]:
        return run(x)
    return torch.cat([run(part) for part in x.split(n)], 0)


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
        translation_offset: bool = False,
        language_tiling: bool = False,
        language_film: bool = False,
    ):
        super().__init__()
        if voxel_size % patch_size or patch_size % 2 == 0:
            # odd: the decoder's p^3 convs keep their size with padding p // 2, as in the official code
            raise ValueError(f"model.patch_size: expected an odd divisor of model.voxel_size={voxel_size}, got {patch_size}")
        for key, v in [("model.num_latents", num_latents), ("model.latent_dim", latent_dim), ("model.attention_heads", heads)]:
            if v < 1:
                raise ValueError(f"{key}: expected >= 1, got {v}")
        if layers < 0:
            raise ValueError(f"model.self_attention_layers: expected >= 0, got {layers}")
        C = feature_dim
        tok = 2 * C
        self.voxel_size, self.patch, self.grid = voxel_size, patch_size, voxel_size // patch_size
        self.language_tokens, self.language_dim, self.rotation_bins = language_tokens, language_dim, rotation_bins
        # the conv module holds the weights (and checkpoint names); forward runs it as a matmul (patchify_tokens)
        self.patchify = nn.Sequential(nn.Conv3d(C, C, patch_size, patch_size), nn.LeakyReLU(SLOPE, inplace=True))
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, C), nn.LeakyReLU(SLOPE, inplace=True))
        self.lang = nn.Linear(language_dim, tok)
        # model.language_tiling: the instruction's mean token feature -> C, added to the tiled proprioception
        self.lang_tile = nn.Linear(language_dim, C) if language_tiling else None
        # model.language_film: the instruction's mean token feature -> a scale and a shift per channel of the final volume;
        # zero-initialised (scale 1, shift 0: PerAct's heads at the start)
        self.lang_film = nn.Linear(language_dim, 2 * C) if language_film else None
        if self.lang_film is not None:
            nn.init.zeros_(self.lang_film.weight)
            nn.init.zeros_(self.lang_film.bias)
        # sigma 1, as the official code's torch.randn (docs/fidelity.md)
        self.pos = nn.Parameter(torch.randn(1, language_tokens + self.grid**3, tok))
        self.latents = nn.Parameter(torch.randn(num_latents, latent_dim))
        # dropout on the attention weights of the encoder cross-attention and the self-attentions, none in the
        # feed-forwards or the decoder: the official input_dropout / attn_dropout / decoder_dropout 0.1, 0.1, 0
        self.cross_attn = Attention(latent_dim, tok, CROSS_HEADS, DIM_HEAD, dropout)
        self.cross_ff = GEGLUFeedForward(latent_dim, FF_MULT)
        self.self_attn = nn.ModuleList(
            [
                nn.ModuleList([Attention(latent_dim, None, heads, DIM_HEAD, dropout), GEGLUFeedForward(latent_dim, FF_MULT)])
                for _ in range(layers)
            ]
        )
        self.decoder_attn = Attention(tok, latent_dim, CROSS_HEADS, DIM_HEAD, 0.0)
        self.up0 = UpsampleConv(tok, C, patch_size)
        self.final = nn.Conv3d(2 * C, C, 3, padding=1, padding_mode="replicate")
        self.trans_decoder = nn.Conv3d(C, 1, 3, padding=1, padding_mode="replicate")
        # model.translation_offset: where in each voxel the target lies (3 channels, linear: a tanh saturated and stopped
        # learning; decoding clamps to +-half a voxel); zero-initialised, so an untrained head decodes voxel centres as PerAct
        self.offset_decoder = nn.Conv3d(C, 3, 3, padding=1, padding_mode="replicate") if translation_offset else None
        if self.offset_decoder is not None:
            nn.init.zeros_(self.offset_decoder.weight)
            nn.init.zeros_(self.offset_decoder.bias)
        pooled = 4 * C + 4 * tok + 4 * C
        self.rot_mlp = nn.Sequential(
            nn.Linear(pooled, 256),
            nn.LeakyReLU(SLOPE, inplace=True),
            nn.Linear(256, 128),
            nn.LeakyReLU(SLOPE, inplace=True),
            nn.Linear(128, 3 * rotation_bins + 4),
        )
        for layer in (
            self.patchify[0],
            self.proprio[0],
            self.up0.conv0,
            self.up0.conv1,
            self.final,
            self.rot_mlp[0],
            self.rot_mlp[2],
        ):
            _init_like_peract(layer, activation=True)
        for layer in (self.trans_decoder, self.rot_mlp[4]):
            _init_like_peract(layer, activation=False)

    def forward(self, volume: torch.Tensor, proprio: torch.Tensor, lang: torch.Tensor) -> dict[str, torch.Tensor]:
        """volume [B, C, D^3 grid], proprio [B, 4], lang [B, L, language_dim] -> logits trans [B, D^3], rot [B, 3, bins], grip [B, 2], collide [B, 2]."""
        B = volume.shape[0]
        if lang.shape[1:] != (self.language_tokens, self.language_dim):
            raise ValueError(f"lang: expected [B, {self.language_tokens}, {self.language_dim}], got {list(lang.shape)}")
        g = self.grid
        p = self.patchify[1](patchify_tokens(volume, self.patchify[0]))  # [B, g^3, C]
        sentence = lang.mean(1) if self.lang_tile is not None or self.lang_film is not None else None  # [B, language_dim]
        pr = self.proprio(proprio)
        if self.lang_tile is not None:
            pr = pr + self.lang_tile(sentence)
        pr = pr[:, None, :].expand(-1, p.shape[1], -1)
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
        final = F.leaky_relu(
            conv_in_slices(self.final, torch.cat([volume, self.up0(out_vol)], 1)), SLOPE, inplace=True
        )  # [B, C, D^3 grid]
        if self.lang_film is not None:
            scale, shift = self.lang_film(sentence).to(final.dtype)[:, :, None, None, None].chunk(2, 1)
            final = final * (1 + scale) + shift
        heads = [self.trans_decoder] + ([self.offset_decoder] if self.offset_decoder is not None else [])
        # the translation logit and the offsets read the same volume: one conv of 1 + 3 outputs, not two passes over it
        y = conv_in_slices(
            self.trans_decoder, final, weight=torch.cat([h.weight for h in heads]), bias=torch.cat([h.bias for h in heads])
        )
        rg = self.rot_mlp(torch.cat([pool_features(volume), pool_features(out_vol), pool_features(final)], -1))
        nb = self.rotation_bins
        out = {
            "trans": y[:, 0].flatten(1),
            "rot": rg[:, : 3 * nb].view(B, 3, nb),
            "grip": rg[:, 3 * nb : 3 * nb + 2],
            "collide": rg[:, 3 * nb + 2 :],
        }
        if self.offset_decoder is not None:
            out["trans_offset"] = y[:, 1:].flatten(2).float()  # [B, 3, D^3]; decoding clamps to +-0.5
        return out


__all__ = [
    "Attention",
    "conv_in_slices",
    "CROSS_HEADS",
    "DIM_HEAD",
    "FF_MULT",
    "GEGLUFeedForward",
    "MAX_CONV_ELEMENTS",
    "patchify_tokens",
    "PerceiverIOPolicy",
    "pool_features",
    "SLOPE",
    "spatial_softmax_3d",
    "TEMPERATURE",
    "upsample_conv",
    "UpsampleConv",
]
