"""IP-Basic depth densification that stays differentiable.

:func:`densify_depth` turns a sparse depth map (0 = no measurement) into a dense one with
the morphological pipeline of IP-Basic's ``fill_in_fast`` (Ku et al., CRV 2018). Every step
is a selection (max, min, median) or a linear filter, so the result is a piecewise-linear
function of the input: the gradient of each output pixel routes to the input pixel its
value was selected from (one ``index_add`` in the backward pass), through the blur's
weights where a blur was applied.

Presets
-------
``"ip_basic"`` reproduces OpenCV's ``fill_in_fast`` (with ``blur_type="gaussian"``), pixel
for pixel (to float rounding in the blur) and with identical validity:

1. invert: where ``d > 0.1``, ``d = max_depth - d`` (near points become large);
2. dilate with the 7x7 diamond ``|i| + |j| <= 3``;
3. close with the full 5x5 square (dilate, then erode);
4. where ``d < 0.1``, take the value of the full 7x7 dilation;
5. optionally (``extrapolate``) extend each column's top valid value to the top of the
   frame, then fill what is still empty from the full 31x31 dilation;
6. 5x5 median on every pixel;
7. 5x5 Gaussian blur, written only where ``d > 0.1``; ``sigma=None`` is OpenCV's
   ``sigma=0`` kernel ``[1, 4, 6, 4, 1] / 16``, a number gives ``exp(-i^2 / 2 sigma^2)``
   normalised;
8. invert back where ``d > 0.1``.

Borders follow OpenCV: dilation and erosion ignore pixels outside the image, the median
replicates the border, the blur reflects it (``BORDER_REFLECT_101``).

``"diff2i2p"`` is the torch variant released with Diff2I2P (ICCV 2025). It differs in
three places: step 3 is an erosion with the full 3x3 square followed by a dilation with the
full 5x5 square (an opening-like step, not a close); dilation, erosion and median pad the
map with zeros (so the erosion clears a one-pixel frame, later refilled, and the median
sees zeros at the border); the Gaussian has a fixed, configurable ``sigma`` (default 1.0)
where the release draws it uniformly from ``[0.1, 2]`` on every call. Its blur pads by
reflection, as the release's torchvision ``GaussianBlur`` does.

Quirks kept on purpose (both presets): a blurred value that falls to ``0.1`` or below is not
inverted back (IP-Basic does the same), and depths beyond ``max_depth`` invert to negative
values and lose every comparison to nearer points.
"""

from __future__ import annotations

import math
from typing import Any, Literal, NamedTuple, get_args

import torch
from torch import nn

from . import _morphology as mo
from ._checks import check_choice, check_float, check_shape

__all__ = ["DepthDensifier", "densify_depth"]

Preset = Literal["ip_basic", "diff2i2p"]
Blur = Literal["gaussian", "none"]
PRESETS = get_args(Preset)
BLURS = get_args(Blur)
_THRESHOLD = 0.1
_DIFF2I2P_SIGMA = 1.0


class _Options(NamedTuple):
    max_depth: float
    preset: str
    blur: str
    sigma: float | None
    extrapolate: bool


def _check_options(
    max_depth: float, preset: str, blur: str, sigma: float | None, extrapolate: bool
) -> _Options:
    if isinstance(max_depth, bool) or not isinstance(max_depth, int | float):
        raise ValueError(f"max_depth: expected a number, got {type(max_depth).__name__}")
    if not math.isfinite(max_depth) or max_depth <= 0:
        raise ValueError(f"max_depth: expected a finite number > 0, got {max_depth}")
    check_choice(preset, "preset", Preset)
    check_choice(blur, "blur", Blur)
    if sigma is not None:
        if isinstance(sigma, bool) or not isinstance(sigma, int | float):
            raise ValueError(f"sigma: expected None or a number, got {type(sigma).__name__}")
        if not math.isfinite(sigma) or sigma <= 0:
            raise ValueError(f"sigma: expected None or a finite number > 0, got {sigma}")
    if not isinstance(extrapolate, bool):
        raise ValueError(f"extrapolate: expected a bool, got {type(extrapolate).__name__}")
    return _Options(
        float(max_depth), preset, blur, None if sigma is None else float(sigma), extrapolate
    )


def _check_depth(depth: torch.Tensor) -> None:
    check_shape(depth, "depth", (None, 1, None, None))
    check_float(depth, "depth")
    if depth.numel():
        lo, hi = torch.aminmax(depth)
        # NaN fails both comparisons, +inf the second, negatives the first
        if not bool((lo >= 0) & (hi < math.inf)):
            raise ValueError(
                "depth: expected finite values >= 0 (0 = no measurement), "
                f"got min {lo.item()}, max {hi.item()}"
            )


