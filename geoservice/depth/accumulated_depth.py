"""Accumulated N-beam depth of a frame: the window's returns moved into it
(:mod:`geoservice.depth.accumulate`), filtered (:mod:`geoservice.depth.visibility`,
:mod:`geoservice.depth.photo_check`), as points, a sparse map or a completion."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from geoservice.depth.accumulate import MovedReturns, Window, move_returns, relative_to
from geoservice.depth.completion import nearest_fill, ring_interpolation
from geoservice.depth.photo_check import PhotoParams, grey_float, photo_consistent
from geoservice.depth.scattered import complete_scattered
from geoservice.depth.sparsify import SparsifyParams
from geoservice.depth.standing import ROAD_TOLERANCE_M, Road, fit_road
from geoservice.depth.visibility import (
    VisibilityParams,
    above_top_ring,
    moves_with_ego,
    near_depth_edge,
    own_conflict,
    sandwiched,
)
from geoservice.errors import DataError
from geoservice.geometry.projection import backproject, pixel_indices, zbuffer
from geoservice.kitti.drive import Drive

FILTERS = ("occlusion", "own_conflict", "moving", "edge", "photometric")
# The measured choice (docs/geometry.md#accumulation): the photometric check drops three times the
# points it should for the wrong ones it finds, so it is there to ask for, not on by default.
DEFAULT_FILTERS = ("occlusion", "own_conflict", "moving", "edge")
# A completion of the points is made better without the edge filter: the points it drops are the ones
# that delimit objects, and without them the completion interpolates across the objects' sides.
COMPLETION_FILTERS = ("occlusion", "own_conflict", "moving")


@dataclass(frozen=True)
class AccumulateParams:
    """The window and the filters of an accumulated frame (``filters``: a subset of :data:`FILTERS`)."""

    window: Window = field(default_factory=Window)
    filters: tuple[str, ...] = DEFAULT_FILTERS
    visibility: VisibilityParams = field(default_factory=VisibilityParams)
    photo: PhotoParams = field(default_factory=PhotoParams)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.filters) - set(FILTERS))
        if unknown:
            raise ValueError(f"unknown filter {unknown[0]!r}: one of {', '.join(FILTERS)}")

    @classmethod
    def for_completion(cls, window: Window) -> AccumulateParams:
        """The params of the points a completion is made of (:data:`COMPLETION_FILTERS`)."""
        return cls(window, COMPLETION_FILTERS)

    def describe(self) -> dict:
        return {"window": str(self.window), "filters": list(self.filters)}


@dataclass(frozen=True)
class Accumulated:
    """The kept returns of a frame's window and, per filter, how many of the other frames' points it
    dropped (a point dropped by several counts for each); ``frames``: the window's frames with a pose;
    ``kept``: (M,) bool over the window's moved returns before filtering (in
    :func:`geoservice.depth.accumulate.move_returns` order)."""

    returns: MovedReturns
    dropped: dict[str, int]
    frames: list[int]
    other_points: int
    kept: np.ndarray


def drop_masks(drive: Drive, t: int, moved: MovedReturns, params: AccumulateParams) -> dict[str, np.ndarray]:
    """(M,) bool per filter of ``params``: the other frames' points it drops."""
    other = ~moved.own
    masks = {}
    if "occlusion" in params.filters:
        masks["occlusion"] = sandwiched(moved.uv, moved.z, other, params.visibility)
    if "own_conflict" in params.filters:
        masks["own_conflict"] = own_conflict(moved.uv, moved.z, other, moved.own, params.visibility)
    own_dense = own_completion(moved, drive.calibration.image_size) if {"moving", "edge"} & set(params.filters) \
        else None
    if "moving" in params.filters:
        exempt = on_road(moved, drive.calibration.K) | on_own_surface(moved, own_dense, 2 * params.visibility.ego_agree)
        masks["moving"] = moves_with_ego(moved.uv, moved.z, moved.uv_src, moved.z_src, other, moved.own, exempt,
                                         params.visibility)
    if "edge" in params.filters:
        top = moved.own & (moved.rings == moved.rings[moved.own].min()) if moved.own.any() else moved.own
        masks["edge"] = near_depth_edge(moved.uv, moved.z, other, own_dense, params.visibility) | \
            above_top_ring(moved.uv, moved.z, other, top, params.visibility)
    if "photometric" in params.filters:
        drop = np.zeros(len(moved.z), dtype=bool)
        grey_t = grey_float(drive.image(t))
        for s in np.unique(moved.source[other]):
            m = moved.source == s
            drop[m] = ~photo_consistent(grey_t, moved.uv[m], grey_float(drive.image(int(s))), moved.uv_src[m],
                                        params.photo)
        masks["photometric"] = drop
    return masks


