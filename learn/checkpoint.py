"""Checkpoints that carry everything needed to run them: weights, architecture, resolution, depth range.

A checkpoint is one ``torch.save`` file written atomically (temporary file, fsync, rename), so a
crash leaves the previous one intact. It holds a :class:`Checkpoint`: the :class:`ModelSpec` of the
network, the full training config, the weights, and what resuming needs (:class:`TrainState`). On
disk it is a plain dict (``format``, ``spec``, ``config``, ``model``, ``pose_net``, ``state``), so
other tools can read it without this module.
"""

from __future__ import annotations

import io
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from geoservice.errors import DataError
from geoservice.fileio import atomic_write_bytes
from learn.networks.depth_net import build_depth_net, network_class, resolve_layers

if TYPE_CHECKING:   # annotations only: inference does not import the training config (pydantic)
    from learn.config import TrainConfig

FORMAT = "lidartouch-checkpoint/1"


@dataclass(frozen=True)
class ModelSpec:
    """What inference needs to rebuild and feed a depth network.

    arch, num_layers: the network and the ResNet depth of its body (None: it has none); min_depth,
    max_depth: its depth range, metres; height, width: the resolution it was trained at, px; beams: the
    LiDAR beams it was trained with; depth_scale: the factor its depth is multiplied by at inference
    (10 for the PnP scale trick, else 1); prior,
    prior_bound: the classical completion it is fed and how far it may correct it
    (:mod:`learn.networks.prior`; "none": no prior); input_accumulate: the frames before t whose
    filtered beams its LiDAR input holds beside frame t's (0: frame t's own only;
    :mod:`learn.evaluation.accumulated_input`).
    """

    arch: str
    num_layers: int | None
    min_depth: float
    max_depth: float
    height: int
    width: int
    beams: int
    depth_scale: float = 1.0
    prior: str = "none"
    prior_bound: float = 0.0
    input_accumulate: int = 0

    @property
    def needs_lidar(self) -> bool:
        return network_class(self.arch).takes_lidar

    @property
    def needs_intrinsics(self) -> bool:
        """Whether the network reads the camera intrinsics (it back-projects its LiDAR: ACMNet)."""
        return network_class(self.arch).takes_intrinsics

    @property
    def needs_prior(self) -> bool:
        """Whether the network takes the classical completion of its LiDAR as a second channel."""
        return self.prior != "none"

    @classmethod
    def of(cls, cfg: TrainConfig) -> ModelSpec:
        # The PnP scale trick trains on translations / 10, so the network's depth is / 10 too.
        return cls(arch=cfg.model.arch, num_layers=resolve_layers(cfg.model.arch, cfg.model.num_layers),
                   min_depth=cfg.model.min_depth, max_depth=cfg.model.max_depth, height=cfg.data.height,
                   width=cfg.data.width, beams=cfg.data.beams,
                   depth_scale=1.0 / cfg.pose.translation_scale, prior=cfg.model.prior,
                   prior_bound=cfg.model.prior_bound if cfg.model.prior != "none" else 0.0,
                   input_accumulate=cfg.data.input_accumulate or 0)

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "needs_lidar": self.needs_lidar, "needs_intrinsics": self.needs_intrinsics}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelSpec:
        arch = str(d["arch"])
        # Files of a network without a ResNet body (ACMNet) once carried a num_layers it never read.
        layers = d.get("num_layers") if network_class(arch).layer_choices else None
        return cls(arch=arch, num_layers=None if layers is None else int(layers), min_depth=float(d["min_depth"]),
                   max_depth=float(d["max_depth"]), height=int(d["height"]), width=int(d["width"]),
                   beams=int(d["beams"]), depth_scale=float(d.get("depth_scale", 1.0)),
                   prior=str(d.get("prior", "none")), prior_bound=float(d.get("prior_bound", 0.0)),
                   input_accumulate=int(d.get("input_accumulate", 0)))

    def build(self) -> nn.Module:
        """A freshly initialised network of this spec."""
        return build_depth_net(self.arch, self.num_layers, self.min_depth, self.max_depth, self.prior,
                               self.prior_bound)


@dataclass
class TrainState:
    """What resuming a run needs besides the weights: the step, the optimiser and scheduler states,
    the best score so far (lower is better) and what it scores, and the last loss. A best.pt keeps
    the step and the scores only (``optimizer`` and ``scheduler`` None): it is for inference."""

    step: int
    optimizer: dict | None
    scheduler: dict | None
    best_loss: float
    loss: float
    # "train_loss": the mean training loss of a checkpoint interval; "val_abs_rel": the validation AbsRel.
    best_by: str = "train_loss"

    @property
    def resumable(self) -> bool:
        return self.optimizer is not None and self.scheduler is not None


@dataclass
class Checkpoint:
    """spec: the network; config: the full training config (``TrainConfig.model_dump()``); model and
    pose_net: state dicts; state: what resuming needs (None in a checkpoint made for inference only)."""

    spec: ModelSpec
    config: dict
    model: dict
    pose_net: dict | None = None
    state: TrainState | None = None


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> None:
    """Write ``ckpt`` atomically to ``path``."""
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "spec": ckpt.spec.as_dict(), "config": ckpt.config, "model": ckpt.model,
                "pose_net": ckpt.pose_net, "state": None if ckpt.state is None else asdict(ckpt.state)}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """The checkpoint in ``path``; DataError naming the file when it is missing or not a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "checkpoint file not found")
    try:
        # Read, not mapped (mmap=True, 0.04 s sooner for 110 MB): mapped weights are the file's pages, and a
        # file overwritten in place (cp over it) would end the process running them in SIGBUS.
        payload = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # torch raises many types for a damaged file; all mean the same to a user
        raise DataError(path, f"not a readable checkpoint ({exc.__class__.__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DataError(path, f"not a lidartouch checkpoint (expected format {FORMAT})")
    for key in ("spec", "model", "config"):
        if key not in payload:
            raise DataError(path, f"checkpoint lacks {key!r}")
    try:
        spec = ModelSpec.from_dict(payload["spec"])
        state = payload.get("state")
        return Checkpoint(spec, payload["config"], payload["model"], payload.get("pose_net"),
                          None if state is None else TrainState(**state))
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(path, f"checkpoint has an unreadable {exc.__class__.__name__} in its spec or state") from None
