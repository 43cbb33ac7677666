"""Training augmentation: what is drawn per sample (:class:`Augmentation`: a flip, a colour jitter, a
ring held out of the LiDAR input), colour jitter (torch, and OpenCV's HSV on the CPU) and the geometry
of a horizontal flip.

Colour jitter follows the Monodepth2 recipe (brightness, contrast, saturation factors in
[1 - x, 1 + x], hue shift in [-h, h] turns of the colour wheel, the four applied in a random
order). One :class:`Jitter` is drawn per sample and applied to the target and every source alike.
An augmentation is drawn from (seed, epoch, index) alone, so a run is reproducible whatever the
number of DataLoader workers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

# Mirror about the camera's y-z plane: x -> -x.
MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
_GREY = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class JitterParams:
    """Jitter strengths (Monodepth2 / official LiDARTouch: 0.2, 0.2, 0.2, 0.05)."""

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05


@dataclass(frozen=True)
class Jitter:
    """One drawn jitter: multiplicative factors, a hue shift (turns) and the order of the four
    operations (0 brightness, 1 contrast, 2 saturation, 3 hue)."""

    brightness: float
    contrast: float
    saturation: float
    hue: float
    order: tuple[int, ...]


def sample_jitter(params: JitterParams, generator: torch.Generator) -> Jitter:
    """Draw a :class:`Jitter` from ``generator`` (reproducible for a seeded generator)."""
    u = torch.rand(4, generator=generator, dtype=torch.float64).tolist()

    def factor(strength: float, x: float) -> float:
        lo = max(0.0, 1.0 - strength)
        return lo + (1.0 + strength - lo) * x

    order = tuple(torch.randperm(4, generator=generator).tolist())
    return Jitter(factor(params.brightness, u[0]), factor(params.contrast, u[1]),
                  factor(params.saturation, u[2]), (2.0 * u[3] - 1.0) * params.hue, order)


@dataclass(frozen=True)
class Augmentation:
    """The random choices of one sample. ``holdout``: None, or a number in [0, 1) that picks the ring
    held out of the LiDAR input among those that may be (:func:`holdout_mask`)."""

    flip: bool
    jitter: Jitter | None
    holdout: float | None = None


NONE = Augmentation(False, None)


def draw_augmentation(seed: int, epoch: int, index: int, flip_prob: float, jitter: JitterParams | None,
                      holdout_ring_prob: float) -> Augmentation:
    """The augmentation of sample ``index`` in ``epoch`` of a run seeded ``seed``: a flip with
    probability ``flip_prob``, a jitter of strengths ``jitter`` (None: none), and a ring held out with
    probability ``holdout_ring_prob``."""
    state = np.random.SeedSequence([seed, epoch, int(index)]).generate_state(1, np.uint64)[0]
    g = torch.Generator().manual_seed(int(state) & 0x7FFF_FFFF_FFFF_FFFF)
    flip = bool(torch.rand(1, generator=g).item() < flip_prob)
    drawn = None if jitter is None else sample_jitter(jitter, g)
    holdout = None
    if holdout_ring_prob > 0:
        held, pick = torch.rand(2, generator=g).tolist()
        holdout = pick if held < holdout_ring_prob else None
    return Augmentation(flip, drawn, holdout)


# A ring may be held out when it has at least this part of the points of the fullest ring in the image.
HOLDOUT_MIN_SHARE = 0.25


def holdout_mask(rings: np.ndarray, pick: float) -> np.ndarray | None:
    """(M,) bool: the returns kept in the input when one ring is held out, or None when fewer than
    three rings lie in the image (too few to interpolate between once one is gone). ``pick`` in [0, 1)
    chooses among the rings with at least :data:`HOLDOUT_MIN_SHARE` of the points of the fullest."""
    ids, counts = np.unique(rings, return_counts=True)
    if len(ids) < 3:
        return None
    eligible = ids[counts >= HOLDOUT_MIN_SHARE * counts.max()]
    return rings != eligible[min(int(pick * len(eligible)), len(eligible) - 1)]


def grey(images: torch.Tensor) -> torch.Tensor:
    """(..., 1, H, W) luma of (..., 3, H, W) RGB images."""
    r, g, b = images.unbind(-3)
    out = r * _GREY[0]
    return out.add_(g, alpha=_GREY[1]).add_(b, alpha=_GREY[2]).unsqueeze(-3)


def rgb_to_hsv(images: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) RGB in [0, 1] -> HSV, every channel in [0, 1] (hue in turns)."""
    r, g, b = images.unbind(-3)
    maxc = images.amax(dim=-3)
    delta = maxc - images.amin(dim=-3)
    # Grey pixels (delta 0) get hue 0 and saturation 0; the clamped divisors only avoid 0 / 0.
    d = delta.clamp_min(1e-12)
    h = torch.where(maxc == r, (g - b) / d, torch.where(maxc == g, (b - r) / d + 2.0, (r - g) / d + 4.0))
    h = (h / 6.0) % 1.0
    s = delta / maxc.clamp_min(1e-12)
    return torch.stack([h, s, maxc], dim=-3)


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rgb_to_hsv`."""
    h, s, v = hsv.unsqueeze(-3).unbind(-4)
    # Closed form per channel: c = v - v s clamp(min(k, 4 - k), 0, 1), k = (n + 6 h) mod 6, n = 5, 3, 1
    # for r, g, b; one pass instead of selecting among six sectors.
    n = torch.tensor([5.0, 3.0, 1.0], dtype=hsv.dtype, device=hsv.device).view(3, 1, 1)
    k = (n + 6.0 * h) % 6.0
    return v - v * s * torch.minimum(k, 4.0 - k).clamp(0.0, 1.0)


def shift_hue_torch(images: torch.Tensor, turns: float) -> torch.Tensor:
    """:func:`shift_hue` in torch alone (any dtype and device): the HSV round trip."""
    hsv = rgb_to_hsv(images)
    return hsv_to_rgb(torch.cat([(hsv[..., :1, :, :] + turns) % 1.0, hsv[..., 1:, :, :]], dim=-3))


def shift_hue(images: torch.Tensor, turns: float) -> torch.Tensor:
    """(..., 3, H, W) float RGB in [0, 1] with every pixel's hue turned by ``turns`` of the colour wheel.

    float32 on the CPU goes through OpenCV's HSV conversions (the same formulas, to ~1e-6; 2.5x faster
    than the torch round trip on three 384x1280 images, which took most of a training sample's time);
    other dtypes and devices through :func:`shift_hue_torch`.
    """
    if images.device.type != "cpu" or images.dtype != torch.float32:
        return shift_hue_torch(images, turns)
    n, h, w = images.shape[:-3].numel(), images.shape[-2], images.shape[-1]
    # All images as one (n H, W, 3) array: one conversion each way. OpenCV's HSV->RGB wraps hues of
    # 360 degrees and more, not negative ones: the shift is taken in [0, 360).
    hwc = images.reshape(n, 3, h, w).permute(0, 2, 3, 1).reshape(n * h, w, 3).numpy()
    hsv = cv2.cvtColor(hwc, cv2.COLOR_RGB2HSV)  # hue in degrees, [0, 360)
    hsv[..., 0] += 360.0 * (turns % 1.0)
    rgb = torch.from_numpy(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)).view(n, h, w, 3)
    return rgb.permute(0, 3, 1, 2).reshape(images.shape)


def apply_jitter(images: torch.Tensor, jitter: Jitter) -> torch.Tensor:
    """Jitter (..., 3, H, W) float RGB images in [0, 1]; each image's contrast pivots on its own mean grey."""
    out = images.clone()
    # In place on the copy: each full-size temporary costs a pass over memory.
    for op in jitter.order:
        if op == 0:
            out.mul_(jitter.brightness)
        elif op == 1:
            # (x - m) c + m; the mean grey is the grey of the channel means (no full-size grey image).
            m = grey(out.mean(dim=(-2, -1), keepdim=True))
            out.mul_(jitter.contrast).add_(m * (1.0 - jitter.contrast))
        elif op == 2:
            g = grey(out)
            out.mul_(jitter.saturation).add_(g, alpha=1.0 - jitter.saturation)
        else:
            out = shift_hue(out, jitter.hue)
        out.clamp_(0.0, 1.0)
    return out


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """(3, 3) intrinsics of the horizontally flipped image: column u -> width - 1 - u."""
    out = np.array(K, dtype=np.float64)
    out[0, 2] = width - 1 - out[0, 2]
    out[0, 1] = -out[0, 1]  # the skew changes sign with x
    return out


def mirror_pose(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) relative pose between mirrored cameras: F T F with F = diag(-1, 1, 1, 1)."""
    return MIRROR @ np.asarray(T, dtype=np.float64) @ MIRROR
