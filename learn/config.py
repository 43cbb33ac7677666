"""Typed training configuration: YAML files under ``configs/``, ``--set key=value`` overrides.

Defaults follow the paper (docs/training.md) where it and the official code differ; the
official choices are options (``loss.lidar_space: inverse_depth``, ``optim.schedule: official``,
``loss.smoothness: 0.01``, ``pose.output_scale: 0.1``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from geoservice.depth.accumulated_depth import FILTERS
from geoservice.types import PoseMethod

# The vocabulary of the configs, spelled once: the LiDAR loss modes and spaces of learn.losses.lidar,
# the precisions of learn.precision. The depth networks are those of the registry in
# learn.networks.depth_net, checked there.
LidarMode = Literal["naive", "masked", "hinted"]
LidarSpace = Literal["depth", "inverse_depth"]
Precision = Literal["auto", "fp32", "bf16", "fp16"]
Prior = Literal["none", "ground", "rings", "nearest", "standing"]
# The filters of the accumulated targets, as measured (docs/training.md#ablation): the points' default adds
# "edge", whose dropped points delimit objects and are worth more as targets than the few wrong among them.
TARGET_FILTERS = ("occlusion", "own_conflict", "moving")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DataConfig(_Section):
    height: int = Field(192, gt=0, description="training height, px (multiple of 32)")
    width: int = Field(640, gt=0, description="training width, px (multiple of 32)")
    source_offsets: list[int] = Field(default_factory=lambda: [-1, 1])
    beams: int = Field(4, gt=0, description="LiDAR beams fed to the network and the loss")
    flip_prob: float = Field(0.5, ge=0, le=1)
    jitter: bool = True
    batch_size: int = Field(4, gt=0, description="global batch (split over DDP processes)")
    num_workers: int = Field(0, ge=0)
    holdout_ring_prob: float = Field(0.0, ge=0, le=1, description="chance that a training sample holds one ring "
                                                                  "out of the LiDAR input (and the prior) and is "
                                                                  "supervised by it there")
    train_drives: list[str] = Field(default_factory=list, description="training drive folders, relative to "
                                                                      "lidartouch train --data-root")
    val_drives: list[str] = Field(default_factory=list, description="validation drive folders, relative to "
                                                                    "--data-root: every frame, evaluated at each "
                                                                    "checkpoint; best.pt by their AbsRel")
    accumulate: list[int] | None = Field(None, description="[P, F]: the LiDAR targets of each training sample "
                                                           "hold the filtered beams of its P frames before and F "
                                                           "after, moved into it with the pose cache's smoothed "
                                                           "poses (loss.lidar_target accumulated); None: off")
    input_accumulate: int | None = Field(None, ge=1, description="P: the causal variant, whose LiDAR input (and "
                                                                 "its prior) is frame t's beams with the filtered "
                                                                 "beams of the P frames before it, as lidartouch "
                                                                 "complete --accumulate P has them; None: frame "
                                                                 "t's own (what predict and serve give)")
    accumulate_filters: list[Literal[FILTERS]] = Field(
        default_factory=lambda: list(TARGET_FILTERS),
        description="the filters the accumulated targets pass (docs/geometry.md#accumulation; default the three "
                    "measured best as targets, docs/training.md#ablation); [] keeps every point")
    cache_images: bool = Field(False, description="keep the resized images in memory (small drives)")
    cache_dir: str | None = Field(None, description="folder where each frame, decoded at the training size, and "
                                                    "its N-beam LiDAR returns are kept for every worker and epoch "
                                                    "(lidartouch train: RUN/frame_cache unless set; ~0.37 MB a "
                                                    "frame at 192x640)")

    @field_validator("height", "width")
    @classmethod
    def _multiple_of_32(cls, v: int) -> int:
        if v % 32:
            raise ValueError(f"{v} is not a multiple of 32 (the encoder halves the image 5 times)")
        return v

    @field_validator("accumulate")
    @classmethod
    def _window(cls, v: list[int] | None) -> list[int] | None:
        if v is not None and (len(v) != 2 or min(v) < 0):
            raise ValueError("accumulate is [P, F]: frames before and after, none negative")
        return v

    @field_validator("source_offsets")
    @classmethod
    def _offsets(cls, v: list[int]) -> list[int]:
        if not v or 0 in v:
            raise ValueError("source_offsets must be non-empty and non-zero, e.g. [-1, 1]")
        return v


class ModelConfig(_Section):
    arch: str = Field("monodepth2l", description="depth network: monodepth2, monodepth2l, s2d, nlspn, acmnet, san")
    num_layers: int | None = Field(None, description="ResNet depth of the network's body, 18 or 34 (default: the "
                                                     "paper's, 34 for s2d and nlspn, else 18; acmnet has none)")
    min_depth: float = Field(0.1, gt=0)
    max_depth: float = Field(100.0, gt=0)
    prior: Prior = Field("none", description="classical completion of the LiDAR input given to the network as a "
                                             "second LiDAR channel (learn.networks.prior; monodepth2l, s2d); "
                                             "standing: ground with surfaces standing on the road in every "
                                             "frame (docs/training.md#a-standing-prior)")
    prior_bound: float = Field(0.5, ge=0, description="with a prior, the network corrects it by at most this in "
                                                      "log depth (0.5: x/ 1.65); 0 = not bounded, the network "
                                                      "predicts the depth itself")

    @model_validator(mode="after")
    def _network_takes_it(self) -> ModelConfig:
        # Imported here: the registry imports torch and the networks, which a config file does not need.
        from learn.networks.depth_net import PRIOR_ARCHS, resolve_layers

        resolve_layers(self.arch, self.num_layers)
        if self.prior != "none" and self.arch not in PRIOR_ARCHS:
            raise ValueError(f"model.prior is built for {', '.join(PRIOR_ARCHS)}, not {self.arch}")
        return self


class PoseConfig(_Section):
    """source: "pnp" reads poses from a pose cache (built first when none is given), "service" from
    the HTTP service (``service_url``), "posenet" trains a pose network, "none" uses no poses (LiDAR or
    ground-truth supervision only)."""

    source: Literal["pnp", "service", "posenet", "none"] = "pnp"
    method: PoseMethod = "smoothed"
    service_url: str | None = None
    service_api_key: str | None = None
    service_batch: int = Field(256, ge=1, le=4096, description="pairs per request to the pose service (fetched "
                                                                "the first time one of them is needed)")
    service_retries: int = Field(2, ge=0, le=10, description="retries of a request that found no server (0.5 s, "
                                                              "then doubling, apart)")
    output_scale: float = Field(0.01, gt=0, description="pose network output scale (0.1 official)")
    translation_scale: float = Field(1.0, gt=0, description="PnP scale trick of Table 5 (*): 0.1 divides the "
                                                             "translation in training; depth is x10 at inference")


class LossConfig(_Section):
    photometric: bool = True
    ssim_alpha: float = Field(0.85, ge=0, le=1)
    automask: bool = True
    lidar: Literal["none", LidarMode] = "masked"
    lidar_space: LidarSpace = "depth"
    lidar_target: Literal["input", "accumulated"] = Field(
        "input", description="what the LiDAR term supervises with: the network's own N-beam input (the paper), "
                             "or the accumulated beams of data.accumulate (the input staying frame t's own)")
    lidar_weight: float = Field(1.0, ge=0)
    lidar_dilation: int = Field(0, ge=0, description="dilate the LiDAR supervision with this square kernel (0 = off; "
                                                     "the paper uses 10)")
    lidar_dilation_iterations: int = Field(2, ge=1)
    supervised_gt: bool = Field(False, description="supervise with the ground-truth depth instead (Lgt)")
    smoothness: float = Field(1e-3, ge=0)
    imu: float = Field(0.0, ge=0, description="IMU translation-magnitude loss weight (0.05 official)")
    scales: int = Field(4, ge=1, le=4)


class OptimConfig(_Section):
    lr: float = Field(1e-4, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    epochs: int = Field(30, gt=0)
    max_steps: int | None = Field(None, gt=0, description="stop after this many steps (overrides epochs)")
    schedule: Literal["paper", "official"] = Field("paper", description="paper: lr halved halfway; official: "
                                                                        "x0.1 every 15 epochs")


class RunConfig(_Section):
    seed: int = 0
    device: str = "auto"
    # auto by default: bf16 autocast + channels-last where the hardware computes bf16 (2-3x faster steps
    # on an AMX CPU). With the depth decoder kept in fp32 (learn.networks.depth_decoder), bf16 trains
    # LiDARTouch-Monodepth2-L on the real drive as fp32 does (bench/metric_scale.py --skip-synthetic
    # --models md2l --steps 200: AbsRel 0.224 against 0.226 on frames never trained on).
    precision: Precision = Field("auto", description="auto (bf16 autocast where the CPU or GPU computes bf16 "
                                                     "natively, else fp32) | fp32 | bf16 | fp16 (CUDA)")
    channels_last: bool = Field(True, description="channels-last memory format for the networks (faster convs, "
                                                  "most of all with bf16)")
    log_every: int = Field(10, gt=0)
    checkpoint_every: int = Field(100, gt=0)
    image_every: int = Field(200, gt=0)
    time_budget_s: float | None = Field(None, gt=0, description="stop (with a checkpoint) after this many "
                                                                "seconds of training; the schedule's halfway is "
                                                                "then half of them (or of the steps, if sooner)")
    bn_recalibration_batches: int = Field(8, ge=0, description="before each checkpoint, re-estimate the batch-norm "
                                                               "statistics on this many batches (0 = off)")


class TrainConfig(_Section):
    name: str = "lidartouch"
    data: DataConfig = Field(default_factory=DataConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    pose: PoseConfig = Field(default_factory=PoseConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    run: RunConfig = Field(default_factory=RunConfig)

    @model_validator(mode="after")
    def _consistent(self) -> TrainConfig:
        if self.pose.source == "service" and not self.pose.service_url:
            raise ValueError("pose.source service needs pose.service_url")
        if not (self.loss.photometric or self.loss.lidar != "none" or self.loss.supervised_gt):
            raise ValueError("no loss left: enable loss.photometric, loss.lidar or loss.supervised_gt")
        if self.loss.photometric and not self.loss.supervised_gt and self.pose.source == "none":
            raise ValueError("the photometric loss needs poses: pose.source pnp, service or posenet")
        if self.loss.imu > 0 and self.pose.source != "posenet":
            raise ValueError("loss.imu supervises a pose network: set pose.source posenet")
        if (self.loss.lidar_target == "accumulated") != (self.data.accumulate is not None):
            raise ValueError("loss.lidar_target accumulated and data.accumulate [P, F] go together")
        if self.data.accumulate is not None and self.pose.source != "pnp":
            raise ValueError("data.accumulate moves other frames' beams with the pose cache: pose.source pnp")
        if self.data.input_accumulate is not None and (self.pose.source != "pnp" or self.model.prior == "nearest"):
            raise ValueError("data.input_accumulate moves past frames' beams with the pose cache (pose.source pnp) "
                             "into a ring completion (model.prior ground, rings or none)")
        return self

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(), sort_keys=False)


class ConfigError(ValueError):
    """A configuration file or override that cannot be used; the message says which key and why."""


def _parse_value(text: str):
    return yaml.safe_load(text) if text.strip() else ""


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """``section.key=value`` strings applied to a nested dict (values parsed as YAML: 1e-4, [-1, 1], true)."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        node = data
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {key!r}: {p!r} is not a section")
        node[parts[-1]] = _parse_value(value)
    return data


def _format_errors(exc: ValidationError, source: str) -> str:
    items = [f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors()]
    return f"{source}: " + "; ".join(items)


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """The config of a YAML file (or the defaults) with overrides applied; ConfigError naming the bad keys."""
    data: dict = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        try:
            loaded = yaml.safe_load(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a mapping of sections")
        data = loaded or {}
    data = apply_overrides(data, overrides or [])
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(exc, source)) from None
