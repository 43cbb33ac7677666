"""GTSAM pose-graph smoothing of the relative poses of a drive.

One Pose3 variable per frame (the colour camera, T_world_cam), one BetweenFactorPose3 per usable
relative pose, weighted by its PnP covariance (which holds its quality: the reprojection RMSE, the
number and geometry of its inliers) and wrapped in a Huber loss; optional OXTS priors (GPS position
and roll/pitch, yaw left free); Levenberg-Marquardt. A ``few_inliers`` pose keeps its covariance:
weighting those by the fallback sigmas or an inflated covariance was measured not to help
(docs/geometry.md#rejection).

Then a robust pass (iteratively re-weighted, with weights 0 or 1): a measurement whose whitened
residual in the optimised graph is beyond ``robust_sigma`` standard deviations, and the largest of
the measurements that share a frame with it, is dropped and the graph optimised again, until none is
left (at most ``robust_rounds`` rounds). Dropping one at a time per neighbourhood keeps a good
measurement that an outlier pulled off with it; a measurement is only dropped where other ones still
join its two frames (pairs +-2 beside +-1: ``--graph-offsets -2,2``), since a pair and its reverse
alone cannot say which of them is wrong. The graph yields a pose for every pair of frames in
it, including pairs whose PnP failed, was rejected or dropped, with a marginal covariance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from geoservice.geometry.se3 import invert
from geoservice.poses.trajectory import chain_poses
from geoservice.types import RelativePose


@dataclass(frozen=True)
class SmoothingParams:
    """cov_scale: PnP covariances come from reprojection residuals only (not depth errors), so they
    are inflated by this factor; sigma_floor_*: lower bounds of a factor's standard deviations;
    huber_k: Huber threshold in standard deviations; gap_sigma_*: the weak constant-velocity link
    that keeps consecutive frames without a usable pose connected; oxts_sigma_*: OXTS priors;
    robust_sigma: the whitened residual (standard deviations, the square root of its chi-square with
    6 degrees of freedom) beyond which the robust pass drops a measurement, robust_rounds: its most
    rounds (0: no robust pass). The good measurements of the shared drives stay within 10 (median
    0.9, docs/geometry.md#rejection); the outliers it is for are hundreds."""

    cov_scale: float = 4.0
    sigma_floor_rot: float = 2e-4
    sigma_floor_trans: float = 5e-3
    fallback_sigma_rot: float = 5e-3
    fallback_sigma_trans: float = 0.05
    huber_k: float = 1.345
    gap_sigma_rot: float = 0.05
    gap_sigma_trans: float = 0.5
    oxts_sigma_pos: float = 0.05
    oxts_sigma_rp: float = float(np.radians(0.1))
    oxts_sigma_yaw: float = float(np.radians(20.0))
    max_iterations: int = 100
    robust_sigma: float = 12.0
    robust_rounds: int = 5


@dataclass(frozen=True)
class SmoothingResult:
    """poses: T_world_cam per frame; pairs: (target, source) -> (T target->source, (6, 6) covariance
    or None); gap_links: consecutive frames that had no usable pose and were tied by the weak link;
    dropped: (target, source) -> whitened residual (standard deviations) of each measurement the
    robust pass dropped, when it was dropped."""

    poses: dict[int, np.ndarray]
    pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray | None]]
    gap_links: list[tuple[int, int]]
    error_before: float
    error_after: float
    dropped: dict[tuple[int, int], float] = field(default_factory=dict)


def _key(frame: int) -> int:
    return gtsam.symbol("x", int(frame))


