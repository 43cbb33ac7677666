"""Building a network whose weights come from a file, without initialising them first."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn
from torch.overrides import TorchFunctionMode

# The random fills of torch.nn.init (and the tensor methods they end in): what a module's constructor
# spends its time on, and what loading a state dict overwrites.
_RANDOM_FILLS: frozenset[Callable] = frozenset({
    nn.init.uniform_, nn.init.normal_, nn.init.trunc_normal_, nn.init.kaiming_uniform_, nn.init.kaiming_normal_,
    nn.init.xavier_uniform_, nn.init.xavier_normal_, nn.init.orthogonal_, torch.Tensor.uniform_,
    torch.Tensor.normal_,
})


class _SkipRandomFills(TorchFunctionMode):
    def __torch_function__(self, func: Callable, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        if func in _RANDOM_FILLS:
            return args[0] if args else kwargs["tensor"]   # left as allocated
        return func(*args, **kwargs)


def build_with_weights(build: Callable[[], nn.Module], weights: dict[str, torch.Tensor]) -> nn.Module:
    """``build()`` holding ``weights`` (a state dict; RuntimeError when it lacks a parameter or buffer of
    the module, or has one more), with the random initialisation that the weights replace skipped:
    9/10 of the construction of a Monodepth2-L (0.3 s of ``predict``'s start-up on 2 cores). Strict
    loading is what makes the skip safe: every tensor the fills would have touched is then loaded."""
    with torch.no_grad(), _SkipRandomFills():
        model = build()
    # assign: the module takes the loaded tensors themselves instead of a copy into the parameters it
    # allocated (0.04 s of predict's start-up for the recipe's 110 MB); they are only read, never written.
    model.load_state_dict(weights, strict=True, assign=True)
    return model
