"""IP-Basic depth densification that stays differentiable.

:func:`densify_depth` turns a sparse depth map (0 = no measurement) into a dense one with
the morphological pipeline of IP-Basic's ``fill_in_fast`` (Ku et al., CRV 2018). Every step
but the bilateral blur is a selection (max, min, median) or a linear filter, so the result
is a piecewise-linear function of the input: the gradient of each output pixel routes to
the input pixel its value was selected from (one ``index_add`` in the backward pass),
through the blur's weights where a blur was applied (and through the bilateral blur's range
weights, which depend on the values).

Presets
-------
``"freereg"`` (the default) is FreeReg's and Diff2I2P's call of OpenCV's ``fill_in_fast``
(``custom_kernel`` the 7x7 diamond, ``blur_type="gaussian"``, ``max_depth`` 15). It is
reproduced pixel for pixel (to float rounding in the blur) and with identical validity:

1. invert: where ``d > 0.1``, ``d = max_depth - d`` (near points become large);
2. dilate with ``kernel`` (here the 7x7 diamond ``|i| + |j| <= 3``);
3. close with the full 5x5 square (dilate, then erode);
4. where ``d < 0.1``, take the value of the full 7x7 dilation;
5. optionally (``extrapolate``) extend each column's top valid value to the top of the
   frame, then fill what is still empty from the full 31x31 dilation;
6. 5x5 median on every pixel;
7. the blur: ``"gaussian"``, a 5x5 Gaussian written only where ``d > 0.1`` (``sigma=None``
   is OpenCV's ``sigma=0`` kernel ``[1, 4, 6, 4, 1] / 16``, a number gives ``exp(-i^2 / 2
   sigma^2)`` normalised); or ``"bilateral"``, OpenCV's ``bilateralFilter(d, 5,
   sigma_color, sigma_space)`` written on every pixel (its disc of radius 2, exact Gaussian
   range weights: see below); or ``"none"``;
8. invert back where ``d > 0.1``.

``"ip_basic"`` is IP-Basic's own ``fill_in_fast`` defaults: the same steps with ``kernel``
the 5x5 diamond, the bilateral blur (``sigma_color`` 1.5, ``sigma_space`` 2.0) and
``max_depth`` 100. (Before version 0.2.0 this name meant what ``"freereg"`` means now.)

Borders follow OpenCV: dilation and erosion ignore pixels outside the image, the median
replicates the border, the blurs reflect it (``BORDER_REFLECT_101``).

``"diff2i2p"`` is the torch variant released with Diff2I2P (ICCV 2025). It differs from
``"freereg"`` in three places: step 3 is an erosion with the full 3x3 square followed by a
dilation with the full 5x5 square (an opening-like step, not a close); dilation, erosion
and median pad the map with zeros (so the erosion clears a one-pixel frame, later refilled,
and the median sees zeros at the border); the Gaussian has a fixed, configurable ``sigma``
(default 1.0) where the release draws it uniformly from ``[0.1, 2]`` on every call. Its blur
pads by reflection, as the release's torchvision ``GaussianBlur`` does.

========================  ===========  ==================  =========  ===========
preset                    max_depth    kernel              blur       borders
========================  ===========  ==================  =========  ===========
``"freereg"`` (default)   15           ``("diamond", 7)``  gaussian   OpenCV's
``"ip_basic"``            100          ``("diamond", 5)``  bilateral  OpenCV's
``"diff2i2p"``            15           ``("diamond", 7)``  gaussian   zero padding
========================  ===========  ==================  =========  ===========

Every option can be overridden; ``kernel`` takes any odd size of the named shapes or any
``(k, k)`` 0/1 element. The bilateral blur uses the exact Gaussian range weight, where
OpenCV's own code interpolates a 4096-bin table over the map's value range (Intel IPP
builds, such as the pip wheels, compute the exact Gaussian too): the difference is bounded
per pixel by the table's interpolation error, below 1e-4 m against IPP's filter and within
the bound (1.4e-4 m on a 0-99 m map with ``sigma_color`` 0.5) against the table.

Quirks kept on purpose (every preset): a blurred value that falls to ``0.1`` or below is not
inverted back (IP-Basic does the same), and depths beyond ``max_depth`` invert to negative
values and lose every comparison to nearer points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple, get_args

import torch
from torch import nn

from . import _morphology as mo
from ._bilateral import bilateral, stage_bilateral
from ._checks import check_choice, check_float, check_shape
from ._func import fold_vmap, transforms_active

__all__ = [
    "DepthDensifier",
    "densify_depth",
    "structuring_element",
]

Preset = Literal["freereg", "ip_basic", "diff2i2p"]
Blur = Literal["gaussian", "bilateral", "none"]
Shape = Literal["diamond", "cross", "full"]
PRESETS = get_args(Preset)
BLURS = get_args(Blur)
SHAPES = get_args(Shape)
_THRESHOLD = 0.1
_DIFF2I2P_SIGMA = 1.0
_BILATERAL_RADIUS = 2  # IP-Basic's d = 5


class _Defaults(NamedTuple):
    max_depth: float
    kernel: tuple[str, int]
    blur: str
    sigma_color: float


# what each preset means when an option is left at None
_PRESET_DEFAULTS = {
    "freereg": _Defaults(15.0, ("diamond", 7), "gaussian", 1.5),
    "ip_basic": _Defaults(100.0, ("diamond", 5), "bilateral", 1.5),
    "diff2i2p": _Defaults(15.0, ("diamond", 7), "gaussian", 1.5),
}


def structuring_element(shape: str, size: int) -> torch.Tensor:
    """A ``(size, size)`` boolean structuring element, as IP-Basic names them.

    ``"diamond"`` is ``|i| + |j| <= size // 2`` (IP-Basic's ``DIAMOND_KERNEL_*``), ``"cross"``
    the centre row and column (``CROSS_KERNEL_*``), ``"full"`` every pixel
    (``FULL_KERNEL_*``); ``i, j`` are the offsets from the centre.

    Args:
        shape: ``"diamond"``, ``"cross"`` or ``"full"``.
        size: odd size ``>= 1``.

    Returns:
        :math:`(size, size)` bool tensor.

    Raises:
        ValueError: for an unknown shape or a size that is not an odd integer ``>= 1``.

    Example:
        >>> structuring_element("diamond", 5).int()
        tensor([[0, 0, 1, 0, 0],
                [0, 1, 1, 1, 0],
                [1, 1, 1, 1, 1],
                [0, 1, 1, 1, 0],
                [0, 0, 1, 0, 0]], dtype=torch.int32)
    """
    check_choice(shape, "shape", Shape)
    if isinstance(size, bool) or not isinstance(size, int) or size < 1 or size % 2 == 0:
        raise ValueError(f"size: expected an odd integer >= 1, got {size!r}")
    return torch.tensor(_element_rows(shape, size), dtype=torch.bool)


def _element_rows(shape: str, size: int) -> tuple[tuple[bool, ...], ...]:
    """The named element as nested host booleans (:func:`structuring_element`'s values)."""
    r = size // 2
    span = range(-r, r + 1)
    if shape == "diamond":
        return tuple(tuple(abs(i) + abs(j) <= r for j in span) for i in span)
    if shape == "cross":
        return tuple(tuple(i == 0 or j == 0 for j in span) for i in span)
    return tuple(tuple(True for _ in span) for _ in span)


class _Options(NamedTuple):
    max_depth: float
    preset: str
    blur: str
    sigma: float | None
    extrapolate: bool
    kernel: tuple[str, int] | tuple[tuple[int, ...], ...]
    sigma_color: float
    sigma_space: float


def _positive(value: float | None, name: str, allow_none: bool = True) -> float | None:
    if value is None and allow_none:
        return None
    what = "None or a number" if allow_none else "a number"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name}: expected {what}, got {type(value).__name__}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}: expected {what} finite and > 0, got {value}")
    return float(value)


