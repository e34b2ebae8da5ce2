"""The translation decoder's upsample-then-conv pair (PerAct's Conv3DUpsampleBlock second half): trilinear x p upsampling of the
token grid followed by a p^3 conv, as torch writes it (``F.interpolate`` + ``nn.Conv3d``, replicate padding) against
:func:`mgwarp.models.perceiver.upsample_conv` (the conv folded onto the token grid). Forward + backward, milliseconds per call.

    python bench/heads.py [--device cpu|cuda] [--channels 128] [--grid 20] [--patch 5] [--batch 2] [--precision fp32|bf16]
                          [--repeats 5]

Both paths get the same input and weights; the max difference of their outputs is printed beside the times.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch
import torch.nn.functional as F

from mgwarp.models.perceiver import upsample_conv


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--channels", type=int, default=128)
    ap.add_argument("--grid", type=int, default=20)
    ap.add_argument("--patch", type=int, default=5)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    dev = torch.device(a.device)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True
    C, g, p = a.channels, a.grid, a.patch
    torch.manual_seed(0)
    conv = torch.nn.Conv3d(C, C, p, padding=p // 2, padding_mode="replicate").to(dev)
    x = torch.randn(a.batch, C, g, g, g, device=dev, requires_grad=True)
    amp = torch.autocast(dev.type, dtype=torch.bfloat16) if a.precision == "bf16" else contextlib.nullcontext()

    def direct():
        return conv(F.interpolate(x, scale_factor=p, mode="trilinear", align_corners=False))

    def folded():
        return upsample_conv(x, conv)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    with amp, torch.no_grad():
        diff = float((direct().float() - folded().float()).abs().max())
    macs = {"direct": C * C * p**3 * (g * p) ** 3 * a.batch, "folded": p**3 * C * C * 27 * g**3 * a.batch}
    print(
        f"bench/heads.py  device={dev} ({torch.cuda.get_device_name(dev) if dev.type == 'cuda' else f'{torch.get_num_threads()} threads'})"
        f"  {C}->{C} ch, {g}^3 -> {g * p}^3, batch {a.batch}, {a.precision}"
    )
    for name, fn in (("direct", direct), ("folded", folded)):
        for i in range(a.repeats + 1):  # the first call: cuDNN autotuning / allocator warm-up, not timed
            if i == 1:
                sync()
                t0 = time.perf_counter()
            with amp:
                y = fn()
            y.float().square().mean().backward()
        sync()
        ms = 1e3 * (time.perf_counter() - t0) / a.repeats
        print(f"{name:<8}{ms:>10.1f} ms fwd+bwd   {macs[name] / 1e9:>8.1f} GMAC forward")
    print(f"max |direct - folded| = {diff:.2e}")


if __name__ == "__main__":
    main()
