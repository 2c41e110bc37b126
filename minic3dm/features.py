"""Perceptual features that need no download (stand-in for App. B's VGG-19, Eq. 12).

The paper compares images through the activations of a pre-trained VGG-19 at four layers,
upsampled to the input resolution. Pre-trained weights are not available here, so
``FilterBankFeatures`` uses a fixed filter bank instead: **local contrast normalisation**
of the luminance at a few scales. At scale sigma (pixels), with ``G`` a Gaussian,

    mu = G * Y,   var = G * (Y - mu)^2,   f = c (Y - mu) / sqrt(var + c^2).

Why this and not colour or edge filters: the appearance loss compares *different instances*
(other colours) under Lambertian shading ``albedo x shading``. Dropping colour and dividing
by the local contrast removes most of a multiplicative albedo change, while shading and
part boundaries, which follow the geometry, remain. At the true geometry the min-k loss with
these features has a minimum about twice as sharp as with raw colours, for pose errors and
shape errors alike (``experiments/percep_landscape.py``; ``benchmarks/RESULTS.md``, "Design
choices"). In training that wins on faces; on cars raw colours do better (their recipe,
``minic3dm.recipes``, uses ``PhotometricFeatures``).

``c`` sets the contrast below which ``f`` is just ``Y - mu`` (flat regions stay quiet) and
keeps ``f`` on the scale of image intensities, so one pseudo-Huber threshold suits both
these features and ``PhotometricFeatures``, which returns the image itself (App. B
Eq. 11, for comparison).

Both are ``nn.Module``s with no trainable parameters (the filters are non-persistent
buffers: they follow ``.to(device)`` and stay out of checkpoints); gradients flow through
them to their input, which the texture loss needs.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from minic3dm.validation import check_int, describe

LUMINANCE = (0.299, 0.587, 0.114)
"""Rec. 601 weights of R, G, B in the luminance Y."""


def _check_images(images: torch.Tensor, channels: int | None = None) -> None:
    if not isinstance(images, torch.Tensor) or images.dim() != 4 or not images.is_floating_point():
        raise ValueError(f"images must be a float tensor of shape (B, C, H, W), got {describe(images)}")
    if channels is not None and images.shape[1] != channels:
        raise ValueError(f"images must have {channels} channels, got {images.shape[1]}")


def gaussian_kernel(sigma: float) -> torch.Tensor:
    """1D Gaussian of radius ceil(3 sigma), summing to 1: (2r+1,) float32."""
    r = max(1, math.ceil(3 * sigma))
    x = torch.arange(-r, r + 1, dtype=torch.float64)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return (g / g.sum()).float()


def blur_matrix(g: torch.Tensor, n: int) -> torch.Tensor:
    """The (n, n) matrix of a 1D convolution with kernel g (2r+1,) and replicate padding.

    Row i holds the weights that output sample i gives to the n input samples: tap
    ``g[r + d]`` goes to input ``clamp(i + d, 0, n - 1)``, so taps past a border pile up on
    the border sample, which is what replicate padding does.
    """
    if not isinstance(g, torch.Tensor) or g.dim() != 1 or g.numel() % 2 == 0:
        raise ValueError(f"g must be a 1D kernel of odd length 2r+1, got {describe(g)}")
    check_int(n, "n", 1)
    r = g.numel() // 2
    taps = torch.arange(-r, r + 1, device=g.device)
    columns = (torch.arange(n, device=g.device)[:, None] + taps[None]).clamp(0, n - 1)  # (n, 2r+1)
    return g.new_zeros(n, n).scatter_add_(1, columns, g.expand(n, -1))


class FilterBankFeatures(nn.Module):
    """Local contrast normalisation of the luminance at several scales (see module docstring).

    Args:
        sigmas: Gaussian scales in pixels of the input image, one feature map each.
        contrast: c, the contrast floor and output scale.

    Call with images (B, 3, H, W); returns a list with one (B, 1, H, W) map per scale
    (replicate padding at the borders).
    """

    def __init__(self, sigmas: tuple[float, ...] = (4.0, 8.0), contrast: float = 0.1):
        super().__init__()
        if not sigmas or any(s <= 0 for s in sigmas):
            raise ValueError(f"sigmas must be a non-empty tuple of scales > 0, got {sigmas}")
        if not contrast > 0:
            raise ValueError(f"contrast must be > 0, got {contrast}")
        self.sigmas = tuple(float(s) for s in sigmas)
        self.contrast = float(contrast)
        self.register_buffer("luminance", torch.tensor(LUMINANCE).view(1, 3, 1, 1), persistent=False)
        for n, s in enumerate(self.sigmas):
            self.register_buffer(f"g{n}", gaussian_kernel(s), persistent=False)

    @staticmethod
    def blur(images: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """Separable Gaussian blur of each channel, replicate padding: (B, C, H, W) -> same.

        Computed as ``G_H @ images @ G_W^T`` with ``G_n = blur_matrix(g, n)``: the same numbers
        as padding and convolving, 20-30x faster on the CPU (forward and backward) for these
        small images and wide kernels, where a depthwise convolution spends its time in overhead.
        """
        H, W = images.shape[-2:]
        g = g.to(images.dtype)
        return blur_matrix(g, H) @ images @ blur_matrix(g, W).T

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        _check_images(images, 3)
        Y = (images * self.luminance.to(images.dtype)).sum(1, keepdim=True)  # (B, 1, H, W)
        c = self.contrast
        out = []
        for n in range(len(self.sigmas)):
            g = getattr(self, f"g{n}")
            centred = Y - self.blur(Y, g)
            var = self.blur(centred * centred, g)
            out.append(c * centred / torch.sqrt(var + c * c))
        return out


class PhotometricFeatures(nn.Module):
    """The identity "feature extractor": ``[images]``, for plain photometric comparison."""

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        _check_images(images)
        return [images]