class _FactorNoise:
    """The noise model of a relative-pose factor: its PnP covariance inflated and floored (or the
    fallback sigmas), under a Huber loss. What every factor shares is made once per graph: at
    ~18,000 factors (bench/poses.py's odometry trajectory) making it per factor took ~0.5 s."""

    def __init__(self, p: SmoothingParams) -> None:
        self.scale = p.cov_scale
        self.floor = np.diag([p.sigma_floor_rot ** 2] * 3 + [p.sigma_floor_trans ** 2] * 3)
        self.fallback = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([p.fallback_sigma_rot] * 3 + [p.fallback_sigma_trans] * 3))
        self.huber = gtsam.noiseModel.mEstimator.Huber.Create(p.huber_k)

    def gaussian(self, m: RelativePose):
        """The measurement's noise without the Huber loss (its residual is judged in it)."""
        if m.covariance is None:
            return self.fallback
        return gtsam.noiseModel.Gaussian.Covariance(self.scale * m.covariance + self.floor)

    def __call__(self, gaussian):
        return gtsam.noiseModel.Robust.Create(self.huber, gaussian)


def _initial_values(frames: list[int], chain: dict[int, np.ndarray], priors: dict[int, np.ndarray] | None
                    ) -> gtsam.Values:
    """OXTS poses where there are priors, else the chain of consecutive measurements."""
    initial = gtsam.Values()
    start = priors if priors is not None else chain
    for f in frames:
        initial.insert(_key(f), gtsam.Pose3(start[f] if f in start else chain[f]))
    return initial


def _gap_links(graph: gtsam.NonlinearFactorGraph, gaps: list[tuple[int, int]],
               step_of: dict[tuple[int, int], np.ndarray], params: SmoothingParams) -> None:
    """Weak links over gaps: the forward motion of the nearest consecutive pair that has one."""
    measured = sorted(step_of)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([params.gap_sigma_rot] * 3 + [params.gap_sigma_trans] * 3))
    for a, b in gaps:
        step = step_of[min(measured, key=lambda ab: abs(ab[0] - a))] if measured else np.eye(4)
        graph.add(gtsam.BetweenFactorPose3(_key(a), _key(b), gtsam.Pose3(step), noise))


def _anchor(graph: gtsam.NonlinearFactorGraph, frames: list[int], priors: dict[int, np.ndarray] | None,
            params: SmoothingParams) -> None:
    """OXTS priors on every frame that has one, or the first frame fixed at the origin."""
    if priors is None:
        graph.add(gtsam.PriorFactorPose3(_key(frames[0]), gtsam.Pose3(np.eye(4)),
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        return
    # camera axes: x right (pitch), y down (~yaw, left free), z forward (roll)
    sig = np.array([params.oxts_sigma_rp, params.oxts_sigma_yaw, params.oxts_sigma_rp] + [params.oxts_sigma_pos] * 3)
    prior_noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
    for f in frames:
        if f in priors:
            graph.add(gtsam.PriorFactorPose3(_key(f), gtsam.Pose3(priors[f]), prior_noise))


def _pair_poses(graph: gtsam.NonlinearFactorGraph, result: gtsam.Values, poses: dict[int, np.ndarray],
                wanted: list[tuple[int, int]], covariances: bool
                ) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray | None]]:
    """T target->source of every wanted pair of the optimised trajectory, with its marginal covariance."""
    marginals = gtsam.Marginals(graph, result) if covariances else None
    pairs = {}
    for t, s in wanted:
        if t not in poses or s not in poses:
            continue
        T_rel = invert(poses[s]) @ poses[t]
        cov = None
        if marginals is not None:
            joint = marginals.jointMarginalCovariance(gtsam.KeyVector([_key(s), _key(t)])).fullMatrix()
            J = np.hstack([-gtsam.Pose3(invert(T_rel)).AdjointMap(), np.eye(6)])
            cov = J @ joint @ J.T
        pairs[(t, s)] = (T_rel, cov)
    return pairs


def _optimise(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, params: SmoothingParams) -> gtsam.Values:
    lm_params = gtsam.LevenbergMarquardtParams()
    lm_params.setMaxIterations(params.max_iterations)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, lm_params).optimize()


