"""One pair's pose as the batch build computes it: the parameters of a build (recorded in its cache),
a frame's SIFT features and target points, the RANSAC PnP pose of a pair."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Literal, get_args

import numpy as np

from geoservice.poses.features import FeatureParams, Features, detect_sift
from geoservice.poses.matching import MatchParams, TargetPoints, correspondences, target_points
from geoservice.poses.pnp import PnPParams, solve_pnp
from geoservice.poses.rejection import RejectionParams
from geoservice.poses.smoothing import SmoothingParams
from geoservice.types import RelativePose

# What the pose graph is smoothed with, as the command line and the service name it.
Smoother = Literal["gtsam", "none"]
SMOOTHERS: tuple[Smoother, ...] = get_args(Smoother)


@dataclass(frozen=True)
class PoseBuildParams:
    """Everything that decides the poses of a cache (recorded in it).

    offsets: the requested pairs (target, target + offset); graph_offsets: extra offsets computed
    only to strengthen the pose graph (e.g. +-2, +-3); smooth: "gtsam" or None; oxts_priors: GPS
    position and roll/pitch priors in the graph when the drive has OXTS.
    """

    beams: int | None = 4
    rings: tuple[int, ...] | None = None
    offsets: tuple[int, ...] = (-1, 1)
    graph_offsets: tuple[int, ...] = ()
    features: FeatureParams = field(default_factory=FeatureParams)
    match: MatchParams = field(default_factory=MatchParams)
    pnp: PnPParams = field(default_factory=PnPParams)
    rejection: RejectionParams = field(default_factory=RejectionParams)
    smooth: str | None = "gtsam"
    smoothing: SmoothingParams = field(default_factory=SmoothingParams)
    oxts_priors: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        d["rings"] = None if self.rings is None else list(self.rings)
        d["offsets"] = list(self.offsets)
        d["graph_offsets"] = list(self.graph_offsets)
        return d

    @classmethod
    def from_options(cls, beams: int = 4, offsets: Sequence[int] = (-1, 1), graph_offsets: Sequence[int] = (),
                     smooth: Smoother = "gtsam", oxts_priors: bool = False) -> PoseBuildParams:
        """The parameters of a build as ``lidartouch poses build`` and a pose job state them; the rest at
        their defaults."""
        if smooth not in SMOOTHERS:
            raise ValueError(f"smooth must be one of {SMOOTHERS}, not {smooth!r}")
        return cls(beams=int(beams), offsets=tuple(int(o) for o in offsets),
                   graph_offsets=tuple(int(o) for o in graph_offsets), smooth=None if smooth == "none" else smooth,
                   oxts_priors=bool(oxts_priors))

    @classmethod
    def from_dict(cls, d: dict) -> PoseBuildParams:
        return cls(beams=d["beams"], rings=None if d["rings"] is None else tuple(d["rings"]),
                   offsets=tuple(d["offsets"]), graph_offsets=tuple(d["graph_offsets"]),
                   # A cache of before the band existed computed SIFT on the whole image.
                   features=FeatureParams(**{"band_deg": None, **d["features"]}), match=MatchParams(**d["match"]),
                   pnp=PnPParams(**d["pnp"]), rejection=RejectionParams(**d["rejection"]), smooth=d["smooth"],
                   smoothing=SmoothingParams(**d["smoothing"]), oxts_priors=d["oxts_priors"])


def frame_features(image: np.ndarray, K: np.ndarray, params: PoseBuildParams) -> Features:
    return detect_sift(image, K, params.features)


def frame_target_points(features: Features, sparse_depth: np.ndarray, K: np.ndarray,
                        params: PoseBuildParams) -> TargetPoints:
    return target_points(features, sparse_depth, K, params.match)


def pair_pose(target: TargetPoints, source: Features, K: np.ndarray, params: PoseBuildParams,
              t: int = -1, s: int = -1) -> RelativePose:
    """The raw PnP pose of one pair from the target's points and the source's features."""
    obj, img = correspondences(target, source, params.match)
    return solve_pnp(obj, img, K, params.pnp, t, s)


def estimate_pose(image_t: np.ndarray, image_s: np.ndarray, sparse_depth_t: np.ndarray, K: np.ndarray,
                  params: PoseBuildParams) -> RelativePose:
    """Pose of one pair from its two images and the target's sparse depth (as the build computes it)."""
    ft = frame_features(image_t, K, params)
    return pair_pose(frame_target_points(ft, sparse_depth_t, K, params), frame_features(image_s, K, params), K,
                     params)
