"""Eigen depth metrics of one prediction against ground truth, and their average over a test set.

Protocol (Eigen et al., as used by Monodepth2 and LiDARTouch): Garg crop, valid ground truth in
(min_depth, max_depth), predictions clamped to [min_depth, max_depth]. Metric models are evaluated as
they are; relative models are rescaled per image by median(gt) / median(pred). The ratio
median(pred) / median(gt) is reported either way: close to 1 means the prediction is metric.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
# Fractions of (height, height, width, width): rows top..bottom, cols left..right.
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
CROPS = ("garg", "none")
MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0


def crop_mask(shape: tuple[int, int], crop: str = "garg") -> np.ndarray:
    """(H, W) bool: the pixels the evaluation looks at. Garg bounds are truncated to int as in the
    reference evaluation scripts."""
    if crop not in CROPS:
        raise ValueError(f"crop must be one of {CROPS}, not {crop!r}")
    h, w = shape
    if crop == "none":
        return np.ones((h, w), dtype=bool)
    top, bottom = int(GARG_CROP[0] * h), int(GARG_CROP[1] * h)
    left, right = int(GARG_CROP[2] * w), int(GARG_CROP[3] * w)
    mask = np.zeros((h, w), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


def evaluation_mask(gt: np.ndarray, crop: str = "garg", min_depth: float = MIN_DEPTH,
                    max_depth: float = MAX_DEPTH) -> np.ndarray:
    """(H, W) bool: pixels inside the crop whose ground truth lies in (min_depth, max_depth)."""
    gt = np.asarray(gt)
    with np.errstate(invalid="ignore"):
        valid = (gt > min_depth) & (gt < max_depth)
    return valid & crop_mask(gt.shape, crop)


@dataclass(frozen=True)
class EigenErrors:
    """The seven Eigen metrics: rmse in metres, a1..a3 fractions of pixels, the rest unitless."""

    abs_rel: float
    sq_rel: float
    rmse: float
    rmse_log: float
    a1: float
    a2: float
    a3: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


@dataclass(frozen=True)
class DepthMetrics(EigenErrors):
    """Eigen metrics of one image."""

    scale_ratio: float  # median(pred) / median(gt) on the valid pixels, before any rescaling
    valid_pixels: int


def _errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """The seven metrics of 1-D float64 arrays of matching valid depths (metres)."""
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


def compute_depth_metrics(pred: np.ndarray, gt: np.ndarray, crop: str = "garg", rescale: bool = False,
                          min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH) -> DepthMetrics | None:
    """Metrics of an (H, W) predicted depth against (H, W) ground truth, both metres (0 = no GT).

    The caller resizes the prediction to the ground-truth size. ``rescale`` multiplies the
    prediction by median(gt) / median(pred) first (relative models). Returns None when the image
    has no valid ground-truth pixel, so averages never count it.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} must be the same (H, W)")
    mask = evaluation_mask(gt, crop, min_depth, max_depth)
    n = int(mask.sum())
    if n == 0:
        return None
    p, g = pred[mask], gt[mask]
    if np.isnan(p).any():
        raise ValueError(f"prediction holds {int(np.isnan(p).sum())} NaN values on valid pixels")
    med_p, med_g = float(np.median(p)), float(np.median(g))
    ratio = med_p / med_g
    if rescale:
        if not (np.isfinite(med_p) and med_p > 0):
            raise ValueError(f"cannot rescale: median prediction is {med_p}")
        p = p * (med_g / med_p)
    p = np.clip(p, min_depth, max_depth)
    return DepthMetrics(**_errors(p, g), scale_ratio=ratio, valid_pixels=n)


@dataclass(frozen=True)
class MetricsSummary(EigenErrors):
    """Per-image metrics averaged over the ``count`` images that had valid ground truth.

    ``skipped``: images without any valid GT pixel (not in the averages). ``scale_ratio_median``:
    median over images of median(pred) / median(gt).
    """

    scale_ratio_median: float
    count: int
    skipped: int


@dataclass
class MetricsAccumulator:
    """Averages per-image metrics over images with valid ground truth.

    The mean divides by the number of images that were evaluated, never by the number of images
    seen or a batch size (a pitfall of public evaluation code).
    """

    crop: str = "garg"
    rescale: bool = False
    min_depth: float = MIN_DEPTH
    max_depth: float = MAX_DEPTH
    _sums: dict[str, float] = field(default_factory=lambda: dict.fromkeys(METRIC_NAMES, 0.0))
    _ratios: list[float] = field(default_factory=list)
    count: int = 0
    skipped: int = 0

    def add(self, metrics: DepthMetrics | None) -> None:
        """Add one image's metrics; None (no valid GT) is counted as skipped."""
        if metrics is None:
            self.skipped += 1
            return
        for k in METRIC_NAMES:
            self._sums[k] += getattr(metrics, k)
        self._ratios.append(metrics.scale_ratio)
        self.count += 1

    def update(self, pred: np.ndarray, gt: np.ndarray) -> list[DepthMetrics | None]:
        """Evaluate and add an (H, W) image or a (B, H, W) batch; returns the per-image metrics."""
        pred, gt = np.asarray(pred), np.asarray(gt)
        if pred.ndim == 2:
            pred, gt = pred[None], gt[None]
        if pred.shape != gt.shape or pred.ndim != 3:
            raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} must be (B, H, W) alike")
        out = []
        for p, g in zip(pred, gt, strict=True):
            m = compute_depth_metrics(p, g, self.crop, self.rescale, self.min_depth, self.max_depth)
            self.add(m)
            out.append(m)
        return out

    def result(self) -> MetricsSummary:
        """The averages (NaN when no image had valid ground truth)."""
        if self.count == 0:
            means = dict.fromkeys(METRIC_NAMES, float("nan"))
            ratio = float("nan")
        else:
            means = {k: v / self.count for k, v in self._sums.items()}
            ratio = float(np.median(self._ratios))
        return MetricsSummary(**means, scale_ratio_median=ratio, count=self.count, skipped=self.skipped)


def format_metrics_table(rows: dict[str, MetricsSummary]) -> str:
    """A Markdown table with one row per named summary."""
    head = "| model | " + " | ".join(METRIC_NAMES) + " | scale | images |"
    sep = "|---" * (len(METRIC_NAMES) + 3) + "|"
    lines = [head, sep]
    for name, s in rows.items():
        vals = " | ".join(f"{getattr(s, k):.3f}" for k in METRIC_NAMES)
        lines.append(f"| {name} | {vals} | {s.scale_ratio_median:.3f} | {s.count} |")
    return "\n".join(lines)
