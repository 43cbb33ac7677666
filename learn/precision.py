"""Which floating-point precision a device computes the networks in, when a run asks for mixed
precision: ``auto`` is bf16 autocast where the hardware runs it natively, fp32 elsewhere.

On a CPU with AVX-512 bf16 or AMX, channels-last + bf16 autocast runs the conv networks 2-4x faster
than fp32 (bench/train_speed.py; docs/benchmarks.md); without those instructions bf16 is emulated
and slower, so ``auto`` keeps fp32 there. Autocast leaves the losses, the optimiser state and the
weights in fp32, and the depth decoder computes in fp32 under it (see
:class:`learn.networks.depth_decoder.DepthDecoder`). ``auto`` is the trainer's default
(``RunConfig.precision``); ``fp32`` switches it off.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:   # annotations only: inference does not import the training config (pydantic)
    from learn.config import Precision


# /proc/cpuinfo flags of the instructions that compute bf16 natively.
BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")


@cache
def cpu_has_bf16() -> bool:
    """Whether this CPU has native bf16 arithmetic (read from /proc/cpuinfo; False where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    return any(f in flags for f in BF16_CPU_FLAGS)


def autocast_dtype(precision: Precision, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of ``precision`` on ``device`` (None: plain fp32).

    auto: bf16 on a CPU with native bf16 and on a CUDA device that supports it, else fp32 (fp16 is
    never chosen automatically: it needs loss scaling). ValueError for fp16 on a CPU.
    """
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision == "fp16":
        if device.type != "cuda":
            raise ValueError("run.precision fp16 needs a CUDA device (use bf16 or fp32 on a CPU)")
        return torch.float16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    return torch.bfloat16 if device.type == "cpu" and cpu_has_bf16() else None


def autocast(device: torch.device, dtype: torch.dtype | None) -> AbstractContextManager:
    """``torch.autocast`` to ``dtype`` on ``device``'s type; a no-op context for None (fp32)."""
    return torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None)


def precision_name(dtype: torch.dtype | None) -> str:
    """"fp32" for None, else the dtype's short name ("bfloat16", "float16")."""
    return "fp32" if dtype is None else str(dtype).removeprefix("torch.")
