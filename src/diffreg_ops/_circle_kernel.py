"""The per-sample circle loss: the blocked kernel, its autograd restatement, the shifted mode.

:class:`_CircleLossFunction` computes the strict loss of :func:`~diffreg_ops.circle_loss`
without any :math:`(M, N)` intermediate: the forward sweeps the distance matrix in blocks of
rows, with exact row log-sum-exps and running (online, rescaled) column log-sum-exps; the
backward recomputes the logits block by block. Both directions end in one routine,
:func:`_finish_directions` (the row and the column log-sum-exps, combined the same way), which
the plain-autograd restatement used for double backward shares. ``masking="shifted"``
(:func:`shifted_circle_per_sample`) is the references' form in plain autograd ops.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F

from ._func import transforms_active

__all__ = [
    "CircleParams",
    "circle_per_sample",
    "compute_dtype",
    "shifted_circle_per_sample",
    "shifted_weights",
]

# the references push the weights of masked entries to 0 with this shift of the distance
_REFERENCE_SHIFT = 1e5


class CircleParams(NamedTuple):
    pos_margin: float
    neg_margin: float
    pos_optimal: float
    neg_optimal: float
    log_scale: float


def compute_dtype(x: torch.Tensor) -> torch.dtype:
    # half-precision inputs are computed in float32: exp/log-sum-exp overflow fp16 at d ~ 2
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def _masked_logits(
    x: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scales: torch.Tensor | None,
    neg_scales: torch.Tensor | None,
    prm: CircleParams,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable logits with stop-gradient weights, ``-inf`` outside the sets.

    The linear factors clamp ``x`` to the region where the weight is non-zero: this changes
    no value or gradient there, and keeps ``0 * inf`` from making NaN where the weight is 0
    (a negative at infinite distance).
    """
    g = prm.log_scale
    xd = x.detach()
    w_p = (xd - prm.pos_optimal).clamp_min(0.0)
    w_n = (prm.neg_optimal - xd).clamp_min(0.0)
    if pos_scales is not None:
        w_p = w_p * pos_scales
    if neg_scales is not None:
        w_n = w_n * neg_scales
    neg_inf = torch.tensor(-math.inf, dtype=x.dtype, device=x.device)
    l_p = torch.where(pos, (g * w_p) * (x.clamp_min(prm.pos_optimal) - prm.pos_margin), neg_inf)
    l_n = torch.where(neg, (g * w_n) * (prm.neg_margin - x.clamp_max(prm.neg_optimal)), neg_inf)
    return l_p, l_n


def _softplus(z: torch.Tensor) -> torch.Tensor:
    """``log(1 + exp(z))`` exactly (``F.softplus`` turns linear above 20, off by e^-20)."""
    return torch.logaddexp(z, torch.zeros_like(z))


