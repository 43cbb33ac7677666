"""learn.networks: shapes, contract, depth range, branch structure, gradients, pose output."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

from learn.networks import Monodepth2, Monodepth2L, PoseNet, ResNetEncoder, build_depth_net
from learn.networks.base import cast_weights_for_autocast, disp_to_depth, sparse_to_inverse_depth
from learn.networks.depth_decoder import DepthDecoder
from learn.networks.resnet import BasicBlock

B, H, W = 2, 64, 192
# Smaller inputs where the size does not matter: the CPUs are shared.
SMALL = (64, 64)


def _image(seed: int = 0, size: tuple[int, int] = (H, W)) -> torch.Tensor:
    return torch.rand(B, 3, *size, generator=torch.Generator().manual_seed(seed))


def _sparse(seed: int = 0, size: tuple[int, int] = (H, W)) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    keep = torch.rand(B, 1, *size, generator=g) < 0.05
    return torch.where(keep, 2.0 + 60.0 * torch.rand(B, 1, *size, generator=g), torch.zeros(B, 1, *size))


@pytest.fixture(scope="module")
def mono() -> Monodepth2:
    torch.manual_seed(0)
    return Monodepth2()


@pytest.fixture(scope="module")
def mono_l() -> Monodepth2L:
    torch.manual_seed(0)
    return Monodepth2L()


@pytest.fixture(scope="module")
def pose_net() -> PoseNet:
    torch.manual_seed(0)
    return PoseNet()


# --- ResNet encoder -------------------------------------------------------------------------------------

@pytest.mark.parametrize("maxpool", [True, False])
def test_encoder_strides_and_channels(maxpool: bool) -> None:
    enc = ResNetEncoder(18, in_channels=1, first_bn=maxpool, maxpool=maxpool)
    feats = enc(torch.rand(B, 1, H, W))
    assert enc.num_ch_enc == [64, 64, 128, 256, 512]
    assert [tuple(f.shape) for f in feats] == [(B, c, H >> (i + 1), W >> (i + 1)) for i, c in enumerate(enc.num_ch_enc)]


@pytest.mark.parametrize(("num_layers", "blocks"), [(18, [2, 2, 2, 2]), (34, [3, 4, 6, 3])])
def test_encoder_depth(num_layers: int, blocks: list[int]) -> None:
    enc = ResNetEncoder(num_layers)
    assert [len(getattr(enc, f"layer{i}")) for i in range(1, 5)] == blocks
    assert all(isinstance(b, BasicBlock) for i in range(1, 5) for b in getattr(enc, f"layer{i}"))


def test_encoder_rejects_other_depths() -> None:
    with pytest.raises(ValueError, match="18, 34"):
        ResNetEncoder(50)


def test_encoder_kaiming_init() -> None:
    enc = ResNetEncoder(18)
    w = enc.layer4[1].conv2.weight  # fan_out = 512 * 9
    assert w.std().item() == pytest.approx(math.sqrt(2.0 / (512 * 9)), rel=0.02)
    assert enc.layer4[1].bn2.weight.eq(1).all() and enc.layer4[1].bn2.bias.eq(0).all()


# --- decoder and depth networks ---------------------------------------------------------------------------

def test_decoder_scales() -> None:
    dec = DepthDecoder([64, 64, 128, 256, 512])
    h, w = SMALL
    feats = [torch.rand(B, c, h >> (i + 1), w >> (i + 1)) for i, c in enumerate([64, 64, 128, 256, 512])]
    with torch.no_grad():
        disps = dec(feats)
    assert [tuple(d.shape) for d in disps] == [(B, 1, h >> s, w >> s) for s in range(4)]
    assert all(((d > 0) & (d < 1)).all() for d in disps)


@pytest.mark.parametrize("arch", ["mono", "mono_l"])
def test_depth_net_contract(arch: str, request) -> None:
    net = request.getfixturevalue(arch)
    with torch.no_grad():
        disps = net(_image(), _sparse())
    assert isinstance(disps, list) and len(disps) == 4
    assert [tuple(d.shape) for d in disps] == [(B, 1, H >> s, W >> s) for s in range(4)]
    for d in disps:
        depth = net.depth(d)
        assert (depth >= 0.1).all() and (depth <= 100.0).all()


def test_depth_mapping_by_hand() -> None:
    net = Monodepth2(min_depth=0.5, max_depth=80.0)
    d = net.depth(torch.tensor([0.0, 1.0, 0.5]))
    expected = [80.0, 0.5, 1.0 / (1 / 80 + 0.5 * (1 / 0.5 - 1 / 80))]
    assert d.tolist() == pytest.approx(expected, rel=1e-6)
    assert disp_to_depth(torch.tensor(0.25), 0.1, 100.0).item() == pytest.approx(1 / (0.01 + 0.25 * 9.99))


def test_monodepth2_ignores_sparse_depth(mono: Monodepth2) -> None:
    mono.eval()
    with torch.no_grad():
        a = mono(_image(size=SMALL), None)
        b = mono(_image(size=SMALL), _sparse(size=SMALL))
    mono.train()
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_monodepth2l_requires_sparse_depth(mono_l: Monodepth2L) -> None:
    with pytest.raises(ValueError, match="sparse_depth"):
        mono_l(_image(size=SMALL), None)
    with pytest.raises(ValueError, match="sparse_depth"):
        mono_l(_image(size=SMALL), _sparse()[:, :, :32])


def test_monodepth2l_lidar_branch_structure(mono_l: Monodepth2L) -> None:
    net = mono_l
    lidar = net.lidar_encoder
    assert lidar.conv1.in_channels == 1 and lidar.num_layers == 18
    assert not any(isinstance(m, nn.MaxPool2d) for m in lidar.modules())
    assert isinstance(lidar.bn1, nn.Identity)
    assert any(isinstance(m, nn.MaxPool2d) for m in net.encoder.modules())
    assert isinstance(net.encoder.bn1, nn.BatchNorm2d)
    assert net.decoder.num_ch_enc == [128, 128, 256, 512, 1024]


def test_monodepth2l_feeds_inverse_depth_to_lidar_branch(mono_l: Monodepth2L, monkeypatch) -> None:
    seen = []
    original = mono_l.lidar_encoder.forward
    monkeypatch.setattr(mono_l.lidar_encoder, "forward", lambda x: seen.append(x) or original(x))
    sparse = _sparse(size=SMALL)
    with torch.no_grad():
        mono_l(_image(size=SMALL), sparse)
    expected = torch.where(sparse > 0, 1.0 / sparse.clamp_min(1e-6), torch.zeros_like(sparse))
    assert torch.equal(seen[0], expected)
    assert seen[0][sparse == 0].eq(0).all()
    assert torch.equal(sparse_to_inverse_depth(torch.tensor([0.0, 2.0, 0.5])), torch.tensor([0.0, 0.5, 2.0]))


# A step this small crosses no ReLU / max-pool kink along the direction (a step of 1e-6 crosses enough to
# move the difference by ~1 %, measured), while fp64 rounding still costs at most ~1e-4 of the derivative.
FD_STEP = 1e-8
FD_REL = 1e-3
# The depth's derivative in a LiDAR depth (metres) is ~1e-7 at initialisation, so at FD_STEP fp64
# rounding alone moves the difference by 0.2-1 % (measured, and by the CPU's kernels); at 1e-6 by ~2e-5,
# and no kink is crossed below ~1e-4 m along the direction (measured: 1e-4 moves it 0.4 %).
LIDAR_FD_STEP = 1e-6


def _directional(f, params: list[torch.Tensor], eps: float = FD_STEP) -> tuple[float, float]:
    """(autograd, central finite difference) derivative of the scalar ``f()`` along a random direction
    of ``params`` (fp64 tensors that require grad): equal to :data:`FD_REL` when the gradient is right."""
    g = torch.Generator().manual_seed(3)
    dirs = [torch.randn(p.shape, generator=g, dtype=p.dtype) for p in params]
    grads = torch.autograd.grad(f(), params)
    analytic = sum((gr * d).sum() for gr, d in zip(grads, dirs, strict=True)).item()
    with torch.no_grad():
        for p, d in zip(params, dirs, strict=True):
            p.add_(eps * d)
        plus = f().item()
        for p, d in zip(params, dirs, strict=True):
            p.sub_(2 * eps * d)
        minus = f().item()
        for p, d in zip(params, dirs, strict=True):
            p.add_(eps * d)
    return analytic, (plus - minus) / (2 * eps)


def _fp64_eval(net: nn.Module) -> nn.Module:
    """A deep copy of ``net`` in fp64 and eval mode (batch norm a fixed map, as finite differences need)."""
    import copy

    return copy.deepcopy(net).double().eval()


def test_monodepth2l_gradients_of_both_branches_match_finite_differences(mono_l: Monodepth2L) -> None:
    net = _fp64_eval(mono_l)
    image, sparse = _image(size=SMALL).double(), _sparse(size=SMALL).double()

    def loss() -> torch.Tensor:
        return sum(d.mean() for d in net(image, sparse))

    for conv in (net.encoder.conv1, net.lidar_encoder.conv1):
        analytic, numeric = _directional(loss, [conv.weight])
        assert abs(analytic) > 1e-6
        assert analytic == pytest.approx(numeric, rel=FD_REL)


def test_monodepth2l_output_derivative_in_the_lidar_matches_finite_differences(mono_l: Monodepth2L) -> None:
    """The depth's derivative in the LiDAR depths, at the pixels with a return, is what perturbing them
    gives (and not zero): the LiDAR reaches the output by the amount the graph says."""
    net = _fp64_eval(mono_l)
    image = _image(size=SMALL).double()
    sparse0 = _sparse(1, SMALL).double()
    has = sparse0 > 0
    values = sparse0[has].clone().requires_grad_(True)

    def depth_mean() -> torch.Tensor:
        sparse = torch.zeros_like(sparse0).masked_scatter(has, values)
        return net(image, sparse)[0].mean()

    analytic, numeric = _directional(depth_mean, [values], LIDAR_FD_STEP)
    assert abs(analytic) > 1e-9
    assert analytic == pytest.approx(numeric, rel=FD_REL)


@pytest.mark.parametrize("size", [(64, 200), (60, 192), (32, 192)])
def test_depth_net_rejects_sizes_not_multiple_of_32(mono: Monodepth2, size: tuple[int, int]) -> None:
    with pytest.raises(ValueError, match="multiples of 32"):
        mono(torch.rand(1, 3, *size))


def test_build_depth_net() -> None:
    assert isinstance(build_depth_net("monodepth2", 18, 0.1, 100.0), Monodepth2)
    net = build_depth_net("monodepth2l", 18, 0.5, 80.0)
    assert isinstance(net, Monodepth2L) and net.encoder.num_layers == 18
    assert (net.min_depth, net.max_depth) == (0.5, 80.0)
    with pytest.raises(ValueError, match=r"monodepth2, monodepth2l"):
        build_depth_net("packnet", 18, 0.1, 100.0)


def test_depth_range_validated() -> None:
    with pytest.raises(ValueError, match="min_depth"):
        Monodepth2(min_depth=10.0, max_depth=1.0)


# --- pose network -----------------------------------------------------------------------------------------

def test_pose_net_output_is_se3_near_identity(pose_net: PoseNet) -> None:
    with torch.no_grad():
        T = pose_net(_image(0, SMALL), _image(1, SMALL))
    assert T.shape == (B, 4, 4)
    R = T[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(B, 3, 3), atol=1e-5, rtol=0)
    assert torch.linalg.det(R).sub(1).abs().max() < 1e-5
    torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(B, 4))
    # Scaled by 0.01 at init: far from any real motion (~1 m, a few degrees).
    assert (R - torch.eye(3)).abs().max() < 0.05
    assert T[:, :3, 3].norm(dim=1).max() < 0.05


def test_pose_net_output_scale_is_linear_and_order_matters(pose_net: PoseNet, monkeypatch) -> None:
    pose_net.eval()
    im0, im1 = _image(0, SMALL), _image(1, SMALL)
    with torch.no_grad():
        aa_a, t_a = pose_net.pose_vectors(im0, im1)
        _, t_swapped = pose_net.pose_vectors(im1, im0)
        monkeypatch.setattr(pose_net, "output_scale", 0.1)
        aa_b, t_b = pose_net.pose_vectors(im0, im1)
    pose_net.train()
    assert PoseNet.__init__.__defaults__ == (18, 0.01)
    torch.testing.assert_close(t_b, 10 * t_a, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(aa_b, 10 * aa_a, rtol=1e-5, atol=1e-7)
    assert not torch.allclose(t_a, t_swapped)
    assert pose_net.encoder.conv1.in_channels == 6


def test_pose_net_gradient_matches_finite_differences(pose_net: PoseNet) -> None:
    net = _fp64_eval(pose_net)
    im0, im1 = _image(0, SMALL).double(), _image(1, SMALL).double()
    analytic, numeric = _directional(lambda: net(im0, im1)[:, :3, 3].sum(), [net.encoder.conv1.weight])
    assert abs(analytic) > 1e-9
    assert analytic == pytest.approx(numeric, rel=FD_REL)


# The convolution operators as a dispatch mode sees them (inference mode keeps conv2d whole); each takes
# (input, weight, bias, ...).
CONVOLUTIONS = (torch.ops.aten.conv2d.default, torch.ops.aten.conv_transpose2d.input,
                torch.ops.aten.convolution.default)


class Bf16ConvolutionsInFp32(TorchDispatchMode):
    """Computes every bf16 convolution as an fp32 convolution of the same bf16 values, rounded to bf16.

    A CPU without native bf16 runs bf16 convolutions through PyTorch's reference loop (ACMNet at 64x64:
    20 s a forward on 2 AVX2 cores). Two runs that feed every convolution the same inputs give the same
    outputs under this kernel as under the real one, and any difference in an input (a value, a dtype)
    shows in both, so comparing two runs under it tests what comparing them under the real kernel tests.
    Mixed dtypes go to the real operator, which refuses them."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in CONVOLUTIONS and args[0].dtype == args[1].dtype == torch.bfloat16:
            x, w, b, *rest = args
            return func(x.float(), w.float(), None if b is None else b.float(), *rest, **kwargs).to(torch.bfloat16)
        return func(*args, **kwargs)


