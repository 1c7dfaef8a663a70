"""Private: the selection steps of IP-Basic's ``fill_in_multiscale``, on values or keys.

Every step up to the last median is a selection, so, as in :mod:`diffreg_ops.densify`, the
tracked run applies the same code to int64 keys (value order code, source index) and
decodes the sources at the end; the blur and the inversion back are plain differentiable
ops in :func:`diffreg_ops.densify_multiscale.densify_depth_multiscale`. Filters reuse the banded
stages of :mod:`diffreg_ops._morphology` (OpenCV's borders: morphology ignores outside
pixels, the median replicates); masks use ``torch.where``, simpler than exact blends here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import torch

from . import _morphology as mo
from ._func import fold_vmap

__all__: list[str] = []

Tensor = torch.Tensor
THRESHOLD = 0.1


class Selected(NamedTuple):
    values: Tensor  # (B, H, W) the map after the last median (inverted depths)
    tags: Tensor | None  # (B, H, W) source index + 1 of each value (0: a constant); tracked
    median_mask: Tensor  # (B, H, W) bool: where the last median was written
    top: Tensor  # (B, H, W) bool: the top mask (all True with extrapolation)


class _Filters:
    """The banded stages used here, each applied to a whole ``(B, H, W)`` map."""

    def __init__(self, like: Tensor, domain: mo.Domain, pad: int) -> None:
        B, H, W = like.shape
        self.frame = mo.Frame(B, H, W, like.device, pad)
        self.domain = domain
        self.a, self.b = self.frame.new(like), self.frame.new(like)

    def run(self, stage: mo.Stage, v: Tensor) -> Tensor:
        self.frame.interior(self.a).copy_(v)
        mo.run_stage(self.frame, stage, self.a, self.b, self.domain)
        return self.frame.interior(self.b).clone()

    def dilate(self, v: Tensor, kernel: Sequence[Sequence[bool]]) -> Tensor:
        for stage in mo.dilation_stages(kernel, 0, "lo"):
            v = self.run(stage, v)
        return v

    def square(self, v: Tensor, radius: int, is_max: bool = True) -> Tensor:
        return self.run(
            mo.Stage(mo.stage_square(is_max, radius), radius, "lo" if is_max else "hi"), v
        )

    def median(self, v: Tensor) -> Tensor:
        return self.run(mo.Stage(mo.median_band, 2, "replicate", even=True), v)


def _top_mask(valid: Tensor) -> tuple[Tensor, Tensor]:
    """(mask of the rows at or below each column's first valid pixel, that row (B, 1, W));
    a column without one keeps every row (its first row is 0)."""
    first = valid.to(torch.uint8).argmax(dim=1, keepdim=True)
    rows = torch.arange(valid.shape[1], device=valid.device).view(1, -1, 1)
    return rows >= first, first


def select(
    depth: Tensor,
    max_depth: float,
    kernels: tuple[Sequence[Sequence[bool]], ...],
    bins: tuple[float, float],
    extrapolate: bool,
    track: bool,
) -> Selected:
    """Steps 1-14 of ``fill_in_multiscale`` on ``depth`` (B, 1, H, W); ``kernels`` are the
    (near, medium, far) structuring elements, ``bins`` the (near, far) depth edges."""
    x = depth[:, 0]
    fdom = mo.float_domain(x.dtype, THRESHOLD)
    thr = fdom.threshold
    near = (x > thr) & (x <= bins[0])
    med = (x > bins[0]) & (x <= bins[1])
    far = x > bins[1]
    inverted = mo.invert(x, max_depth, fdom)
    codec: mo.KeyCodec | None = None
    if track:
        codec = mo.KeyCodec(inverted, THRESHOLD)
        s1, dom = codec.keys, codec.domain
    else:
        s1, dom = inverted, fdom
    pad = max(len(k) // 2 for k in kernels)
    f = _Filters(s1, dom, pad)
    zero = torch.full_like(s1, dom.zero)

    def above(v: Tensor) -> Tensor:
        return dom.mask_above(v).bool()

    s2 = s1
    for mask, kernel in ((far, kernels[2]), (med, kernels[1]), (near, kernels[0])):
        dilated = f.dilate(torch.where(mask, s1, zero), kernel)
        s2 = torch.where(above(dilated), dilated, s2)  # near written last: it wins
    s3 = f.square(f.square(s2, 2), 2, is_max=False)  # close with the full 5x5
    s4 = torch.where(above(s3), f.median(s3), s3)
    top, _ = _top_mask(above(s4))
    empty = ~above(s4) & top
    # a fill with nothing to fill changes nothing: skip its dilation (on the CPU in eager
    # mode only: elsewhere the test is a host synchronisation, or a graph break)
    skip = x.device.type == "cpu" and not torch.compiler.is_compiling()
    if skip and not bool(empty.any()):
        s5 = s4
    else:
        s5 = torch.where(empty, f.square(s4, 4), s4)  # full 9x9
    valid5 = above(s5)
    top, first = _top_mask(valid5)
    if extrapolate:
        s7 = torch.where(top, s5, s5.gather(1, first).expand_as(s5))
        top = torch.ones_like(top)
    else:
        s7 = s5
    for _ in range(6):
        empty = dom.mask_below(s7).bool() & top
        if skip and not bool(empty.any()):
            break  # nothing left to fill: the remaining passes change nothing
        s7 = torch.where(empty, f.square(s7, 2), s7)
    median_mask = above(s7) & top
    s7 = torch.where(median_mask, f.median(s7), s7)
    if codec is None:
        return Selected(s7, None, median_mask, top)
    values, tags = codec.decode(s7)
    return Selected(values, tags, median_mask, top)


class _Blur5(torch.autograd.Function):
    """OpenCV's separable 5-tap blur (rows, then columns; reflect-101 border)."""

    @staticmethod
    def forward(x: Tensor, taps: tuple[float, float, float]) -> Tensor:
        p = mo.pad_reflect101(x, 2)
        ws = mo.NoScratch(x)
        out = torch.stack([mo.blur_line(mo.blur_line(m, taps, 1, ws), taps, 0, ws) for m in p])
        return out

    @staticmethod
    def setup_context(ctx: object, inputs: tuple[object, ...], output: object) -> None:
        ctx.taps = inputs[1]  # type: ignore[attr-defined]

    @staticmethod
    def backward(ctx: object, g: Tensor) -> tuple[Tensor, None]:
        return mo.blur_adjoint(g, ctx.taps), None  # type: ignore[attr-defined]

    @staticmethod
    def vmap(info: Any, in_dims: tuple[Any, ...], *args: Any) -> tuple[Any, Any]:
        return fold_vmap(_Blur5, info, in_dims, *args)


def blur5(x: Tensor, taps: tuple[float, float, float]) -> Tensor:
    """:class:`_Blur5` on ``(B, H, W)`` maps."""
    return _Blur5.apply(x, taps)