def _direction_coefficients(
    valid_r: torch.Tensor, valid_c: torch.Tensor, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-row and per-column weights of each sample's loss, and which samples count.

    A sample's loss is the mean of its row mean and its column mean; where only one
    direction has valid rows, that direction's mean; where neither, 0.
    """
    n_r = valid_r.sum(-1)
    n_c = valid_c.sum(-1)
    has_r, has_c = n_r > 0, n_c > 0
    k = (has_r.to(torch.int64) + has_c.to(torch.int64)).clamp_min(1)
    coef_r = has_r.to(dtype) / (k * n_r.clamp_min(1)).to(dtype)
    coef_c = has_c.to(dtype) / (k * n_c.clamp_min(1)).to(dtype)
    return coef_r, coef_c, has_r | has_c


class _Directions(NamedTuple):
    loss: torch.Tensor  # (B,) per-sample loss
    counted: torch.Tensor  # (B,) the sample has a valid row or column
    z: tuple[torch.Tensor, torch.Tensor]  # (B, M), (B, N): lse_p + lse_n, 0 where invalid
    coef: tuple[torch.Tensor, torch.Tensor]  # (B,) each: the row and the column weight


def _finish_directions(
    lse_p: tuple[torch.Tensor, torch.Tensor],
    lse_n: tuple[torch.Tensor, torch.Tensor],
    valid: tuple[torch.Tensor, torch.Tensor],
    log_scale: float,
) -> _Directions:
    """The per-sample loss from the log-sum-exps of the rows and of the columns.

    Args:
        lse_p: the positives' log-sum-exps over the rows :math:`(B, M)` and over the
            columns :math:`(B, N)`.
        lse_n: the negatives', the same.
        valid: bool :math:`(B, M)` and :math:`(B, N)`: the rows (columns) with a positive
            and a negative; only they count (their ``z`` is 0 elsewhere, so that an empty
            set's ``-inf`` never reaches a gradient).
        log_scale: :math:`\\gamma`.
    """
    coef_r, coef_c, counted = _direction_coefficients(*valid, lse_p[0].dtype)
    zero = torch.zeros((), dtype=lse_p[0].dtype, device=lse_p[0].device)
    z = tuple(torch.where(v, p + n, zero) for p, n, v in zip(lse_p, lse_n, valid, strict=True))
    loss_r, loss_c = (
        torch.where(v, _softplus(zz), zero).sum(-1) for zz, v in zip(z, valid, strict=True)
    )
    loss = (coef_r * loss_r + coef_c * loss_c) / log_scale
    return _Directions(loss, counted, (z[0], z[1]), (coef_r, coef_c))


# Row blocks of about this many entries keep every elementwise pass in the CPU cache (a
# chain of elementwise ops ran ~8x faster in such blocks than on a whole 4096 x 4096 matrix,
# one core; 2^16-2^18 measured alike). On other devices the whole matrix is one block.
_CPU_BLOCK_ENTRIES = 1 << 17


class _Limits(NamedTuple):
    big: float  # distances are clamped to [-big, big]
    off_set: float  # subtracted from logits outside a set: below every logit inside
    exp_floor: float  # exp() arguments are clamped here (exp(-inf) is slow on CPU)


# |logit| <= log_scale * scale * big**2 stays far below off_set; the flushed terms
# exp(exp_floor) are below 1e-26 (float32) / 1e-260 (float64) of the largest term of a sum,
# and far enough from the denormal range that products with them stay normal.
_LIMITS = {
    torch.float32: _Limits(big=1e15, off_set=1e36, exp_floor=-60.0),
    torch.float64: _Limits(big=1e100, off_set=1e250, exp_floor=-600.0),
}


def _block_rows(dist: torch.Tensor) -> int:
    B, M, N = dist.shape
    if dist.device.type != "cpu":
        return max(M, 1)
    return max(1, min(M, _CPU_BLOCK_ENTRIES // max(1, B * N)))


class _Block(NamedTuple):
    l_p: torch.Tensor  # logits, minus off_set outside the set
    l_n: torch.Tensor
    u_p: torch.Tensor  # uint8 masks (a view of the bool masks)
    u_n: torch.Tensor
    wg_p: torch.Tensor  # log_scale * weight (zeroed outside the set when asked for)
    wg_n: torch.Tensor


def _block(
    dist: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scales: torch.Tensor | None,
    neg_scales: torch.Tensor | None,
    rows: slice,
    prm: CircleParams,
    weights: bool,
) -> _Block:
    """Logits (and, for the backward, weights) of one block of rows, in the compute dtype.

    Only arithmetic, no select: on CPU ``where``/``masked_fill`` with an irregular bool
    mask run 20-30x slower than a multiply (branch mispredictions). So the masks are read
    as uint8 and converted to 0/1 floats, distances are clamped to ``[-big, big]`` (an
    infinite distance anywhere is harmless) and logits outside a set are pushed below
    every logit inside it.
    """
    cdt = compute_dtype(dist)
    lim = _LIMITS[cdt]
    g = prm.log_scale
    x = dist[:, rows].to(cdt).clamp(-lim.big, lim.big)
    u_p, u_n = _as_uint8(pos[:, rows]), _as_uint8(neg[:, rows])
    out = []
    for sign, optimal, margin, u, scales in (
        (1.0, prm.pos_optimal, prm.pos_margin, u_p, pos_scales),
        (-1.0, prm.neg_optimal, prm.neg_margin, u_n, neg_scales),
    ):
        # with s = +1 (positives) / -1 (negatives):  g w = max(g s (x - O), 0)
        wg = torch.add(_scalar(-sign * g * optimal, x), x, alpha=sign * g).clamp_min_(0.0)
        if scales is not None:
            wg.mul_(scales[:, rows].to(cdt))
        # l = g w s (x - D), with x clamped at the optimum: that changes nothing where the
        # weight is non-zero, and keeps the product finite where it is 0
        xc = x.clamp_min(optimal) if sign > 0 else x.clamp_max(optimal)
        logit = torch.add(_scalar(-sign * margin, x), xc, alpha=sign, out=xc).mul_(wg)
        logit.add_((1 - u).to(cdt), alpha=-lim.off_set)
        out.append((logit, wg.mul_(u.to(cdt)) if weights else wg))
    (l_p, wg_p), (l_n, wg_n) = out
    return _Block(l_p, l_n, u_p, u_n, wg_p, wg_n)


def _as_uint8(mask: torch.Tensor) -> torch.Tensor:
    """A bool mask as 0/1 ``uint8``: a free view in eager mode, a cast under
    ``torch.compile``, where inductor has reduced such views wrongly (``amax`` of a bool
    mask's ``uint8`` view counting rows without an entry, issue 29); the cast fuses into
    the compiled kernel, so it costs nothing there."""
    if torch.compiler.is_compiling():
        return mask.to(torch.uint8)
    return mask.view(torch.uint8)


def _scalar(value: float, like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(value, dtype=like.dtype, device=like.device)


def _exp_shifted(logit: torch.Tensor, shift: torch.Tensor, floor: float) -> torch.Tensor:
    """``exp(logit - shift)`` with the argument clamped at ``floor`` (finite, never above 1
    inside the set when ``shift`` is the set's maximum)."""
    return (logit - shift).clamp_min_(floor).exp_()


class _CircleLossFunction(torch.autograd.Function):
    """Per-sample circle loss :math:`(B,)` from :math:`(B, M, N)` distances.

    Both passes sweep the matrix in blocks of rows: the forward keeps exact row
    log-sum-exps and running (online, rescaled) column log-sum-exps; the backward
    recomputes the logits block by block. Nothing of size :math:`(M, N)` is saved besides
    the inputs, and on CPU every pass runs in cache.
    """

    @staticmethod
    def forward(
        dist: torch.Tensor,
        pos: torch.Tensor,
        neg: torch.Tensor,
        pos_scales: torch.Tensor | None,
        neg_scales: torch.Tensor | None,
        prm: CircleParams,
    ) -> tuple[torch.Tensor, ...]:
        B, M, N = dist.shape
        cdt = compute_dtype(dist)
        floor = _LIMITS[cdt].exp_floor
        dev = dist.device
        lse_r = [torch.zeros(B, M, dtype=cdt, device=dev) for _ in range(2)]
        has_r = [torch.zeros(B, M, dtype=torch.uint8, device=dev) for _ in range(2)]
        col_max = [torch.full((B, N), -math.inf, dtype=cdt, device=dev) for _ in range(2)]
        col_sum = [torch.zeros(B, N, dtype=cdt, device=dev) for _ in range(2)]
        has_c = [torch.zeros(B, N, dtype=torch.uint8, device=dev) for _ in range(2)]
        step = _block_rows(dist)
        for i0 in range(0, M, step):
            rows = slice(i0, i0 + step)
            blk = _block(dist, pos, neg, pos_scales, neg_scales, rows, prm, weights=False)
            for k, (lg, u) in enumerate(((blk.l_p, blk.u_p), (blk.l_n, blk.u_n))):
                has_row = u.amax(-1)
                has_r[k][:, rows] = has_row
                has_c[k] = torch.maximum(has_c[k], u.amax(-2))
                # rows without an entry in the set get shift 0 (their sum is ignored)
                m = lg.amax(-1, keepdim=True) * has_row[..., None].to(cdt)
                s = _exp_shifted(lg, m, floor).sum(-1)
                lse_r[k][:, rows] = s.log() + m[..., 0]
                # online column log-sum-exp: rescale the running sum to the new maximum
                new_max = torch.maximum(col_max[k], lg.amax(-2))
                s_c = _exp_shifted(lg, new_max[:, None, :], floor).sum(-2)
                col_sum[k] = col_sum[k] * torch.exp(col_max[k] - new_max) + s_c
                col_max[k] = new_max
        valid_r = (has_r[0] & has_r[1]).bool()
        valid_c = (has_c[0] & has_c[1]).bool()
        lse_pr, lse_nr = lse_r
        lse_pc, lse_nc = (s.log() + m for s, m in zip(col_sum, col_max, strict=True))
        out = _finish_directions(
            (lse_pr, lse_pc), (lse_nr, lse_nc), (valid_r, valid_c), prm.log_scale
        )
        loss, counted, (z_r, z_c), (coef_r, coef_c) = out
        zero = torch.zeros((), dtype=cdt, device=dev)
        # d loss_b / d z_i = coef * sigmoid(z_i) (the 1/g cancels the g in the logits)
        sig_r = torch.where(valid_r, coef_r[:, None] * torch.sigmoid(z_r), zero)
        sig_c = torch.where(valid_c, coef_c[:, None] * torch.sigmoid(z_c), zero)
        # the lse of an empty set is replaced by a huge value: its row/column does not
        # count, and exp(logit - lse) must then underflow (to the floor), never overflow
        huge = torch.tensor(_LIMITS[cdt].off_set, dtype=cdt, device=dev)
        lses = tuple(
            torch.where(has.bool(), v, huge)
            for v, has in zip((lse_pr, lse_nr, lse_pc, lse_nc), (*has_r, *has_c), strict=True)
        )
        return (loss, counted, sig_r, sig_c, *lses)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        dist, pos, neg, pos_scales, neg_scales, prm = inputs
        _, counted, *vectors = output
        ctx.prm = prm
        ctx.has_scales = (pos_scales is not None, neg_scales is not None)
        ctx.mark_non_differentiable(counted, *vectors)
        scales = [s for s in (pos_scales, neg_scales) if s is not None]
        ctx.save_for_backward(dist, pos, neg, *scales, *vectors)

    @staticmethod
    def backward(ctx: Any, grad_loss: torch.Tensor, *_: Any) -> tuple[torch.Tensor | None, ...]:
        none5 = (None, None, None, None, None)
        if not ctx.needs_input_grad[0]:
            return (None, *none5)
        dist, pos, neg, *rest = ctx.saved_tensors
        has_sp, has_sn = ctx.has_scales
        sp = rest.pop(0) if has_sp else None
        sn = rest.pop(0) if has_sn else None
        prm: CircleParams = ctx.prm
        if torch.is_grad_enabled():
            # create_graph=True: differentiate a recomputation so that higher derivatives
            # are exact (the weights stay stop-gradient there too)
            with torch.enable_grad():
                loss = _circle_per_sample_autograd(dist, pos, neg, sp, sn, prm)[0]
                (grad,) = torch.autograd.grad(loss, dist, grad_loss, create_graph=True)
            return (grad, *none5)
        sig_r, sig_c, lse_pr, lse_nr, lse_pc, lse_nc = rest
        cdt = compute_dtype(dist)
        floor = _LIMITS[cdt].exp_floor
        # the weights come as g * w: fold the 1/g into the row and column factors
        g = grad_loss.to(cdt)[:, None] / prm.log_scale
        a_r, a_c = g * sig_r, g * sig_c
        grad = torch.empty(dist.shape, dtype=dist.dtype, device=dist.device)
        step = _block_rows(dist)
        for i0 in range(0, dist.shape[1], step):
            rows = slice(i0, i0 + step)
            blk = _block(dist, pos, neg, sp, sn, rows, prm, weights=True)
            # d loss / d d_ij = w_ij (a_i softmax_row + a_j softmax_col) on each set; the
            # weights are zero off the set, so the exp(floor) terms there vanish
            parts = []
            for wg, lg, lse_row, lse_col in (
                (blk.wg_p, blk.l_p, lse_pr, lse_pc),
                (blk.wg_n, blk.l_n, lse_nr, lse_nc),
            ):
                e = _exp_shifted(lg, lse_row[:, rows, None], floor).mul_(a_r[:, rows, None])
                e_c = _exp_shifted(lg, lse_col[:, None, :], floor).mul_(a_c[:, None, :])
                parts.append(e.add_(e_c).mul_(wg))
            grad[:, rows] = parts[0].sub_(parts[1])
        return (grad, *none5)


def _circle_per_sample_autograd(
    dist: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scales: torch.Tensor | None,
    neg_scales: torch.Tensor | None,
    prm: CircleParams,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The same per-sample loss in plain differentiable torch ops (for double backward)."""
    cdt = compute_dtype(dist)
    x = dist.to(cdt)
    sp = None if pos_scales is None else pos_scales.to(cdt)
    sn = None if neg_scales is None else neg_scales.to(cdt)
    l_p, l_n = _masked_logits(x, pos, neg, sp, sn, prm)
    zero = torch.zeros((), dtype=cdt, device=x.device)

    def lse(v: torch.Tensor, has: torch.Tensor, dim: int) -> torch.Tensor:
        # rows of only -inf would give NaN gradients: make them finite (they do not count)
        return torch.logsumexp(torch.where(has.unsqueeze(dim), v, zero), dim)

    has_pr, has_nr = pos.any(-1), neg.any(-1)
    has_pc, has_nc = pos.any(-2), neg.any(-2)
    out = _finish_directions(
        (lse(l_p, has_pr, -1), lse(l_p, has_pc, -2)),
        (lse(l_n, has_nr, -1), lse(l_n, has_nc, -2)),
        (has_pr & has_nr, has_pc & has_nc),
        prm.log_scale,
    )
    return out.loss, out.counted


def shifted_weights(
    x: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scales: torch.Tensor | None,
    neg_scales: torch.Tensor | None,
    prm: CircleParams,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The references' stop-gradient weights: the masks enter as a shift of the distance,
    so a masked entry gets weight 0 unless its distance exceeds the shift."""
    xd = x.detach()
    w_p = (xd - _REFERENCE_SHIFT * (~pos).to(xd.dtype) - prm.pos_optimal).clamp_min(0.0)
    w_n = (prm.neg_optimal - (xd + _REFERENCE_SHIFT * (~neg).to(xd.dtype))).clamp_min(0.0)
    if pos_scales is not None:
        w_p = w_p * pos_scales
    if neg_scales is not None:
        w_n = w_n * neg_scales
    return w_p, w_n


def shifted_circle_per_sample(
    x: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    w_p: torch.Tensor,
    w_n: torch.Tensor,
    prm: CircleParams,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample loss :math:`(B,)` of ``masking="shifted"`` for given (constant) weights.

    The log-sum-exps run over whole rows and columns, so every zero-weight entry adds
    :math:`e^0`; only the rows (columns) with a positive and a negative are averaged, and
    ``F.softplus`` (linear above 20) is the references'. Plain autograd ops: the gradient
    with respect to ``x`` at fixed weights, and its higher derivatives, are exact.
    """
    g = prm.log_scale
    l_p = g * (x - prm.pos_margin) * w_p
    l_n = g * (prm.neg_margin - x) * w_n
    valid_r = pos.any(-1) & neg.any(-1)
    valid_c = pos.any(-2) & neg.any(-2)
    zero = torch.zeros((), dtype=x.dtype, device=x.device)
    z_r = torch.logsumexp(l_p, -1) + torch.logsumexp(l_n, -1)
    z_c = torch.logsumexp(l_p, -2) + torch.logsumexp(l_n, -2)
    loss_r = torch.where(valid_r, F.softplus(z_r), zero).sum(-1)
    loss_c = torch.where(valid_c, F.softplus(z_c), zero).sum(-1)
    coef_r, coef_c, counted = _direction_coefficients(valid_r, valid_c, x.dtype)
    return (coef_r * loss_r + coef_c * loss_c) / g, counted


def circle_per_sample(
    dist: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scales: torch.Tensor | None,
    neg_scales: torch.Tensor | None,
    prm: CircleParams,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The strict per-sample circle loss by the blocked kernel.

    Args:
        dist: :math:`(B, M, N)` float distances (differentiable).
        pos: :math:`(B, M, N)` bool positive mask.
        neg: :math:`(B, M, N)` bool negative mask.
        pos_scales: optional :math:`(B, M, N)` positive weight scales (treated as constants).
        neg_scales: optional :math:`(B, M, N)` negative weight scales (treated as constants).
        prm: the margins, optima and log scale.

    Returns:
        The per-sample loss :math:`(B,)` in the compute dtype (float32 or float64), and
        which samples count :math:`(B,)` bool.
    """
    if transforms_active():
        # torch.func (grad, jacrev, jacfwd, vmap, and their compositions): the same loss
        # in plain autograd ops, which every transform handles; O(MN) memory
        sp = None if pos_scales is None else pos_scales.detach()
        sn = None if neg_scales is None else neg_scales.detach()
        return _circle_per_sample_autograd(dist, pos, neg, sp, sn, prm)
    loss, counted, *_ = _CircleLossFunction.apply(
        dist,
        pos,
        neg,
        None if pos_scales is None else pos_scales.detach(),
        None if neg_scales is None else neg_scales.detach(),
        prm,
    )
    return loss, counted