def _autocast_then_cast_weights(arch: str) -> tuple[nn.Module, list[torch.Tensor], list[torch.Tensor]]:
    """A network's outputs under bf16 autocast, then again with its weights cast once beforehand."""
    torch.manual_seed(0)
    net = build_depth_net(arch, None if arch == "acmnet" else 18).eval()
    for m in net.modules():
        if isinstance(m, DepthDecoder):
            m.fp32_under_autocast = False
    # The smallest size the networks take; the roundings compared do not depend on the size.
    image = torch.rand(1, 3, 64, 64)
    sparse = torch.zeros(1, 1, 64, 64)
    sparse[..., 32::8, ::3] = torch.rand_like(sparse[..., 32::8, ::3]) * 40 + 2
    with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16):
        K = torch.tensor([[[37.0, 0.0, 32.0], [0.0, 123.0, 32.0], [0.0, 0.0, 1.0]]])
        want = net(image, sparse, K)
        cast_weights_for_autocast(net, torch.bfloat16)
        got = net(image, sparse, K)
    return net, want, got


def _check_cast(net: nn.Module, want: list[torch.Tensor], got: list[torch.Tensor]) -> None:
    for w, g in zip(want, got, strict=True):
        assert g.dtype == torch.float32 and torch.equal(w, g)
    heads = [p for h in net.disparity_heads() for p in h.parameters()]
    assert heads and all(p.dtype == torch.float32 for p in heads)
    convs = [m.weight for m in net.modules() if isinstance(m, nn.Conv2d)]
    assert sum(w.dtype == torch.bfloat16 for w in convs) >= len(convs) - len(heads)


@pytest.mark.parametrize("arch", ["monodepth2", "monodepth2l", "s2d", "nlspn", "acmnet", "san"])
def test_weights_cast_once_compute_exactly_what_autocast_computes(arch: str) -> None:
    """The inference fast path casts the conv / linear weights to bf16 once instead of in every
    forward: the same roundings, so the same output bit for bit; the disparity heads stay fp32."""
    with Bf16ConvolutionsInFp32():
        _check_cast(*_autocast_then_cast_weights(arch))


def test_weights_cast_once_compute_what_autocast_computes_with_the_real_bf16_kernels() -> None:
    _check_cast(*_autocast_then_cast_weights("monodepth2l"))
