"""Accumulated LiDAR (geoservice.depth.accumulate / accumulated_depth / visibility / scattered) on a
synthetic drive with exact depth, exact poses and lead vehicles that drive at the ego's speed (so their
points, moved with the ego motion, are smeared): every claim is checked against rays cast into the
scene itself."""

from __future__ import annotations

import numpy as np
import pytest

from geoservice.depth.accumulate import Window, move_returns, relative_to
from geoservice.depth.accumulated_depth import (
    AccumulateParams,
    accumulated_returns,
    complete_accumulated,
    drop_masks,
)
from geoservice.depth.completion import complete
from geoservice.depth.scattered import complete_scattered
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.depth.visibility import VisibilityParams, above_top_ring, near_depth_edge
from geoservice.geometry.projection import backproject
from geoservice.geometry.se3 import transform_points
from geoservice.kitti.drive import open_drive
from geoservice.synth.raycast import cast, make_ray_grid
from geoservice.synth.render import CAMERA_VIEW_AHEAD_M, CAMERA_VIEW_BEHIND_M
from geoservice.synth.rig import FRAME_PERIOD_S
from geoservice.synth.writer import scene_of, synthetic_ground_truth

SPARSIFY = SparsifyParams(beams=4)
T = 3                       # the target frame: two frames either side in the 6-frame drive
WINDOW = Window(2, 2)


@pytest.fixture(scope="module")
def scene(synth_root):
    drive = open_drive(synth_root)
    poses = dict(enumerate(synthetic_ground_truth(drive.path)["T_world_cam"]))
    return drive, poses, scene_of(drive.path)


def true_depth(scene, frame: int, X_cam: np.ndarray) -> np.ndarray:
    """(N,) the camera z of the first surface along the ray of camera ``frame`` through each (N, 3)
    camera-frame point, in the scene at that frame's time."""
    _, poses, (_, _, street) = scene
    T_w = poses[frame]
    d = (X_cam / X_cam[:, 2:3]) @ T_w[:3, :3].T          # scaled so that the ray parameter is camera z
    x = float(T_w[0, 3])
    objects = street.objects_near(x, CAMERA_VIEW_BEHIND_M, CAMERA_VIEW_AHEAD_M, frame * FRAME_PERIOD_S)
    hit, _ = cast(make_ray_grid(T_w[:3, 3].copy(), d, (1, len(d)), (1, 64)), objects)
    return hit


def on_lead_vehicle(scene, frame: int, X_cam: np.ndarray) -> np.ndarray:
    """(N,) bool: the points (camera ``frame``) on a lead vehicle's surface at that frame's time."""
    _, poses, (_, _, street) = scene
    X_w = transform_points(poses[frame], X_cam)
    out = np.zeros(len(X_w), dtype=bool)
    for box in street.lead_boxes(frame * FRAME_PERIOD_S):
        local = box.to_local(X_w - box.center)
        out |= np.all(np.abs(local) <= box.half + 0.01, axis=1)
    return out


@pytest.fixture(scope="module")
def moved(scene):
    """The window's returns in frame T and, per point, its truth: the depth camera T sees along its
    ray, and whether it was measured on a lead vehicle."""
    drive, poses, _ = scene
    frames = WINDOW.frames(T, set(drive.scan_frames))
    mr = move_returns(drive, T, relative_to(poses, T, frames), SPARSIFY)
    K = drive.calibration.K
    seen = true_depth(scene, T, backproject(K, mr.uv, mr.z))
    lead = np.zeros(len(mr.z), dtype=bool)
    for s in frames:
        m = mr.source == s
        lead[m] = on_lead_vehicle(scene, s, backproject(K, mr.uv_src[m], mr.z_src[m]))
    return mr, seen, lead


def test_static_points_land_on_the_true_depth_with_exact_poses(moved) -> None:
    mr, seen, lead = moved
    static = ~lead
    visible = static & (seen > mr.z - 0.01)
    # Every static point lies on a surface: camera T sees it there, or something nearer hides it.
    assert (seen[static] <= mr.z[static] + 1e-3).all()
    assert np.abs(seen[visible] - mr.z[visible]).max() < 1e-3
    assert visible.sum() > 0.8 * static.sum() and (~mr.own & visible).sum() > 2 * (mr.own & visible).sum()


