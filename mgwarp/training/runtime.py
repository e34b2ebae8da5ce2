"""What a training process checks and fixes before it builds anything: that its kernels can run the run's losses, and the
process-wide torch settings a run's numbers depend on (CPU threads; cuDNN autotuning and TF32 on CUDA)."""

from __future__ import annotations

import torch

from mgwarp.schema import Experiment
from mgwarp.kernels import BACKEND as KERNELS


def configure_torch(exp: Experiment, device: torch.device) -> None:
    t = exp.train  # its ranges were checked when the experiment loaded (mgwarp.config.validate)
    if KERNELS != "warp" and (exp.loss.geo > 0 or exp.loss.sem > 0 or exp.loss.dyna > 0):
        raise ValueError(
            f"loss.geo/sem/dyna = {exp.loss.geo}/{exp.loss.sem}/{exp.loss.dyna}: the Gaussian losses render with "
            "Warp's splatting kernels, but the kernels run on torch here (MGWARP_KERNELS=torch or no warp-lang); "
            "set them to 0 or install warp-lang"
        )
    if t.precision in ("bf16", "tf32") and device.type != "cuda":
        raise ValueError(f"train.precision: {t.precision} needs a CUDA device, got device {device}")
    if device.type == "cpu":
        torch.set_num_threads(t.threads)  # a run's numbers depend on the thread count: fixed by the run, not inherited
    if device.type == "cuda":
        # fixed shapes every step: let cuDNN time its 3D-conv algorithms once (CUDA runs are not bitwise anyway: atomics)
        torch.backends.cudnn.benchmark = True
        # process-wide switch; "fp32" leaves matmuls in full fp32 (convolutions use cuDNN's TF32 default either way)
        torch.backends.cuda.matmul.allow_tf32 = t.precision == "tf32"


__all__ = ["configure_torch"]
