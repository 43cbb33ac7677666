"""learn.warping: exact geometry on hand-made cases and view synthesis on a synthetic drive."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from geoservice.geometry.se3 import relative, so3_exp
from geoservice.kitti.drive import open_drive
from geoservice.synth.writer import synthetic_ground_truth
from learn.losses.photometric import photometric_error
from learn.warping import (
    axis_angle_to_matrix,
    backproject,
    pixel_coordinates,
    pose_vec_to_matrix,
    project,
    transform,
    warp,
)

K_SMALL = torch.tensor([[50.0, 0.0, 15.5], [0.0, 40.0, 9.5], [0.0, 0.0, 1.0]])


def _K(b: int = 1) -> torch.Tensor:
    return K_SMALL.expand(b, 3, 3).clone()


def _textured(h: int = 20, w: int = 32, c: int = 3, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, c, h, w, generator=g)


# --- rotations -------------------------------------------------------------------------------------

@pytest.mark.parametrize("angle", [0.3, -1.2, 2.5, math.pi])
def test_axis_angle_about_z_matches_closed_form(angle: float) -> None:
    R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, angle]], dtype=torch.float64))[0]
    c, s = math.cos(angle), math.sin(angle)
    expected = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(R, expected, atol=1e-12, rtol=0)


def test_axis_angle_about_x_rotates_y_into_z() -> None:
    R = axis_angle_to_matrix(torch.tensor([[math.pi / 2, 0.0, 0.0]], dtype=torch.float64))[0]
    torch.testing.assert_close(R @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64),
                               torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-12, rtol=0)


def test_axis_angle_matches_geoservice_rodrigues() -> None:
    rng = np.random.default_rng(3)
    w = rng.normal(size=(8, 3)) * np.array([[1.0], [0.1], [1e-3], [1e-5], [1e-9], [2.0], [0.5], [3.0]])
    R = axis_angle_to_matrix(torch.tensor(w)).numpy()
    for wi, Ri in zip(w, R, strict=True):
        np.testing.assert_allclose(Ri, so3_exp(wi), atol=1e-12)


def test_axis_angle_gradient_finite_at_zero() -> None:
    w = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    R = axis_angle_to_matrix(w)
    torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    (R * torch.arange(9.0, dtype=torch.float64).reshape(3, 3)).sum().backward()
    assert torch.isfinite(w.grad).all()
    # dR/dw at 0 is the skew matrix: d/dw_z sum(M * [w]_x) = M[1,0] - M[0,1] = 3 - 1.
    assert w.grad[0, 2].item() == pytest.approx(2.0)


def test_pose_vec_to_matrix_is_rigid_transform() -> None:
    aa = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64)
    t = torch.tensor([[1.0, 2.0, -3.0]], dtype=torch.float64)
    T = pose_vec_to_matrix(aa, t)[0]
    torch.testing.assert_close(T[:3, :3], axis_angle_to_matrix(aa)[0])
    torch.testing.assert_close(T[:3, 3], t[0])
    torch.testing.assert_close(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))


# --- projection geometry ------------------------------------------------------------------------------

def test_pixel_coordinates_row_major() -> None:
    pix = pixel_coordinates(2, 3)
    assert pix.tolist() == [[0, 1, 2, 0, 1, 2], [0, 0, 0, 1, 1, 1], [1, 1, 1, 1, 1, 1]]


def test_backproject_by_hand() -> None:
    depth = torch.full((1, 1, 20, 32), 4.0)
    pts = backproject(depth, torch.linalg.inv(_K()))
    # Pixel (u=25, v=3) at 4 m: X = (u - cx) Z / fx, Y = (v - cy) Z / fy.
    idx = 3 * 32 + 25
    torch.testing.assert_close(pts[0, :, idx], torch.tensor([(25 - 15.5) * 4 / 50, (3 - 9.5) * 4 / 40, 4.0]))


def test_project_inverts_backproject() -> None:
    depth = 1.0 + 10 * _textured(c=1)
    pts = backproject(depth, torch.linalg.inv(_K()))
    pix = project(pts, _K())
    torch.testing.assert_close(pix, pixel_coordinates(20, 32)[:2][None], atol=1e-4, rtol=0)


def test_transform_by_hand() -> None:
    T = pose_vec_to_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]), torch.tensor([[1.0, 0.0, 0.0]]))
    out = transform(T, torch.tensor([[[1.0], [0.0], [5.0]]]))
    torch.testing.assert_close(out[0, :, 0], torch.tensor([1.0, 1.0, 5.0]), atol=1e-6, rtol=0)


# --- warping -------------------------------------------------------------------------------------------

def test_identity_pose_reproduces_source_exactly() -> None:
    # Only true with the pixel-centre convention of grid_sample(align_corners=False) done right.
    src = _textured()
    depth = 2.0 + 5 * _textured(c=1, seed=1)
    warped, valid = warp(src, depth, torch.eye(4)[None], _K())
    torch.testing.assert_close(warped, src, atol=1e-5, rtol=0)
    assert valid.all()


def test_lateral_translation_shifts_by_whole_pixels() -> None:
    # Fronto-parallel plane at Z: moving points by tx shifts them by fx tx / Z pixels in the source.
    z, shift = 5.0, 2
    src = _textured(seed=4)
    depth = torch.full((1, 1, 20, 32), z)
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = shift * z / 50.0
    warped, valid = warp(src, depth, T, _K())
    torch.testing.assert_close(warped[..., :-shift], src[..., shift:], atol=1e-5, rtol=0)
    assert valid[..., :-shift].all()
    assert not valid[..., -shift + 1:].any()  # the last column lands 0.5 px past the image edge


def test_points_behind_camera_are_invalid() -> None:
    src = _textured()
    depth = torch.full((1, 1, 20, 32), 3.0)
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -4.0  # the source camera is 4 m in front: the target plane is behind it
    _, valid = warp(src, depth, T, _K())
    assert not valid.any()


def test_warp_batch_elements_independent_and_differentiable() -> None:
    src = _textured().repeat(2, 1, 1, 1)
    depth = torch.full((2, 1, 20, 32), 5.0, requires_grad=True)
    T = torch.eye(4).repeat(2, 1, 1)
    T[1, 0, 3] = 0.2
    warped, _ = warp(src, depth, T, _K(2))
    torch.testing.assert_close(warped[0], src[0], atol=1e-5, rtol=0)
    warped[1].sum().backward()
    assert depth.grad[1].abs().sum() > 0 and depth.grad[0].abs().sum() == 0


# --- the synthetic drive: true depth + true pose reconstructs the target ------------------------------

@pytest.fixture(scope="module")
def small_drive(synthetic_drive):
    root = synthetic_drive(frames=3, seed=11, width=320, height=96, lead_vehicles=0)
    return open_drive(root), synthetic_ground_truth(root)["T_world_cam"]


def _image(drive, i: int) -> torch.Tensor:
    return torch.from_numpy(drive.image(i)).permute(2, 0, 1)[None].float() / 255.0


def _away_from_depth_edges(depth: np.ndarray, radius: int) -> np.ndarray:
    """Pixels with depth, farther than ``radius`` from a depth discontinuity (occlusion boundaries)."""
    log_d = np.log(np.where(depth > 0, depth, 1e3))
    gy, gx = np.gradient(log_d)
    edges = ((np.abs(gx) + np.abs(gy)) > 0.05).astype(np.uint8)
    near = cv2.dilate(edges, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)) > 0
    return (depth > 0) & ~near


@pytest.mark.parametrize("source", [0, 2])
def test_true_depth_and_pose_reconstruct_target(small_drive, source: int) -> None:
    drive, T_world_cam = small_drive
    t = 1
    K = torch.tensor(drive.calibration.K, dtype=torch.float32)[None]
    depth = drive.depth_gt(t)
    target, src = _image(drive, t), _image(drive, source)
    depth_t = torch.from_numpy(depth)[None, None]

    def warped_with(translation_scale: float) -> tuple[torch.Tensor, np.ndarray]:
        T = relative(T_world_cam[t], T_world_cam[source])  # target camera -> source camera
        T[:3, 3] *= translation_scale
        warped, valid = warp(src, depth_t, torch.tensor(T, dtype=torch.float32)[None], K)
        return warped, valid[0, 0].numpy()

    true_warp, true_valid = warped_with(1.0)
    wrong_warp, wrong_valid = warped_with(1.5)
    mask = true_valid & wrong_valid & _away_from_depth_edges(depth, 3)
    assert mask.mean() > 0.3

    def grey_levels(a: torch.Tensor) -> np.ndarray:
        return ((target - a).abs().mean(dim=1)[0].numpy() * 255.0)[mask]

    true_err, wrong_err, identity_err = grey_levels(true_warp), grey_levels(wrong_warp), grey_levels(src)
    # Left over: bilinear interpolation of sharp texture edges (measured mean ~3, median ~0.6).
    assert true_err.mean() < 5.0
    assert np.median(true_err) < 1.5
    assert true_err.mean() < 0.4 * wrong_err.mean()
    assert true_err.mean() < 0.25 * identity_err.mean()

    pe_true = photometric_error(true_warp, target)[0, 0].numpy()[mask].mean()
    pe_identity = photometric_error(src, target)[0, 0].numpy()[mask].mean()
    assert pe_true < 0.25 * pe_identity, (pe_true, pe_identity)
