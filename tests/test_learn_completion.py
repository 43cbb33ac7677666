"""The depth-completion networks (S2D, NLSPN, ACMNet, SAN): contract, gradients, and their operators
against closed forms (NLSPN propagation and deformable sampling, ACMNet's k-NN and back-projection,
the SAN's masked convolution)."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F
from test_learn_objective import _batch

from learn.config import LossConfig
from learn.networks import ARCHS, LIDAR_ARCHS, NETWORKS, SAN, build_depth_net
from learn.networks.graph import knn, pooled_points
from learn.networks.nlspn import BASE_OFFSETS, NLSPN, normalise_affinity, propagate, sample_neighbours, sampling_grid
from learn.networks.sparse_conv import MaskedBatchNorm2d, MaskedConv2d, SparseEncoder
from learn.training.objective import Objective, PoseInputs, scale_of


def _inputs(b: int, h: int, w: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """An image and a 4-row sparse depth (every 3rd column), like a 4-beam scan."""
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(b, 3, h, w, generator=g)
    sparse = torch.zeros(b, 1, h, w)
    rows = torch.linspace(h * 0.45, h * 0.8, 4).long()
    sparse[:, :, rows, ::3] = 3.0 + 60.0 * torch.rand(b, 1, 4, len(range(0, w, 3)), generator=g)
    return image, sparse


def _K(b: int, h: int, w: int) -> torch.Tensor:
    """KITTI-like intrinsics at (h, w), for the networks that back-project their LiDAR."""
    return torch.tensor([[0.58 * w, 0.0, 0.5 * w], [0.0, 1.92 * h, 0.5 * h], [0.0, 0.0, 1.0]]).expand(b, 3, 3)


def _layers(arch: str) -> int | None:
    """The smallest body of each network (ACMNet has no ResNet body)."""
    return None if arch == "acmnet" else 18


def test_every_arch_is_registered() -> None:
    assert set(ARCHS) == set(NETWORKS) == {"monodepth2", "monodepth2l", "s2d", "nlspn", "acmnet", "san"}
    assert set(LIDAR_ARCHS) == set(ARCHS) - {"monodepth2"}
    assert all(NETWORKS[a].name == a for a in ARCHS)


@pytest.mark.parametrize("arch", sorted(NETWORKS))
def test_forward_backward_reaches_every_parameter(arch: str) -> None:
    # 64x192 (the smallest training size of the suite, 4 decoder scales and ACMNet's three graph levels
    # included); no operator of the networks depends on the size beyond its multiple of 32.
    size = (64, 192)
    torch.manual_seed(0)
    net = build_depth_net(arch)     # the paper's body: ResNet-34 for S2D and NLSPN
    image, sparse = _inputs(2, *size)
    disps = net(image, sparse, _K(2, *size))
    assert disps[0].shape == (2, 1, *size)
    for d in disps:
        assert d.shape[:2] == (2, 1) and size[0] % d.shape[-2] == 0
        assert torch.isfinite(d).all() and d.min() >= 0 and d.max() <= 1
    depth = net.depth(disps[0])
    assert depth.min() >= net.min_depth - 1e-4 and depth.max() <= net.max_depth + 1e-3
    sum(d.mean() for d in disps).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, f"no gradient reaches {missing[:5]}"
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())


@pytest.mark.parametrize("arch", sorted(NETWORKS))
def test_every_network_starts_unsaturated_in_the_middle_of_its_depth_range(arch: str) -> None:
    # Each disparity head starts at the disparity of sqrt(min_depth * max_depth) (3.2 m for 0.1-100 m;
    # learn.networks.base), and its logits must stay near that start: a sigmoid far from it passes little
    # gradient (ACMNet with He-initialised heads: 42-71 % of its disparities more than 4.6 logits from
    # their start, i.e. outside (0.01, 0.99) from a start at 0.5, and short trainings did not learn).
    torch.manual_seed(0)
    net = build_depth_net(arch, _layers(arch)).train()
    assert net.start_depth() == pytest.approx(math.sqrt(net.min_depth * net.max_depth))
    start = torch.logit(net.disp(torch.tensor(net.start_depth())))
    image, sparse = _inputs(2, 64, 192)
    with torch.no_grad():
        disps = net(image, sparse if arch in LIDAR_ARCHS else None, _K(2, 64, 192))
    for i, d in enumerate(disps):
        near = ((torch.logit(d) - start).abs() < 4.6).float().mean().item()
        assert near > 0.99, f"{arch} output {i}: only {near:.1%} of the logits within 4.6 of the start"
    median = net.depth(disps[0]).median().item()
    assert net.start_depth() / 2 < median < 2 * net.start_depth(), f"{arch} starts at {median:.2f} m"


@pytest.mark.parametrize("arch", ["s2d", "nlspn", "acmnet"])
def test_completion_nets_need_and_use_the_lidar(arch: str) -> None:
    torch.manual_seed(0)
    net = build_depth_net(arch, _layers(arch)).eval()
    image, sparse = _inputs(1, 64, 128)
    K = _K(1, 64, 128)
    with pytest.raises(ValueError, match="sparse_depth"):
        net(image, None, K)
    with torch.no_grad():
        a, b = (net.depth(net(image, lidar, K)[0]) for lidar in (sparse, sparse * 0.5))
    # float32 noise is ~1e-7 relative; a network that ignored its LiDAR would give exactly the same depth
    assert ((a - b).abs() / a).max() > 1e-4


# --- NLSPN ------------------------------------------------------------------------------------------------

def test_nlspn_with_zero_affinities_returns_its_initial_depth() -> None:
    torch.manual_seed(0)
    net = NLSPN(18).eval()
    last = net.guidance_head[-1].conv
    with torch.no_grad():
        last.weight[16:] = 0.0    # channels 16..23: the affinity logits
        last.bias[16:] = 0.0
    image, sparse = _inputs(1, 64, 128)
    with torch.no_grad():
        depth0, offsets, logits, _ = net.initial(image, sparse)
        out = net(image, sparse)[0]
    assert offsets.abs().max() > 0 and logits.abs().max() == 0
    assert torch.equal(out, net.disp(depth0))
    # And the propagation alone: zero affinity is the identity, whatever the offsets.
    depth = torch.rand(2, 1, 9, 11)
    grid = sampling_grid(torch.randn(2, 16, 9, 11))
    assert torch.equal(propagate(depth, torch.zeros(2, 8, 9, 11), grid, 18), depth)


def test_nlspn_zero_offsets_is_a_3x3_weighted_average() -> None:
    g = torch.Generator().manual_seed(3)
    h, w = 7, 9
    depth = torch.rand(2, 1, h, w, generator=g) * 50
    affinity = normalise_affinity(torch.randn(2, 8, h, w, generator=g), torch.rand(2, 8, h, w, generator=g),
                                  torch.tensor(4.0))
    out = propagate(depth, affinity, sampling_grid(torch.zeros(2, 16, h, w)), iterations=1)
    padded = F.pad(depth, (1, 1, 1, 1))                 # zeros outside the image
    by_hand = torch.zeros_like(depth)
    for b, y, x in itertools.product(range(2), range(h), range(w)):
        total = depth[b, 0, y, x].clone()
        for k, (dy, dx) in enumerate(BASE_OFFSETS):
            a = affinity[b, k, y, x]
            total += a * (padded[b, 0, y + 1 + dy, x + 1 + dx] - depth[b, 0, y, x])
        by_hand[b, 0, y, x] = total
    torch.testing.assert_close(out, by_hand, rtol=1e-5, atol=1e-5)


def test_nlspn_affinity_normalisation() -> None:
    logits = torch.randn(3, 8, 5, 5) * 4
    a = normalise_affinity(logits, torch.ones(3, 8, 5, 5), torch.tensor(0.5))
    assert a.abs().sum(dim=1).max() <= 1 + 1e-6
    small = normalise_affinity(logits, torch.ones(3, 8, 5, 5), torch.tensor(100.0))
    torch.testing.assert_close(small, torch.tanh(logits) / 100.0)    # sum |a| <= 8 / 100: left as is


def test_deformable_sampling_equals_an_explicit_bilinear_gather() -> None:
    g = torch.Generator().manual_seed(5)
    b, c, h, w = 2, 3, 6, 8
    x = torch.randn(b, c, h, w, generator=g)
    offsets = torch.randn(b, 16, h, w, generator=g) * 2.0      # some neighbours land outside the image
    sampled = sample_neighbours(x, sampling_grid(offsets))      # (B, C, 8, H, W)
    expected = torch.zeros_like(sampled)

    def at(bi: int, yi: int, xi: int) -> torch.Tensor:
        inside = 0 <= yi < h and 0 <= xi < w
        return x[bi, :, yi, xi] if inside else torch.zeros(c)

    for bi, k, yy, xx in itertools.product(range(b), range(8), range(h), range(w)):
        py = yy + BASE_OFFSETS[k][0] + float(offsets[bi, 2 * k, yy, xx])
        px = xx + BASE_OFFSETS[k][1] + float(offsets[bi, 2 * k + 1, yy, xx])
        y0, x0 = int(torch.floor(torch.tensor(py))), int(torch.floor(torch.tensor(px)))
        fy, fx = py - y0, px - x0
        expected[bi, :, k, yy, xx] = ((1 - fy) * (1 - fx) * at(bi, y0, x0) + (1 - fy) * fx * at(bi, y0, x0 + 1)
                                      + fy * (1 - fx) * at(bi, y0 + 1, x0) + fy * fx * at(bi, y0 + 1, x0 + 1))
    torch.testing.assert_close(sampled, expected, rtol=1e-5, atol=1e-5)


# --- ACMNet -------------------------------------------------------------------------------------------

def test_chunked_knn_equals_brute_force() -> None:
    g = torch.Generator().manual_seed(7)
    points = torch.rand(700, 3, generator=g) * torch.tensor([40.0, 5.0, 80.0])
    batch = torch.cat([torch.zeros(400, dtype=torch.long), torch.ones(297, dtype=torch.long),
                       torch.full((3,), 2, dtype=torch.long)])        # element 2: fewer than k + 1 points
    idx, valid = knn(points, batch, k=6, block_elements=3 * 700 * 16)  # blocks of 16 query points
    for i in range(len(points)):
        same = torch.nonzero(batch == batch[i]).squeeze(1)
        same = same[same != i]
        d = (points[same] - points[i]).pow(2).sum(-1)
        order = same[torch.argsort(d)][:6]
        n = len(order)
        assert valid[i, :n].all() and not valid[i, n:].any()
        assert torch.equal(idx[i, :n], order)
        assert (idx[i, n:] == i).all()


def test_pooled_points_back_project_the_pixel_of_the_return() -> None:
    sparse = torch.zeros(1, 1, 8, 8)
    sparse[0, 0, 5, 2] = 10.0
    sparse[0, 0, 5, 3] = 12.0        # same 2x2 cell at stride 2: the farther one is kept
    sparse[0, 0, 1, 7] = 4.0
    K = torch.tensor([[[100.0, 0, 3.5], [0, 50.0, 3.5], [0, 0, 1]]])
    cells, batch, xyz = pooled_points(sparse, K, 2)
    assert cells.tolist() == [3, 2 * 4 + 1]     # (y=0, x=3) and (y=2, x=1) in the 4 x 4 map
    assert batch.tolist() == [0, 0]
    torch.testing.assert_close(xyz[0], torch.tensor([(7 - 3.5) * 4 / 100, (1 - 3.5) * 4 / 50, 4.0]))
    torch.testing.assert_close(xyz[1], torch.tensor([(3 - 3.5) * 12 / 100, (5 - 3.5) * 12 / 50, 12.0]))


def test_acmnet_trains_on_its_three_outputs_with_the_original_weights() -> None:
    net = NETWORKS["acmnet"]
    assert net.output_weights == (1.0, 0.5, 0.5)
    batch = _batch()
    T = torch.eye(4).expand(2, 2, 4, 4).clone()
    T[:, :, 0, 3] = 0.3
    poses = PoseInputs(T, torch.ones(2, 2, dtype=torch.bool))
    g = torch.Generator().manual_seed(2)
    disps = [torch.rand(2, 1, 16, 24, generator=g) * 0.5 + 0.05 for _ in range(3)]
    depth_of = net().depth
    cfg = LossConfig()
    weighted = Objective(cfg)(disps, depth_of, batch, poses, net.output_weights).loss
    each = [Objective(cfg)([d], depth_of, batch, poses).loss for d in disps]
    torch.testing.assert_close(weighted, (each[0] + 0.5 * each[1] + 0.5 * each[2]) / 2.0)
    assert [scale_of(d, (16, 24)) for d in disps] == [0, 0, 0]
    assert scale_of(torch.zeros(1, 1, 4, 6), (16, 24)) == 2


# --- SAN ------------------------------------------------------------------------------------------------

def test_masked_conv_equals_a_dense_conv_at_the_active_sites() -> None:
    g = torch.Generator().manual_seed(11)
    torch.manual_seed(0)
    conv = MaskedConv2d(2, 3, kernel_size=5)
    x = torch.randn(1, 2, 9, 10, generator=g)
    mask = (torch.rand(1, 1, 9, 10, generator=g) < 0.3).float()
    out = conv(x, mask)
    r = 2
    for y, xx in itertools.product(range(9), range(10)):
        if not mask[0, 0, y, xx]:
            assert (out[0, :, y, xx] == 0).all()
            continue
        # The sum over the active inputs of the window only.
        total = conv.bias.detach().clone()
        for dy, dx in itertools.product(range(-r, r + 1), range(-r, r + 1)):
            yy, xi = y + dy, xx + dx
            if 0 <= yy < 9 and 0 <= xi < 10 and mask[0, 0, yy, xi]:
                total += conv.weight[:, :, dy + r, dx + r].detach() @ x[0, :, yy, xi]
        torch.testing.assert_close(out[0, :, y, xx], total, rtol=1e-5, atol=1e-5)


def test_sparse_encoder_is_zero_off_the_active_cells() -> None:
    torch.manual_seed(0)
    enc = SparseEncoder(1, (8, 8, 16, 16, 32))
    mask = torch.zeros(1, 1, 64, 64)
    mask[0, 0, 40, 10] = 1.0
    maps = enc(mask * 0.1, mask)
    for s, m in enumerate(maps):
        stride = 2 ** (s + 1)
        active = torch.zeros(m.shape[-2:], dtype=torch.bool)
        active[40 // stride, 10 // stride] = True
        assert (m[0][:, ~active] == 0).all()


def test_san_without_lidar_is_its_image_path() -> None:
    torch.manual_seed(0)
    san = SAN(18).eval()
    image, sparse = _inputs(1, 64, 128)
    with torch.no_grad():
        alone = san(image, None)
        path = san.decoder(san.encoder((image - 0.45) / 0.225))
        completed = san(image, sparse)
    for a, b in zip(alone, path, strict=True):
        assert torch.equal(a, b)
    assert (completed[0] - alone[0]).abs().max() > 1e-4


def test_masked_batch_norm_uses_the_active_sites_only() -> None:
    g = torch.Generator().manual_seed(13)
    x = torch.randn(2, 4, 6, 7, generator=g) * 3 + 1
    mask = (torch.rand(2, 1, 6, 7, generator=g) < 0.4).float()
    bn = MaskedBatchNorm2d(4)
    out = bn(x, mask)
    active = x.permute(1, 0, 2, 3)[:, mask[:, 0].bool()]           # (C, n) the active values
    ref = torch.nn.BatchNorm1d(4)
    expected = ref(active.T).T
    torch.testing.assert_close(out.permute(1, 0, 2, 3)[:, mask[:, 0].bool()], expected, rtol=1e-5, atol=1e-5)
    assert (out[mask.expand_as(out) == 0] == 0).all()
    torch.testing.assert_close(bn.running_mean, ref.running_mean)
    torch.testing.assert_close(bn.running_var, ref.running_var)
