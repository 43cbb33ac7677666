"""Training: the loop, its schedule, checkpoints with exact resume, and DDP.

Exact resume rests on three things: the order of the samples of an epoch is a permutation drawn from
(seed, epoch) alone, the augmentation of a sample from (seed, epoch, index) alone (see the dataset),
and the checkpoint holds the model, optimizer and scheduler states and the step. A run resumed at
step N therefore takes the same batches and the same updates as one that never stopped.

DDP (``torchrun --nproc-per-node K lidartouch train ...``): ``data.batch_size`` is the global batch;
each process takes its share of every global batch, gradients are averaged by DDP, the logged loss is
averaged over processes, and only rank 0 writes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.profiler import record_function

from geoservice.depth.accumulate import Window
from geoservice.depth.accumulated_depth import AccumulateParams
from geoservice.depth.sparsify import SparsifyParams
from geoservice.fileio import atomic_write_text
from geoservice.kitti.drive import Drive
from geoservice.poses.drive_poses import drive_trajectory
from learn.checkpoint import Checkpoint, ModelSpec, load_checkpoint
from learn.config import TrainConfig
from learn.data.augment import JitterParams
from learn.data.batch import Batch
from learn.data.dataset import DatasetConfig, DepthDataset
from learn.data.pose_source import PoseSource
from learn.deploy.inference import DepthPredictor
from learn.evaluation.accumulated_input import input_params
from learn.networks.depth_net import network_class
from learn.networks.pose_net import PoseNet
from learn.precision import autocast, autocast_dtype
from learn.training.checkpointer import Checkpointer
from learn.training.distributed import DistEnv, max_over_processes, mean_over_processes, setup_distributed, wrap_ddp
from learn.training.objective import Objective, read_values
from learn.training.runlog import RunLogger
from learn.training.schedule import batch_loader, optimiser_and_schedule
from learn.training.step import StepResult, diagnostics, recalibrate_batchnorm, run_network, warp_poses
from learn.training.validator import Validator


def dataset_config(cfg: TrainConfig, train: bool = True) -> DatasetConfig:
    network = network_class(cfg.model.arch)
    return DatasetConfig(height=cfg.data.height, width=cfg.data.width, source_offsets=tuple(cfg.data.source_offsets),
                         sparsify=SparsifyParams(beams=cfg.data.beams), pose_method=cfg.pose.method,
                         flip_prob=cfg.data.flip_prob if train else 0.0,
                         jitter=JitterParams() if cfg.data.jitter and train else None,
                         gt_source="auto", seed=cfg.run.seed, train_gt=cfg.loss.supervised_gt and train,
                         cache_images=cfg.data.cache_images, cache_dir=cfg.data.cache_dir,
                         prior=None if cfg.model.prior == "none" else cfg.model.prior,
                         holdout_ring_prob=cfg.data.holdout_ring_prob if train else 0.0,
                         accumulate=None if cfg.data.accumulate is None or not train else
                         AccumulateParams(Window(*cfg.data.accumulate), tuple(cfg.data.accumulate_filters)),
                         input_accumulate=input_params(ModelSpec.of(cfg)),
                         # Graphs for the batches the network is fed; evaluation predicts frame by frame.
                         graph_strides=network.graph_strides if train else (), graph_k=network.graph_k)


def validation_poses(spec: ModelSpec, dataset: DepthDataset, validation: Sequence[tuple[Drive, int]] | None
                     ) -> Callable[[Drive], dict[int, np.ndarray]] | None:
    """T_world_cam per frame of each validation drive, read from the training's pose cache here (so
    that a drive it lacks fails the run before its first step), for a network fed past frames' beams;
    None for one fed its frame's own."""
    if not spec.input_accumulate or not validation:
        return None
    path = dataset.reads.pose_cache_path
    if path is None:
        raise ValueError("data.input_accumulate moves past frames' beams with a pose cache file: give one")
    drives = {d.name: d for d, _ in validation}
    trajectories = {name: drive_trajectory(d, "cache", path) for name, d in drives.items()}
    return lambda drive: trajectories[drive.name]


def make_validator(validation: Sequence[tuple[Drive, int]] | None, spec: ModelSpec, out: Path, writes: bool,
                   dataset: DepthDataset) -> Validator | None:
    """The run's validation on ``validation`` (None without frames)."""
    if not validation:
        return None
    return Validator(validation, spec, out, writes, validation_poses(spec, dataset, validation))


@dataclass
class TrainResult:
    steps: int
    loss: float
    last: Path
    best: Path | None
    seconds: float
    samples_per_second: float


def seed_everything(seed: int) -> None:
    """Seed torch and NumPy: the initial weights of a run depend on its seed alone."""
    torch.manual_seed(seed)
    np.random.seed(seed % (2 ** 32))


