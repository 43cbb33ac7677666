"""What every depth network shares: the input contract, the image normalisation, the depth range, and
what a network says about itself (its name, what it takes), from which the registry of
:mod:`learn.networks.depth_net` is made.

Contract of a depth network: ``forward(image, sparse_depth, K) -> [disp_0, ...]``, image (B, 3, H, W)
float in [0, 1], sparse_depth (B, 1, H, W) metres with 0 = no return (None for a camera-only network),
K (B, 3, 3) the intrinsics at (H, W), px (read by the networks that back-project their LiDAR,
``takes_intrinsics``; the others may be given it and do not use it); each disp (B, 1, h, w) a sigmoid
disparity in [0, 1] at the input size or a power-of-two fraction of it, the first one the prediction;
``depth(disp)`` maps a disparity to metres in [min_depth, max_depth]. H and W must be multiples of 32,
at least 64. The checks of these inputs are :meth:`DepthNet.check_inputs`, run by every ``forward``.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from torch import Tensor, nn

# Monodepth2's input normalisation, applied inside the networks so callers pass plain [0, 1] images.
IMAGE_MEAN = 0.45
IMAGE_STD = 0.225
SIZE_MULTIPLE = 32
# The stride-32 map must be at least 2 x 2 for the decoder's reflection padding.
MIN_SIZE = 64


def at_least_fp32(x: Tensor) -> Tensor:
    """``x`` in fp32 when it is in a narrower float type (bf16, fp16), else unchanged: a network put in
    fp64 (the gradient checks of the tests) stays in fp64 where the fp32 islands of autocast are."""
    return x.to(torch.promote_types(x.dtype, torch.float32))


def disparity_head(head: nn.Module, features: Tensor) -> Tensor:
    """sigmoid(head(features)): a network's disparity, computed in fp32 whatever the autocast.

    A disparity logit l in bf16 carries a relative error of ~|l| x 2^-8, and disp ~ e^l for the far
    depths, so the depth did too: 1.4 % at p99 on a trained Monodepth2-L against 0.56 % with the head
    in fp32. The head has one output channel; fp32 costs nothing there.
    """
    with torch.autocast(features.device.type, enabled=False):
        return torch.sigmoid(head(at_least_fp32(features)))


def disp_to_depth(disp: Tensor, min_depth: float, max_depth: float) -> Tensor:
    """Monodepth2 mapping of a sigmoid disparity in [0, 1] to depth in metres in [min_depth, max_depth]."""
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


def depth_to_disp(depth: Tensor, min_depth: float, max_depth: float) -> Tensor:
    """The inverse of :func:`disp_to_depth`: metres (clamped to [min_depth, max_depth]) -> disparity in [0, 1]."""
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    return (1.0 / depth.clamp(min_depth, max_depth) - min_disp) / (max_disp - min_disp)


def sparse_to_inverse_depth(sparse_depth: Tensor) -> Tensor:
    """1 / H where H > 0, else 0; same shape. Metres -> 1/m (and, applied twice, back)."""
    has_return = sparse_depth > 0
    # The clamp keeps the unused branch finite, so no inf/NaN leaks through torch.where.
    return torch.where(has_return, 1.0 / sparse_depth.clamp_min(1e-6), torch.zeros_like(sparse_depth))


def normalise_image(image: Tensor) -> Tensor:
    """(B, C, H, W) images in [0, 1] (C = 3, or 6 for a stacked pair) -> the networks' zero-centred input."""
    return (image - IMAGE_MEAN) / IMAGE_STD


def check_image(image: Tensor) -> None:
    """ValueError unless ``image`` is (B, 3, H, W) with H, W multiples of 32, at least 64."""
    if image.dim() != 4 or image.shape[1] != 3:
        raise ValueError(f"image must be (B, 3, H, W), got {tuple(image.shape)}")
    h, w = image.shape[-2:]
    if h % SIZE_MULTIPLE or w % SIZE_MULTIPLE or h < MIN_SIZE or w < MIN_SIZE:
        raise ValueError(f"image height and width must be multiples of {SIZE_MULTIPLE} and at least {MIN_SIZE}, "
                         f"got {h} x {w}")


def check_sparse(image: Tensor, sparse_depth: Tensor | None, name: str, channels: int = 1) -> Tensor:
    """``sparse_depth``, checked to be (B, channels, H, W) beside the (B, 3, H, W) image (2 channels:
    the returns and their classical completion, :mod:`learn.networks.prior`); ValueError naming the
    network."""
    if sparse_depth is None:
        raise ValueError(f"{name} needs sparse_depth (B, {channels}, H, W) in metres, 0 = no return")
    expected = (image.shape[0], channels, *image.shape[-2:])
    if tuple(sparse_depth.shape) != expected:
        raise ValueError(f"sparse_depth must be {expected}, got {tuple(sparse_depth.shape)}")
    return sparse_depth


def check_intrinsics(image: Tensor, K: Tensor | None, name: str) -> Tensor:
    """``K``, checked to be (B, 3, 3) beside the (B, 3, H, W) image; ValueError naming the network."""
    if K is None:
        raise ValueError(f"{name} back-projects its LiDAR with the camera intrinsics: give K (B, 3, 3), px, at "
                         "the network's input size")
    if tuple(K.shape) != (image.shape[0], 3, 3):
        raise ValueError(f"K must be ({image.shape[0]}, 3, 3), got {tuple(K.shape)}")
    return K


