"""Private: a differentiable bilateral filter with OpenCV's support, weights and border.

For a map ``x`` and each pixel ``p``, with the taps ``q = p + (i, j)`` of the disc
``i^2 + j^2 <= r^2`` (OpenCV's ``bilateralFilter`` support for ``d = 2 r + 1``) and the
border reflected (``BORDER_REFLECT_101``, OpenCV's default)::

    w_pq = exp(-(i^2 + j^2) / (2 sigma_space^2)) * exp(-(x_q - x_p)^2 / (2 sigma_color^2))
    y_p = sum_q w_pq x_q / sum_q w_pq

The range weight is the exact Gaussian. OpenCV's own code reads it from a 4096-bin lookup
table over the image's value range ``[min, max]``, interpolated linearly, so the two differ
by the table's interpolation error (:func:`lut_error_bound`). Where OpenCV is built with
Intel IPP (the pip wheels), ``cv2.bilateralFilter`` runs IPP's filter instead, which is the
exact Gaussian to a few float32 ulps; the bound covers both.

The backward pass is written out, recomputing the weights instead of saving one tensor
per tap. With ``c = -1 / (2 sigma_color^2)`` and ``a_p = g_p / sum_q w_pq``::

    dy_p / dx_q = (w_pq + t_pq) / D_p   (through the value and its weight, q != p)
    dy_p / dx_p = (1 - sum_q t_pq) / D_p (the centre, through every weight)
    t_pq = 2 c w_pq (x_q - x_p) (x_q - y_p)
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import torch

from ._morphology import reflect101

__all__: list[str] = []

Tensor = torch.Tensor


@cache
def disc_taps(radius: int, sigma_space: float) -> tuple[tuple[int, int, float], ...]:
    """``(i, j, spatial weight)`` of the disc's taps, the centre excluded (its weight is 1)."""
    taps = []
    for i in range(-radius, radius + 1):
        for j in range(-radius, radius + 1):
            if (i, j) != (0, 0) and i * i + j * j <= radius * radius:
                taps.append((i, j, math.exp(-(i * i + j * j) / (2.0 * sigma_space**2))))
    return tuple(taps)


def _padded(x: Tensor, r: int) -> Tensor:
    """``(B, H, W) -> (B, H + 2r, W + 2r)`` with the border reflected (reflect-101)."""
    H, W = x.shape[-2:]
    rows = torch.tensor([reflect101(i, H) for i in range(-r, H + r)], device=x.device)
    cols = torch.tensor([reflect101(i, W) for i in range(-r, W + r)], device=x.device)
    return x.index_select(-2, rows).index_select(-1, cols)


def _fold(gp: Tensor, r: int, H: int, W: int) -> Tensor:
    """Adjoint of :func:`_padded`: add each padded cell's gradient to its source pixel."""
    rows = torch.tensor([reflect101(i, H) for i in range(-r, H + r)], device=gp.device)
    cols = torch.tensor([reflect101(i, W) for i in range(-r, W + r)], device=gp.device)
    g = gp.new_zeros(gp.shape[0], H, W + 2 * r).index_add_(1, rows, gp)
    return gp.new_zeros(gp.shape[0], H, W).index_add_(2, cols, g)


def _forward(
    x: Tensor, radius: int, sigma_color: float, sigma_space: float
) -> tuple[Tensor, Tensor]:
    H, W = x.shape[-2:]
    p = _padded(x, radius)
    c = -0.5 / sigma_color**2
    num, den = x.clone(), torch.ones_like(x)
    for i, j, s in disc_taps(radius, sigma_space):
        v = p[:, radius + i : radius + i + H, radius + j : radius + j + W]
        w = (v - x).square_().mul_(c).exp_().mul_(s)
        num.addcmul_(w, v)
        den.add_(w)
    return num.div_(den), den


