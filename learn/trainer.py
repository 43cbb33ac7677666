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
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.profiler import record_function
from torch.utils.data import DataLoader, Dataset

from geoservice.depth.completion import complete
from geoservice.depth.preview import depth_preview
from geoservice.depth.sparsify import SparsifyParams
from geoservice.errors import DataError
from geoservice.fileio import atomic_link, atomic_write_text, write_png
from geoservice.kitti.drive import Drive
from learn.checkpoint import Checkpoint, ModelSpec, TrainState, load_checkpoint, save_checkpoint
from learn.config import TrainConfig
from learn.data.augment import JitterParams
from learn.data.batch import Batch, collate
from learn.data.dataset import DatasetConfig, DepthDataset
from learn.distributed import DistEnv, max_over_processes, mean_over_processes, setup_distributed, wrap_ddp
from learn.evaluate import evaluate_frames
from learn.evaluation.metrics import METRIC_NAMES
from learn.inference import DepthPredictor
from learn.networks.depth_net import network_class
from learn.networks.pose_net import PoseNet
from learn.objective import Objective, PoseInputs, read_values
from learn.precision import autocast, autocast_dtype
from learn.runlog import RunLogger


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
                         # Graphs for the batches the network is fed; evaluation predicts frame by frame.
                         graph_strides=network.graph_strides if train else (), graph_k=network.graph_k)


def network_lidar(batch: Batch, spec: ModelSpec) -> torch.Tensor | None:
    """What the network of ``spec`` is fed beside the image: None (camera only), the (B, 1, H, W)
    sparse depth, or that and its classical completion, (B, 2, H, W) (:mod:`learn.networks.prior`)."""
    if not spec.needs_lidar:
        return None
    if not spec.needs_prior:
        return batch.sparse_depth
    if batch.prior is None:
        raise ValueError(f"this network takes the {spec.prior} completion of its LiDAR, and the batch has none")
    return torch.cat([batch.sparse_depth, batch.prior], dim=1)


def run_network(model: torch.nn.Module, image: torch.Tensor, batch: Batch, spec: ModelSpec) -> list[torch.Tensor]:
    """The disparities of ``model`` (the network of ``spec``, or its DDP wrapper) for ``image`` and what
    ``batch`` gives it beside: the LiDAR (:func:`network_lidar`), K, and the point graphs where the
    data pipeline built them."""
    lidar = network_lidar(batch, spec)
    if batch.graphs is not None:
        return model(image, lidar, batch.K, graphs=batch.graphs)
    return model(image, lidar, batch.K)


def lr_factor(cfg: TrainConfig, step: int, total_steps: int, steps_per_epoch: int,
              time_fraction: float = 0.0) -> float:
    """Learning-rate multiplier at ``step``: paper = halved halfway; official = x0.1 every 15 epochs.

    ``time_fraction``: the part of ``run.time_budget_s`` already spent (0 without a budget). A run with
    a time budget ends when either its steps or its time run out, so "halfway" (and the official epoch
    15 of 30) is whichever of the two comes first.
    """
    if cfg.optim.schedule == "paper":
        return 0.5 if step >= total_steps // 2 or time_fraction >= 0.5 else 1.0
    epoch_steps = 15 * steps_per_epoch
    stages = max(step // epoch_steps, int(time_fraction * cfg.optim.epochs // 15))
    return 0.1 ** stages


class _Batches(torch.utils.data.Sampler):
    """Index lists of this process for steps ``start``..``stop``: step k is batch k % n of the epoch
    k // n permutation (drawn from seed and epoch), cut into ``world`` shares."""

    def __init__(self, n: int, batch: int, seed: int, start: int, stop: int, rank: int, world: int) -> None:
        self.n, self.batch, self.seed, self.start, self.stop = n, batch, seed, start, stop
        self.rank, self.world = rank, world
        self.per_epoch = n // batch

    def __len__(self) -> int:
        return self.stop - self.start

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        epoch, perm = -1, None
        for step in range(self.start, self.stop):
            e, k = divmod(step, self.per_epoch)
            if e != epoch:
                g = torch.Generator().manual_seed(self.seed * 1_000_003 + e)
                perm, epoch = torch.randperm(self.n, generator=g).tolist(), e
            idx = perm[k * self.batch:(k + 1) * self.batch]
            yield [(e, i) for i in idx[self.rank::self.world]]


class _EpochIndexed(Dataset):
    """The dataset addressed by (epoch, index), so DataLoader workers see the epoch of every sample."""

    def __init__(self, ds: DepthDataset) -> None:
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        epoch, index = key
        if self.ds.epoch != epoch:
            self.ds.set_epoch(epoch)
        return self.ds[index]


@dataclass
class TrainResult:
    steps: int
    loss: float
    last: Path
    best: Path | None
    seconds: float
    samples_per_second: float


BATCH_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)


