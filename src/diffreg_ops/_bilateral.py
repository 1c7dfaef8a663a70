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

The backward pass is written out. It reuses the forward's range weights, one tensor per
pair of opposite taps (six for ``d = 5``), saved by the differentiable forward, which runs
on the whole map (the no-gradient forward runs in bands of rows and keeps nothing). With
``c = -1 / (2 sigma_color^2)`` and ``a_p = g_p / sum_q w_pq``::

    dy_p / dx_q = (w_pq + t_pq) / D_p   (through the value and its weight, q != p)
    dy_p / dx_p = (1 - sum_q t_pq) / D_p (the centre, through every weight)
    t_pq = 2 c w_pq (x_q - x_p) (x_q - y_p)
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from functools import cache
from typing import Any

import torch
import torch.nn.functional as F

from . import _morphology as mo
from ._func import first_order_only, fold_vmap, transforms_active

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


def _floor(dtype: torch.dtype) -> float:
    """The least exponent whose ``exp`` is a normal number of ``dtype``. Clamping there
    keeps ``exp`` off its slow subnormal path; the weights it raises (below 1.2e-38 in
    float32) move no result by a representable amount."""
    return math.log(torch.finfo(dtype).tiny) + 0.5


def _half_taps(radius: int, sigma_space: float) -> tuple[tuple[int, int, float], ...]:
    """One tap of each pair ``(i, j)``, ``(-i, -j)``: the pair shares its range weight."""
    return tuple((i, j, s) for i, j, s in disc_taps(radius, sigma_space) if (i, j) > (0, 0))


def _squared_difference(a: Tensor, b: Tensor, out: Tensor | None = None) -> Tensor:
    """``(b - a)^2`` in one pass over the maps: the elementwise kernel of ``mse_loss``
    (reduction 0, none) rounds the difference and then its square, as ``sub`` and
    ``square`` do, without writing and rereading the difference."""
    if out is None:
        return torch.ops.aten.mse_loss(b, a, 0)
    return torch.ops.aten.mse_loss.out(b, a, 0, out=out)


def _pairs(
    p: Tensor,
    radius: int,
    sigma_color: float,
    sigma_space: float,
    saved: tuple[Tensor, ...] | None = None,
    buf: Tensor | None = None,
) -> Iterator[tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor], tuple[slice, slice]]]:
    """For each pair of taps ``(+o, -o)`` of the padded maps ``p`` (pad ``radius``): the
    pair's weights over its box, ``(w+, v+, w-, v-)`` (each interior pixel's weight and
    neighbour value for the two taps) and the neighbour ``+o``'s slice of ``p``. The weight
    of the pair ``(q, q + o)`` serves both pixels, ``q``'s tap ``+o`` and ``(q + o)``'s tap
    ``-o``, so a pair costs one ``exp``, computed over the box of the ``q`` that either
    needs (reflected pixels included), or taken from ``saved`` (the boxes of an earlier
    call on the same ``p``). With ``buf`` (a flat tensor of at least :func:`_box_elems`
    elements) every pair's weights are written there, each valid until the next pair."""
    r = radius
    H, W = p.shape[-2] - 2 * r, p.shape[-1] - 2 * r
    c = -0.5 / sigma_color**2
    lo = _floor(p.dtype)
    for n, (i, j, s) in enumerate(_half_taps(r, sigma_space)):
        # q spans rows [r - i, r + H) (i >= 0) and columns [r - max(j, 0), r + W - min(j, 0))
        r0, c0 = r - i, r - max(j, 0)
        h, w_ = H + i, W + abs(j)
        a = p[:, r0 : r0 + h, c0 : c0 + w_]
        b = p[:, r0 + i : r0 + i + h, c0 + j : c0 + j + w_]
        if saved is not None:
            wq = saved[n]
        else:
            out = None if buf is None else buf[: a.numel()].view(a.shape)
            wq = _squared_difference(a, b, out).mul_(c).add_(math.log(s)).clamp_(min=lo).exp_()
        at_p = (slice(i, i + H), slice(r - c0, r - c0 + W))  # q = p: p's tap +o
        at_back = (slice(0, H), slice(r - c0 - j, r - c0 - j + W))  # q = p - o: tap -o
        taps = (
            wq[:, at_p[0], at_p[1]],
            b[:, at_p[0], at_p[1]],
            wq[:, at_back[0], at_back[1]],
            a[:, at_back[0], at_back[1]],
        )
        yield wq, taps, (slice(r + i, r + i + H), slice(r + j, r + j + W))