def _taps(opts: _Options) -> tuple[float, float, float] | None:
    if opts.blur == "none":
        return None
    if opts.preset == "ip_basic":
        return mo.gaussian_taps(opts.sigma)
    return mo.gaussian_taps(_DIFF2I2P_SIGMA if opts.sigma is None else opts.sigma)


def _stages(opts: _Options, final: bool) -> tuple[list[mo.Stage], mo.Stage, mo.Stage, str]:
    """(stages up to the fill, the median, the blur (with the final inversion when
    ``final``), the extrapolation's border)."""
    if opts.preset == "ip_basic":
        pre = [
            # diamond-7 then the close's dilation: one stage (exact, see stage_dilate_diamond)
            mo.Stage(mo.stage_dilate_diamond(2), 5, "lo"),
            mo.Stage(mo.stage_square(False, 2), 2, "hi"),
            mo.Stage(mo.stage_fill(3), 3, "lo"),
        ]
        median = mo.Stage(mo.median_band, 2, "replicate", even=True)
        pad = "lo"
    else:
        pre = [
            mo.Stage(mo.stage_dilate_diamond(0), 3, "zero"),
            mo.Stage(mo.stage_square(False, 1), 1, "zero"),
            mo.Stage(mo.stage_square(True, 2), 2, "zero"),
            mo.Stage(mo.stage_fill(3), 3, "zero"),
        ]
        median = mo.Stage(mo.median_band, 2, "zero", even=True)
        pad = "zero"
    blur = mo.stage_blur(_taps(opts), opts.max_depth if final else None)
    return pre, median, mo.Stage(blur, 2, "reflect"), pad


class _Result(NamedTuple):
    out: torch.Tensor  # (B, 1, H, W)
    tags: torch.Tensor | None  # (B, H, W) source of each median value: index + 1, 0 = pad
    median_valid: torch.Tensor | None  # (B, H, W) 0/1: where the blur was written
    blurred_valid: torch.Tensor | None  # (B, H, W) 0/1: where the result was inverted back


def _pipeline(depth: torch.Tensor, opts: _Options, track: bool) -> _Result:
    B, _, H, W = depth.shape
    x = depth[:, 0]
    frame = mo.Frame(B, H, W, depth.device)
    md = opts.max_depth
    fdom = mo.float_domain(x.dtype, _THRESHOLD)
    pre, median, blur, pad = _stages(opts, final=not track)
    codec: mo.KeyCodec | None = None
    if track:
        codec = mo.KeyCodec(mo.invert(x, md, fdom), _THRESHOLD)
        dom = codec.domain
        a, b = frame.new(x, torch.int64), frame.new(x, torch.int64)
        frame.interior(a).copy_(codec.keys)
        mo.run_stage(frame, pre[0], a, b, dom)
    else:
        # the inversion runs inside the first stage's bands; the raw border value is the
        # one that inverts to the stage's border (-finfo.max acts as -inf under a max)
        dom = fdom
        a, b = frame.new(x), frame.new(x)
        frame.interior(a).copy_(x)
        raw = torch.finfo(x.dtype).max if pre[0].border == "lo" else 0.0
        mo.run_stage(
            frame, pre[0], a, b, dom, lambda t, ws: mo.invert(t, md, fdom, ws), border_value=raw
        )
    a, b = b, a
    for stage in pre[1:]:
        mo.run_stage(frame, stage, a, b, dom)
        a, b = b, a
    if opts.extrapolate:
        v = frame.interior(a)
        v.copy_(mo.extrapolate(v, dom, 15, pad))
    mo.run_stage(frame, median, a, b, dom)
    a, b = b, a
    if codec is None:
        mo.run_stage(frame, blur, a, b, fdom)
        return _Result(frame.interior(b).contiguous().unsqueeze(1), None, None, None)
    values, tags = codec.decode(frame.interior(a))
    a, b = frame.new(x), frame.new(x)
    frame.interior(a).copy_(values)
    mo.run_stage(frame, blur, a, b, fdom)
    m, z = frame.interior(a), frame.interior(b)
    zv = fdom.mask_above(z)
    out = mo.invert(z, md, fdom).unsqueeze(1)
    return _Result(out, tags, fdom.mask_above(m), zv)