def seed_everything(seed: int) -> None:
    """Seed torch and NumPy: the initial weights of a run depend on its seed alone."""
    torch.manual_seed(seed)
    np.random.seed(seed % (2 ** 32))


def _diagnostics(disp0: torch.Tensor, sparse: torch.Tensor, T: torch.Tensor | None,
                 valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """The overfitting signs of the paper's appendix: median disparity with and without LiDAR, |t|
    (NaN where there is none: the masks' sizes are not read back to decide)."""
    has = sparse > 0
    d = disp0.detach()
    out = {"diag/median_disp_lidar": d.masked_fill(~has, float("nan")).nanmedian(),
           "diag/median_disp_no_lidar": d.masked_fill(has, float("nan")).nanmedian()}
    if T is not None:
        t = T.detach()[..., :3, 3].norm(dim=-1)
        out["diag/pose_translation_m"] = (t * valid).sum() / valid.sum()
    return out


@dataclass
class StepResult:
    """What one optimisation step reports: the loss parts and diagnostics (0-dim tensors, on the device
    until :func:`learn.objective.read_values` reads them) and the learning rate, and the
    full-resolution depth of the batch's scale 0 (B, 1, H, W), metres."""

    values: dict[str, torch.Tensor | float]
    depth: torch.Tensor | None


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
        # The fused kernel: one pass over the parameters instead of a dozen ops per tensor (Monodepth2-L's
        # 27.5 M parameters on 2 AVX2 cores: 19 against 85 ms a step).
        self.optimizer = torch.optim.Adam(params, lr=cfg.optim.lr, betas=(0.9, 0.999),
                                          weight_decay=cfg.optim.weight_decay, fused=True)
        self._time_fraction = 0.0  # of run.time_budget_s, the same on every process (see max_over_processes)
        self._last_loss = math.nan   # the loss of the last step before the last checkpoint
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(cfg, s, self.total_steps, self.steps_per_epoch, self._time_fraction))
        self.step = 0
        # With validation frames, best.pt is the checkpoint of the lowest validation AbsRel (no
        # rescaling); without, of the lowest mean training loss of a checkpoint interval.
        self.validation = list(validation or [])
        self.best_by = "val_abs_rel" if self.validation else "train_loss"
        self.best_loss = math.inf
        self.ckpt_dir = self.out / "checkpoints"
        if resume is not None:
            self._restore(resume, self.ckpt_dir / "last.pt")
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
        (:func:`learn.distributed.setup_distributed`, unless ``env`` is given), networks initialised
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

    # --- checkpoints ---------------------------------------------------------------------------
    def _restore(self, ckpt: Checkpoint, path: Path) -> None:
        if ckpt.spec != self.spec:
            raise DataError(path, "was written for another network or resolution; use another --out")
        self.model.load_state_dict(ckpt.model)
        if self.pose_net is not None:
            if ckpt.pose_net is None:
                raise DataError(path, "has no pose network but the config trains one")
            self.pose_net.load_state_dict(ckpt.pose_net)
        if ckpt.state is None:
            raise DataError(path, "holds no training state to resume from")
        self.optimizer.load_state_dict(ckpt.state.optimizer)
        self.scheduler.load_state_dict(ckpt.state.scheduler)
        self.step = ckpt.state.step
        # A run resumed with (or without) validation scores its checkpoints anew.
        self.best_loss = ckpt.state.best_loss if ckpt.state.best_by == self.best_by else math.inf

    def _recalibrate_batchnorm(self) -> None:
        """Population statistics for the batch norms, from a fixed set of batches, before a checkpoint.

        The running averages lag far behind weights that change quickly (short runs, high learning
        rates): on the real drive after 100 steps, eval-mode depth was 55 % off at the LiDAR pixels
        against 10 % in train mode. Training itself never reads these statistics.
        """
        n = self.cfg.run.bn_recalibration_batches
        norms = [m for m in self.model.modules() if isinstance(m, BATCH_NORMS)]
        if n == 0 or not norms:
            return
        saved = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # cumulative average over the batches below
        was_training = self.model.training
        self.model.train()
        bs = self.cfg.data.batch_size
        with torch.no_grad():
            for k in range(min(n, len(self.dataset) // bs)):
                batch = collate([self.dataset[i] for i in range(k * bs, (k + 1) * bs)]).to(self.device)
                run_network(self.model, batch.image, batch, self.spec)
        for m, mom in zip(norms, saved, strict=True):
            m.momentum = mom
        self.model.train(was_training)

    def _save(self, name: str, loss: float) -> Path:
        path = self.ckpt_dir / name
        if self.env.is_main:
            state = TrainState(step=self.step, optimizer=self.optimizer.state_dict(),
                               scheduler=self.scheduler.state_dict(), best_loss=self.best_loss, loss=loss,
                               best_by=self.best_by)
            save_checkpoint(path, Checkpoint(
                spec=self.spec, config=self.cfg.model_dump(), model=self.model.state_dict(),
                pose_net=None if self.pose_net is None else self.pose_net.state_dict(), state=state))
        return path

    # --- one step -----------------------------------------------------------------------------------
    def _poses(self, batch: Batch) -> PoseInputs:
        """The poses the losses warp with: the pose source's (with the PnP scale trick applied), or the
        pose network's predictions."""
        if self.train_pose is None:
            if batch.T is None:
                return PoseInputs(None, batch.pose_valid)
            T = batch.T.clone()
            T[..., :3, 3] *= self.cfg.pose.translation_scale
            return PoseInputs(T, batch.pose_valid)
        T = torch.stack([self.train_pose(batch.image_aug, batch.sources_aug[:, j])
                         for j in range(batch.sources_aug.shape[1])], dim=1)
        # The translation of T is the network's translation (T = [R | t]), which the IMU loss supervises.
        return PoseInputs(T, torch.ones(T.shape[:2], dtype=torch.bool, device=T.device), T[..., :3, 3])

    def train_step(self, batch: Batch, diagnostics: bool = True) -> StepResult:
        """One optimisation step on ``batch`` (already on :attr:`device`); the caller counts steps and
        reads the values (:func:`learn.objective.read_values`) when it logs them; ``diagnostics``: add
        the overfitting signs of :func:`_diagnostics` (a median over the batch, only worth it then)."""
        self.train_model.train()
        if self.train_pose is not None:
            self.train_pose.train()
        # The named ranges are what bench/train_speed.py's profile sorts the step's time into.
        with record_function("step/network"), autocast(self.device, self.autocast_dtype):
            disps = run_network(self.train_model, batch.image_aug, batch, self.spec)
            poses = self._poses(batch)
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
        if diagnostics:
            values.update(_diagnostics(disps[0], batch.sparse_depth, poses.T, poses.valid))
        values["lr"] = self.optimizer.param_groups[0]["lr"]
        return StepResult(values, result.depth)

    # --- the loop --------------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        cfg = self.cfg
        if self.env.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.out / "config.yaml", cfg.to_yaml())
        logger = RunLogger(self.out, enabled=self.env.is_main)
        sampler = _Batches(len(self.dataset), cfg.data.batch_size, cfg.run.seed, self.step, self.total_steps,
                           self.env.rank, self.env.world)
        loader = DataLoader(_EpochIndexed(self.dataset), batch_sampler=sampler, collate_fn=collate,
                            num_workers=cfg.data.num_workers, persistent_workers=False,
                            pin_memory=self.device.type == "cuda")
        t0 = time.perf_counter()
        first_step = self.step
        # The losses of this checkpoint interval, left on the device until the checkpoint reads them.
        window: list[torch.Tensor] = []
        try:
            for batch in loader:
                logs = (self.step + 1) % cfg.run.log_every == 0 or self.step + 1 == self.total_steps
                step = self.train_step(batch.to(self.device), diagnostics=logs)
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
        seconds = time.perf_counter() - t0
        done = self.step - first_step
        best = self.ckpt_dir / "best.pt"
        return TrainResult(self.step, self._last_loss, self.ckpt_dir / "last.pt", best if best.exists() else None,
                           seconds,
                           done * cfg.data.batch_size / seconds if seconds > 0 and done else 0.0)

    def _checkpoint(self, window: list[torch.Tensor], logger: RunLogger) -> list[torch.Tensor]:
        """Write last.pt (and best.pt when this checkpoint scores best so far); a new window.

        A best checkpoint is written once, as best.pt, and last.pt becomes a second name of that file
        (Monodepth2-L's checkpoint with its optimiser state is 330 MB). best.pt first: a run killed
        in between resumes from the previous last.pt and scores this checkpoint again."""
        losses = list(read_values(dict(enumerate(window))).values())
        read = mean_over_processes({"mean": float(np.mean(losses)), "last": losses[-1]}, self.env)
        last_loss = self._last_loss = read["last"]
        self._recalibrate_batchnorm()
        score = self._score(read["mean"], logger)
        if score < self.best_loss:
            self.best_loss = score
            best = self._save("best.pt", last_loss)
            if self.env.is_main:
                atomic_link(best, self.ckpt_dir / "last.pt")
        else:
            self._save("last.pt", last_loss)
        return []

    def _score(self, mean_loss: float, logger: RunLogger) -> float:
        """Lower is better: the validation AbsRel (logged with the other metrics as val/...), or the
        interval's mean training loss (over the processes). Every process computes it, so all agree on
        best.pt."""
        if not self.validation:
            return mean_loss if math.isfinite(mean_loss) else math.inf
        predictor = DepthPredictor(self.model, self.spec, self.device, self.step)
        ev = evaluate_frames(predictor, self.validation)
        self._previews(predictor, logger)
        self.model.train()
        m = ev.metric
        logger.scalars(self.step, {**{f"val/{k}": getattr(m, k) for k in METRIC_NAMES},
                                   "val/scale": m.scale_ratio_median, "val/frames": float(m.count)})
        return m.abs_rel if m.count else math.inf


    def _previews(self, predictor: DepthPredictor, logger: RunLogger) -> None:
        """The stacked preview (image, LiDAR input, classical completion, prediction, their difference)
        of the first and the middle validation frame: in TensorBoard (val/preview/...) and as
        RUN/previews/<drive>_<frame>.png, replaced at every checkpoint."""
        if not self.env.is_main:
            return
        method = self.spec.prior if self.spec.needs_prior else "ground"
        picks = sorted({0, len(self.validation) // 2})
        for drive, frame in (self.validation[i] for i in picks):
            image = drive.image(frame)
            sparse = predictor.drive_lidar(drive, frame, always=True)
            depth = predictor.predict(image, sparse if self.spec.needs_lidar else None, drive.calibration.K)
            rgb = depth_preview(image, depth, sparse.depth, self.spec.max_depth, complete(sparse, method))
            name = f"{drive.name.replace('/', '_')}_{frame:06d}"
            logger.image(self.step, f"val/preview/{name}", rgb)
            write_png(self.out / "previews" / f"{name}.png", rgb)


def build_dataset(cfg: TrainConfig, drives: Sequence[str | Path | Drive], pose_source=None, train: bool = True,
                  samples: Sequence[tuple[int, int]] | None = None) -> DepthDataset:
    """The training dataset of ``drives`` (``samples``: its (drive index, target) pairs, default every
    valid target); ``pose_source``: a pose cache path, a PoseCache, or any object with the cache's
    ``get(drive, target, source, method)`` (e.g. the HTTP pose client)."""
    return DepthDataset(drives, dataset_config(cfg, train), samples, pose_cache=pose_source, train=train)


def with_resolution(cfg: TrainConfig, height: int | None, width: int | None) -> TrainConfig:
    """``cfg`` with the training resolution replaced where given (validated again)."""
    data = {**cfg.data.model_dump(), **{k: v for k, v in (("height", height), ("width", width)) if v}}
    return TrainConfig.model_validate({**cfg.model_dump(), "data": data})
