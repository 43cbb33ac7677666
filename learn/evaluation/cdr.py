"""CDR, the catastrophic distance rate (LiDARTouch paper, section 7): how often a model places a
vehicle much farther than it is, the "infinite depth" failure on cars that move with the camera.

Per frame, every instance mask (vehicle id > 0 in the instance PNG) is filtered:

1. size: at least ``min_pixels`` pixels;
2. central band: the mask's centroid column lies within the central ``band_fraction`` of the image
   width, i.e. |mean column - (W - 1) / 2| <= band_fraction * W / 2 (the band where vehicles drive
   ahead of the camera);
3. approximate convexity: the mask dilated with a 10x10 square kernel 4 times (which closes small
   gaps left by occluders and edge noise) must be one region without holes whose Douglas-Peucker
   polygon (tolerance ``dp_epsilon`` times its perimeter) is convex. Masks of partly occluded
   vehicles are not, and their ground truth mixes the vehicle with the occluder.

For a kept mask k, R_k = mean over its pixels with valid ground truth of (D_hat - D) / D (signed:
positive = predicted too far). Masks without any valid GT pixel are skipped and counted as
``no_gt``. CDR(tau) = fraction of kept masks with R_k > tau, for tau = 0.1, 0.2, ..., 1.0.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from geoservice.fileio import atomic_write_bytes, atomic_write_text
from learn.evaluation.metrics import MAX_DEPTH, MIN_DEPTH

TAUS: tuple[float, ...] = tuple(round(0.1 * i, 1) for i in range(1, 11))
Curve = Mapping[float, float]


@dataclass(frozen=True)
class CDRParams:
    """Mask selection and ground-truth validity (GT in (min_depth, max_depth), prediction clamped
    to [min_depth, max_depth] as in the Eigen protocol)."""

    band_fraction: float = 0.2
    min_pixels: int = 20
    dilate_kernel: int = 10
    dilate_iterations: int = 4
    dp_epsilon: float = 0.02
    min_depth: float = MIN_DEPTH
    max_depth: float = MAX_DEPTH


class MaskRatio(NamedTuple):
    """A kept mask: its instance id, R_k (signed relative error) and the GT pixels it averaged."""

    instance_id: int
    ratio: float
    pixels: int


@dataclass
class MaskStats:
    """How many masks were seen and where each one that was not kept dropped out."""

    masks: int = 0
    too_small: int = 0
    off_centre: int = 0
    not_convex: int = 0
    no_gt: int = 0
    kept: int = 0

    def merge(self, other: MaskStats) -> None:
        for k in vars(self):
            setattr(self, k, getattr(self, k) + getattr(other, k))


def is_approximately_convex(mask: np.ndarray, params: CDRParams | None = None) -> bool:
    """Whether an (H, W) bool mask passes the dilation + Douglas-Peucker convexity test."""
    p = params or CDRParams()
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return False
    # Work on the bounding box padded by the full dilation reach, so the result does not depend on
    # where the image border is.
    pad = p.dilate_kernel * p.dilate_iterations + 2
    crop = mask[rows.min():rows.max() + 1, cols.min():cols.max() + 1].astype(np.uint8)
    crop = np.pad(crop, pad)
    grown = cv2.dilate(crop, np.ones((p.dilate_kernel, p.dilate_kernel), np.uint8), iterations=p.dilate_iterations)
    # RETR_CCOMP also returns holes: a ring has two contours and is not convex.
    contours, _ = cv2.findContours(grown, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if len(contours) != 1:
        return False
    contour = contours[0]
    poly = cv2.approxPolyDP(contour, p.dp_epsilon * cv2.arcLength(contour, True), True)
    return bool(cv2.isContourConvex(poly))


def _instance_pixels(instances: np.ndarray) -> Iterable[tuple[int, np.ndarray]]:
    """(id, flat pixel indices) of every id > 0, by one sort instead of one scan per id."""
    flat = instances.ravel()
    order = np.argsort(flat, kind="stable")
    ids, starts = np.unique(flat[order], return_index=True)
    ends = np.append(starts[1:], flat.size)
    for i, s, e in zip(ids, starts, ends, strict=True):
        if i > 0:
            yield int(i), order[s:e]


def frame_mask_ratios(pred: np.ndarray, gt: np.ndarray, instances: np.ndarray,
                      params: CDRParams | None = None) -> tuple[list[MaskRatio], MaskStats]:
    """R_k of the kept masks of one frame and the selection counts. See :func:`mask_ratios`."""
    p = params or CDRParams()
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    instances = np.asarray(instances)
    if not (pred.shape == gt.shape == instances.shape) or pred.ndim != 2:
        raise ValueError(f"prediction {pred.shape}, ground truth {gt.shape} and instances {instances.shape} "
                         "must be the same (H, W)")
    _h, w = instances.shape
    half_band = p.band_fraction * w / 2.0
    centre = (w - 1) / 2.0
    out: list[MaskRatio] = []
    stats = MaskStats()
    for inst, lin in _instance_pixels(instances):
        stats.masks += 1
        if lin.size < p.min_pixels:
            stats.too_small += 1
            continue
        if abs(float(np.mean(lin % w)) - centre) > half_band:
            stats.off_centre += 1
            continue
        if not is_approximately_convex(instances == inst, p):
            stats.not_convex += 1
            continue
        g = gt.flat[lin]
        valid = (g > p.min_depth) & (g < p.max_depth)
        if not valid.any():
            stats.no_gt += 1
            continue
        d = np.clip(pred.flat[lin][valid], p.min_depth, p.max_depth)
        g = g[valid]
        out.append(MaskRatio(inst, float(np.mean((d - g) / g)), int(valid.sum())))
        stats.kept += 1
    return out, stats


def mask_ratios(pred: np.ndarray, gt: np.ndarray, instances: np.ndarray,
                params: CDRParams | None = None) -> list[MaskRatio]:
    """(instance id, R_k, GT pixels) of every kept mask of one frame.

    pred, gt: (H, W) metres (gt 0 = none); instances: (H, W) int ids, 0 = background.
    """
    return frame_mask_ratios(pred, gt, instances, params)[0]


def cdr_curve(ratios: Iterable[float | MaskRatio], taus: Sequence[float] = TAUS) -> dict[float, float]:
    """CDR(tau): fraction (0..1) of masks with R_k > tau, for each tau; NaN without masks."""
    r = np.array([x.ratio if isinstance(x, MaskRatio) else float(x) for x in ratios], dtype=np.float64)
    if r.size == 0:
        return {float(t): float("nan") for t in taus}
    return {float(t): float(np.mean(r > t)) for t in taus}


@dataclass
class CDRAccumulator:
    """Collects the R_k of the kept masks over frames."""

    params: CDRParams = field(default_factory=CDRParams)
    stats: MaskStats = field(default_factory=MaskStats)
    records: list[tuple[Any, MaskRatio]] = field(default_factory=list)
    frames: int = 0

    def add(self, pred: np.ndarray, gt: np.ndarray, instances: np.ndarray | None, key: Any = None
            ) -> list[MaskRatio]:
        """Add one frame; ``key`` (e.g. (drive, frame)) is stored with its masks. A frame without
        instance masks (None) adds nothing."""
        if instances is None:
            return []
        kept, stats = frame_mask_ratios(pred, gt, instances, self.params)
        self.stats.merge(stats)
        self.records += [(key, m) for m in kept]
        self.frames += 1
        return kept

    @property
    def ratios(self) -> list[float]:
        return [m.ratio for _, m in self.records]

    def curve(self, taus: Sequence[float] = TAUS) -> dict[float, float]:
        return cdr_curve(self.ratios, taus)


def format_cdr_table(curves: Mapping[str, Curve]) -> str:
    """A Markdown table, one row per named curve, CDR in percent per tau."""
    taus = sorted({t for c in curves.values() for t in c})
    lines = ["| model | " + " | ".join(f"CDR({t:g})" for t in taus) + " |", "|---" * (len(taus) + 1) + "|"]
    for name, c in curves.items():
        cells = " | ".join(f"{100.0 * c[t]:.2f} %" if t in c else "" for t in taus)
        lines.append(f"| {name} | {cells} |")
    return "\n".join(lines)


def write_cdr_csv(path: str | Path, curves: Mapping[str, Curve]) -> None:
    """Atomically write ``model,tau,cdr`` rows (cdr a fraction, full float precision)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["model", "tau", "cdr"])
    for name, c in curves.items():
        for t in sorted(c):
            writer.writerow([name, repr(float(t)), repr(float(c[t]))])
    atomic_write_text(path, buf.getvalue())


def read_cdr_csv(path: str | Path) -> dict[str, dict[float, float]]:
    """The curves written by :func:`write_cdr_csv`."""
    out: dict[str, dict[float, float]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            out.setdefault(row["model"], {})[float(row["tau"])] = float(row["cdr"])
    return out


def plot_cdr(path: str | Path, curves: Mapping[str, Curve], title: str = "Catastrophic distance rate") -> None:
    """Write a PNG of CDR (percent) against tau, one line per named curve. Needs matplotlib."""
    try:
        # Imported here: matplotlib is optional, and the Agg canvas avoids pyplot's global backend.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError("plot_cdr needs matplotlib (pip install matplotlib)") from None
    fig = Figure(figsize=(6.0, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name, c in curves.items():
        taus = sorted(c)
        ax.plot(taus, [100.0 * c[t] for t in taus], marker="o", label=name)
    ax.set_xlabel("tau (relative overestimation R_k)")
    ax.set_ylabel("CDR (% of masks with R_k > tau)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if curves:
        ax.legend()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())