class _Densify(torch.autograd.Function):
    """Densification with a backward pass that routes through the selected pixels."""

    @staticmethod
    def forward(
        depth: torch.Tensor, opts: _Options
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        res = _pipeline(depth, opts, track=True)
        if res.tags is None or res.median_valid is None or res.blurred_valid is None:
            raise RuntimeError("tracked pipeline returned no sources")  # pragma: no cover
        return res.out, res.tags, res.median_valid, res.blurred_valid

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        depth, opts = inputs
        _, tags, mv, zv = output
        ctx.mark_non_differentiable(tags, mv, zv)
        ctx.save_for_backward(depth, tags, mv, zv)
        ctx.taps = _taps(opts)

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[torch.Tensor | None, None]:
        depth, tags, mv, zv = ctx.saved_tensors
        g = grads[0][:, 0] * (1 - 2 * zv)  # through the final inversion
        if ctx.taps is not None:  # blur written where mv == 1
            g = g * (1 - mv) + mo.blur_adjoint(g * mv, ctx.taps)
        flat = g.new_zeros(g.numel() + 1).index_add_(0, tags.reshape(-1), g.reshape(-1))
        g_inv = flat[1:].view_as(g)  # tag 0: a padding constant
        # measurements (d > 0.1) were inverted: -1; empty pixels are constants: 0
        v0 = mo.exact_mask_above(depth[:, 0].detach(), _THRESHOLD)
        return (g_inv * v0).neg_().unsqueeze(1), None


def densify_depth(
    depth: torch.Tensor,
    *,
    max_depth: float = 15.0,
    preset: str = "ip_basic",
    blur: str = "gaussian",
    sigma: float | None = None,
    extrapolate: bool = False,
) -> torch.Tensor:
    """Densify sparse depth maps with IP-Basic's ``fill_in_fast``, differentiably.

    See the module documentation for the steps of each preset. The gradient of an output
    pixel goes to the input pixel its value was selected from (scaled by the blur's weights
    where the blur was written, and by ``-1`` through each inversion). Input pixels at or
    below ``0.1`` (IP-Basic's "empty") are constants: they get no gradient, so an output
    that stays empty has none either.

    Args:
        depth: :math:`(B, 1, H, W)` depth maps, ``0`` where there is no measurement.
        max_depth: inversion constant (IP-Basic's ``max_depth``), metres.
        preset: ``"ip_basic"`` (OpenCV's ``fill_in_fast``) or ``"diff2i2p"`` (the paper
            release's torch variant).
        blur: ``"gaussian"`` or ``"none"`` (skip step 7).
        sigma: Gaussian sigma in pixels; ``None`` is the preset's default (``ip_basic``:
            OpenCV's ``sigma=0`` kernel ``[1, 4, 6, 4, 1] / 16``; ``diff2i2p``: 1.0).
            Ignored with ``blur="none"``.
        extrapolate: extend the top valid value of each column to the top of the frame and
            fill the rest from a 31x31 dilation (IP-Basic's ``extrapolate``).

    Returns:
        :math:`(B, 1, H, W)` dense depth maps (same dtype and device).

    Raises:
        ShapeError: if ``depth`` is not :math:`(B, 1, H, W)`.
        ValueError: if ``depth`` is not floating point or has negative or non-finite
            values, or an option is invalid (the message lists the valid choices).

    Example:
        >>> sparse = torch.zeros(2, 1, 48, 64)
        >>> sparse[:, :, ::4, ::4] = 3.0
        >>> dense = densify_depth(sparse)
        >>> dense.shape, bool((dense > 0).all())
        (torch.Size([2, 1, 48, 64]), True)
    """
    opts = _check_options(max_depth, preset, blur, sigma, extrapolate)
    _check_depth(depth)
    if depth.numel() == 0:
        return depth.clone()
    if torch.is_grad_enabled() and depth.requires_grad:
        return _Densify.apply(depth, opts)[0]
    return _pipeline(depth, opts, track=False).out


class DepthDensifier(nn.Module):
    """:func:`densify_depth` as a module holding its options.

    Args:
        max_depth: inversion constant, metres.
        preset: ``"ip_basic"`` or ``"diff2i2p"``.
        blur: ``"gaussian"`` or ``"none"``.
        sigma: Gaussian sigma, ``None`` for the preset's default.
        extrapolate: IP-Basic's top-of-frame extrapolation.

    Raises:
        ValueError: if an option is invalid.

    Example:
        >>> densifier = DepthDensifier(preset="diff2i2p", sigma=0.8)
        >>> densifier(torch.zeros(1, 1, 32, 32)).shape
        torch.Size([1, 1, 32, 32])
    """

    def __init__(
        self,
        max_depth: float = 15.0,
        preset: str = "ip_basic",
        blur: str = "gaussian",
        sigma: float | None = None,
        extrapolate: bool = False,
    ) -> None:
        super().__init__()
        self._opts = _check_options(max_depth, preset, blur, sigma, extrapolate)

    @property
    def options(self) -> dict[str, Any]:
        """The keyword options passed to :func:`densify_depth`."""
        return self._opts._asdict()

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        """Densify ``depth`` :math:`(B, 1, H, W)`; returns :math:`(B, 1, H, W)`."""
        return densify_depth(depth, **self.options)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options.items())