def _connected(frames: list[int], edges) -> bool:
    """Whether the edges (frame pairs) join every frame into one graph (union-find)."""
    parent = {f: f for f in frames}

    def root(f: int) -> int:
        while parent[f] != f:
            parent[f] = parent[parent[f]]
            f = parent[f]
        return f

    for a, b in edges:
        parent[root(a)] = root(b)
    return len({root(f) for f in frames}) == 1


def _to_drop(kept: dict[tuple[int, int], gtsam.BetweenFactorPose3], values: gtsam.Values,
             frames: list[int], gaps: list[tuple[int, int]], params: SmoothingParams) -> dict[tuple[int, int], float]:
    """The measurements beyond ``robust_sigma`` that are also the largest residual among those that
    share a frame with them, and whose two frames stay joined without them and their reverse pair:
    (target, source) -> whitened residual. Where only a pair and its reverse join two frames, the
    graph cannot tell which of them is wrong (the residuals split their disagreement by their
    covariances; the larger one is often the good pose's): the rules of rejection decide there."""
    sigma = {pair: float(np.sqrt(2.0 * f.error(values))) for pair, f in kept.items()}
    worst_at: dict[int, float] = {}
    for (t, s), r in sigma.items():
        for f in (t, s):
            worst_at[f] = max(worst_at.get(f, 0.0), r)
    chosen: dict[tuple[int, int], float] = {}
    for (t, s), r in sorted(sigma.items(), key=lambda kv: -kv[1]):
        if r <= params.robust_sigma:
            break
        if r < worst_at[t] or r < worst_at[s]:
            continue
        left = [pair for pair in kept if pair not in chosen and {pair[0], pair[1]} != {t, s}]
        if _connected(frames, left + gaps):
            chosen[(t, s)] = r
    return chosen


def smooth(frames: list[int], measurements: list[RelativePose], wanted: list[tuple[int, int]],
           priors: dict[int, np.ndarray] | None = None, params: SmoothingParams = SmoothingParams(),
           covariances: bool = True) -> SmoothingResult:
    """Optimise the trajectory of ``frames`` from the usable ``measurements``; poses and marginal
    covariances for the ``wanted`` (target, source) pairs. ``priors``: T_world_cam per frame from
    OXTS (world = OXTS local frame); without them the first frame is the world origin."""
    frames = sorted(set(int(f) for f in frames))
    usable = {(m.target, m.source): m for m in measurements if m.usable and m.T is not None}
    walk = chain_poses({pair: m.T for pair, m in usable.items()}, frames)
    initial = _initial_values(frames, walk.poses, priors)

    noise = _FactorNoise(params)
    plain = {(t, s): gtsam.BetweenFactorPose3(_key(s), _key(t), gtsam.Pose3(m.T), noise.gaussian(m))
             for (t, s), m in usable.items() if t in walk.poses and s in walk.poses}
    fixed = gtsam.NonlinearFactorGraph()
    _gap_links(fixed, walk.gaps, walk.steps, params)
    _anchor(fixed, frames, priors, params)

    def graph_of(kept: dict) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        for (t, s), f in kept.items():
            graph.add(gtsam.BetweenFactorPose3(_key(s), _key(t), f.measured(), noise(f.noiseModel())))
        graph.push_back(fixed)
        return graph

    kept = dict(plain)
    graph = graph_of(kept)
    result = _optimise(graph, initial, params)
    dropped: dict[tuple[int, int], float] = {}
    for _ in range(params.robust_rounds):
        worst = _to_drop(kept, result, frames, walk.gaps, params)
        if not worst:
            break
        dropped.update(worst)
        kept = {pair: f for pair, f in kept.items() if pair not in worst}
        graph = graph_of(kept)
        result = _optimise(graph, result, params)
    poses = {f: result.atPose3(_key(f)).matrix() for f in frames}
    return SmoothingResult(poses=poses, pairs=_pair_poses(graph, result, poses, wanted, covariances),
                           gap_links=walk.gaps, error_before=float(graph.error(initial)),
                           error_after=float(graph.error(result)), dropped=dropped)