class Training:
    """One training run: ``Training.create(cfg, dataset, out).run()``, which resumes from
    ``out/checkpoints/last.pt`` when there is one.

    The constructor takes its parts ready-made (the process's :class:`DistEnv`, the initialised
    networks, the checkpoint to resume from) and builds the optimiser and the schedule around them;
    :meth:`create` makes those parts.
    """

    def __init__(self, cfg: TrainConfig, dataset: DepthDataset, out: str | Path, env: DistEnv, model: nn.Module,
                 pose_net: nn.Module | None = None, resume: Checkpoint | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 validation: Sequence[tuple[Drive, int]] | None = None) -> None:
        if cfg.data.batch_size % env.world:
            raise ValueError(f"data.batch_size {cfg.data.batch_size} is not divisible by {env.world} processes")
        n = len(dataset)
        if n < cfg.data.batch_size:
            raise ValueError(f"{n} training samples, fewer than data.batch_size {cfg.data.batch_size}")
        self.cfg, self.dataset, self.out, self.env = cfg, dataset, Path(out), env
        self.progress = progress
        self.device = env.device
        self.steps_per_epoch = n // cfg.data.batch_size
        self.total_steps = cfg.optim.max_steps or cfg.optim.epochs * self.steps_per_epoch
        self.spec = ModelSpec.of(cfg)
        memory_format = torch.channels_last if cfg.run.channels_last else torch.contiguous_format
        self.model = model.to(self.device, memory_format=memory_format)
        self.pose_net = None if pose_net is None else pose_net.to(self.device, memory_format=memory_format)
        params = list(self.model.parameters()) + ([] if self.pose_net is None else list(self.pose_net.parameters()))
        self._time_fraction = 0.0  # of run.time_budget_s, the same on every process (see max_over_processes)
        self._last_loss = math.nan   # the loss of the last step before the last checkpoint
        self.optimizer, self.scheduler = optimiser_and_schedule(
            cfg, params, self.total_steps, self.steps_per_epoch, lambda: self._time_fraction)
        self.step = 0
        # With validation frames, best.pt is the checkpoint of the lowest validation AbsRel (no
        # rescaling); without, of the lowest mean training loss of a checkpoint interval.
        self.validator = make_validator(validation, self.spec, self.out, env.is_main, dataset)
        self.checkpoints = Checkpointer(self.out, cfg, self.spec, self.model, self.pose_net, self.optimizer,
                                        self.scheduler, "val_abs_rel" if validation else "train_loss", env.is_main)
        if resume is not None:
            self.step = self.checkpoints.restore(resume, self.checkpoints.last)
        self.train_model = wrap_ddp(self.model, env)
        self.train_pose = None if self.pose_net is None else wrap_ddp(self.pose_net, env)
        self.objective = Objective(cfg.loss)
        self.autocast_dtype = autocast_dtype(cfg.run.precision, self.device)
        # Loss scaling is for fp16 only: bf16 has the exponent range of fp32.
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.autocast_dtype == torch.float16)

    @classmethod
    def create(cls, cfg: TrainConfig, dataset: DepthDataset, out: str | Path, env: DistEnv | None = None,
               progress: Callable[[int, int], None] | None = None,
               validation: Sequence[tuple[Drive, int]] | None = None) -> Training:
        """A run of ``cfg`` on ``dataset`` into ``out``: this process's place in a ``torchrun`` launch
        (:func:`learn.training.distributed.setup_distributed`, unless ``env`` is given), networks initialised
        from ``run.seed``, and the run's last checkpoint to resume from, if any. ``validation``:
        (drive, frame) evaluated at every checkpoint (Eigen metrics, no rescaling), which then picks
        best.pt."""
        env = env if env is not None else setup_distributed(cfg.run.device)
        seed_everything(cfg.run.seed)
        model = ModelSpec.of(cfg).build()
        pose_net = PoseNet(18, cfg.pose.output_scale) if cfg.pose.source == "posenet" else None
        last = Path(out) / "checkpoints" / "last.pt"
        resume = load_checkpoint(last, map_location=env.device) if last.exists() else None
        return cls(cfg, dataset, out, env, model, pose_net, resume, progress, validation)

    # --- one step -----------------------------------------------------------------------------------
    def train_step(self, batch: Batch, with_signs: bool = True) -> StepResult:
        """One optimisation step on ``batch`` (already on :attr:`device`); the caller counts steps and
        reads the values (:func:`learn.training.objective.read_values`) when it logs them; ``with_signs``: add
        the overfitting signs of :func:`learn.training.step.diagnostics` (a median over the batch, only
        worth it then)."""
        self.train_model.train()
        if self.train_pose is not None:
            self.train_pose.train()
        # The named ranges are what bench/train_speed.py's profile sorts the step's time into.
        with record_function("step/network"), autocast(self.device, self.autocast_dtype):
            disps = run_network(self.train_model, batch.image_aug, batch, self.spec)
            poses = warp_poses(batch, self.train_pose, self.cfg.pose.translation_scale)
        with record_function("step/objective"):
            disps = [d.float() for d in disps]
            if poses.T is not None:
                poses = replace(poses, T=poses.T.float())
            result = self.objective(disps, self.model.depth, batch, poses, self.model.output_weights)
        with record_function("step/backward"):
            self.optimizer.zero_grad(set_to_none=True)
            self.scaler.scale(result.loss).backward()
        with record_function("step/optimizer"):
            self.scaler.step(self.optimizer)
            self.scaler.update()
            self.scheduler.step()
        values = dict(result.parts)
        if with_signs:
            values.update(diagnostics(disps[0], batch.sparse_depth, poses.T, poses.valid))
        values["lr"] = self.optimizer.param_groups[0]["lr"]
        return StepResult(values, result.depth)

    # --- the loop --------------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        cfg = self.cfg
        if self.env.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.out / "config.yaml", cfg.to_yaml())
        logger = RunLogger(self.out, enabled=self.env.is_main)
        loader = batch_loader(self.dataset, cfg, self.step, self.total_steps, self.env)
        t0 = time.perf_counter()
        first_step = self.step
        # The losses of this checkpoint interval, left on the device until the checkpoint reads them.
        window: list[torch.Tensor] = []
        try:
            for batch in loader:
                logs = (self.step + 1) % cfg.run.log_every == 0 or self.step + 1 == self.total_steps
                step = self.train_step(batch.to(self.device), with_signs=logs)
                self.step += 1
                window.append(step.values["loss"])
                if self.progress:
                    self.progress(self.step, self.total_steps)
                if logs:
                    values = {k: v for k, v in read_values(step.values).items() if math.isfinite(v)}
                    values = mean_over_processes(values, self.env)
                    logger.scalars(self.step, {f"train/{k}" if "/" not in k else k: v for k, v in values.items()})
                if self.step % cfg.run.image_every == 0 and step.depth is not None:
                    logger.depth_image(self.step, "train/depth", step.depth[0, 0], cfg.model.max_depth)
                if cfg.run.time_budget_s is not None:
                    self._time_fraction = max_over_processes((time.perf_counter() - t0) / cfg.run.time_budget_s,
                                                             self.env)
                out_of_time = self._time_fraction >= 1.0
                if self.step % cfg.run.checkpoint_every == 0 or self.step == self.total_steps or out_of_time:
                    window = self._checkpoint(window, logger)
                if out_of_time:
                    break
        finally:
            logger.close()
        seconds, done, best = time.perf_counter() - t0, self.step - first_step, self.checkpoints.best
        return TrainResult(self.step, self._last_loss, self.checkpoints.last, best if best.exists() else None, seconds,
                           done * cfg.data.batch_size / seconds if seconds > 0 and done else 0.0)

    def _checkpoint(self, window: list[torch.Tensor], logger: RunLogger) -> list[torch.Tensor]:
        """Score this checkpoint (every process, so that all agree on best.pt) and write it; a new window."""
        losses = list(read_values(dict(enumerate(window))).values())
        read = mean_over_processes({"mean": float(np.mean(losses)), "last": losses[-1]}, self.env)
        self._last_loss = read["last"]
        recalibrate_batchnorm(self.model, self.dataset, self.cfg.run.bn_recalibration_batches,
                              self.cfg.data.batch_size, self.spec, self.device)
        if self.validator is None:
            score = read["mean"] if math.isfinite(read["mean"]) else math.inf
        else:
            score = self.validator.score(DepthPredictor(self.model, self.spec, self.device, self.step), self.step,
                                         logger)
            self.model.train()
        self.checkpoints.commit(self.step, score, self._last_loss)
        return []


def build_dataset(cfg: TrainConfig, drives: Sequence[str | Path | Drive],
                  pose_source: str | Path | PoseSource | None = None, train: bool = True,
                  samples: Sequence[tuple[int, int]] | None = None) -> DepthDataset:
    """The training dataset of ``drives`` (``samples``: its (drive index, target) pairs, default every
    valid target); ``pose_source``: a pose cache path or a :class:`learn.data.pose_source.PoseSource`
    (an open cache, the HTTP pose client)."""
    return DepthDataset(drives, dataset_config(cfg, train), samples, pose_cache=pose_source, train=train)


def with_resolution(cfg: TrainConfig, height: int | None, width: int | None) -> TrainConfig:
    """``cfg`` with the training resolution replaced where given (validated again)."""
    data = {**cfg.data.model_dump(), **{k: v for k, v in (("height", height), ("width", width)) if v}}
    return TrainConfig.model_validate({**cfg.model_dump(), "data": data})
