"""The learning-path check: a network overfits one real frame through the whole training path.

``lidartouch train``'s own parts (the dataset, the LiDARTouch objective with the real drive's PnP poses,
the trainer, a checkpoint, the predictor) train one network on frame 10 of the real drive alone, at
64x192, in fp32 on a fixed number of threads, with no augmentation: the same numbers every run, not the
chaotic outcome of a short training on many frames. What must hold (for seeds 0, 1 and 2, measured:
tests/test_learning_path.py):

- the loss of the last step is at most half the loss of the first;
- at the 4-beam LiDAR pixels the network was trained on, the median relative depth error of its
  checkpoint, through ``DepthPredictor`` at the image's full size, is under :data:`LIDAR_REL`;
- at the pixels of the 64-beam scan between the lowest and the highest ring in view that the 4-beam
  input does not hold (never an input, never a target), under :data:`HELD_OUT_REL`: a network that
  copies its input, or one that learnt nothing but the rings, cannot pass there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.drive import Drive

REPO = Path(__file__).resolve().parents[1]
FRAME = 10
SIZE = (64, 192)
STEPS = 40
LR = 3e-4
THREADS = 2
LOSS_RATIO = 0.5
LIDAR_REL = 0.2
HELD_OUT_REL = 0.35


@dataclass(frozen=True)
class Overfit:
    """One network trained on one frame: its run folder and checkpoint, the loss of every step, the
    median relative error at the input LiDAR pixels and at the held-out 64-beam pixels, and seconds."""

    arch: str
    seed: int
    run: Path
    checkpoint: Path
    losses: list[float]
    lidar_rel: float
    held_out_rel: float
    seconds: float

    @property
    def loss_ratio(self) -> float:
        return self.losses[-1] / self.losses[0]


def config_path(arch: str) -> Path:
    """The shipped LiDARTouch config of ``arch``; the camera-only Monodepth2 takes Monodepth2-L's."""
    return REPO / "configs" / f"lidartouch_{'monodepth2l' if arch == 'monodepth2' else arch}.yaml"


def held_out_pixels(lidar: np.ndarray, scan: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of the 64-beam ``scan`` depth that the 4-beam ``lidar`` leaves empty,
    in the rows from its highest to its lowest return."""
    rows = np.nonzero((lidar > 0).any(axis=1))[0]
    band = np.zeros_like(lidar, dtype=bool)
    band[rows.min():rows.max() + 1] = True
    return band & (scan > 0) & (lidar == 0)


def median_rel(depth: np.ndarray, reference: np.ndarray, where: np.ndarray) -> float:
    return float(np.median(np.abs(depth[where] - reference[where]) / reference[where]))


def overfit_one_frame(arch: str, drive: Drive, pose_cache: Path, out: Path, seed: int = 0,
                      steps: int = STEPS) -> Overfit:
    """Train ``arch`` on frame :data:`FRAME` of ``drive`` (its poses from ``pose_cache``) into ``out``."""
    from learn.config import load_config
    from learn.data.ground_truth import ground_truth_depth
    from learn.deploy.inference import DepthPredictor
    from learn.training.runlog import read_metrics
    from learn.training.trainer import Training, build_dataset, with_resolution

    cfg = with_resolution(load_config(config_path(arch), [
        # The smallest ResNet body (ACMNet has none).
        f"model.arch={arch}", f"model.num_layers={'null' if arch == 'acmnet' else 18}", f"optim.max_steps={steps}",
        f"optim.lr={LR}",
        "data.batch_size=1", "data.flip_prob=0", "data.jitter=false", "data.cache_images=true",
        "run.precision=fp32", "run.channels_last=false", f"run.seed={seed}", "run.log_every=1",
        f"run.checkpoint_every={steps}",
        "run.bn_recalibration_batches=1"]), *SIZE)
    threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        t0 = time.perf_counter()
        result = Training.create(cfg, build_dataset(cfg, [drive], pose_cache, samples=[(0, FRAME)]), out).run()
        seconds = time.perf_counter() - t0
        lidar = frame_sparse_depth(drive, FRAME, SparsifyParams(beams=4))[0]
        depth = DepthPredictor.load(result.last, "cpu", "fp32").predict(drive.image(FRAME), lidar, drive.calibration.K)
    finally:
        torch.set_num_threads(threads)
    scan, _ = ground_truth_depth(drive, FRAME, "velodyne")
    losses = [r["train/loss"] for r in read_metrics(out)]
    return Overfit(arch, seed, out, result.last, losses, median_rel(depth, lidar.depth, lidar.depth > 0),
                   median_rel(depth, scan, held_out_pixels(lidar.depth, scan)), seconds)
