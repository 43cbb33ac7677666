"""Where a training process runs: its device, its rank in a ``torchrun`` launch, and agreeing with
the other processes (mean of logged values, max of the spent time budget)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when available, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``; ValueError for
    an unknown name or a CUDA device that is not there."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"unknown device {name!r} (use auto, cpu, cuda or cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("run.device is cuda but no CUDA device is available")
    return device


@dataclass(frozen=True)
class DistEnv:
    """This process: rank among ``world`` processes and the device it trains on."""

    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes checkpoints and logs."""
        return self.rank == 0


def setup_distributed(device_name: str = "auto") -> DistEnv:
    """This process's place in a ``torchrun`` launch (WORLD_SIZE, RANK, LOCAL_RANK; one process when
    unset), with the process group started when there are several: gloo on the CPU, NCCL on GPUs,
    one GPU per process by LOCAL_RANK."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = resolve_device(device_name)
    if world > 1:
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return DistEnv(rank, world, device)


def wrap_ddp(module: nn.Module, env: DistEnv) -> nn.Module:
    """``module`` inside DistributedDataParallel when there are several processes, else itself."""
    if env.world == 1:
        return module
    return DistributedDataParallel(module, device_ids=[env.device.index] if env.device.type == "cuda" else None)


def mean_over_processes(values: dict[str, float], env: DistEnv) -> dict[str, float]:
    """Each value averaged over the processes (every process must pass the same keys)."""
    if env.world == 1:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(t)
    return {k: float(v) / env.world for k, v in zip(keys, t.tolist(), strict=True)}


def max_over_processes(value: float, env: DistEnv) -> float:
    """The largest ``value`` over the processes, so that all of them decide alike (stop, change the
    learning rate) at the same step."""
    if env.world == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return float(t.item())
