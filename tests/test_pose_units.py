"""Pose-engine units with exact answers: PnP, rejection, smoothing, trajectories, splits."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from geoservice.errors import DataError
from geoservice.geometry.projection import project
from geoservice.geometry.se3 import invert, make_T, relative, rotation_error_deg, rpy_to_R, transform_points
from geoservice.kitti.splits import read_split
from geoservice.poses.compute import one_library_thread
from geoservice.poses.estimate import PoseBuildParams
from geoservice.poses.features import FeatureParams, band_top_row, detect_sift
from geoservice.poses.matching import lidar_depth_at, match_descriptors
from geoservice.poses.pnp import PnPParams, solve_pnp
from geoservice.poses.rejection import RejectionParams, loop_residual, reject_by_translation_median, reject_outliers
from geoservice.poses.smoothing import SmoothingParams, smooth
from geoservice.poses.trajectory import chain_trajectory, format_kitti_trajectory, format_tum_trajectory
from geoservice.synth.outliers import direction_outliers, turned
from geoservice.types import PoseStatus, RelativePose

K = np.array([[721.5, 0.0, 609.6], [0.0, 721.5, 172.9], [0.0, 0.0, 1.0]])


def _motion(step: float = 1.0, yaw_deg: float = 1.0) -> np.ndarray:
    """Target camera -> source camera for a forward motion of ``step`` m with a small yaw."""
    T_s_t_inv = make_T(rpy_to_R(0.0, np.radians(yaw_deg), 0.0), np.array([0.05, 0.0, step]))
    return invert(T_s_t_inv)


def _scene(rng, n: int = 400) -> np.ndarray:
    return np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-2, 1.5, n), rng.uniform(4, 40, n)])


def test_pnp_recovers_exact_pose_with_outliers() -> None:
    rng = np.random.default_rng(0)
    X = _scene(rng)
    T = _motion()
    uv, z = project(K, transform_points(T, X))
    assert np.all(z > 0)
    uv = uv.copy()
    bad = rng.choice(len(uv), 80, replace=False)
    uv[bad] += rng.uniform(20, 60, (80, 2))
    pose = solve_pnp(X, uv, K, PnPParams(), target=3, source=4)
    assert pose.status == PoseStatus.OK and pose.usable
    assert np.abs(pose.T - T).max() < 1e-6
    assert pose.inliers == 320 and pose.inlier_ratio == pytest.approx(0.8)
    assert pose.rmse_px < 1e-4
    assert pose.covariance is not None and pose.covariance.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(pose.covariance) > 0)


def test_pnp_covariance_grows_with_pixel_noise() -> None:
    rng = np.random.default_rng(1)
    X = _scene(rng)
    T = _motion()
    uv, _ = project(K, transform_points(T, X))
    traces = []
    for sigma in (0.2, 1.0):
        pose = solve_pnp(X, uv + rng.normal(0, sigma, uv.shape), K)
        traces.append(np.trace(pose.covariance[3:, 3:]))
        assert rotation_error_deg(pose.T, T) < 0.1
    assert traces[1] > 10 * traces[0]


def test_pnp_too_few_points_and_ransac_failure_have_reasons() -> None:
    rng = np.random.default_rng(2)
    few = solve_pnp(_scene(rng, 3), rng.uniform(0, 300, (3, 2)), K)
    assert few.status == PoseStatus.TOO_FEW_POINTS and few.T is None and "3 correspondences" in few.reason
    noise = solve_pnp(_scene(rng, 200), rng.uniform(0, 1200, (200, 2)), K)
    assert noise.status == PoseStatus.RANSAC_FAILED and not noise.usable and "inliers" in noise.reason


def test_lidar_depth_at_takes_nearest_return_in_window_and_keeps_subpixel_keypoints() -> None:
    depth = np.zeros((20, 20))
    depth[10, 12] = 7.0
    depth[10, 13] = 7.1
    d = lidar_depth_at(np.array([[10.4, 10.3], [2.0, 2.0]]), depth, window=2)
    assert d[0] == pytest.approx(7.0)
    assert d[1] == 0


def test_ratio_and_mutual_matching() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 128)).astype(np.float32)
    perm = rng.permutation(50)
    b = a[perm] + rng.normal(0, 0.01, (50, 128)).astype(np.float32)
    m = match_descriptors(a, b, ratio=0.8, mutual=True)
    ia, ib = m[:, 0], m[:, 1]
    assert len(ia) == 50
    assert np.array_equal(perm[ib], ia)
    # a duplicate descriptor makes the ratio test ambiguous: dropped
    b2 = np.vstack([b, b[:1]])
    m2 = match_descriptors(a, b2, ratio=0.8, mutual=True)
    assert perm[0] not in set(m2[:, 0].tolist()) and len(m2) == 49


def test_the_build_threads_run_one_opencv_and_one_blas_thread_each_and_match_the_same() -> None:
    """Inside the pose build's threads (geoservice.poses.compute.one_library_thread) OpenCV and the BLAS run one thread
    each, the settings come back after, and the matches of a pair are the same as with more threads."""
    def blas_threads() -> set[int]:
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    rng = np.random.default_rng(4)
    a = rng.normal(size=(130, 128)).astype(np.float32)   # a target's points, a source's keypoints:
    b = rng.normal(size=(2300, 128)).astype(np.float32)  # the sizes of the real drive's pairs
    b[rng.permutation(2300)[:130]] = a + rng.normal(0, 0.9, a.shape)  # matches, some near the ratio
    before = cv2.getNumThreads()
    cv2.setNumThreads(2)
    try:
        with threadpool_limits(2, user_api="blas"):
            m2 = match_descriptors(a, b, ratio=0.8, mutual=True)
            with one_library_thread():
                assert cv2.getNumThreads() == 1 and blas_threads() == {1}
                m1 = match_descriptors(a, b, ratio=0.8, mutual=True)
            assert cv2.getNumThreads() == 2 and blas_threads() == {2}
    finally:
        cv2.setNumThreads(before)
    assert 10 < len(m1) < 130 and np.array_equal(m1, m2)


def test_band_top_row_is_the_row_of_the_angle_above_the_axis() -> None:
    assert band_top_row(K, 375, 7.0) == int(np.floor(172.9 - 721.5 * np.tan(np.radians(7.0)))) == 84
    assert band_top_row(K, 375, None) == 0
    assert band_top_row(K, 375, 60.0) == 0  # above the image: clipped
    assert band_top_row(K, 375, -60.0) == 374


def test_sift_looks_only_in_the_band_and_reports_full_image_pixels() -> None:
    rng = np.random.default_rng(5)
    h, w = 375, 400
    blobs = np.zeros((h, w), np.float32)
    for v, u in zip(rng.integers(10, h - 10, 120), rng.integers(10, w - 10, 120), strict=True):
        blobs[v - 3:v + 4, u - 3:u + 4] = rng.uniform(0.3, 1.0)
    image = (255 * blobs).astype(np.uint8)
    top = band_top_row(K, h, 7.0)
    band = detect_sift(image, K, FeatureParams(n_features=0))
    whole = detect_sift(image, K, FeatureParams(n_features=0, band_deg=None))
    assert len(band) and band.uv[:, 1].min() >= top and whole.uv[:, 1].min() < top - 20
    # Away from the band's edge a keypoint is where the whole-image SIFT finds it, to the sub-pixel.
    inner = whole.uv[whole.uv[:, 1] > top + 40]
    d = np.linalg.norm(inner[:, None, :] - band.uv[None, :, :], axis=2).min(axis=1)
    assert len(inner) > 20 and np.median(d) < 1e-3
    # n_features is for the whole image: the band keeps its share by rows.
    capped = detect_sift(image, K, FeatureParams(n_features=400))
    assert len(capped) <= round(400 * (h - top) / h) + 5 < len(band)


def test_a_cache_of_before_the_band_reads_as_whole_image_sift() -> None:
    d = PoseBuildParams().to_dict()
    assert PoseBuildParams.from_dict(d) == PoseBuildParams()
    del d["features"]["band_deg"]
    assert PoseBuildParams.from_dict(d).features.band_deg is None


def _pose(t: int, s: int, T: np.ndarray | None, status: str = PoseStatus.OK) -> RelativePose:
    return RelativePose(t, s, T, status, inliers=100, inlier_ratio=0.5, rmse_px=0.5, correspondences=200)


def test_rejection_drops_poses_far_from_the_median_only() -> None:
    poses = [_pose(i, i + 1, _motion(1.0)) for i in range(10)]
    poses[4] = _pose(4, 5, _motion(90.0))        # the "90 m" failure of the official recipe
    poses[6] = _pose(6, 7, _motion(1.2))          # 20 % off: inside the 30 % band
    poses[7] = _pose(7, 8, None, PoseStatus.RANSAC_FAILED)
    out = reject_by_translation_median(poses, RejectionParams(band_rel=0.3, band_abs=0.1, window=0))
    assert all(p.method == "filtered" for p in out)
    assert [p.status for p in out].count(PoseStatus.REJECTED_BY_MEDIAN) == 1
    assert out[4].status == PoseStatus.REJECTED_BY_MEDIAN and "median" in out[4].reason
    assert out[6].status == PoseStatus.OK and out[7].status == PoseStatus.RANSAC_FAILED


def test_rejection_window_follows_a_drive_that_slows_down() -> None:
    steps = [1.0] * 15 + [0.3] * 15
    poses = [_pose(i, i + 1, _motion(s)) for i, s in enumerate(steps)]
    whole = reject_by_translation_median(poses, RejectionParams(window=0))
    local = reject_by_translation_median(poses, RejectionParams(window=7))
    # one median for the whole drive (0.65 m) lies between the two speeds: everything is rejected
    assert sum(p.status == PoseStatus.REJECTED_BY_MEDIAN for p in whole) == 30
    assert sum(p.status == PoseStatus.REJECTED_BY_MEDIAN for p in local) == 0


def _trajectory(n: int) -> dict[int, np.ndarray]:
    """T_world_cam of a camera driving 1 m per frame along z with a slow turn."""
    return {i: make_T(rpy_to_R(0.0, np.radians(0.5 * i), 0.0), np.array([0.02 * i * i, 0.0, 1.0 * i]))
            for i in range(n)}


def test_smoothing_fills_failed_pairs_and_averages_noise() -> None:
    rng = np.random.default_rng(4)
    world = _trajectory(12)
    frames = list(world)
    wanted = [(t, t + o) for t in frames for o in (-1, 1) if t + o in world]
    meas = []
    for t, s in wanted + [(t, t + 2) for t in frames if t + 2 in world]:
        T = relative(world[t], world[s])
        if (t, s) in {(5, 6), (6, 5)}:
            meas.append(_pose(t, s, None, PoseStatus.RANSAC_FAILED))
            continue
        noisy = make_T(rpy_to_R(*rng.normal(0, 2e-4, 3)) @ T[:3, :3], T[:3, 3] + rng.normal(0, 0.01, 3))
        meas.append(_pose(t, s, noisy))
    res = smooth(frames, meas, wanted)
    assert set(res.pairs) == set(wanted)
    err = [np.linalg.norm(res.pairs[p][0][:3, 3] - relative(world[p[0]], world[p[1]])[:3, 3]) for p in wanted]
    raw = [np.linalg.norm(m.T[:3, 3] - relative(world[m.target], world[m.source])[:3, 3])
           for m in meas if m.T is not None and (m.target, m.source) in set(wanted)]
    assert np.median(err) < np.median(raw)
    filled, cov = res.pairs[(5, 6)]
    assert np.linalg.norm(filled[:3, 3] - relative(world[5], world[6])[:3, 3]) < 0.05
    assert cov is not None and np.all(np.linalg.eigvalsh(cov) > 0)
    # the failed step also gets the weak constant-velocity link; the +-2 factors dominate it
    assert res.gap_links == [(5, 6)]
    assert res.error_after < res.error_before


def test_smoothing_huber_limits_a_gross_outlier() -> None:
    world = _trajectory(8)
    frames = list(world)
    wanted = [(t, t + 1) for t in frames[:-1]]
    meas = [_pose(t, s, relative(world[t], world[s])) for t, s in wanted + [(t, t + 2) for t in frames[:-2]]]
    meas[3] = _pose(3, 4, _motion(30.0))
    res = smooth(frames, meas, wanted)
    T34 = res.pairs[(3, 4)][0]
    assert np.linalg.norm(T34[:3, 3] - relative(world[3], world[4])[:3, 3]) < 0.2


def test_smoothing_links_a_frame_with_no_pose_at_all() -> None:
    world = _trajectory(6)
    frames = list(world)
    wanted = [(t, t + 1) for t in frames[:-1]]
    meas = [_pose(t, s, relative(world[t], world[s])) for t, s in wanted if t != 2]
    res = smooth(frames, meas, wanted)
    assert res.gap_links == [(2, 3)]
    assert set(res.pairs) == set(wanted)
    assert np.linalg.norm(res.pairs[(2, 3)][0][:3, 3] - relative(world[2], world[3])[:3, 3]) < 0.1


# --- whole-motion rejection and the robust pass, on hand-made graphs -----------------------------------

def _pairs(n: int, offsets=(-1, 1)) -> list[tuple[int, int]]:
    return [(t, t + o) for t in range(n) for o in offsets if 0 <= t + o < n]


def _measured(world: dict[int, np.ndarray], pairs, noise_m: float = 0.0, seed: int = 0) -> list[RelativePose]:
    """Relative poses of ``pairs`` of the trajectory ``world``, their translations with Gaussian noise
    of ``noise_m`` per axis, and the covariance that says so (rotation 1e-4 rad)."""
    rng = np.random.default_rng(seed)
    cov = np.diag([1e-8] * 3 + [max(noise_m, 1e-3) ** 2] * 3)
    out = []
    for t, s in pairs:
        T = relative(world[t], world[s])
        T[:3, 3] += rng.normal(0.0, noise_m, 3) if noise_m else 0.0
        out.append(replace(_pose(t, s, T), covariance=cov, inliers=30))
    return out


def _turn(p: RelativePose, deg: float, seed: int = 0) -> RelativePose:
    T = p.T.copy()
    T[:3, 3] = turned(T[:3, 3], np.radians(deg), np.random.default_rng(seed))
    return replace(p, T=T)


def _statuses(poses: list[RelativePose]) -> dict[tuple[int, int], str]:
    return {(p.target, p.source): p.status for p in poses if p.status != PoseStatus.OK}


def test_the_direction_rule_rejects_a_step_of_the_right_length_pointing_wrong_and_keeps_a_turn_and_a_stop() -> None:
    world = _trajectory(20)                      # 1 m a frame, turning 0.5 degrees a frame
    poses = _measured(world, _pairs(20))
    i = next(k for k, p in enumerate(poses) if (p.target, p.source) == (10, 11))
    poses[i] = _turn(poses[i], 40.0)
    assert reject_by_translation_median(poses)[i].status == PoseStatus.OK    # its length is right
    out = reject_outliers(poses)
    assert _statuses(out) == {(10, 11): PoseStatus.REJECTED_BY_DIRECTION}
    assert "deg" in out[i].reason and out[i].T is not None
    # a car at a stop: 1 cm steps in every direction are not judged (their end moves < direction_m)
    still = {f: make_T(np.eye(3), np.random.default_rng(f).normal(0, 0.01, 3)) for f in range(12)}
    assert _statuses(reject_outliers(_measured(still, _pairs(12)))) == {}


def test_the_consistency_rule_rejects_the_one_of_two_opposite_poses_that_disagrees_with_its_neighbours() -> None:
    world = _trajectory(16)
    alone = RejectionParams(direction_deg=180.0)   # the direction rule off: the consistency rule decides
    poses = _measured(world, _pairs(16))
    at = {(p.target, p.source): k for k, p in enumerate(poses)}
    poses[at[(8, 7)]] = _turn(poses[at[(8, 7)]], 20.0)
    m, _ = loop_residual(poses[at[(8, 7)]].T, poses[at[(7, 8)]].T)
    assert m > 0.3
    out = reject_outliers(poses, alone)
    assert _statuses(out) == {(8, 7): PoseStatus.REJECTED_BY_CONSISTENCY}
    assert "with 7->8" in out[at[(8, 7)]].reason
    # a rotation that does not close the loop (3 degrees), no direction to tell them apart: the fewer inliers
    R = rpy_to_R(np.radians(3.0), 0.0, 0.0)
    poses = _measured(world, _pairs(16))
    k = at[(4, 5)]
    poses[k] = replace(poses[k], T=make_T(R @ poses[k].T[:3, :3], poses[k].T[:3, 3]), inliers=20)
    assert _statuses(reject_outliers(poses, alone)) == {(4, 5): PoseStatus.REJECTED_BY_CONSISTENCY}


def test_the_oxts_rule_rejects_what_oxts_contradicts_only_when_given_oxts() -> None:
    world = _trajectory(12)
    poses = _measured(world, _pairs(12, (1,)))
    poses[6] = replace(poses[6], T=poses[6].T @ make_T(np.eye(3), np.array([0.0, 0.0, 0.28])))
    assert _statuses(reject_outliers(poses)) == {}                # 28 % longer: inside the length band
    out = reject_outliers(poses, oxts=world)
    assert _statuses(out) == {(6, 7): PoseStatus.REJECTED_BY_OXTS} and "from OXTS" in out[6].reason


def test_a_pose_with_too_few_inliers_is_marked_and_weighed_as_before() -> None:
    world = _trajectory(12)
    pairs = _pairs(12, (-2, -1, 1, 2))
    poses = _measured(world, pairs)
    k = pairs.index((5, 6))
    poses[k] = replace(poses[k], inliers=9)
    marked = reject_outliers(poses)
    assert _statuses(marked) == {(5, 6): PoseStatus.FEW_INLIERS} and marked[k].usable
    assert "9 inliers" in marked[k].reason
    assert _statuses(reject_outliers(poses, RejectionParams(trusted_inliers=9))) == {}
    # weighting them otherwise was measured not to help (docs/geometry.md#rejection): the graph is the same
    assert _moved(smooth(list(world), marked, pairs), smooth(list(world), poses, pairs), pairs) == 0.0


def translation_error_of(T: np.ndarray, world: dict[int, np.ndarray], t: int, s: int) -> float:
    return float(np.linalg.norm(T[:3, 3] - relative(world[t], world[s])[:3, 3]))


def _moved(a, b, pairs) -> float:
    """The largest translation difference (m) between two smoothing results over ``pairs``."""
    return max(float(np.linalg.norm(a.pairs[p][0][:3, 3] - b.pairs[p][0][:3, 3])) for p in pairs)


def test_the_robust_pass_drops_a_bad_measurement_and_leaves_the_graph_as_without_it() -> None:
    world = _trajectory(20)
    pairs = _pairs(20, (-2, -1, 1, 2))
    wanted = _pairs(20)
    poses = _measured(world, pairs, noise_m=0.005, seed=3)
    k = pairs.index((9, 10))
    poses[k] = _turn(poses[k], 90.0)
    res = smooth(list(world), poses, wanted)
    assert set(res.dropped) == {(9, 10)} and res.dropped[(9, 10)] > SmoothingParams().robust_sigma
    without = smooth(list(world), poses[:k] + poses[k + 1:], wanted)
    assert without.dropped == {}
    assert _moved(res, without, wanted) < 1e-5    # the same optimum, to LM's tolerance
    huber_only = smooth(list(world), poses, wanted, params=SmoothingParams(robust_rounds=0))
    assert _moved(huber_only, without, wanted) > 1e-3    # Huber alone still lets the bad pose pull


def test_the_robust_pass_drops_nothing_where_only_a_pair_and_its_reverse_join_two_frames() -> None:
    world = _trajectory(12)
    poses = _measured(world, _pairs(12), noise_m=0.005)
    poses[8] = _turn(poses[8], 90.0)
    assert smooth(list(world), poses, _pairs(12)).dropped == {}


@pytest.mark.parametrize("offsets", [(-1, 1), (-2, -1, 1, 2)])
def test_injected_outliers_of_the_wrong_direction_are_caught_and_leave_the_good_poses_alone(offsets) -> None:
    world = _trajectory(40)
    pairs = _pairs(40, offsets)
    wanted = _pairs(40)
    clean = _measured(world, pairs, noise_m=0.01, seed=5)

    def new(poses):
        return smooth(list(world), reject_outliers(poses), wanted)

    today = smooth(list(world), reject_by_translation_median(clean), wanted, params=SmoothingParams(robust_rounds=0))
    assert _moved(new(clean), today, wanted) < 1e-3
    for seed in range(3):
        bad, injected = direction_outliers(clean, 0.05, seed)
        assert len(injected) == round(0.05 * len(pairs))
        res = new(bad)
        assert max(translation_error_of(res.pairs[p][0], world, *p) for p in wanted) < 0.5
        assert {(p.target, p.source) for p in reject_outliers(bad) if PoseStatus(p.status).rejected} == injected
        without = new([p for p in clean if (p.target, p.source) not in injected])
        good = [p for p in wanted if p not in injected]
        # the issue asks 1 cm; every outlier caught leaves them where they are without it (Huber alone: 6-25 mm)
        assert _moved(res, without, good) < 1e-3


def test_chain_trajectory_and_text_formats() -> None:
    world = _trajectory(5)
    poses = [_pose(t, t + 1, relative(world[t], world[t + 1])) for t in range(4)]
    poses[2] = _pose(2, 3, None, PoseStatus.RANSAC_FAILED)
    traj, guessed = chain_trajectory(poses, list(world))
    first = invert(world[0])
    for f in (0, 1, 2):
        assert np.allclose(traj[f], first @ world[f], atol=1e-9)
    assert guessed == [3]
    kitti = format_kitti_trajectory(traj).splitlines()
    assert len(kitti) == 5 and all(len(line.split()) == 12 for line in kitti)
    assert np.allclose(np.array(kitti[1].split(), float).reshape(3, 4), traj[1][:3])
    tum = format_tum_trajectory(traj, {i: 10.0 + 0.1 * i for i in range(5)}).splitlines()
    tum = [line for line in tum if not line.startswith("#")]
    assert len(tum) == 5 and all(len(line.split()) == 8 for line in tum)
    assert float(tum[2].split()[0]) == pytest.approx(10.2)
    assert np.allclose(np.array(tum[1].split()[1:4], float), traj[1][:3, 3])


def test_read_split_both_formats(tmp_path, data_root) -> None:
    eigen = read_split(data_root / "splits" / "eigen_test_files.txt") if (
        data_root / "splits" / "eigen_test_files.txt").exists() else None
    f = tmp_path / "split.txt"
    f.write_text("2011_09_26/2011_09_26_drive_0009_sync/image_02/data/0000000016.png\n"
                 "2011_09_26/2011_09_26_drive_0009_sync 32 l\n\n"
                 "2011_09_26/2011_09_26_drive_0009_sync/image_02/data/0000000016.png\n")
    assert read_split(f) == {"2011_09_26/2011_09_26_drive_0009_sync": [16, 32]}
    f.write_text("garbage line\n")
    with pytest.raises(DataError, match="line 1"):
        read_split(f)
    if eigen is not None:
        assert "2011_09_26/2011_09_26_drive_0009_sync" in eigen