class _Bilateral(torch.autograd.Function):
    @staticmethod
    def forward(x: Tensor, radius: int, sigma_color: float, sigma_space: float) -> Tensor:
        return _forward(x, radius, sigma_color, sigma_space)[0]

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        x, radius, sigma_color, sigma_space = inputs
        ctx.save_for_backward(x, output)
        ctx.options = (radius, sigma_color, sigma_space)

    @staticmethod
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, None, None, None]:
        x, y = ctx.saved_tensors
        radius, sigma_color, sigma_space = ctx.options
        r, (H, W) = radius, x.shape[-2:]
        p = _padded(x, r)
        c = -0.5 / sigma_color**2
        den = torch.ones_like(x)
        taps = disc_taps(r, sigma_space)
        weights = []
        for i, j, s in taps:  # the denominators first: a = g / D
            v = p[:, r + i : r + i + H, r + j : r + j + W]
            w = (v - x).square_().mul_(c).exp_().mul_(s)
            den.add_(w)
            weights.append(w)
        a = g / den
        centre = a.clone()
        gp = torch.zeros_like(p)
        for (i, j, _), w in zip(taps, weights, strict=True):
            v = p[:, r + i : r + i + H, r + j : r + j + W]
            t = (v - x).mul_(v - y).mul_(w).mul_(2 * c).mul_(a)  # a t_pq
            centre.sub_(t)
            gp[:, r + i : r + i + H, r + j : r + j + W].add_(w.mul_(a).add_(t))
        return centre + _fold(gp, r, H, W), None, None, None


def bilateral(x: Tensor, radius: int, sigma_color: float, sigma_space: float) -> Tensor:
    """Bilateral filter of ``(B, H, W)`` maps (see the module documentation)."""
    if torch.is_grad_enabled() and x.requires_grad:
        return _Bilateral.apply(x, radius, sigma_color, sigma_space)
    return _forward(x, radius, sigma_color, sigma_space)[0]


def lut_error_bound(
    x: Tensor, radius: int, sigma_color: float, sigma_space: float, bins: int = 4096
) -> Tensor:
    """Per-pixel bound on ``|bilateral(x) - cv2.bilateralFilter(x)|`` for float32 maps.

    OpenCV interpolates the range weight ``f(u) = exp(-u^2 / (2 sigma_color^2))`` linearly
    between samples ``h = (max x - min x) / bins`` apart. For ``u`` in a bin the error is at
    most ``h^2 / 8`` times ``max |f''|`` over the bin, and ``|f''(v)| = |v^2 / sigma^4 -
    1 / sigma^2| f(v) <= ((u + h)^2 / sigma^4 + 1 / sigma^2) f(max(u - h, 0))``. Each weight
    ``w_q`` (spatial weight ``s_q``) is so off by at most ``e_q``, and ``y = sum w v / sum
    w`` moves by at most ``sum_q e_q |v_q - y| / (sum_q w_q - e_q)``. A float32 rounding
    allowance of ``8 ulp`` of the largest value is added.
    """
    H, W = x.shape[-2:]
    xd = x.double()
    lo, hi = float(xd.min()), float(xd.max())
    h = (hi - lo) / bins
    s2 = sigma_color**2
    y, den = _forward(xd, radius, sigma_color, sigma_space)
    p = _padded(xd, radius)
    spread = torch.zeros_like(xd)
    esum = torch.zeros_like(xd)
    for i, j, s in disc_taps(radius, sigma_space):
        v = p[:, radius + i : radius + i + H, radius + j : radius + j + W]
        u = (v - xd).abs_()
        curv = ((u + h).square() / s2 + 1).div_(s2)
        e = (u - h).clamp_min_(0).square_().div_(-2 * s2).exp_().mul_(curv).mul_(s * h * h / 8)
        spread.addcmul_(e, (v - y).abs_())
        esum.add_(e)
    ulp = 8.0 * max(abs(lo), abs(hi), 1e-30) * 2.0**-23
    return (spread / (den - esum).clamp_min(1e-12) + ulp).to(x.dtype)
