"""Evaluation of a checkpoint on a drive: Eigen metrics (metric and median-rescaled) and CDR.

Predictions are made exactly as ``lidartouch predict`` makes them (the image at its own size, its
N-beam LiDAR when the model takes it), then compared with the ground truth of each frame: the
drive's KITTI depth PNGs, or else its 64-beam scan projected into the image (camera z).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from geoservice.drive import Drive
from geoservice.errors import DataError
from geoservice.sparsify import SparsifyParams, frame_sparse_depth
from learn.evaluation.cdr import CDRAccumulator
from learn.evaluation.ground_truth import ground_truth_depth
from learn.evaluation.metrics import MetricsAccumulator, MetricsSummary
from learn.inference import DepthPredictor


@dataclass
class Evaluation:
    metric: MetricsSummary
    rescaled: MetricsSummary
    cdr: dict[float, float]
    cdr_masks: int
    frames: int
    gt_sources: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"metric": self.metric.as_dict(), "rescaled": self.rescaled.as_dict(),
                "cdr": {f"{k:.1f}": v for k, v in self.cdr.items()}, "cdr_masks": self.cdr_masks,
                "frames": self.frames, "gt_sources": self.gt_sources}


def predict_frame(predictor: DepthPredictor, drive: Drive, frame: int) -> np.ndarray:
    """(H, W) float32 metres of one frame of a drive, with its LiDAR when the model needs it."""
    sparse = None
    if predictor.needs_lidar:
        sparse, _ = frame_sparse_depth(drive, frame, SparsifyParams(beams=predictor.spec.beams))
    return predictor.predict(drive.image(frame), sparse)


def evaluate_drive(predictor: DepthPredictor, drive: Drive, frames: Sequence[int] | None = None,
                   gt_source: str = "auto", progress: Callable[[int], None] | None = None) -> Evaluation:
    """Metrics over ``frames`` (default: every frame with an image and a scan)."""
    if frames is None:
        frames = sorted(set(drive.image_frames) & set(drive.scan_frames))
    if not frames:
        raise DataError(drive.path, "has no frame with both an image and a scan to evaluate")
    metric = MetricsAccumulator(rescale=False)
    rescaled = MetricsAccumulator(rescale=True)
    cdr = CDRAccumulator()
    sources: dict[str, int] = {}
    for f in frames:
        pred = predict_frame(predictor, drive, f)
        gt, kind = ground_truth_depth(drive, f, gt_source)
        sources[kind] = sources.get(kind, 0) + 1
        metric.update(pred, gt)
        rescaled.update(pred, gt)
        cdr.add(pred, gt, drive.instances(f), key=f)
        if progress:
            progress(1)
    return Evaluation(metric.result(), rescaled.result(), cdr.curve(), len(cdr.ratios), len(frames), sources)
