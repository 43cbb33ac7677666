"""learn.losses: SSIM, photometric error and auto-masking, LiDAR losses, smoothness, IMU; exact answers."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from learn.losses import (
    automask,
    dilate_sparse,
    hinted_loss,
    imu_loss,
    lidar_loss,
    lidar_residual,
    masked_loss,
    min_over_sources,
    naive_loss,
    photometric_error,
    reprojection_error,
    smoothness_loss,
    ssim,
    ssim_dissimilarity,
)
from learn.losses.ssim import C1, C2


def _t(rows: list, dtype=torch.float64) -> torch.Tensor:
    """A (1, 1, h, w) tensor from nested lists."""
    return torch.tensor(rows, dtype=dtype)[None, None]


def _window_ssim(xs: list[float], ys: list[float], c1: float, c2: float) -> float:
    """SSIM of two explicit 9-value windows, the textbook formula with biased variances."""
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    vx = sum((a - mx) ** 2 for a in xs) / n
    vy = sum((b - my) ** 2 for b in ys) / n
    cov = sum((a - mx) * (b - my) for a, b in zip(xs, ys, strict=True)) / n
    return (2 * mx * my + c1) * (2 * cov + c2) / ((mx * mx + my * my + c1) * (vx + vy + c2))


# --- SSIM -------------------------------------------------------------------------------------------------

def test_ssim_of_image_with_itself_is_one() -> None:
    x = torch.rand(2, 3, 16, 20, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(ssim(x, x), torch.ones_like(x), atol=1e-6, rtol=0)
    assert ssim_dissimilarity(x, x).abs().max() < 1e-6


def test_ssim_centre_pixel_by_hand() -> None:
    # Centre of a 3x3 image: the window is the whole image, no padding involved.
    y = [[0.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]]
    x = [[0.5] * 3] * 3
    # mu_x = 1/2, mu_y = 4/9, var_x = 0, var_y = 4/9 - 16/81 = 20/81, cov = 0.
    expected = (2 * 0.5 * 4 / 9 + C1) * C2 / ((0.25 + 16 / 81 + C1) * (20 / 81 + C2))
    assert ssim(_t(x), _t(y))[0, 0, 1, 1].item() == pytest.approx(expected, rel=1e-9)
    assert ssim_dissimilarity(_t(x), _t(y))[0, 0, 1, 1].item() == pytest.approx((1 - expected) / 2, rel=1e-9)


def test_ssim_corner_pixel_reflection_padding_by_hand() -> None:
    x = [[0.0, 0.1, 0.2], [0.3, 0.4, 0.5], [0.6, 0.7, 0.8]]
    y = [[0.9, 0.2, 0.0], [0.1, 0.7, 0.3], [0.5, 0.5, 0.4]]
    # Reflection padding mirrors without repeating the edge: the window of pixel (0, 0) is
    # rows (1, 0, 1) x cols (1, 0, 1).
    def window(a: list) -> list[float]:
        return [a[r][c] for r in (1, 0, 1) for c in (1, 0, 1)]

    for c1, c2 in ((C1, C2), (0.01**2, 0.03**2)):
        expected = _window_ssim(window(x), window(y), c1, c2)
        assert ssim(_t(x), _t(y), c1, c2)[0, 0, 0, 0].item() == pytest.approx(expected, rel=1e-9)
    # The constants matter: the two settings give different values here.
    assert ssim(_t(x), _t(y))[0, 0, 0, 0].item() != pytest.approx(ssim(_t(x), _t(y), 1e-2, 3e-2)[0, 0, 0, 0].item())


# --- photometric error --------------------------------------------------------------------------------------

def test_photometric_error_constant_images_by_hand() -> None:
    a = torch.full((1, 3, 5, 6), 0.2, dtype=torch.float64)
    b = torch.full((1, 3, 5, 6), 0.5, dtype=torch.float64)
    s = (2 * 0.2 * 0.5 + C1) / (0.04 + 0.25 + C1)  # variances and covariance are 0
    expected = 0.85 * (1 - s) / 2 + 0.15 * 0.3
    pe = photometric_error(a, b)
    assert pe.shape == (1, 1, 5, 6)
    torch.testing.assert_close(pe, torch.full_like(pe, expected), atol=1e-7, rtol=0)
    torch.testing.assert_close(photometric_error(a, b, alpha=0.0), torch.full_like(pe, 0.3))


def test_photometric_error_averages_channels() -> None:
    a = torch.zeros(1, 3, 4, 4, dtype=torch.float64)
    b = a.clone()
    b[:, 0] = 0.6  # only one channel differs, by 0.6
    torch.testing.assert_close(photometric_error(a, b, alpha=0.0), torch.full((1, 1, 4, 4), 0.2, dtype=torch.float64))


def test_min_over_sources_and_automask_by_hand() -> None:
    e1, e2 = _t([[0.1, 0.5, 0.3]]), _t([[0.4, 0.2, 0.3]])
    assert min_over_sources([e1, e2]).flatten().tolist() == [0.1, 0.2, 0.3]
    identity = _t([[0.2, 0.1, 0.3]])
    mask = automask(min_over_sources([e1, e2]), identity)
    assert mask.dtype == torch.bool
    assert mask.flatten().tolist() == [True, False, False]  # the tie is not explained by the warp
    # Off by default means deterministic; on, the tiny noise breaks the tie in favour of the warp.
    assert torch.equal(automask(e1, identity), automask(e1, identity))
    noisy = automask(min_over_sources([e1, e2]), identity, tie_break=1e-5, generator=torch.Generator().manual_seed(0))
    assert noisy.flatten().tolist() == [True, False, True]


def test_reprojection_error_perfect_warp_is_zero_and_masked_in() -> None:
    g = torch.Generator().manual_seed(1)
    target = torch.rand(1, 3, 8, 10, generator=g)
    other = torch.rand(1, 3, 8, 10, generator=g)
    error, mask = reprojection_error(target, [other, target], sources=[other, other])
    assert error.abs().max() < 1e-6
    assert mask.all()
    error, mask = reprojection_error(target, [other], sources=None)
    assert mask.all() and error.min() > 0


# --- LiDAR losses -------------------------------------------------------------------------------------------

D = [[2.0, 4.0], [6.0, 8.0]]
HL = [[1.0, 0.0], [0.0, 10.0]]
PHOTO = [[0.1, 0.2], [0.3, 0.8]]


def test_lidar_residual_both_spaces() -> None:
    assert lidar_residual(_t(D), _t(HL)).flatten().tolist() == [1.0, 0.0, 0.0, 2.0]
    inv = lidar_residual(_t(D), _t(HL), space="inverse_depth").flatten().tolist()
    assert inv == pytest.approx([0.5, 0.0, 0.0, 1 / 8 - 1 / 10])
    with pytest.raises(ValueError, match="depth, inverse_depth"):
        lidar_residual(_t(D), _t(HL), space="log")


def test_naive_loss_by_hand() -> None:
    loss, parts = naive_loss(_t(D), _t(HL), _t(PHOTO))
    assert parts["lidar"].item() == pytest.approx(1.5)  # (|2-1| + |8-10|) / 2
    assert parts["photometric"].item() == pytest.approx(0.35)  # all four pixels
    assert parts["lidar_fraction"].item() == pytest.approx(0.5)
    assert loss.item() == pytest.approx(1.85)
    loss, _ = naive_loss(_t(D), _t(HL), _t(PHOTO), lidar_weight=0.5, space="inverse_depth")
    assert loss.item() == pytest.approx(0.5 * (0.5 + 0.025) / 2 + 0.35)
    mask = _t([[True, False], [True, True]], dtype=torch.bool)
    _, parts = naive_loss(_t(D), _t(HL), _t(PHOTO), photo_mask=mask)
    assert parts["photometric"].item() == pytest.approx((0.1 + 0.3 + 0.8) / 3)


def test_masked_loss_by_hand() -> None:
    loss, parts = masked_loss(_t(D), _t(HL), _t(PHOTO))
    assert parts["photometric"].item() == pytest.approx(0.25)  # only the two pixels without LiDAR
    assert loss.item() == pytest.approx(1.75)


def test_masked_loss_has_no_photometric_term_at_lidar_pixels() -> None:
    photo = _t(PHOTO).requires_grad_(True)
    loss, _ = masked_loss(_t(D), _t(HL), photo)
    loss.backward()
    assert photo.grad.flatten().tolist() == pytest.approx([0.0, 0.5, 0.5, 0.0])
    changed = _t(PHOTO)
    changed[_t(HL) > 0] = 7.0
    assert masked_loss(_t(D), _t(HL), changed)[0].item() == loss.item()
    # The naive loss, in contrast, sees the change.
    assert naive_loss(_t(D), _t(HL), changed)[0].item() != naive_loss(_t(D), _t(HL), _t(PHOTO))[0].item()


def test_hinted_loss_by_hand() -> None:
    # LiDAR better at (0, 0) only; the 0 hints at (0, 1) and (1, 0) must be ignored: no LiDAR there.
    hint = _t([[0.05, 0.0], [0.0, 0.9]])
    depth = _t(D).requires_grad_(True)
    loss, parts = hinted_loss(depth, _t(HL), _t(PHOTO), hint)
    assert parts["lidar"].item() == pytest.approx(1.0)
    assert parts["hint_fraction"].item() == pytest.approx(0.5)
    assert loss.item() == pytest.approx(1.35)
    loss.backward()
    assert depth.grad.flatten().tolist() == pytest.approx([1.0, 0.0, 0.0, 0.0])  # d|D - H|/dD = sign = +1


def test_lidar_loss_dispatch() -> None:
    args = (_t(D), _t(HL), _t(PHOTO))
    assert lidar_loss("masked", *args)[0].item() == masked_loss(*args)[0].item()
    assert lidar_loss("naive", *args)[0].item() == naive_loss(*args)[0].item()
    assert lidar_loss("hinted", *args, hint_error=_t(PHOTO) - 1)[0].item() == pytest.approx(1.5 + 0.35)
    with pytest.raises(ValueError, match="hint_error"):
        lidar_loss("hinted", *args)
    with pytest.raises(ValueError, match="naive, masked, hinted"):
        lidar_loss("other", *args)


def test_lidar_loss_without_returns_is_photometric_only() -> None:
    loss, parts = masked_loss(_t(D), torch.zeros(1, 1, 2, 2, dtype=torch.float64), _t(PHOTO))
    assert parts["lidar"].item() == 0.0
    assert loss.item() == pytest.approx(0.35)


# --- dilated LiDAR ------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("kernel", "iterations"), [(3, 1), (4, 1), (10, 2)])
def test_dilate_sparse_matches_cv2_on_inverse_depth(kernel: int, iterations: int) -> None:
    rng = np.random.default_rng(kernel)
    sparse = np.where(rng.random((24, 40)) < 0.02, rng.uniform(2.0, 80.0, (24, 40)), 0.0).astype(np.float32)
    inv = np.where(sparse > 0, 1.0 / np.where(sparse > 0, sparse, 1.0), 0.0).astype(np.float32)
    ref_inv = cv2.dilate(inv, np.ones((kernel, kernel), np.uint8), iterations=iterations)
    ref = np.where(ref_inv > 0, 1.0 / np.where(ref_inv > 0, ref_inv, 1.0), 0.0)
    out = dilate_sparse(torch.from_numpy(sparse)[None, None], kernel, iterations)[0, 0].numpy()
    assert out.shape == sparse.shape
    np.testing.assert_allclose(out, ref, rtol=1e-6, atol=0)
    assert ((out > 0) == (ref_inv > 0)).all()


def test_dilate_sparse_keeps_nearest_by_hand() -> None:
    sparse = torch.zeros(1, 1, 1, 5)
    sparse[0, 0, 0, 1] = 10.0
    sparse[0, 0, 0, 3] = 5.0
    assert dilate_sparse(sparse, 3)[0, 0, 0].tolist() == [10.0, 10.0, 5.0, 5.0, 5.0]


# --- smoothness ------------------------------------------------------------------------------------------------

def test_smoothness_zero_on_constant_depth() -> None:
    image = torch.rand(2, 3, 6, 7, generator=torch.Generator().manual_seed(0))
    assert smoothness_loss(torch.full((2, 1, 6, 7), 0.3), image).item() == 0.0


def test_smoothness_by_hand() -> None:
    disp = _t([[1.0, 3.0], [1.0, 3.0]])  # mean 2: d* = [[0.5, 1.5], [0.5, 1.5]], |dx d*| = 1, dy = 0
    flat = torch.zeros(1, 3, 2, 2, dtype=torch.float64)
    assert smoothness_loss(disp, flat).item() == pytest.approx(1.0)
    edge = flat.clone()
    edge[:, 0, :, 1] = 1.5  # channel-mean |dx I| = 0.5 on both rows
    assert smoothness_loss(disp, edge).item() == pytest.approx(math.exp(-0.5))
    assert smoothness_loss(10 * disp, edge).item() == pytest.approx(math.exp(-0.5))  # scale invariant


# --- IMU -------------------------------------------------------------------------------------------------------

def test_imu_loss_by_hand() -> None:
    t_pred = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
    imu = torch.tensor([4.0, 1.5])
    assert imu_loss(t_pred, imu).item() == pytest.approx(0.75)  # (|5 - 4| + |1 - 1.5|) / 2
    assert imu_loss(t_pred, imu, valid=torch.tensor([True, False])).item() == pytest.approx(1.0)
    assert imu_loss(t_pred, imu, valid=torch.tensor([False, False])).item() == 0.0
