"""Pose evaluation: the reference trajectory of a drive and the errors of relative poses against it.

A reference is T_world_cam of the colour camera per frame: the drive's ground-truth poses (KITTI
odometry ``poses/NN.txt``, a synthetic drive's ``poses.txt``), its OXTS records, or a KITTI poses
file given by the user (cam0 poses, as KITTI writes them). A relative pose T (target camera ->
source camera) is compared with ``inv(T_world_source) @ T_world_target`` of the reference.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.geometry.se3 import invert, rotation_error_deg, translation_error
from geoservice.kitti.drive import Drive, open_drive
from geoservice.kitti.formats import read_poses_file
from geoservice.poses.cache import PoseCache
from geoservice.types import POSE_METHODS, PoseMethod, PoseStatus, RelativePose

# Named references; anything else given as a reference is a KITTI poses file.
REFERENCES = ("auto", "gt", "oxts")
# The error above which a pose counts as an outlier in the summaries, metres.
OUTLIER_M = 0.5


@dataclass(frozen=True)
class Reference:
    """T_world_cam (4, 4) of the colour camera per frame, and where it comes from."""

    poses: dict[int, np.ndarray]
    name: str


def reference_poses(drive: Drive, how: str = "auto") -> Reference:
    """The reference ``how`` of a drive: "gt", "oxts", "auto" (ground truth when present, else OXTS)
    or the path of a KITTI poses file of the drive's cam0. DataError when the drive lacks it."""
    if how in ("auto", "gt"):
        gt = drive.ground_truth_poses()
        if gt is not None:
            return Reference(gt, "ground truth")
        if how == "gt":
            raise DataError(drive.path, "has no ground-truth poses file")
    if how in ("auto", "oxts"):
        ox = drive.oxts_camera_poses()
        if ox is not None:
            return Reference(ox, "oxts")
        raise DataError(drive.path, "has neither ground-truth poses nor OXTS to compare with" if how == "auto"
                        else "has no OXTS records (or no IMU calibration)")
    return Reference(drive.colour_camera_poses(read_poses_file(how)), Path(how).name)


@dataclass(frozen=True)
class PairError:
    """Errors of one relative pose: |t - t_ref| (m), rotation angle (deg), |t| / |t_ref|."""

    drive: str
    target: int
    source: int
    translation_m: float
    rotation_deg: float
    magnitude_ratio: float


def pair_error(drive: str, p: RelativePose, reference: dict[int, np.ndarray]) -> PairError:
    """The errors of a usable pose whose frames are both in ``reference``."""
    T_ref = invert(reference[p.source]) @ reference[p.target]
    n_ref = float(np.linalg.norm(T_ref[:3, 3]))
    return PairError(drive, p.target, p.source, translation_error(p.T, T_ref), rotation_error_deg(p.T, T_ref),
                     p.translation_norm / n_ref if n_ref > 0 else float("nan"))


def pair_errors(poses: list[tuple[str, RelativePose]], reference: dict[str, dict[int, np.ndarray]]
                ) -> tuple[list[PairError], int]:
    """Errors of the usable (drive, pose) rows against each drive's reference, and how many rows had no
    usable pose. Rows whose frames the reference does not have are left out of both."""
    out, missing = [], 0
    for drive, p in poses:
        ref = reference.get(drive, {})
        if p.target not in ref or p.source not in ref:
            continue
        if not p.usable:
            missing += 1
            continue
        out.append(pair_error(drive, p, ref))
    return out, missing


@dataclass(frozen=True)
class ErrorSummary:
    """Median / p90 / max of the pose errors, and the count above ``threshold_m``; None where there
    is no usable pose."""

    pairs: int
    usable: int
    missing: int
    threshold_m: float = OUTLIER_M
    t_median_m: float | None = None
    t_p90_m: float | None = None
    t_max_m: float | None = None
    t_above_threshold: int | None = None
    r_median_deg: float | None = None
    r_p90_deg: float | None = None
    r_max_deg: float | None = None
    ratio_median: float | None = None