def _check_kernel(kernel: object) -> tuple[str, int] | tuple[tuple[int, ...], ...]:
    """A named ``(shape, size)`` stays as it is; a given element becomes nested 0/1 ints."""
    if isinstance(kernel, tuple) and len(kernel) == 2 and isinstance(kernel[0], str):
        structuring_element(kernel[0], kernel[1])  # validates
        return (kernel[0], int(kernel[1]))
    if isinstance(kernel, torch.Tensor):
        k = kernel.detach().cpu()
    elif isinstance(kernel, Sequence) and not isinstance(kernel, str):
        try:
            k = torch.tensor(kernel)
        except (TypeError, ValueError) as err:
            raise ValueError(f"kernel: expected a (k, k) 0/1 array, got {kernel!r}") from err
    else:
        raise ValueError(
            f"kernel: expected None, a (shape, size) pair with shape in {SHAPES}, or a "
            f"(k, k) 0/1 tensor, got {type(kernel).__name__}"
        )
    if k.dim() != 2 or k.shape[0] != k.shape[1] or k.shape[0] % 2 == 0:
        raise ValueError(f"kernel: expected a (k, k) array with k odd, got {tuple(k.shape)}")
    if k.dtype.is_complex or not bool(((k == 0) | (k == 1)).all()):
        raise ValueError("kernel: expected 0/1 (or bool) entries")
    if not bool(k[k.shape[0] // 2, k.shape[0] // 2]):
        # without it a pixel near the border can be reached by no tap and get no value
        raise ValueError("kernel: its centre must be 1 (as in every IP-Basic kernel)")
    return tuple(tuple(int(v) for v in row) for row in k.tolist())


@torch.compiler.disable
def _kernel_rows(
    kernel: tuple[str, int] | tuple[tuple[int, ...], ...],
) -> tuple[tuple[bool, ...], ...]:
    """The checked kernel as nested host booleans (what the morphology plans with).

    Left out of a compiled graph: dynamo may treat the kernel's size as a symbolic integer
    (it varies between calls), and the plan must be built from concrete booleans."""
    if isinstance(kernel[0], str):
        return _element_rows(kernel[0], int(kernel[1]))
    return tuple(tuple(bool(v) for v in row) for row in kernel)


def _check_options(
    max_depth: float | None,
    preset: str,
    blur: str | None,
    sigma: float | None,
    extrapolate: bool,
    kernel: object = None,
    sigma_color: float | None = None,
    sigma_space: float | None = None,
) -> _Options:
    check_choice(preset, "preset", Preset)
    d = _PRESET_DEFAULTS[preset]
    md = d.max_depth if max_depth is None else _positive(max_depth, "max_depth", False)
    blur = d.blur if blur is None else blur
    check_choice(blur, "blur", Blur)
    sigma = _positive(sigma, "sigma")
    sc = _positive(sigma_color, "sigma_color")
    ss = _positive(sigma_space, "sigma_space")
    if not isinstance(extrapolate, bool):
        raise ValueError(f"extrapolate: expected a bool, got {type(extrapolate).__name__}")
    k = d.kernel if kernel is None else _check_kernel(kernel)
    return _Options(
        float(md),  # type: ignore[arg-type]
        preset,
        blur,
        sigma,
        extrapolate,
        k,
        d.sigma_color if sc is None else sc,
        2.0 if ss is None else ss,
    )


def _check_depth(depth: torch.Tensor) -> None:
    check_shape(depth, "depth", (None, 1, None, None))
    check_float(depth, "depth")
    if depth.numel() and not transforms_active():  # (a value check cannot be vmapped)
        lo, hi = torch.aminmax(depth.detach())
        # NaN fails both comparisons, +inf the second, negatives the first
        ok = (lo >= 0) & (hi < math.inf)
        if torch.compiler.is_compiling():  # checked when the graph runs: no graph break
            torch._assert_async(ok, "depth: expected finite values >= 0 (0 = no measurement)")
            return
        if not bool(ok):  # the one host synchronisation of a call
            raise ValueError(
                "depth: expected finite values >= 0 (0 = no measurement), "
                f"got min {lo.item()}, max {hi.item()}"
            )


def _taps(opts: _Options) -> tuple[float, float, float] | None:
    if opts.blur != "gaussian":
        return None
    if opts.preset == "diff2i2p" and opts.sigma is None:
        return mo.gaussian_taps(_DIFF2I2P_SIGMA)
    return mo.gaussian_taps(opts.sigma)


def _stages(opts: _Options, final: bool) -> tuple[list[mo.Stage], mo.Stage, mo.Stage | None, str]:
    """(stages up to the fill, the median, the blur (with the final inversion when
    ``final``; None for no blur, and for the bilateral blur of the tracked path), the
    extrapolation's border)."""
    kernel = _kernel_rows(opts.kernel)
    if opts.preset in ("freereg", "ip_basic"):
        pre = [
            *mo.dilation_stages(kernel, 2, "lo"),
            mo.Stage(mo.stage_square(False, 2), 2, "hi"),
            mo.Stage(mo.stage_fill(3), 3, "lo"),
        ]
        median = mo.Stage(mo.median_band, 2, "replicate", even=True)
        pad = "lo"
    else:
        pre = [
            *mo.dilation_stages(kernel, 0, "zero"),
            mo.Stage(mo.stage_square(False, 1), 1, "zero"),
            mo.Stage(mo.stage_square(True, 2), 2, "zero"),
            mo.Stage(mo.stage_fill(3), 3, "zero"),
        ]
        median = mo.Stage(mo.median_band, 2, "zero", even=True)
        pad = "zero"
    if opts.blur == "bilateral":
        if not final:  # the tracked path blurs with autograd
            return pre, median, None, pad
        fn = stage_bilateral(_BILATERAL_RADIUS, opts.sigma_color, opts.sigma_space, opts.max_depth)
        return pre, median, mo.Stage(fn, _BILATERAL_RADIUS, "reflect"), pad
    blur = mo.stage_blur(_taps(opts), opts.max_depth if final else None)
    return pre, median, mo.Stage(blur, 2, "reflect"), pad


class _Result(NamedTuple):
    out: torch.Tensor  # (B, 1, H, W); without a blur stage: the median's values (B, H, W)
    tags: torch.Tensor | None  # (B, H, W) source of each median value: index + 1, 0 = pad
    median_valid: torch.Tensor | None  # (B, H, W) 0/1: where the blur was written
    blurred_valid: torch.Tensor | None  # (B, H, W) 0/1: where the result was inverted back


def _pipeline(depth: torch.Tensor, opts: _Options, track: bool) -> _Result:
    B, _, H, W = depth.shape
    x = depth[:, 0]
    md = opts.max_depth
    fdom = mo.float_domain(x.dtype, _THRESHOLD)
    pre, median, blur, pad = _stages(opts, final=not track)
    frame = mo.Frame(B, H, W, depth.device, max(s.halo for s in pre))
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
    if blur is None:  # the median's values; the caller blurs and inverts
        if codec is None:
            return _Result(frame.interior(a).clone(), None, None, None)
        values, tags = codec.decode(frame.interior(a))
        return _Result(values, tags, None, None)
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


def _route(g: torch.Tensor, tags: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Gradient wrt ``depth`` (B, 1, H, W) of the selections ``tags`` (B, H, W) picked, given
    the gradient ``g`` (B, H, W) wrt the selected (inverted) values."""
    # out of place, so that torch.func can vmap this backward (jacrev)
    flat = g.new_zeros(g.numel() + 1).index_add(0, tags.reshape(-1), g.reshape(-1))
    g_inv = flat[1:].view_as(g)  # tag 0: a padding constant
    # measurements (d > 0.1) were inverted: -1; empty pixels are constants: 0
    v0 = mo.exact_mask_above(depth[:, 0].detach(), _THRESHOLD)
    return (g_inv * v0).neg_().unsqueeze(1)


class _Selected(torch.autograd.Function):
    """The inverted map after the median (B, H, W), every value selected from the input."""

    @staticmethod
    def forward(depth: torch.Tensor, opts: _Options) -> tuple[torch.Tensor, torch.Tensor]:
        res = _pipeline(depth, opts, track=True)
        if res.tags is None:
            raise RuntimeError("tracked pipeline returned no sources")  # pragma: no cover
        return res.out, res.tags

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        ctx.mark_non_differentiable(output[1])
        ctx.save_for_backward(inputs[0], output[1])

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor, *_: Any) -> tuple[torch.Tensor | None, None]:
        depth, tags = ctx.saved_tensors
        return _route(g, tags, depth), None

    @staticmethod
    def vmap(info: Any, in_dims: tuple[Any, ...], *args: Any) -> tuple[Any, Any]:
        return fold_vmap(_Selected, info, in_dims, *args)


def _bilateral_fill(depth: torch.Tensor, opts: _Options, track: bool) -> torch.Tensor:
    """Steps 1-6, then the bilateral blur on every pixel and the inversion back."""
    if not track:  # the blur and the inversion run as the pipeline's last stage
        return _pipeline(depth, opts, track=False).out
    m = _Selected.apply(depth, opts)[0]
    z = bilateral(m, _BILATERAL_RADIUS, opts.sigma_color, opts.sigma_space)
    inverted = z.detach() > mo.float_domain(z.dtype, _THRESHOLD).threshold
    return torch.where(inverted, opts.max_depth - z, z).unsqueeze(1)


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
        return _route(g, tags, depth), None

    @staticmethod
    def vmap(info: Any, in_dims: tuple[Any, ...], *args: Any) -> tuple[Any, Any]:
        return fold_vmap(_Densify, info, in_dims, *args)


def densify_depth(
    depth: torch.Tensor,
    *,
    max_depth: float | None = None,
    preset: str = "freereg",
    blur: str | None = None,
    sigma: float | None = None,
    extrapolate: bool = False,
    kernel: object = None,
    sigma_color: float | None = None,
    sigma_space: float | None = None,
) -> torch.Tensor:
    """Densify sparse depth maps with IP-Basic's ``fill_in_fast``, differentiably.

    See the module documentation for the steps of each preset. An option left at ``None``
    takes the preset's value (the table there). The gradient of an output pixel goes to
    the input pixel its value was selected from (scaled by the blur's weights where the
    blur was written, through the bilateral blur's range weights too, and by ``-1`` through
    each inversion). Input pixels at or below ``0.1`` (IP-Basic's "empty") are constants:
    they get no gradient, so an output that stays empty has none either.

    Args:
        depth: :math:`(B, 1, H, W)` depth maps, ``0`` where there is no measurement.
        max_depth: inversion constant (IP-Basic's ``max_depth``), metres.
        preset: ``"freereg"`` (FreeReg / Diff2I2P's call of OpenCV's ``fill_in_fast``),
            ``"ip_basic"`` (IP-Basic's own defaults) or ``"diff2i2p"`` (the paper
            release's torch variant).
        blur: ``"gaussian"``, ``"bilateral"`` or ``"none"`` (skip step 7).
        sigma: Gaussian sigma in pixels; ``None`` is the preset's default (OpenCV's
            ``sigma=0`` kernel ``[1, 4, 6, 4, 1] / 16``; ``diff2i2p``: 1.0). Only for
            ``blur="gaussian"``.
        extrapolate: extend the top valid value of each column to the top of the frame and
            fill the rest from a 31x31 dilation (IP-Basic's ``extrapolate``).
        kernel: the first dilation's structuring element (IP-Basic's ``custom_kernel``):
            a named ``(shape, size)`` pair, shape ``"diamond"``, ``"cross"`` or ``"full"``
            and any odd size (:func:`structuring_element`), or a :math:`(k, k)` 0/1 tensor
            with ``k`` odd and its centre 1, anchored at its centre.
        sigma_color: the bilateral blur's range sigma (metres; default 1.5).
        sigma_space: the bilateral blur's spatial sigma (pixels; default 2.0). The
            bilateral support is OpenCV's for ``d = 5``: the disc of radius 2.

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
        >>> ipb = densify_depth(sparse, preset="ip_basic", kernel=("cross", 5))
    """
    opts = _check_options(
        max_depth, preset, blur, sigma, extrapolate, kernel, sigma_color, sigma_space
    )
    _check_depth(depth)
    if depth.numel() == 0:
        return depth.clone()
    if depth.dtype in (torch.float16, torch.bfloat16):
        # the blend masks and the blur need float32: in half precision the empty-pixel
        # test at 0.1 and the inversion at max_depth lose metres
        options: dict[str, Any] = dict(max_depth=max_depth, preset=preset, blur=blur)
        options.update(sigma=sigma, extrapolate=extrapolate, kernel=kernel)
        options.update(sigma_color=sigma_color, sigma_space=sigma_space)
        return densify_depth(depth.float(), **options).to(depth.dtype)
    # under torch.func the Functions run (their vmap rules fold the vmapped dimension)
    track = (torch.is_grad_enabled() and depth.requires_grad) or transforms_active()
    if opts.blur == "bilateral":
        return _bilateral_fill(depth, opts, track)
    if track:
        return _Densify.apply(depth, opts)[0]
    return _pipeline(depth, opts, track=False).out


class _Densifier(nn.Module):
    """A densification function as a module holding its checked options."""

    _opts: NamedTuple

    @property
    def options(self) -> dict[str, Any]:
        """The keyword options passed to the function (every one resolved)."""
        return self._opts._asdict()

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options.items())


class DepthDensifier(_Densifier):
    """:func:`densify_depth` as a module holding its options.

    Args:
        max_depth: inversion constant, metres (``None``: the preset's).
        preset: ``"freereg"``, ``"ip_basic"`` or ``"diff2i2p"``.
        blur: ``"gaussian"``, ``"bilateral"`` or ``"none"`` (``None``: the preset's).
        sigma: Gaussian sigma, ``None`` for the preset's default.
        extrapolate: IP-Basic's top-of-frame extrapolation.
        kernel: the first dilation's structuring element (``None``: the preset's).
        sigma_color: the bilateral range sigma (``None``: 1.5).
        sigma_space: the bilateral spatial sigma (``None``: 2.0).

    Raises:
        ValueError: if an option is invalid.

    Example:
        >>> densifier = DepthDensifier(preset="diff2i2p", sigma=0.8)
        >>> densifier(torch.zeros(1, 1, 32, 32)).shape
        torch.Size([1, 1, 32, 32])
    """

    def __init__(
        self,
        max_depth: float | None = None,
        preset: str = "freereg",
        blur: str | None = None,
        sigma: float | None = None,
        extrapolate: bool = False,
        kernel: object = None,
        sigma_color: float | None = None,
        sigma_space: float | None = None,
    ) -> None:
        super().__init__()
        self._opts = _check_options(
            max_depth, preset, blur, sigma, extrapolate, kernel, sigma_color, sigma_space
        )

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        """:func:`densify_depth` of ``depth`` :math:`(B, 1, H, W)` with these options."""
        return densify_depth(depth, **self.options)