def _box_elems(p: Tensor, radius: int) -> int:
    """Elements of the largest pair box of the padded maps ``p`` (at most ``radius`` more
    rows and columns than the interior)."""
    H, W = p.shape[-2] - 2 * radius, p.shape[-1] - 2 * radius
    return p.shape[0] * (H + radius) * (W + radius)


def _sums(
    p: Tensor,
    radius: int,
    sigma_color: float,
    sigma_space: float,
    den: Tensor,
    keep: list[Tensor] | None = None,
    ws: mo.Scratch | mo.NoScratch | None = None,
) -> Tensor:
    """``sum_q w_pq x_q`` over the interior of the padded maps ``p``; ``sum_q w_pq`` is
    added to ``den`` (which holds the centre's weight, 1), and each pair's weights are
    appended to ``keep`` when given. Given ``ws`` and no ``keep``, the sum and the weights
    live in ``ws`` (the caller puts the sum back): a fresh band-sized tensor per pair
    costs its page faults."""
    r = radius
    centre = p[:, r:-r, r:-r]
    if ws is None or keep is not None:
        num, buf = centre.clone(), None
    else:
        num = ws.get(tuple(centre.shape)).copy_(centre)
        buf = ws.get((_box_elems(p, r),))
    for wq, (wf, vf, wb, vb), _ in _pairs(p, r, sigma_color, sigma_space, buf=buf):
        num.addcmul_(wf, vf).addcmul_(wb, vb)
        den.add_(wf).add_(wb)
        if keep is not None:
            keep.append(wq)
    if buf is not None and ws is not None:
        ws.put(buf)
    return num


# least bytes per band on the CPU (mo.band_rows), as for the banded stages
_BAND_BYTES = mo.BAND_BYTES


def _forward(
    x: Tensor, radius: int, sigma_color: float, sigma_space: float
) -> tuple[Tensor, Tensor]:
    """``(y, sum_q w_pq)``, in bands of rows on the CPU (their temporaries in the scratch
    arena of :mod:`diffreg_ops._morphology`)."""
    r, (B, H, W) = radius, x.shape
    p = mo.pad_reflect101(x, r)
    y, den = torch.empty_like(x), torch.ones_like(x)
    rows = H
    if x.device.type == "cpu":
        rows = mo.band_rows(H, B * W * x.element_size(), _BAND_BYTES)
    ws = mo.Scratch.for_band(x, _box_elems(p[:, : rows + 2 * r], r)) or mo.NoScratch(x)
    for r0 in range(0, H, rows):
        r1 = min(r0 + rows, H)
        d = den[:, r0:r1]
        num = _sums(p[:, r0 : r1 + 2 * r], r, sigma_color, sigma_space, d, ws=ws)
        torch.div(num, d, out=y[:, r0:r1])
        ws.put(num)
    return y, den


def _forward_keeping_weights(
    x: Tensor, radius: int, sigma_color: float, sigma_space: float
) -> tuple[Tensor, ...]:
    """``(y, sum_q w_pq, *pair weights)`` on the whole map."""
    den = torch.ones_like(x)
    weights: list[Tensor] = []
    p = mo.pad_reflect101(x, radius)
    num = _sums(p, radius, sigma_color, sigma_space, den, weights)
    return (num.div_(den), den, *weights)


class _Bilateral(torch.autograd.Function):
    @staticmethod
    def forward(
        x: Tensor, radius: int, sigma_color: float, sigma_space: float
    ) -> tuple[Tensor, ...]:
        return _forward_keeping_weights(x, radius, sigma_color, sigma_space)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        x, radius, sigma_color, sigma_space = inputs
        ctx.mark_non_differentiable(*output[1:])
        ctx.save_for_backward(x, *output)
        ctx.options = (radius, sigma_color, sigma_space)

    @staticmethod
    def backward(ctx: Any, g: Tensor, *_: Tensor) -> tuple[Tensor | None, None, None, None]:
        x, y, den, *weights = ctx.saved_tensors
        a = g / den
        # torch.func, and create_graph=True, need the backward without out= arguments
        plain = transforms_active() or torch.is_grad_enabled()
        backward = _backward_out_of_place if plain else _backward_in_place
        grad = backward(x, y, a, tuple(weights), ctx.options)
        # the range weights are saved as constants: a second derivative would miss them
        (out,) = first_order_only((grad,), "the bilateral blur of densify_depth", x)
        return out, None, None, None

    @staticmethod
    def vmap(info: Any, in_dims: tuple[Any, ...], *args: Any) -> tuple[Any, Any]:
        return fold_vmap(_Bilateral, info, in_dims, *args)