def summarize(errors: list[PairError], missing: int, threshold_m: float = OUTLIER_M) -> ErrorSummary:
    """The :class:`ErrorSummary` of ``errors`` (plus ``missing`` pairs without a usable pose)."""
    if not errors:
        return ErrorSummary(pairs=missing, usable=0, missing=missing, threshold_m=threshold_m)
    t = np.array([e.translation_m for e in errors])
    r = np.array([e.rotation_deg for e in errors])
    m = np.array([e.magnitude_ratio for e in errors])
    ratio = float(np.nanmedian(m)) if np.isfinite(m).any() else None
    return ErrorSummary(
        pairs=len(errors) + missing, usable=len(errors), missing=missing, threshold_m=threshold_m,
        t_median_m=float(np.median(t)), t_p90_m=float(np.percentile(t, 90)), t_max_m=float(t.max()),
        t_above_threshold=int((t > threshold_m).sum()),
        r_median_deg=float(np.median(r)), r_p90_deg=float(np.percentile(r, 90)), r_max_deg=float(r.max()),
        ratio_median=ratio)


@dataclass(frozen=True)
class FlaggedPair:
    """A requested pair whose PnP pose the rules rejected (stage filtered), the robust pass dropped
    (stage smoothed) or that was marked few_inliers, with the reason and the PnP pose's error against
    the reference (m, degrees; None without one): was the pose that was set aside wrong?"""

    drive: str
    target: int
    source: int
    stage: PoseMethod
    status: str
    reason: str
    pnp_translation_m: float | None
    pnp_rotation_deg: float | None


def flagged_pairs(cache: PoseCache, reference: dict[str, dict[int, np.ndarray]]) -> list[FlaggedPair]:
    """The :class:`FlaggedPair` rows of a cache, by drive, target, source and stage."""
    pnp = {(d, p.target, p.source): p for d, p in cache.poses(None, "pnp")}
    out = []
    for stage in ("filtered", "smoothed"):
        for d, p in cache.poses(None, stage):
            status = PoseStatus(p.status)
            if not (status.rejected or status in (PoseStatus.DROPPED_BY_SMOOTHING, PoseStatus.FEW_INLIERS)):
                continue
            if stage == "smoothed" and status == PoseStatus.FEW_INLIERS:
                continue  # the filtered row says it
            raw = pnp.get((d, p.target, p.source))
            ref = reference.get(d, {})
            err = (pair_error(d, raw, ref) if raw is not None and raw.T is not None and p.target in ref
                   and p.source in ref else None)
            out.append(FlaggedPair(d, p.target, p.source, stage, status.value, p.reason,
                                   None if err is None else err.translation_m,
                                   None if err is None else err.rotation_deg))
    return sorted(out, key=lambda f: (f.drive, f.target, f.source, f.stage))


@dataclass(frozen=True)
class CacheEvaluation:
    """The errors of every method of a pose cache against one reference, and the pairs set aside."""

    reference: str
    summaries: dict[PoseMethod, ErrorSummary]
    pairs: dict[PoseMethod, list[PairError]]
    flagged: list[FlaggedPair]

    def as_dict(self) -> dict:
        return {"reference": self.reference, "methods": {m: asdict(s) for m, s in self.summaries.items()},
                "pairs": {m: [asdict(e) for e in errors] for m, errors in self.pairs.items()},
                "flagged": [asdict(f) for f in self.flagged]}


def evaluate_cache(cache: PoseCache, how: str = "auto") -> CacheEvaluation:
    """Errors of the requested poses of every method of ``cache`` against the reference ``how`` of
    each of its drives (see :func:`reference_poses`; a poses file fits a cache of one drive)."""
    drives = cache.drives()
    if not drives:
        raise DataError(cache.path, "holds no drive")
    if how not in REFERENCES and len(drives) != 1:
        raise DataError(cache.path, f"holds {len(drives)} drives; a reference poses file fits a cache of one drive")
    reference, names = {}, set()
    for d in drives:
        ref = reference_poses(open_drive(d.path), how)
        reference[d.drive] = ref.poses
        names.add(ref.name)
    summaries, pairs = {}, {}
    for method in POSE_METHODS:
        errors, missing = pair_errors(cache.poses(None, method), reference)
        summaries[method] = summarize(errors, missing)
        pairs[method] = errors
    return CacheEvaluation("/".join(sorted(names)), summaries, pairs, flagged_pairs(cache, reference))