class DepthNet(nn.Module):
    """Depth range handling and the input checks shared by the depth networks, and what each network
    says about itself (class attributes; :mod:`learn.networks.depth_net` registers them by ``name``):

    name             its config name (``model.arch``)
    display_name     how the paper names it
    takes_lidar      whether it is fed the sparse depth (``lidar_optional``: it also predicts without)
    takes_intrinsics whether it reads K (it back-projects its LiDAR)
    layer_choices    the ResNet depths its body may have (``model.num_layers``), ``default_layers`` the
                     paper's; empty for a network without a ResNet body, which then refuses the option
    takes_prior      whether it can be fed the classical completion (:mod:`learn.networks.prior`)
    graph_strides    the strides of the point graphs it reads, ``graph_k`` their neighbours (the data
                     pipeline builds them: :mod:`learn.data.point_graphs`); empty for none
    output_weights   the weight of each output in the loss (None: all outputs weigh the same)

    Subclasses implement :meth:`disparities` (the inputs already checked); a network with a Monodepth2
    decoder (``self.decoder``) has its disparity heads found there.
    """

    name: ClassVar[str] = ""
    display_name: ClassVar[str] = ""
    takes_lidar: ClassVar[bool] = True
    lidar_optional: ClassVar[bool] = False
    takes_intrinsics: ClassVar[bool] = False
    layer_choices: ClassVar[tuple[int, ...]] = (18, 34)
    default_layers: ClassVar[int | None] = 18
    takes_prior: ClassVar[bool] = False
    graph_strides: ClassVar[tuple[int, ...]] = ()
    graph_k: ClassVar[int] = 0
    output_weights: tuple[float, ...] | None = None
    # The channels of the sparse-depth input: 1, or 2 with the prior of learn.networks.prior.
    lidar_channels: int = 1

    def __init__(self, min_depth: float, max_depth: float) -> None:
        super().__init__()
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)

    def depth(self, disp: Tensor) -> Tensor:
        """Metres in [min_depth, max_depth] from a sigmoid disparity of any shape."""
        return disp_to_depth(disp, self.min_depth, self.max_depth)

    def disp(self, depth: Tensor) -> Tensor:
        """The disparity in [0, 1] of a depth in metres (clamped to the range)."""
        return depth_to_disp(depth, self.min_depth, self.max_depth)

    def check_inputs(self, image: Tensor, sparse_depth: Tensor | None, K: Tensor | None) -> None:
        """ValueError, naming the network, unless the inputs are those of the contract above."""
        check_image(image)
        if self.takes_lidar and not (self.lidar_optional and sparse_depth is None):
            check_sparse(image, sparse_depth, self.display_name, self.lidar_channels)
        if self.takes_intrinsics:
            check_intrinsics(image, K, self.display_name)

    def forward(self, image: Tensor, sparse_depth: Tensor | None = None, K: Tensor | None = None) -> list[Tensor]:
        self.check_inputs(image, sparse_depth, K)
        return self.disparities(image, sparse_depth, K)

    def disparities(self, image: Tensor, sparse_depth: Tensor | None, K: Tensor | None) -> list[Tensor]:
        """The outputs of :meth:`forward`, its inputs checked."""
        raise NotImplementedError

    def disparity_heads(self) -> list[nn.Module]:
        """The modules this network runs through :func:`disparity_head` (they compute in fp32): those of
        its Monodepth2 decoder, unless it says otherwise."""
        return list(self.decoder.dispconv)

    def start_depth(self) -> float:
        """The depth, metres, a freshly initialised network predicts about: the middle of its range in
        log depth, sqrt(min_depth * max_depth) (3.2 m for 0.1-100 m)."""
        return math.sqrt(self.min_depth * self.max_depth)

    def start_at_the_middle_depth(self) -> None:
        """Set the bias of every disparity head's output convolution to the logit of the disparity of
        :meth:`start_depth`; each network calls it last in its constructor.

        With a zero bias a sigmoid head starts at disparity 0.5, i.e. 2 x min_depth (0.2 m), far below
        any scene: the depth must then cross the steepest part of the disparity mapping, where the
        LiDAR loss's gradient grows ~50-fold on the way (d depth / d logit ~ depth^2), and Adam, whose
        step sizes trail that growth, overshoots to the far end of the range, where the sigmoid passes
        no gradient. Measured on one real frame at 64x192 (Monodepth2-L, 40 steps, lr 3e-4): from 0.2 m
        the masked LiDAR loss went 15.4 -> 7.9 m with spikes to 24 m; from 3.2 m, 12.4 -> 1.7 m.
        """
        disp = float(depth_to_disp(torch.tensor(self.start_depth()), self.min_depth, self.max_depth))
        logit = math.log(disp / (1.0 - disp))
        for head in self.disparity_heads():
            output = [m for m in head.modules() if isinstance(m, nn.Conv2d)][-1]
            with torch.no_grad():
                output.bias.fill_(logit)


# The layers whose weights autocast casts to its dtype on every call.
AUTOCAST_CAST_LAYERS = (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)


def cast_weights_for_autocast(network: DepthNet, dtype: torch.dtype) -> None:
    """Cast, in place and once, the weights that autocast to ``dtype`` would cast in every forward
    (convolutions and linear layers), except those of the disparity heads, which compute in fp32.

    For inference: under autocast the network then computes exactly as before (the same roundings),
    without the casts (5 of 53 ms of Monodepth2-L's bf16 forward at 192x640 on this project's CPU).
    Every other layer must run under autocast (``DepthDecoder.fp32_under_autocast = False``), and a
    network so cast must not be trained (its optimiser would update bf16 weights).
    """
    heads = {id(m) for head in network.disparity_heads() for m in head.modules()}
    for m in network.modules():
        if isinstance(m, AUTOCAST_CAST_LAYERS) and id(m) not in heads:
            m.to(dtype)


def conv_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """3x3 conv (zero padding 1, no bias) + batch norm + ReLU."""
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))
