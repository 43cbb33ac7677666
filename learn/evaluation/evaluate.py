"""Evaluation of a checkpoint on drives or a split: Eigen metrics (metric and median-rescaled) and CDR.

Predictions are made exactly as ``lidartouch predict`` makes them (the image at its own size, its
N-beam LiDAR when the model takes it), then compared with the ground truth of each frame: the
drive's KITTI depth PNGs, or else its 64-beam scan projected into the image (camera z).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.errors import DataError
from geoservice.fileio import atomic_write_text
from geoservice.kitti.drive import Drive
from learn.data.ground_truth import find_ground_truth
from learn.deploy.inference import DepthPredictor
from learn.evaluation.cdr import CDRAccumulator
from learn.evaluation.metrics import METRIC_NAMES, DepthMetrics, MetricsAccumulator, MetricsSummary


@dataclass(frozen=True)
class FrameResult:
    """One evaluated frame: its metrics without rescaling (None: no valid ground-truth pixel)."""

    drive: str
    frame: int
    gt_source: str
    metrics: DepthMetrics | None


@dataclass
class Evaluation:
    """metric / rescaled: the Eigen metrics averaged over the frames with ground truth; frames: how
    many were predicted; no_gt: (drive, frame) of those without any ground truth (not averaged)."""

    metric: MetricsSummary
    rescaled: MetricsSummary
    cdr: dict[float, float]
    cdr_masks: int
    frames: int
    gt_sources: dict[str, int] = field(default_factory=dict)
    per_frame: list[FrameResult] = field(default_factory=list)
    no_gt: list[tuple[str, int]] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"metric": self.metric.as_dict(), "rescaled": self.rescaled.as_dict(),
                "cdr": {f"{k:.1f}": v for k, v in self.cdr.items()}, "cdr_masks": self.cdr_masks,
                "frames": self.frames, "gt_sources": self.gt_sources,
                "no_ground_truth": [{"drive": d, "frame": f} for d, f in self.no_gt]}


def predict_frame(predictor: DepthPredictor, drive: Drive, frame: int) -> np.ndarray:
    """(H, W) float32 metres of one frame of a drive, with its LiDAR when the model needs it."""
    return predictor.predict(drive.image(frame), predictor.drive_lidar(drive, frame), drive.calibration.K)


class _Scores:
    """What one predictor's evaluation accumulates, frame by frame."""

    def __init__(self) -> None:
        self.metric = MetricsAccumulator(rescale=False)
        self.rescaled = MetricsAccumulator(rescale=True)
        self.cdr = CDRAccumulator()
        self.sources: dict[str, int] = {}
        self.rows: list[FrameResult] = []

    def add(self, drive: Drive, frame: int, kind: str, pred: np.ndarray, gt: np.ndarray) -> None:
        self.sources[kind] = self.sources.get(kind, 0) + 1
        self.rows.append(FrameResult(drive.name, frame, kind, self.metric.update(pred, gt)[0]))
        self.rescaled.update(pred, gt)
        self.cdr.add(pred, gt, drive.instances(frame), key=(drive.name, frame))

    def result(self, no_gt: list[tuple[str, int]]) -> Evaluation:
        return Evaluation(self.metric.result(), self.rescaled.result(), self.cdr.curve(), len(self.cdr.ratios),
                          len(self.rows), self.sources, self.rows, list(no_gt))


def evaluate_each(predictors: Sequence[DepthPredictor], items: Sequence[tuple[Drive, int]], gt_source: str = "auto",
                  progress: Callable[[int], None] | None = None) -> list[Evaluation]:
    """:func:`evaluate_frames` of each of ``predictors`` on the same ``items``, reading each frame's
    image, ground truth and sparse depth (per beam count) once for all of them."""
    if not items:
        raise ValueError("no frame to evaluate")
    scores = [_Scores() for _ in predictors]
    no_gt: list[tuple[str, int]] = []
    for drive, f in items:
        gt, kind = find_ground_truth(drive, f, gt_source)
        if gt is None:
            no_gt.append((drive.name, f))
        else:
            image, sparse = drive.image(f), {}
            for predictor, score in zip(predictors, scores, strict=True):
                if hasattr(predictor, "predict_at"):   # it needs the drive's other frames
                    score.add(drive, f, kind, predictor.predict_at(drive, f), gt)
                    continue
                lidar = None
                if predictor.needs_lidar:
                    beams = predictor.spec.beams
                    if beams not in sparse:
                        sparse[beams] = frame_sparse_depth(drive, f, SparsifyParams(beams=beams))[0]
                    lidar = sparse[beams]
                score.add(drive, f, kind, predictor.predict(image, lidar, drive.calibration.K), gt)
        if progress:
            progress(1)
    return [score.result(no_gt) for score in scores]


def evaluate_frames(predictor: DepthPredictor, items: Sequence[tuple[Drive, int]], gt_source: str = "auto",
                    progress: Callable[[int], None] | None = None) -> Evaluation:
    """Metrics over the (drive, frame) ``items``, in order. A frame whose requested ground truth is
    not on disk (``improved`` without its PNG) is predicted nowhere and listed in ``no_gt``; one whose
    ground truth has no valid pixel in the crop is counted as skipped by the summaries."""
    return evaluate_each([predictor], items, gt_source, progress)[0]


def evaluate_drive(predictor: DepthPredictor, drive: Drive, frames: Sequence[int] | None = None,
                   gt_source: str = "auto", progress: Callable[[int], None] | None = None) -> Evaluation:
    """Metrics over ``frames`` of one drive (default: every frame with an image and a scan)."""
    if frames is None:
        frames = drive.paired_frames
    if not frames:
        raise DataError(drive.path, "has no frame with both an image and a scan to evaluate")
    return evaluate_frames(predictor, [(drive, f) for f in frames], gt_source, progress)


def write_per_frame_csv(path: str | Path, evaluation: Evaluation) -> None:
    """One row per evaluated frame (drive, frame, ground truth, the metrics without rescaling, the
    scale ratio, valid pixels; empty metrics where the frame had no valid pixel), then the frames
    without ground truth."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["drive", "frame", "gt", *METRIC_NAMES, "scale_ratio", "valid_pixels"])
    for r in evaluation.per_frame:
        m = r.metrics
        values = [""] * (len(METRIC_NAMES) + 2) if m is None else [
            *(f"{getattr(m, k):.6f}" for k in METRIC_NAMES), f"{m.scale_ratio:.6f}", m.valid_pixels]
        w.writerow([r.drive, r.frame, r.gt_source, *values])
    for d, f in evaluation.no_gt:
        w.writerow([d, f, "none", *([""] * (len(METRIC_NAMES) + 2))])
    atomic_write_text(path, buf.getvalue())
