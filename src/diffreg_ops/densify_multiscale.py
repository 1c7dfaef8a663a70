"""IP-Basic's ``fill_in_multiscale``, differentiable.

:func:`densify_depth_multiscale` and its module; the options, kernels, gradient routing
and checks are those of :mod:`diffreg_ops.densify` (``fill_in_fast``), the selection steps
are in :mod:`diffreg_ops._multiscale`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch

from . import _morphology as mo
from . import _multiscale as ms
from ._bilateral import bilateral
from ._checks import check_choice
from ._func import fold_vmap, transforms_active
from .densify import (
    _BILATERAL_RADIUS,
    _THRESHOLD,
    Blur,
    _check_depth,
    _check_kernel,
    _Densifier,
    _kernel_rows,
    _positive,
    _route,
)

__all__ = ["MultiscaleDepthDensifier", "densify_depth_multiscale"]


class _MultiscaleOptions(NamedTuple):
    max_depth: float
    kernel_near: tuple[str, int] | tuple[tuple[int, ...], ...]
    kernel_med: tuple[str, int] | tuple[tuple[int, ...], ...]
    kernel_far: tuple[str, int] | tuple[tuple[int, ...], ...]
    bins: tuple[float, float]
    extrapolate: bool
    blur: str
    sigma: float | None
    sigma_color: float
    sigma_space: float


def _check_multiscale_options(
    max_depth: float,
    kernel_near: object,
    kernel_med: object,
    kernel_far: object,
    bins: object,
    extrapolate: bool,
    blur: str,
    sigma: float | None,
    sigma_color: float,
    sigma_space: float,
) -> _MultiscaleOptions:
    md = _positive(max_depth, "max_depth", False)
    kernels = [_check_kernel(k) for k in (kernel_near, kernel_med, kernel_far)]
    if (
        not isinstance(bins, Sequence)
        or len(bins) != 2
        or any(isinstance(b, bool) or not isinstance(b, int | float) for b in bins)
        or not 0.1 <= bins[0] <= bins[1] < math.inf
    ):
        raise ValueError(f"bins: expected two numbers 0.1 <= near <= far < inf, got {bins!r}")
    if not isinstance(extrapolate, bool):
        raise ValueError(f"extrapolate: expected a bool, got {type(extrapolate).__name__}")
    check_choice(blur, "blur", Blur)
    return _MultiscaleOptions(
        float(md),  # type: ignore[arg-type]
        kernels[0],
        kernels[1],
        kernels[2],
        (float(bins[0]), float(bins[1])),
        extrapolate,
        blur,
        _positive(sigma, "sigma"),
        float(_positive(sigma_color, "sigma_color", False)),  # type: ignore[arg-type]
        float(_positive(sigma_space, "sigma_space", False)),  # type: ignore[arg-type]
    )


def _multiscale_select(depth: torch.Tensor, opts: _MultiscaleOptions, track: bool) -> ms.Selected:
    kernels = tuple(_kernel_rows(k) for k in (opts.kernel_near, opts.kernel_med, opts.kernel_far))
    return ms.select(depth, opts.max_depth, kernels, opts.bins, opts.extrapolate, track)


class _MultiscaleSelected(torch.autograd.Function):
    """The multiscale map after its last median, every value selected from the input."""

    @staticmethod
    def forward(
        depth: torch.Tensor, opts: _MultiscaleOptions
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        sel = _multiscale_select(depth, opts, track=True)
        if sel.tags is None:
            raise RuntimeError("tracked pipeline returned no sources")  # pragma: no cover
        return sel.values, sel.tags, sel.median_mask, sel.top

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        ctx.mark_non_differentiable(*output[1:])
        ctx.save_for_backward(inputs[0], output[1])

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor, *_: Any) -> tuple[torch.Tensor | None, None]:
        depth, tags = ctx.saved_tensors
        return _route(g, tags, depth), None

    @staticmethod
    def vmap(info: Any, in_dims: tuple[Any, ...], *args: Any) -> tuple[Any, Any]:
        return fold_vmap(_MultiscaleSelected, info, in_dims, *args)


def densify_depth_multiscale(
    depth: torch.Tensor,
    *,
    max_depth: float = 100.0,
    kernel_near: object = ("cross", 7),
    kernel_med: object = ("cross", 5),
    kernel_far: object = ("cross", 3),
    bins: tuple[float, float] = (15.0, 30.0),
    extrapolate: bool = False,
    blur: str = "bilateral",
    sigma: float | None = None,
    sigma_color: float = 0.5,
    sigma_space: float = 2.0,
) -> torch.Tensor:
    """Densify sparse depth maps with IP-Basic's ``fill_in_multiscale``, differentiably.

    The defaults are IP-Basic's. With ``t = 0.1`` and OpenCV's borders (as in
    :func:`densify_depth`):

    1. bin the measurements by depth: near ``(t, 15]``, medium ``(15, 30]``, far ``> 30``
       (``bins``); invert (``max_depth - d`` where ``d > t``);
    2. dilate each bin's inverted depths alone (zeros elsewhere) with its kernel (near:
       the 7x7 cross, medium: the 5x5 cross, far: the 3x3 cross), and write each dilation
       where it is above ``t``: far first, near last (near wins);
    3. close with the full 5x5 square; 5x5 median written where above ``t``;
    4. the top mask: the rows at or below each column's first value above ``t``; where
       not above ``t`` inside it, the full 9x9 dilation;
    5. with ``extrapolate``, extend each column's first value above ``t`` to the top of the
       frame (the top mask then covers everything); else the top mask is recomputed;
    6. six times: where below ``t`` inside the top mask, the full 5x5 dilation;
    7. 5x5 median, written where above ``t`` inside the top mask;
    8. the blur: ``"bilateral"`` (``cv2.bilateralFilter(d, 5, sigma_color, sigma_space)``)
       written on step 7's mask (IP-Basic takes it before the median); ``"gaussian"``
       (5x5, ``sigma=None`` OpenCV's ``sigma=0`` kernel) written where above ``t`` inside
       the top mask after the median; or ``"none"``;
    9. invert back where above ``t``.

    Gradients route as in :func:`densify_depth`: to the input pixel each value was
    selected from, through the blur's weights (and the bilateral range weights). The bins
    and masks are piecewise constant and carry none.

    Args:
        depth: :math:`(B, 1, H, W)` depth maps, ``0`` where there is no measurement.
        max_depth: inversion constant, metres.
        kernel_near: structuring element of the near bin (as ``kernel`` of
            :func:`densify_depth`: a ``(shape, size)`` pair or a ``(k, k)`` 0/1 tensor).
        kernel_med: of the medium bin.
        kernel_far: of the far bin.
        bins: ``(near, far)`` edges in metres, ``0.1 <= near <= far``.
        extrapolate: extend the top values to the top of the frame.
        blur: ``"bilateral"``, ``"gaussian"`` or ``"none"``.
        sigma: Gaussian sigma (``None``: OpenCV's ``sigma=0`` kernel).
        sigma_color: bilateral range sigma, metres.
        sigma_space: bilateral spatial sigma, pixels.

    Returns:
        :math:`(B, 1, H, W)` dense depth maps (same dtype and device).

    Raises:
        ShapeError: if ``depth`` is not :math:`(B, 1, H, W)`.
        ValueError: if ``depth`` is not floating point or has negative or non-finite
            values, or an option is invalid.

    Example:
        >>> sparse = torch.zeros(1, 1, 48, 64)
        >>> sparse[:, :, ::3, ::3] = 20.0
        >>> dense = densify_depth_multiscale(sparse)
        >>> dense.shape, bool((dense[:, :, :-2] > 0).all())
        (torch.Size([1, 1, 48, 64]), True)
    """
    opts = _check_multiscale_options(
        max_depth,
        kernel_near,
        kernel_med,
        kernel_far,
        bins,
        extrapolate,
        blur,
        sigma,
        sigma_color,
        sigma_space,
    )
    _check_depth(depth)
    if depth.numel() == 0:
        return depth.clone()
    if depth.dtype in (torch.float16, torch.bfloat16):  # computed in float32, as densify_depth
        options: dict[str, Any] = dict(zip(_MultiscaleOptions._fields, opts, strict=True))
        return densify_depth_multiscale(depth.float(), **options).to(depth.dtype)
    if (torch.is_grad_enabled() and depth.requires_grad) or transforms_active():
        v, _, median_mask, top = _MultiscaleSelected.apply(depth, opts)
    else:
        v, _, median_mask, top = _multiscale_select(depth, opts, track=False)
    thr = mo.float_domain(v.dtype, _THRESHOLD).threshold
    if opts.blur == "bilateral":
        blurred = bilateral(v, _BILATERAL_RADIUS, opts.sigma_color, opts.sigma_space)
        v = torch.where(median_mask, blurred, v)
    elif opts.blur == "gaussian":
        blurred = ms.blur5(v, mo.gaussian_taps(opts.sigma))
        v = torch.where((v.detach() > thr) & top, blurred, v)
    return torch.where(v.detach() > thr, opts.max_depth - v, v).unsqueeze(1)


class MultiscaleDepthDensifier(_Densifier):
    """:func:`densify_depth_multiscale` as a module holding its options (the same keyword
    arguments and defaults).

    Example:
        >>> densifier = MultiscaleDepthDensifier(extrapolate=True)
        >>> densifier(torch.zeros(1, 1, 32, 32)).shape
        torch.Size([1, 1, 32, 32])
    """

    def __init__(
        self,
        max_depth: float = 100.0,
        kernel_near: object = ("cross", 7),
        kernel_med: object = ("cross", 5),
        kernel_far: object = ("cross", 3),
        bins: tuple[float, float] = (15.0, 30.0),
        extrapolate: bool = False,
        blur: str = "bilateral",
        sigma: float | None = None,
        sigma_color: float = 0.5,
        sigma_space: float = 2.0,
    ) -> None:
        super().__init__()
        self._opts = _check_multiscale_options(
            max_depth,
            kernel_near,
            kernel_med,
            kernel_far,
            bins,
            extrapolate,
            blur,
            sigma,
            sigma_color,
            sigma_space,
        )

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        """:func:`densify_depth_multiscale` of ``depth`` :math:`(B, 1, H, W)`."""
        return densify_depth_multiscale(depth, **self.options)