_Options = tuple[int, float, float]  # radius, sigma_color, sigma_space


def _backward_in_place(
    x: Tensor, y: Tensor, a: Tensor, weights: tuple[Tensor, ...], options: _Options
) -> Tensor:
    """The backward of :class:`_Bilateral` given ``a = g / D``, in reused buffers."""
    radius, sigma_color, sigma_space = options
    r, (H, W) = radius, x.shape[-2:]
    k = -1.0 / sigma_color**2  # 2 c
    centre = a.clone()
    p = mo.pad_reflect101(x, r)
    gp = torch.zeros_like(p)
    # three buffers for every tap: a fresh map-sized tensor per op costs its page faults
    u, d, e = (torch.empty_like(x) for _ in range(3))
    pairs = _pairs(p, r, sigma_color, sigma_space, weights)
    for _wq, (wf, vf, wb, vb), (rows, cols) in pairs:
        # tap +o: the neighbour is the padded cell p + o; tap -o: the cell p - o
        for w, v, (rr, cc) in (
            (wf, vf, (rows, cols)),
            (wb, vb, (_mirror(rows, r, H), _mirror(cols, r, W))),
        ):
            torch.mul(w, a, out=u)
            torch.sub(v, x, out=d).mul_(torch.sub(v, y, out=e))  # a t_pq = k u d
            centre.addcmul_(d, u, value=-k)
            gp[:, rr, cc].addcmul_(d, u, value=k).add_(u)
    return centre + mo.fold_reflect101(gp, x, r)


def _backward_out_of_place(
    x: Tensor, y: Tensor, a: Tensor, weights: tuple[Tensor, ...], options: _Options
) -> Tensor:
    """The same without ``out=`` or in-place writes, for ``torch.func`` (``jacrev`` vmaps
    the backward over the cotangents)."""
    radius, sigma_color, sigma_space = options
    r, (H, W) = radius, x.shape[-2:]
    k = -1.0 / sigma_color**2
    p = mo.pad_reflect101(x, r)
    Hp, Wp = p.shape[-2:]
    centre = a
    gp = F.pad(torch.zeros_like(a), (r, r, r, r))
    for _wq, (wf, vf, wb, vb), (rows, cols) in _pairs(p, r, sigma_color, sigma_space, weights):
        for w, v, (rr, cc) in (
            (wf, vf, (rows, cols)),
            (wb, vb, (_mirror(rows, r, H), _mirror(cols, r, W))),
        ):
            u = w * a
            du = (v - x) * (v - y) * u
            centre = centre - k * du
            gp = gp + F.pad(k * du + u, (cc.start, Wp - cc.stop, rr.start, Hp - rr.stop))
    return centre + mo.fold_reflect101(gp, x, r)


def _mirror(s: slice, r: int, n: int) -> slice:
    """The slice of offset ``-o`` given that of ``+o`` (both of length ``n``, pad ``r``)."""
    start = 2 * r - s.start
    return slice(start, start + n)


def stage_bilateral(
    radius: int, sigma_color: float, sigma_space: float, max_depth: float
) -> mo.BandFn:
    """The filter as a banded stage of :mod:`diffreg_ops._morphology` (halo ``radius``,
    border ``"reflect"``), followed by IP-Basic's inversion back: the no-gradient path of
    the bilateral presets, without a pass of its own."""

    def fn(x: Tensor, out: Tensor, domain: mo.Domain, ws: mo.Scratch | mo.NoScratch) -> None:
        r = radius
        den = ws.get((1, x.shape[0] - 2 * r, x.shape[1] - 2 * r)).fill_(1)
        num = _sums(x[None], r, sigma_color, sigma_space, den, ws=ws)
        mo.invert(num.div_(den)[0], max_depth, domain, ws, out)
        ws.put(num, den)

    return fn


def bilateral(x: Tensor, radius: int, sigma_color: float, sigma_space: float) -> Tensor:
    """Bilateral filter of ``(B, H, W)`` maps (see the module documentation)."""
    if (torch.is_grad_enabled() and x.requires_grad) or transforms_active():
        return _Bilateral.apply(x, radius, sigma_color, sigma_space)[0]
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
    p = mo.pad_reflect101(xd, radius)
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
