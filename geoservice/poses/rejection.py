"""Outlier rejection of the relative poses of a drive: on their length, and on the whole motion.

The rules run in this order on the successful PnP poses, each on what the previous ones kept:

1. **Length** (the paper's appendix): a pose is rejected (``rejected_by_median``) when its translation
   magnitude is too far from the median over the poses of the same frame offset (|t| grows with it),
   over a centred window of target frames (``window``; 0 = the whole drive, the paper's choice), so that
   a drive that slows down or stops is not rejected wholesale::

       | |t| - median | > max(band_rel * median, band_abs)

2. **Direction** (``rejected_by_direction``): a pose of about the right length can still point the wrong
   way. At 10 Hz the motion changes slowly, so the direction of t is compared with the median direction
   of the poses of the same offset at the ``2 * direction_window`` nearest targets (itself left out);
   rejected when the angle is beyond ``direction_deg`` and moves the step's end by more than
   ``direction_m`` (the direction of a short step is noisy and its error small), in rounds that take
   the worst of a neighbourhood first. Steps shorter than ``direction_min_m`` (a car that stops) have
   no direction and are neither judged nor neighbours.
3. **Forward-backward consistency** (``rejected_by_consistency``): when both T(t->s) and T(s->t) were
   estimated, T(t->s) T(s->t) is the identity; beyond ``max(consistency_rel * |t|, consistency_m)`` or
   ``consistency_deg`` one of the two is wrong. The one that agrees worse with its neighbours (the
   direction rule's angle; then the fewer inliers) is rejected, the other kept.
4. **OXTS** (``rejected_by_oxts``), when the build has OXTS priors: the pose against the relative motion
   of the OXTS poses, beyond ``max(oxts_rel * |t_oxts|, oxts_m)`` or ``oxts_deg``.

A kept pose with fewer than ``trusted_inliers`` inliers is marked ``few_inliers``: measured on a
synthetic drive with exact poses, below 10 inliers a PnP covariance stops describing the pose's error
(the error in its own standard deviations: p90 20-23 below 10, 8 at 10-12, 3 at 16-20) and a third
of those poses are off by more than 0.3 m. The mark says so to whoever reads the cache; the rules and
the robust pass judge such poses like any other.

The thresholds were set from the spread measured on the shared drives (docs/geometry.md#rejection):
good poses stay many times inside them, and the outliers they are for (a wrong direction of 30 degrees
or more) far outside.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from geoservice.geometry.se3 import relative, rotation_angle, rotation_error_deg, translation_error
from geoservice.types import PoseStatus, RelativePose

# Not in RejectionParams, whose every field is recorded in a pose cache (a new field would make every
# existing cache refuse the build's parameters): the direction rule's rounds (each rejects the worst
# of a neighbourhood: a bound on the loop, not a tuned value) and the direction difference under which two
# contradicting poses are told apart by their inliers instead (the spread of good poses' directions
# at 10 Hz is below a degree).
DIRECTION_ROUNDS = 10
TIE_DEG = 1.0


@dataclass(frozen=True)
class RejectionParams:
    """band_rel, band_abs (m), window (targets): the length rule; direction_deg, direction_window
    (targets on each side), direction_min_m: the direction rule; consistency_m, consistency_deg: the
    forward-backward rule; oxts_rel, oxts_m, oxts_deg: the OXTS rule (only with OXTS priors)."""

    band_rel: float = 0.3
    band_abs: float = 0.1
    window: int = 21
    direction_deg: float = 15.0
    direction_m: float = 0.1
    direction_window: int = 3
    direction_min_m: float = 0.05
    consistency_rel: float = 0.15
    consistency_m: float = 0.15
    consistency_deg: float = 1.5
    oxts_rel: float = 0.25
    oxts_m: float = 0.25
    oxts_deg: float = 1.5
    trusted_inliers: int = 10


def _kept(poses: list[RelativePose]) -> list[int]:
    return [i for i, p in enumerate(poses) if p.status == PoseStatus.OK and p.T is not None]


def _by_offset(poses: list[RelativePose]) -> dict[int, list[int]]:
    """Indices of the kept poses per signed offset (source - target), in target order."""
    groups: dict[int, list[int]] = {}
    for i in _kept(poses):
        groups.setdefault(poses[i].source - poses[i].target, []).append(i)
    return {o: sorted(idx, key=lambda i: poses[i].target) for o, idx in groups.items()}


def _length_rule(out: list[RelativePose], params: RejectionParams) -> None:
    groups: dict[int, list[int]] = {}
    for i in _kept(out):
        groups.setdefault(abs(out[i].source - out[i].target), []).append(i)
    for idx in groups.values():
        targets = np.array([out[i].target for i in idx])
        norms = np.array([out[i].translation_norm for i in idx])
        for i, t in zip(idx, targets, strict=True):
            near = np.abs(targets - t) <= params.window // 2 if params.window > 0 else slice(None)
            med = float(np.median(norms[near]))
            if abs(out[i].translation_norm - med) > max(params.band_rel * med, params.band_abs):
                out[i] = replace(out[i], status=PoseStatus.REJECTED_BY_MEDIAN,
                                 reason=f"|t| = {out[i].translation_norm:.3f} m, median {med:.3f} m")


def direction_deviations(poses: list[RelativePose], params: RejectionParams = RejectionParams()
                         ) -> dict[int, float]:
    """Index -> angle (degrees) between the translation of each kept pose and the median direction of
    its ``2 * direction_window`` nearest neighbours by target among the kept poses of the same offset
    (itself left out; at the ends of a drive they lie on one side). Poses shorter than
    ``direction_min_m`` are neither judged nor neighbours."""
    dev: dict[int, float] = {}
    n_near = 2 * params.direction_window
    for idx in _by_offset(poses).values():
        t = np.array([poses[i].T[:3, 3] for i in idx])
        norm = np.linalg.norm(t, axis=1)
        long = np.nonzero(norm >= params.direction_min_m)[0]
        if len(long) < 2:
            continue
        unit = t[long] / norm[long, None]
        targets = np.array([poses[idx[k]].target for k in long])
        for a, k in enumerate(long):
            order = np.argsort(np.abs(targets - targets[a]), kind="stable")
            near = [b for b in order[:n_near + 1] if b != a][:n_near]
            med = np.median(unit[near], axis=0)
            if np.linalg.norm(med) < 1e-9:
                continue
            cos = float(unit[a] @ med / np.linalg.norm(med))
            dev[idx[k]] = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return dev


def _direction_rule(out: list[RelativePose], params: RejectionParams) -> dict[int, float]:
    """Rejects in rounds: each round the poses beyond the limits that deviate most among the poses of
    their offset within ``direction_window`` targets, so that two outliers side by side do not make
    their good neighbours look wrong. Returns the deviations of the poses it kept."""
    for _ in range(DIRECTION_ROUNDS):
        dev = direction_deviations(out, params)
        beyond = {}
        for i, angle in dev.items():
            moved = 2.0 * out[i].translation_norm * np.sin(np.radians(angle) / 2.0)
            if angle > params.direction_deg and moved > params.direction_m:
                beyond[i] = (angle, moved)
        worst = [i for i, (angle, _) in beyond.items()
                 if all(angle >= beyond[j][0] for j in beyond
                        if out[j].source - out[j].target == out[i].source - out[i].target
                        and abs(out[j].target - out[i].target) <= params.direction_window)]
        if not worst:
            return dev
        for i in worst:
            angle, moved = beyond[i]
            out[i] = replace(out[i], status=PoseStatus.REJECTED_BY_DIRECTION,
                             reason=f"direction {angle:.1f} deg ({moved:.2f} m) from its neighbours' (limits "
                                    f"{params.direction_deg:g} deg, {params.direction_m:g} m)")
    return direction_deviations(out, params)


def loop_residual(T_ts: np.ndarray, T_st: np.ndarray) -> tuple[float, float]:
    """How far T(t->s) T(s->t) is from the identity: (translation m, rotation degrees)."""
    E = T_ts @ T_st
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))


def _worse(out: list[RelativePose], i: int, j: int, dev: dict[int, float]) -> int:
    """The worse of two poses that contradict each other: the one whose direction departs more from its
    neighbours' where that differs by over :data:`TIE_DEG`, otherwise the one with fewer inliers, then
    the larger reprojection RMSE."""
    a, b = dev.get(i), dev.get(j)
    if a is not None and b is not None and abs(a - b) > TIE_DEG:
        return i if a > b else j
    return min((i, j), key=lambda k: (out[k].inliers, -out[k].rmse_px))


def _consistency_rule(out: list[RelativePose], params: RejectionParams, dev: dict[int, float]) -> None:
    at = {(out[i].target, out[i].source): i for i in _kept(out)}
    for (t, s), i in sorted(at.items()):
        j = at.get((s, t))
        if j is None or t > s or out[i].status != PoseStatus.OK or out[j].status != PoseStatus.OK:
            continue
        m, deg = loop_residual(out[i].T, out[j].T)
        limit = max(params.consistency_rel * 0.5 * (out[i].translation_norm + out[j].translation_norm),
                    params.consistency_m)
        if m <= limit and deg <= params.consistency_deg:
            continue
        worse = _worse(out, i, j, dev)
        other = out[j if worse == i else i]
        out[worse] = replace(out[worse], status=PoseStatus.REJECTED_BY_CONSISTENCY,
                             reason=f"with {other.target}->{other.source}: {m:.3f} m, {deg:.2f} deg from the "
                                    f"identity (limits {limit:.3f} m, {params.consistency_deg:g} deg)")


def _oxts_rule(out: list[RelativePose], params: RejectionParams, reference: dict[int, np.ndarray]) -> None:
    for i in _kept(out):
        p = out[i]
        if p.target not in reference or p.source not in reference:
            continue
        T_ref = relative(reference[p.target], reference[p.source])
        m, deg = translation_error(p.T, T_ref), rotation_error_deg(p.T, T_ref)
        limit = max(params.oxts_rel * float(np.linalg.norm(T_ref[:3, 3])), params.oxts_m)
        if m > limit or deg > params.oxts_deg:
            why = f"{m:.3f} m, {deg:.2f} deg from OXTS (limits {limit:.3f} m, {params.oxts_deg:g} deg)"
            out[i] = replace(p, status=PoseStatus.REJECTED_BY_OXTS, reason=why)


def reject_outliers(poses: list[RelativePose], params: RejectionParams = RejectionParams(),
                    oxts: dict[int, np.ndarray] | None = None) -> list[RelativePose]:
    """The same poses with method "filtered", the rules of the module applied in order; a rejected
    pose keeps its T (for inspection) and says why in ``reason``; failures stay failures. ``oxts``:
    T_world_cam per frame from OXTS, for the OXTS rule (None: not applied)."""
    out = [replace(p, method="filtered") for p in poses]
    _length_rule(out, params)
    dev = _direction_rule(out, params)
    _consistency_rule(out, params, dev)
    if oxts is not None:
        _oxts_rule(out, params, oxts)
    for i in _kept(out):
        if out[i].inliers < params.trusted_inliers:
            out[i] = replace(out[i], status=PoseStatus.FEW_INLIERS,
                             reason=f"{out[i].inliers} inliers (under {params.trusted_inliers}): its covariance "
                                    "says little about its error")
    return out


def reject_by_translation_median(poses: list[RelativePose], params: RejectionParams = RejectionParams()
                                 ) -> list[RelativePose]:
    """The length rule alone (the paper's), with method "filtered"."""
    out = [replace(p, method="filtered") for p in poses]
    _length_rule(out, params)
    return out