def test_the_window_holds_smeared_and_hidden_points_that_the_filters_remove(scene, moved) -> None:
    drive, poses, _ = scene
    mr, seen, lead = moved
    other = ~mr.own
    smeared = other & lead & (np.abs(seen - mr.z) > 0.05 * mr.z)
    hidden = other & ~lead & (seen < 0.9 * mr.z)
    assert smeared.sum() > 50 and hidden.sum() > 20          # the drive does test both
    acc = accumulated_returns(drive, T, poses, AccumulateParams(WINDOW), SPARSIFY)
    kept_mask = acc.kept
    assert len(kept_mask) == len(mr.z)
    # Frame T's own returns are all kept; of the wrong points of the other frames, few are.
    assert kept_mask[mr.own].all()
    wrong = smeared | hidden
    right = other & ~wrong & (np.abs(seen - mr.z) < 0.01 * mr.z)
    assert kept_mask[wrong].mean() < 0.2
    assert acc.other_points == other.sum() and set(acc.dropped) == {"occlusion", "own_conflict", "moving", "edge"}
    # With exact poses nothing lands on the wrong side of a boundary: the edge filter (next test) only
    # costs here; the others keep most of the right points.
    three = accumulated_returns(drive, T, poses, AccumulateParams(WINDOW, ("occlusion", "own_conflict", "moving")),
                                SPARSIFY).kept
    assert three[wrong].mean() < 0.2
    assert three[right].mean() > 0.8


def test_the_edge_filter_drops_points_that_a_pose_error_puts_across_a_boundary(scene) -> None:
    drive, poses, _ = scene
    # The source frames' poses turned by 0.1 degree about the vertical: their points land ~1.3 px off.
    a = np.deg2rad(0.1)
    turn = np.eye(4)
    turn[[0, 0, 2, 2], [0, 2, 0, 2]] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a)
    off = {f: (T_w if f == T else T_w @ turn) for f, T_w in poses.items()}
    frames = WINDOW.frames(T, set(drive.scan_frames))
    mr = move_returns(drive, T, relative_to(off, T, frames), SPARSIFY)
    seen = true_depth(scene, T, backproject(drive.calibration.K, mr.uv, mr.z))
    lead = np.zeros(len(mr.z), dtype=bool)
    for s in frames:
        m = mr.source == s
        lead[m] = on_lead_vehicle(scene, s, backproject(drive.calibration.K, mr.uv_src[m], mr.z_src[m]))
    static = ~mr.own & ~lead
    wrong = static & (np.abs(seen - mr.z) > 0.1 * seen)
    assert wrong.sum() > 100                                    # the error does put points across
    masks = drop_masks(drive, T, mr, AccumulateParams(WINDOW))
    others = ~(masks["occlusion"] | masks["own_conflict"] | masks["moving"])
    with_edge = others & ~masks["edge"]
    # Of the wrong points the other filters keep, the edge filter drops at least three in four, and
    # the points it drops are near boundaries only: most of the right ones stay.
    assert with_edge[wrong].sum() < 0.25 * others[wrong].sum()
    assert with_edge[static & ~wrong].mean() > 0.7


def test_scattered_completion_of_frame_t_alone_is_the_ground_completion(scene) -> None:
    drive, _, _ = scene
    sd, _ = frame_sparse_depth(drive, T, SPARSIFY)
    size = drive.calibration.image_size
    alone = complete_scattered(sd.uv, sd.z, sd.rings, np.full(len(sd.z), T), np.ones(len(sd.z), bool), size)
    np.testing.assert_array_equal(alone, complete(sd, "ground"))


