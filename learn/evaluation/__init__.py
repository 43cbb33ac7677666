"""Evaluation of depth networks: Eigen metrics and the CDR curve (the ground truth of a frame, from
learn.data.ground_truth, re-exported)."""

from learn.data.ground_truth import GT_SOURCES, ground_truth_depth, scan_ground_truth
from learn.evaluation.cdr import (
    TAUS,
    CDRAccumulator,
    CDRParams,
    MaskRatio,
    MaskStats,
    cdr_curve,
    format_cdr_table,
    frame_mask_ratios,
    mask_ratios,
    plot_cdr,
    read_cdr_csv,
    write_cdr_csv,
)
from learn.evaluation.metrics import (
    METRIC_NAMES,
    DepthMetrics,
    EigenErrors,
    MetricsAccumulator,
    MetricsSummary,
    compute_depth_metrics,
    crop_mask,
    evaluation_mask,
    format_metrics_table,
)

__all__ = [
    "GT_SOURCES",
    "METRIC_NAMES",
    "TAUS",
    "CDRAccumulator",
    "CDRParams",
    "DepthMetrics",
    "EigenErrors",
    "MaskRatio",
    "MaskStats",
    "MetricsAccumulator",
    "MetricsSummary",
    "cdr_curve",
    "compute_depth_metrics",
    "crop_mask",
    "evaluation_mask",
    "format_cdr_table",
    "format_metrics_table",
    "frame_mask_ratios",
    "ground_truth_depth",
    "mask_ratios",
    "plot_cdr",
    "read_cdr_csv",
    "scan_ground_truth",
    "write_cdr_csv",
]
