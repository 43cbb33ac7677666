"""A drive's pose build finished: its filtered and smoothed poses from the PnP poses in the cache, and
the report of the build."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from geoservice.poses.cache import PoseCache
from geoservice.poses.estimate import PoseBuildParams
from geoservice.poses.plan import DrivePlan
from geoservice.poses.rejection import reject_outliers
from geoservice.poses.smoothing import smooth
from geoservice.types import PoseStatus, RelativePose


def finalize_drive(cache: PoseCache, plan: DrivePlan, params: PoseBuildParams) -> None:
    """Filtered and smoothed poses of a drive whose PnP poses are all in the cache."""
    drive = plan.drive
    pnp = [p for _, p in cache.poses(drive.name, "pnp", requested_only=False)]
    wanted = set(plan.pairs)
    pnp = [p for p in pnp if (p.target, p.source) in wanted]
    priors = drive.oxts_camera_poses() if params.oxts_priors else None
    filtered = reject_outliers(pnp, params.rejection, priors)
    smoothed: list[RelativePose] = []
    trajectory = None
    if params.smooth == "gtsam":
        result = smooth(plan.frames, filtered, plan.pairs, priors, params.smoothing)
        trajectory = result.poses
        by_pair = {(p.target, p.source): p for p in filtered}
        for t, s in plan.pairs:
            if (t, s) in result.pairs:
                T, cov = result.pairs[(t, s)]
                smoothed.append(replace(by_pair[(t, s)], T=T, covariance=cov, method="smoothed",
                                        **smoothed_status(by_pair[(t, s)], result.dropped.get((t, s)), params)))
    cache.replace_stage(drive.name, filtered, smoothed, trajectory, set(plan.requested))


def smoothed_status(filtered: RelativePose, dropped_sigma: float | None, params: PoseBuildParams) -> dict:
    """The status and reason of a pair's smoothed pose: its filtered one's where the graph used it,
    ``dropped_by_smoothing`` where the robust pass dropped it, ``smoothed`` where it had none."""
    if dropped_sigma is not None:
        return {"status": PoseStatus.DROPPED_BY_SMOOTHING,
                "reason": f"{dropped_sigma:.1f} standard deviations from the graph (limit "
                          f"{params.smoothing.robust_sigma:g}): dropped, the pose is the graph's"}
    if filtered.usable:
        return {"status": filtered.status, "reason": filtered.reason}
    return {"status": PoseStatus.SMOOTHED, "reason": f"filled by the pose graph ({filtered.status})"}


@dataclass
class DriveReport:
    drive: str
    pairs: int = 0
    ok: int = 0
    failed: int = 0
    rejected: int = 0
    dropped: int = 0
    filled: int = 0
    median_t: float = float("nan")
    seconds: float = 0.0
    computed: int = 0
    failures: list[str] = field(default_factory=list)


def drive_report(cache: PoseCache, plan: DrivePlan, seconds: float, computed: int) -> DriveReport:
    name = plan.drive.name
    pnp = [p for _, p in cache.poses(name, "pnp")]
    filt = {(p.target, p.source): p for _, p in cache.poses(name, "filtered")}
    sm = [p for _, p in cache.poses(name, "smoothed")]
    ok = [p for p in pnp if p.status == PoseStatus.OK]
    return DriveReport(
        drive=name, pairs=len(plan.requested), ok=len(ok), failed=len(pnp) - len(ok),
        rejected=sum(PoseStatus(p.status).rejected for p in filt.values()),
        dropped=sum(p.status == PoseStatus.DROPPED_BY_SMOOTHING for p in sm),
        filled=sum(p.status == PoseStatus.SMOOTHED for p in sm),
        median_t=float(np.median([p.translation_norm for p in ok])) if ok else float("nan"),
        seconds=seconds, computed=computed,
        failures=[f"{p.target}->{p.source}: {p.status} ({p.reason})" for p in pnp if p.status != PoseStatus.OK])