def test_accumulated_completion_is_closer_to_the_truth_than_frame_t_alone(scene) -> None:
    drive, poses, _ = scene
    size = drive.calibration.image_size
    gt = drive.depth_gt(T)
    sd, _ = frame_sparse_depth(drive, T, SPARSIFY)
    acc = accumulated_returns(drive, T, poses, AccumulateParams(Window(2, 0)), SPARSIFY)
    lower = np.zeros_like(gt, dtype=bool)
    lower[int(0.4 * gt.shape[0]):] = True
    valid = lower & (gt > 0) & (gt < 80)

    def abs_rel(pred: np.ndarray) -> float:
        return float(np.mean(np.abs(pred[valid] - gt[valid]) / gt[valid]))

    accumulated = complete_accumulated(acc.returns, size, "ground", drive.calibration.K)
    assert abs_rel(accumulated) < 0.95 * abs_rel(complete(sd, "ground"))


@pytest.mark.parametrize(("text", "message"), [("-1:2", "negative"), ("2:x", "whole numbers"), ("1:2:3", "P:F or P")])
def test_bad_windows_are_refused(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Window.parse(text)


def test_window_frames_are_clipped_to_the_drive() -> None:
    assert Window.parse("2:1").frames(0, set(range(5))) == [0, 1]
    assert Window.parse("3").frames(4, set(range(5))) == [4, 1, 2, 3]
    assert Window.parse("3").causal and not Window.parse("3:1").causal


def test_points_near_a_depth_edge_are_dropped_and_points_away_from_it_kept() -> None:
    # Frame t's own completion: a pole at 10 m in columns 100-119 before a wall at 30 m.
    dense = np.full((60, 200), 30.0, np.float32)
    dense[:, 100:120] = 10.0
    dense[:10] = 0.0                                      # above the top ring: no completion
    params = VisibilityParams()
    # Tested points on the wall well away from the pole, at its sides, in its middle, above the rings.
    uv = np.array([[40.0, 30.0], [97.0, 30.0], [122.5, 31.0], [110.0, 30.0], [160.0, 5.0]])
    z = np.array([30.0, 30.0, 30.0, 10.0, 30.0])
    tested = np.ones(len(z), bool)
    np.testing.assert_array_equal(near_depth_edge(uv, z, tested, dense, params), [False, True, True, False, False])
    # Only tested points are judged.
    assert not near_depth_edge(uv, z, np.zeros(len(z), bool), dense, params).any()
    # A boundary the points show where the completion has none: two points 3 px apart, 10 and 20 m.
    flat = np.full((60, 200), 20.0, np.float32)
    uv2 = np.array([[50.0, 30.0], [53.0, 30.0], [150.0, 30.0], [151.0, 31.0], [80.0, 30.0], [80.0, 36.0]])
    z2 = np.array([10.0, 20.0, 20.0, 21.0, 10.0, 20.0])
    np.testing.assert_array_equal(near_depth_edge(uv2, z2, np.ones(6, bool), flat, params),
                                  [True, True, False, False, False, False])


def test_points_lifted_over_an_objects_top_are_dropped_above_the_top_ring_only() -> None:
    # Frame t's top ring: row 100 (a little lower to the right), a car at 10 m in columns 80-120, a
    # wall at 20 m elsewhere.
    cols = np.arange(0.0, 200.0, 2.0)
    top_uv = np.stack([cols, 100.0 + cols / 100.0], axis=1)
    top_z = np.where((cols >= 80) & (cols <= 120), 10.0, 20.0)
    # Above the ring: nearer than the wall below (lifted), as near, farther; nearer above the car
    # than the car is; below the ring, nearer.
    uv = np.array([[40.0, 90.0], [41.0, 95.0], [42.0, 80.0], [100.0, 92.0], [60.0, 110.0]])
    z = np.array([10.0, 19.0, 30.0, 8.5, 10.0])
    all_uv, all_z = np.concatenate([top_uv, uv]), np.concatenate([top_z, z])
    top = np.arange(len(all_z)) < len(top_z)
    got = above_top_ring(all_uv, all_z, ~top, top, VisibilityParams())
    np.testing.assert_array_equal(got[~top], [True, False, False, True, False])
    assert not got[top].any()
    assert not above_top_ring(all_uv, all_z, np.zeros(len(all_z), bool), top, VisibilityParams()).any()
