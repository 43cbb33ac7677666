"""Checkpoints that carry everything needed to run them: weights, architecture, resolution, depth range.

A checkpoint is one ``torch.save`` file written atomically (temporary file, fsync, rename), so a
crash leaves the previous one intact. ``spec`` describes the network (see :func:`model_spec`);
``config`` is the full training config; ``state`` holds what resuming needs (optimizer, scheduler,
step, best loss).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch
from torch import nn

from geoservice.errors import DataError
from geoservice.fileio import atomic_write_bytes
from learn.config import TrainConfig
from learn.networks.depth_net import build_depth_net

FORMAT = "lidartouch-checkpoint/1"


def model_spec(cfg: TrainConfig) -> dict:
    """What inference needs to rebuild and feed the depth network of ``cfg``."""
    return {
        "arch": cfg.model.arch,
        "num_layers": cfg.model.num_layers,
        "min_depth": cfg.model.min_depth,
        "max_depth": cfg.model.max_depth,
        "height": cfg.data.height,
        "width": cfg.data.width,
        "beams": cfg.data.beams,
        "needs_lidar": cfg.model.arch == "monodepth2l",
        # The PnP scale trick trains on translations / 10, so the network's depth is / 10 too.
        "depth_scale": 1.0 / cfg.pose.translation_scale,
    }


def build_from_spec(spec: dict) -> nn.Module:
    return build_depth_net(spec["arch"], spec["num_layers"], spec["min_depth"], spec["max_depth"])


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` (with the format tag added) atomically to ``path``."""
    buf = io.BytesIO()
    torch.save({"format": FORMAT, **payload}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The payload of a checkpoint; DataError naming the file when it is missing or not a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "checkpoint file not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # torch raises many types for a damaged file; all mean the same to a user
        raise DataError(path, f"not a readable checkpoint ({exc.__class__.__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DataError(path, f"not a lidartouch checkpoint (expected format {FORMAT})")
    for key in ("spec", "model", "config"):
        if key not in payload:
            raise DataError(path, f"checkpoint lacks {key!r}")
    return payload