def on_road(moved: MovedReturns, K: np.ndarray) -> np.ndarray:
    """(M,) bool: the returns within :data:`geoservice.depth.standing.ROAD_TOLERANCE_M` of the plane that
    most of frame t's own returns lie on, its road (all False when it has too few)."""
    road = fit_road(K, moved.uv[moved.own], moved.z[moved.own])
    if road is None:
        return np.zeros(len(moved.z), dtype=bool)
    return np.abs(backproject(K, moved.uv, moved.z) @ road.normal - road.offset) <= ROAD_TOLERANCE_M


def own_completion(moved: MovedReturns, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 metres: frame t's own ``ground`` completion (its returns alone), which is exact on
    any plane its rings cross (a wall along the street, the road)."""
    own = moved.own
    return ring_interpolation(moved.uv[own], moved.z[own], moved.rings[own], size, ground=True)


def on_own_surface(moved: MovedReturns, own_dense: np.ndarray, agree: float) -> np.ndarray:
    """(M,) bool: the returns within ``agree`` (relative) of frame t's own completion ``own_dense`` at
    their pixel (:func:`own_completion`)."""
    cols, rows = pixel_indices(moved.uv)
    return np.abs(own_dense[rows, cols] - moved.z) <= agree * moved.z


def accumulated_returns(drive: Drive, t: int, poses: Mapping[int, np.ndarray], params: AccumulateParams,
                        sparsify: SparsifyParams, imu_poses: dict[int, np.ndarray] | None = None) -> Accumulated:
    """The filtered returns of frame ``t``'s window, moved with ``poses`` (T_world_cam of the colour
    camera per frame). DataError when frame t has no pose or a scan is broken."""
    if t not in poses:
        raise DataError(drive.path, f"frame {t} has no pose: it cannot take other frames' points")
    frames = params.window.frames(t, set(drive.scan_frames) & set(poses))
    moved = move_returns(drive, t, relative_to(poses, t, frames), sparsify, imu_poses)
    masks = drop_masks(drive, t, moved, params)
    keep = np.ones(len(moved.z), dtype=bool)
    for m in masks.values():
        keep &= ~m
    return Accumulated(moved.subset(keep), {k: int(m.sum()) for k, m in masks.items()}, frames,
                       int((~moved.own).sum()), keep)


def accumulated_map(returns: MovedReturns, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 metres, 0 = none: the z-buffered depth of the returns in an image of ``size``."""
    return zbuffer(returns.uv, returns.z.astype(np.float32), size).depth


# Fewer of the other frames' points than this in the image cannot choose how a column goes between its
# knots; standing surfaces must fit them this much better (relative, median error) to be chosen. Both
# measured on the shared drives (docs/geometry.md#standing): without the margin two frames of 09 stand.
MIN_CHOICE_POINTS = 20
CHOICE_MARGIN = 0.05


def standing_fits_better(returns: MovedReturns, size: tuple[int, int], road: Road | None) -> bool:
    """Whether frame t's own completion fits the other frames' points better (median relative error at
    their pixels, by :data:`CHOICE_MARGIN`) with surfaces standing on ``road`` between its knots than
    linear there (:mod:`geoservice.depth.standing`): the choice a single frame cannot make."""
    own, other = returns.own, ~returns.own
    if road is None or not own.any() or other.sum() < MIN_CHOICE_POINTS:
        return False
    cols, rows = pixel_indices(returns.uv[other])         # moved returns lie in frame t's image
    z = returns.z[other]

    def error(with_road: Road | None) -> float:
        dense = complete_scattered(returns.uv[own], returns.z[own], returns.rings[own], returns.source[own],
                                   own[own], size, road=with_road)
        return float(np.median(np.abs(dense[rows, cols] - z) / z))

    return error(road) < (1 - CHOICE_MARGIN) * error(None)


def chosen_road(returns: MovedReturns, size: tuple[int, int], K: np.ndarray) -> Road | None:
    """Frame t's road (intrinsics ``K``) where surfaces standing on it fit the other frames' points
    better (:func:`standing_fits_better`), else None: what ``ground`` between the knots stands on."""
    road = fit_road(K, returns.uv[returns.own], returns.z[returns.own])
    return road if standing_fits_better(returns, size, road) else None


def complete_accumulated(returns: MovedReturns, size: tuple[int, int], method: str, K: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres: the completion ``method`` ("ground", "rings" or "nearest") of the
    returns, by :func:`geoservice.depth.scattered.complete_scattered` for the first two; ``ground``
    stands surfaces on frame t's road (intrinsics ``K``) between the knots where the other frames'
    points say it fits better (:func:`chosen_road`)."""
    if method == "nearest":
        return nearest_fill(accumulated_map(returns, size))
    road = chosen_road(returns, size, K) if method == "ground" else None
    return complete_scattered(returns.uv, returns.z, returns.rings, returns.source, returns.own, size,
                              ground=method == "ground", road=road)
