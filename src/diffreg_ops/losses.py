r"""Circle losses for 2-D/3-D feature matching and the offset loss of DCT.

The weighted circle loss (Sun et al. 2020, in the form used by GeoTransformer and
2D3D-MATR) on a distance matrix :math:`d` with positive set :math:`P_i` and negative set
:math:`N_i` per row :math:`i`, log scale :math:`\gamma`, margins :math:`\Delta_p,
\Delta_n`, optima :math:`O_p, O_n` and scales :math:`s_p, s_n`:

.. math::

    w^p_{ij} = \mathrm{sg}\big(\max(d_{ij} - O_p, 0)\, s^p_{ij}\big), \qquad
    w^n_{ij} = \mathrm{sg}\big(\max(O_n - d_{ij}, 0)\, s^n_{ij}\big),

    \ell_i = \frac{1}{\gamma}\,\mathrm{softplus}\Big(
        \operatorname*{LSE}_{j \in P_i} \gamma w^p_{ij} (d_{ij} - \Delta_p) +
        \operatorname*{LSE}_{k \in N_i} \gamma w^n_{ik} (\Delta_n - d_{ik})\Big),

with :math:`\mathrm{sg}` the stop-gradient. The log-sum-exps run over the positive and the
negative set **only**: entries outside a set add nothing (the references add
:math:`e^0 = 1` for every masked entry, which floors the loss). The same is done over
columns; the loss is the mean of the row mean and the column mean, each over the rows
(columns) that have at least one positive and one negative.

:func:`circle_loss` is the general op; :func:`coarse_circle_loss` (patch overlaps) and
:func:`fine_circle_loss` (pixel-point pairs) build the masks with the paper's settings.
``masking="shifted"`` on all three reproduces the reference implementations instead
(vision3d / GeoTransformer's whole-row log-sum-exps with the masks folded into the weights
by a :math:`\pm 10^5` shift, and 2D3D-MATR's coarse masks), for comparing with published
loss values.
:func:`offset_loss` supervises the offsets predicted by Deformable Correspondence Tuning.
"""

from __future__ import annotations

import math
from typing import Any, Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import (
    ShapeError,
    check_float,
    check_intrinsics,
    check_like,
    check_shape,
)
from .camera import backproject_pixels, project_points, transform_points

__all__ = [
    "CircleLoss",
    "CoarseCircleLoss",
    "FineCircleLoss",
    "OffsetLoss",
    "circle_loss",
    "coarse_circle_loss",
    "fine_circle_loss",
    "offset_loss",
]

Reduction = Literal["mean", "sum", "none"]
Masking = Literal["strict", "shifted"]
_REDUCTIONS = ("mean", "sum", "none")
_MASKINGS = ("strict", "shifted")
# the references push the weights of masked entries to 0 with this shift of the distance
_REFERENCE_SHIFT = 1e5
_POS_SCALES = ("sqrt", "linear", "none")


class _CircleParams(NamedTuple):
    pos_margin: float
    neg_margin: float
    pos_optimal: float
    neg_optimal: float
    log_scale: float


def _check_choice(value: str, name: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    # half-precision inputs are computed in float32: exp/log-sum-exp overflow fp16 at d ~ 2
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def _masked_logits(
    x: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scales: torch.Tensor | None,
    neg_scales: torch.Tensor | None,
    prm: _CircleParams,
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
    prm: _CircleParams,
    weights: bool,
) -> _Block:
    """Logits (and, for the backward, weights) of one block of rows, in the compute dtype.

    Only arithmetic, no select: on CPU ``where``/``masked_fill`` with an irregular bool
    mask run 20-30x slower than a multiply (branch mispredictions). So the masks are read
    as uint8 and converted to 0/1 floats, distances are clamped to ``[-big, big]`` (an
    infinite distance anywhere is harmless) and logits outside a set are pushed below
    every logit inside it.
    """
    cdt = _compute_dtype(dist)
    lim = _LIMITS[cdt]
    g = prm.log_scale
    x = dist[:, rows].to(cdt).clamp(-lim.big, lim.big)
    u_p, u_n = pos[:, rows].view(torch.uint8), neg[:, rows].view(torch.uint8)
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
        prm: _CircleParams,
    ) -> tuple[torch.Tensor, ...]:
        B, M, N = dist.shape
        cdt = _compute_dtype(dist)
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
        coef_r, coef_c, counted = _direction_coefficients(valid_r, valid_c, cdt)
        zero = torch.zeros((), dtype=cdt, device=dev)
        z_r = torch.where(valid_r, lse_pr + lse_nr, zero)
        z_c = torch.where(valid_c, lse_pc + lse_nc, zero)
        loss_r = torch.where(valid_r, _softplus(z_r), zero).sum(-1)
        loss_c = torch.where(valid_c, _softplus(z_c), zero).sum(-1)
        loss = (coef_r * loss_r + coef_c * loss_c) / prm.log_scale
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
        prm: _CircleParams = ctx.prm
        if torch.is_grad_enabled():
            # create_graph=True: differentiate a recomputation so that higher derivatives
            # are exact (the weights stay stop-gradient there too)
            with torch.enable_grad():
                loss = _circle_per_sample_autograd(dist, pos, neg, sp, sn, prm)[0]
                (grad,) = torch.autograd.grad(loss, dist, grad_loss, create_graph=True)
            return (grad, *none5)
        sig_r, sig_c, lse_pr, lse_nr, lse_pc, lse_nc = rest
        cdt = _compute_dtype(dist)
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
    prm: _CircleParams,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The same per-sample loss in plain differentiable torch ops (for double backward)."""
    cdt = _compute_dtype(dist)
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
    valid_r, valid_c = has_pr & has_nr, has_pc & has_nc
    z_r = torch.where(valid_r, lse(l_p, has_pr, -1) + lse(l_n, has_nr, -1), zero)
    z_c = torch.where(valid_c, lse(l_p, has_pc, -2) + lse(l_n, has_nc, -2), zero)
    coef_r, coef_c, counted = _direction_coefficients(valid_r, valid_c, cdt)
    loss_r = torch.where(valid_r, _softplus(z_r), zero).sum(-1)
    loss_c = torch.where(valid_c, _softplus(z_c), zero).sum(-1)
    loss = (coef_r * loss_r + coef_c * loss_c) / prm.log_scale
    return loss, counted


def _shifted_weights(
    x: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scales: torch.Tensor | None,
    neg_scales: torch.Tensor | None,
    prm: _CircleParams,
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


def _shifted_circle_per_sample(
    x: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    w_p: torch.Tensor,
    w_n: torch.Tensor,
    prm: _CircleParams,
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


def _reduce_samples(
    loss: torch.Tensor, counted: torch.Tensor, reduction: str, batched: bool
) -> torch.Tensor:
    if reduction == "none":
        return loss if batched else loss[0]
    if reduction == "sum":
        return loss.sum()
    return loss.sum() / counted.sum().clamp_min(1).to(loss.dtype)


def circle_loss(
    dist: torch.Tensor,
    pos_mask: torch.Tensor,
    neg_mask: torch.Tensor,
    *,
    pos_scales: torch.Tensor | None = None,
    neg_scales: torch.Tensor | None = None,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    pos_optimal: float = 0.1,
    neg_optimal: float = 1.4,
    log_scale: float = 24.0,
    reduction: Reduction = "mean",
    masking: Masking = "strict",
) -> torch.Tensor:
    r"""Weighted circle loss with strict log-sum-exps over the positive and negative sets.

    Row :math:`i` contributes

    .. math::

        \ell_i = \tfrac{1}{\gamma}\,\mathrm{softplus}\Big(
        \operatorname*{LSE}_{j \in P_i} \gamma w^p_{ij} (d_{ij} - \Delta_p) +
        \operatorname*{LSE}_{k \in N_i} \gamma w^n_{ik} (\Delta_n - d_{ik})\Big)

    with the stop-gradient weights :math:`w^p = \mathrm{sg}(\max(d - O_p, 0) s_p)` and
    :math:`w^n = \mathrm{sg}(\max(O_n - d, 0) s_n)`; columns likewise. A sample's loss is
    the mean of (the mean over rows with at least one positive and one negative) and (the
    same over columns); where only one direction has such rows, that direction's mean;
    where neither has, 0 with a zero gradient (never NaN). Entries in neither mask are
    ignored: they enter no log-sum-exp and get a zero gradient, whatever their distance
    (``inf`` included). A negative at any distance stays a negative. An entry in both
    masks is counted in both sets, as the formula reads. Distances are clamped to
    :math:`\pm 10^{15}` (float32; :math:`\pm 10^{100}` in float64), far beyond where a
    positive's loss would overflow; a NaN distance, in or out of the masks, makes its
    sample's loss NaN.

    Computed in float32 for float16/bfloat16 inputs (the result is then float32; the
    gradient reaches ``dist`` in its own dtype) and in float64 for float64 inputs; exact
    to round-off for distances up to :math:`10^6` and beyond (terms below
    :math:`e^{-60}` (float32) / :math:`e^{-600}` (float64) of the largest term of a
    log-sum-exp are flushed). Memory: the matrix is swept in blocks of rows (an online
    log-sum-exp for the columns) and the backward recomputes the logits, so nothing of
    size :math:`(M, N)` is kept but the inputs. Double backward (``create_graph=True``)
    is supported.

    With :math:`d = 1 - \cos`, unit scales, ``pos_optimal = -m``, ``pos_margin = m``,
    ``neg_optimal = 1 + m``, ``neg_margin = 1 - m`` this is pytorch-metric-learning's
    ``CircleLoss(m, gamma)`` divided by ``gamma`` (rows; the columns are its loss with
    the roles of the two embedding sets swapped).

    ``masking="shifted"`` computes the loss as vision3d / GeoTransformer do (the values
    and gradients of their ``circle_loss(feat_dists, pos_masks, neg_masks, ...)`` on each
    sample): the weights are :math:`w^p = \mathrm{sg}(\max(d - 10^5 [\lnot P] - O_p, 0)
    s_p)`, :math:`w^n = \mathrm{sg}(\max(O_n - d - 10^5 [\lnot N], 0) s_n)` and the
    log-sum-exps run over **whole** rows and columns, so every entry of zero weight (all
    masked entries, and positives/negatives past their optimum) adds :math:`e^0 = 1`, and a
    non-positive entry farther than :math:`10^5` leaks in as a positive. Rows and columns
    count as above. Where the references give NaN (no row or column with a positive and a
    negative: the mean of nothing) this gives what ``"strict"`` gives (the other direction's
    mean, or 0); a batch is the mean of the per-sample references' losses (the references
    take one :math:`(M, N)` matrix). Plain autograd, :math:`O(MN)` memory.

    Args:
        dist: :math:`(M, N)` or :math:`(B, M, N)` distances (any float dtype).
        pos_mask: bool, same shape: positive pairs.
        neg_mask: bool, same shape: negative pairs.
        pos_scales: optional scales :math:`s_p \ge 0`, same shape (default 1). They only
            enter the stop-gradient weights and receive no gradient.
        neg_scales: optional scales :math:`s_n \ge 0`, same shape (default 1).
        pos_margin: :math:`\Delta_p`.
        neg_margin: :math:`\Delta_n`.
        pos_optimal: :math:`O_p`.
        neg_optimal: :math:`O_n`.
        log_scale: :math:`\gamma > 0`.
        reduction: ``"mean"`` (over the samples of the batch that have a valid row or
            column), ``"sum"``, or ``"none"``.
        masking: ``"strict"`` (ours) or ``"shifted"`` (the references', see above).

    Returns:
        The loss: a scalar, or :math:`(B,)` per-sample losses for ``reduction="none"``
        with batched input (a scalar for :math:`(M, N)` input).

    Raises:
        ShapeError: ``dist`` is not 2-D or 3-D, or a mask/scale has another shape.
        ValueError: a mask is not bool, ``dist`` is not floating point, a dtype/device
            mismatch, ``log_scale <= 0``, or an unknown ``reduction`` or ``masking``.

    Example:
        >>> d = torch.rand(2, 6, 5)
        >>> pos = torch.eye(6, 5, dtype=torch.bool).expand(2, 6, 5)
        >>> circle_loss(d, pos, ~pos).shape
        torch.Size([])
        >>> circle_loss(d, pos, ~pos, reduction="none").shape
        torch.Size([2])
        >>> bool(circle_loss(d, pos, ~pos, masking="shifted") > circle_loss(d, pos, ~pos))
        True
    """
    _check_choice(reduction, "reduction", _REDUCTIONS)
    _check_choice(masking, "masking", _MASKINGS)
    if not isinstance(dist, torch.Tensor) or dist.dim() not in (2, 3):
        got = tuple(dist.shape) if isinstance(dist, torch.Tensor) else type(dist).__name__
        raise ShapeError(f"dist: expected shape (M, N) or (B, M, N), got {got}")
    check_float(dist, "dist")
    if not log_scale > 0:
        raise ValueError(f"log_scale: must be > 0, got {log_scale}")
    shape = tuple(dist.shape)
    for m, name in ((pos_mask, "pos_mask"), (neg_mask, "neg_mask")):
        check_shape(m, name, shape)
        if m.dtype != torch.bool:
            raise ValueError(f"{name}: expected a bool tensor, got dtype {m.dtype}")
        if m.device != dist.device:
            raise ValueError(
                f"{name}: device {m.device} does not match dist's device {dist.device}"
            )
    for s, name in ((pos_scales, "pos_scales"), (neg_scales, "neg_scales")):
        if s is not None:
            check_shape(s, name, shape)
            check_float(s, name)
            if s.device != dist.device:
                raise ValueError(
                    f"{name}: device {s.device} does not match dist's device {dist.device}"
                )
    batched = dist.dim() == 3
    if dist.numel() == 0:
        # no rows or no columns: nothing counts (keeps the graph, with a zero gradient)
        per_sample = dist.sum((-1, -2)).to(_compute_dtype(dist)) * 0.0
        return per_sample if reduction == "none" else per_sample.sum()
    if not batched:
        dist, pos_mask, neg_mask = dist[None], pos_mask[None], neg_mask[None]
        pos_scales = None if pos_scales is None else pos_scales[None]
        neg_scales = None if neg_scales is None else neg_scales[None]
    prm = _CircleParams(
        float(pos_margin),
        float(neg_margin),
        float(pos_optimal),
        float(neg_optimal),
        float(log_scale),
    )
    if masking == "shifted":
        cdt = _compute_dtype(dist)
        x = dist.to(cdt)
        sp = None if pos_scales is None else pos_scales.detach().to(cdt)
        sn = None if neg_scales is None else neg_scales.detach().to(cdt)
        w_p, w_n = _shifted_weights(x, pos_mask, neg_mask, sp, sn, prm)
        loss, counted = _shifted_circle_per_sample(x, pos_mask, neg_mask, w_p, w_n, prm)
        return _reduce_samples(loss, counted, reduction, batched)
    loss, counted, *_ = _CircleLossFunction.apply(
        dist,
        pos_mask,
        neg_mask,
        None if pos_scales is None else pos_scales.detach(),
        None if neg_scales is None else neg_scales.detach(),
        prm,
    )
    return _reduce_samples(loss, counted, reduction, batched)


def _unit_features(x: torch.Tensor) -> torch.Tensor:
    return F.normalize(x.to(_compute_dtype(x)), dim=-1)


def _feature_distance(
    feats_a: torch.Tensor, feats_b: torch.Tensor, squared: bool, eps: float
) -> torch.Tensor:
    """``2 - 2 cos`` (squared) or ``sqrt(2 - 2 cos + eps)`` of L2-normalised features."""
    a, b = _unit_features(feats_a), _unit_features(feats_b)
    sq = (2.0 - 2.0 * (a @ b.transpose(-1, -2))).clamp_min(0.0)
    return sq if squared else torch.sqrt(sq + eps)


def _check_features(
    feats_2d: torch.Tensor, feats_3d: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, bool, dict[str, int]]:
    if not isinstance(feats_2d, torch.Tensor) or feats_2d.dim() not in (2, 3):
        got = tuple(feats_2d.shape) if isinstance(feats_2d, torch.Tensor) else type(feats_2d)
        raise ShapeError(f"feats_2d: expected shape (M, C) or (B, M, C), got {got}")
    batched = feats_2d.dim() == 3
    dims: dict[str, int] = {}
    if batched:
        check_shape(feats_2d, "feats_2d", ("B", "M", "C"), dims)
        check_shape(feats_3d, "feats_3d", ("B", "N", "C"), dims)
    else:
        check_shape(feats_2d, "feats_2d", ("M", "C"), dims)
        check_shape(feats_3d, "feats_3d", ("N", "C"), dims)
        feats_2d, feats_3d = feats_2d[None], feats_3d[None]
        dims["B"] = 1
    check_float(feats_2d, "feats_2d")
    check_like(feats_3d, "feats_3d", feats_2d, "feats_2d")
    return feats_2d, feats_3d, batched, dims


def _check_valid(
    valid: torch.Tensor | None,
    name: str,
    spec: tuple[str, ...],
    dims: dict[str, int],
    ref: torch.Tensor,
    batched: bool,
) -> torch.Tensor | None:
    if valid is None:
        return None
    check_shape(valid, name, spec if batched else spec[1:], dims)
    if valid.dtype != torch.bool:
        raise ValueError(f"{name}: expected a bool tensor, got dtype {valid.dtype}")
    if valid.device != ref.device:
        raise ValueError(f"{name}: device {valid.device} does not match the features' device")
    return valid if batched else valid[None]


def _pair_valid(
    valid_2d: torch.Tensor | None, valid_3d: torch.Tensor | None
) -> torch.Tensor | None:
    rows = None if valid_2d is None else valid_2d[:, :, None]
    cols = None if valid_3d is None else valid_3d[:, None, :]
    if rows is None or cols is None:
        return rows if cols is None else cols
    return rows & cols


def coarse_circle_loss(
    feats_2d: torch.Tensor,
    feats_3d: torch.Tensor,
    overlap_2d: torch.Tensor,
    overlap_3d: torch.Tensor,
    *,
    valid_2d: torch.Tensor | None = None,
    valid_3d: torch.Tensor | None = None,
    pos_overlap: float = 0.3,
    neg_overlap: float = 0.2,
    pos_scale: Literal["sqrt", "linear", "none"] = "sqrt",
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    pos_optimal: float = 0.1,
    neg_optimal: float = 1.4,
    log_scale: float = 40.0,
    eps: float = 1e-8,
    reduction: Reduction = "mean",
    masking: Masking = "strict",
) -> torch.Tensor:
    r"""Overlap-weighted circle loss between image patches and point patches.

    Feature distances are :math:`d = \sqrt{2 - 2\cos + \epsilon}` of the L2-normalised
    features (not squared; the :math:`\epsilon` keeps the gradient finite for identical
    features). A patch pair is **positive** where both overlaps are :math:`\ge`
    ``pos_overlap`` and **negative** where both are :math:`<` ``neg_overlap`` (the paper's
    definition; 2D3D-MATR's code tests the smaller overlap twice, so its negatives include
    pairs where only one side overlaps little). Pairs in between are ignored. The positive
    scale is ``sqrt`` (2D3D-MATR, GeoTransformer), ``linear`` or ``none`` (1) of the
    smaller overlap.

    ``masking="shifted"`` reproduces 2D3D-MATR's coarse loss: its masks (positive where
    the smaller overlap is :math:`>` ``pos_overlap``, negative where the **smaller**
    overlap is :math:`<` ``neg_overlap``) and the shifted circle loss of
    :func:`circle_loss`.

    Args:
        feats_2d: :math:`(M, C)` or :math:`(B, M, C)` image-patch features.
        feats_3d: :math:`(N, C)` or :math:`(B, N, C)` point-patch features.
        overlap_2d: :math:`(M, N)` or :math:`(B, M, N)` image-side overlap of each pair
            (fraction of the image patch covered by the point patch), in ``[0, 1]``.
            Build it from a sparse list of ground-truth pairs with
            ``overlap.index_put_((i, j), value)``.
        overlap_3d: same shape, point-side overlap.
        valid_2d: optional bool :math:`(M,)` or :math:`(B, M)`: real (not padded) patches.
        valid_3d: optional bool :math:`(N,)` or :math:`(B, N)`.
        pos_overlap: positive threshold (inclusive).
        neg_overlap: negative threshold (exclusive).
        pos_scale: ``"sqrt"``, ``"linear"`` or ``"none"``.
        pos_margin: :math:`\Delta_p`.
        neg_margin: :math:`\Delta_n`.
        pos_optimal: :math:`O_p`.
        neg_optimal: :math:`O_n`.
        log_scale: :math:`\gamma` (40 in the paper).
        eps: added under the square root.
        reduction: as in :func:`circle_loss`.
        masking: ``"strict"`` or ``"shifted"`` (2D3D-MATR's masks and loss, see above).

    Returns:
        The loss, as in :func:`circle_loss`.

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: non-float features or overlaps, non-bool valid masks, dtype/device
            mismatch, or an unknown ``pos_scale``/``reduction``/``masking``.

    Example:
        >>> f2, f3 = torch.randn(8, 16), torch.randn(6, 16)
        >>> o = torch.zeros(8, 6)
        >>> o[torch.arange(6), torch.arange(6)] = 0.8
        >>> coarse_circle_loss(f2, f3, o, o).shape
        torch.Size([])
    """
    _check_choice(pos_scale, "pos_scale", _POS_SCALES)
    _check_choice(masking, "masking", _MASKINGS)
    feats_2d, feats_3d, batched, dims = _check_features(feats_2d, feats_3d)
    spec = ("B", "M", "N") if batched else ("M", "N")
    for o, name in ((overlap_2d, "overlap_2d"), (overlap_3d, "overlap_3d")):
        check_shape(o, name, spec, dims)
        check_float(o, name)
        if o.device != feats_2d.device:
            raise ValueError(f"{name}: device {o.device} does not match feats_2d's device")
    v2 = _check_valid(valid_2d, "valid_2d", ("B", "M"), dims, feats_2d, batched)
    v3 = _check_valid(valid_3d, "valid_3d", ("B", "N"), dims, feats_2d, batched)
    o2 = overlap_2d if batched else overlap_2d[None]
    o3 = overlap_3d if batched else overlap_3d[None]
    with torch.no_grad():
        lo, hi = torch.minimum(o2, o3), torch.maximum(o2, o3)
        if masking == "shifted":  # 2D3D-MATR: both masks from the smaller overlap
            pos, neg = lo > pos_overlap, lo < neg_overlap
        else:
            pos, neg = lo >= pos_overlap, hi < neg_overlap
        pair_valid = _pair_valid(v2, v3)
        if pair_valid is not None:
            pos, neg = pos & pair_valid, neg & pair_valid
        scales = None
        if pos_scale != "none":
            lo_pos = torch.where(pos, lo, torch.zeros_like(lo)).to(_compute_dtype(feats_2d))
            scales = lo_pos.clamp_min(0).sqrt() if pos_scale == "sqrt" else lo_pos
    dist = _feature_distance(feats_2d, feats_3d, squared=False, eps=eps)
    loss = circle_loss(
        dist,
        pos,
        neg,
        pos_scales=scales,
        pos_margin=pos_margin,
        neg_margin=neg_margin,
        pos_optimal=pos_optimal,
        neg_optimal=neg_optimal,
        log_scale=log_scale,
        reduction=reduction,
        masking=masking,
    )
    return loss if batched or reduction != "none" else loss.reshape(())


def fine_circle_loss(
    feats_2d: torch.Tensor,
    feats_3d: torch.Tensor,
    pixels: torch.Tensor,
    pixel_depth: torch.Tensor,
    points_3d: torch.Tensor,
    K: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    *,
    valid_2d: torch.Tensor | None = None,
    valid_3d: torch.Tensor | None = None,
    pos_radius_3d: float = 0.0375,
    pos_radius_2d: float = 8.0,
    neg_radius_3d: float = 0.1,
    neg_radius_2d: float = 12.0,
    squared: bool = True,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    pos_optimal: float = 0.1,
    neg_optimal: float = 1.4,
    log_scale: float = 24.0,
    eps: float = 1e-8,
    reduction: Reduction = "mean",
    masking: Masking = "strict",
) -> torch.Tensor:
    r"""Circle loss on pixel-point pairs, with masks from the ground-truth pose.

    For pixel :math:`i` and point :math:`j` of one sample: :math:`d_3` is the distance
    between the pixel back-projected with its depth and the point in the camera frame
    (``R_gt x + t_gt``), :math:`d_2` the distance between the pixel and the point's
    projection. **Positive**: :math:`d_3 <` ``pos_radius_3d`` (3.75 cm) and
    :math:`d_2 <` ``pos_radius_2d`` (8 px). **Negative**: :math:`d_3 >`
    ``neg_radius_3d`` (10 cm) or :math:`d_2 >` ``neg_radius_2d`` (12 px). A pixel without
    valid depth (:math:`\le 0` or not finite) has no :math:`d_3`: it is never positive and
    negative only by :math:`d_2`; a point with :math:`z \le 0` has no projection: never
    positive, negative only by :math:`d_3`.

    The feature distance is, by default, **squared**: :math:`2 - 2\cos` of the
    L2-normalised features (as 2D3D-MATR and the Diff2I2P release compute it, although the
    default margins were chosen for unsquared distances); ``squared=False`` uses
    :math:`\sqrt{2 - 2\cos + \epsilon}`. The masks carry no gradient.

    ``masking="shifted"`` applies the shifted circle loss of :func:`circle_loss` to the
    same masks, as 2D3D-MATR's fine loss does (its pixels all have depth, being
    ground-truth correspondences, so its masks are these).

    Args:
        feats_2d: :math:`(B, M, C)` pixel features (``B`` samples, e.g. patch pairs).
        feats_3d: :math:`(B, N, C)` point features.
        pixels: :math:`(B, M, 2)` pixel coordinates ``(u, v)``.
        pixel_depth: :math:`(B, M)` depth of each pixel (metres; :math:`\le 0` = none).
        points_3d: :math:`(B, N, 3)` points (world/cloud frame).
        K: :math:`(3, 3)` or :math:`(B, 3, 3)` intrinsics.
        R_gt: :math:`(B, 3, 3)` ground-truth camera-from-world rotations.
        t_gt: :math:`(B, 3)` ground-truth translations.
        valid_2d: optional bool :math:`(B, M)`: real (not padded) pixels.
        valid_3d: optional bool :math:`(B, N)`: real points.
        pos_radius_3d: metres.
        pos_radius_2d: pixels.
        neg_radius_3d: metres.
        neg_radius_2d: pixels.
        squared: squared feature distance (see above).
        pos_margin: :math:`\Delta_p`.
        neg_margin: :math:`\Delta_n`.
        pos_optimal: :math:`O_p`.
        neg_optimal: :math:`O_n`.
        log_scale: :math:`\gamma` (24 in the paper).
        eps: added under the square root when ``squared=False``.
        reduction: as in :func:`circle_loss`.
        masking: ``"strict"`` or ``"shifted"``.

    Returns:
        The loss, as in :func:`circle_loss` (:math:`(B,)` for ``reduction="none"``).

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: non-float inputs, non-bool valid masks, dtype/device mismatch, or an
            unknown ``reduction`` or ``masking``.

    Example:
        >>> B, M, N = 2, 5, 7
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> R, t = torch.eye(3).expand(B, 3, 3), torch.zeros(B, 3)
        >>> loss = fine_circle_loss(torch.randn(B, M, 8), torch.randn(B, N, 8),
        ...     torch.rand(B, M, 2) * 100, torch.ones(B, M), torch.randn(B, N, 3) + 3, K, R, t)
        >>> loss.shape
        torch.Size([])
    """
    _check_choice(masking, "masking", _MASKINGS)
    dims: dict[str, int] = {}
    check_shape(feats_2d, "feats_2d", ("B", "M", "C"), dims)
    check_shape(feats_3d, "feats_3d", ("B", "N", "C"), dims)
    check_float(feats_2d, "feats_2d")
    check_like(feats_3d, "feats_3d", feats_2d, "feats_2d")
    check_shape(pixels, "pixels", ("B", "M", 2), dims)
    check_shape(pixel_depth, "pixel_depth", ("B", "M"), dims)
    check_shape(points_3d, "points_3d", ("B", "N", 3), dims)
    check_float(points_3d, "points_3d")
    check_like(pixels, "pixels", points_3d, "points_3d")
    check_like(pixel_depth, "pixel_depth", points_3d, "points_3d")
    _check_pose_gt(R_gt, t_gt, dims, points_3d)
    check_intrinsics(K, dims["B"], points_3d, ref_name="points_3d")
    v2 = _check_valid(valid_2d, "valid_2d", ("B", "M"), dims, feats_2d, True)
    v3 = _check_valid(valid_3d, "valid_3d", ("B", "N"), dims, feats_2d, True)
    with torch.no_grad():
        geo = _correspondence_geometry(pixels, pixel_depth, points_3d, K, R_gt, t_gt)
        d3, d2, has_depth, in_front = geo
        pos = (d3 < pos_radius_3d) & (d2 < pos_radius_2d)
        pos &= has_depth[:, :, None] & in_front[:, None, :]
        neg = ((d3 > neg_radius_3d) & has_depth[:, :, None]) | (
            (d2 > neg_radius_2d) & in_front[:, None, :]
        )
        pair_valid = _pair_valid(v2, v3)
        if pair_valid is not None:
            pos, neg = pos & pair_valid, neg & pair_valid
        pos, neg = pos.to(feats_2d.device), neg.to(feats_2d.device)
    dist = _feature_distance(feats_2d, feats_3d, squared=squared, eps=eps)
    return circle_loss(
        dist,
        pos,
        neg,
        pos_margin=pos_margin,
        neg_margin=neg_margin,
        pos_optimal=pos_optimal,
        neg_optimal=neg_optimal,
        log_scale=log_scale,
        reduction=reduction,
        masking=masking,
    )


def _check_pose_gt(
    R_gt: torch.Tensor, t_gt: torch.Tensor, dims: dict[str, int], ref: torch.Tensor
) -> None:
    check_shape(R_gt, "R_gt", ("B", 3, 3), dims)
    check_shape(t_gt, "t_gt", ("B", 3), dims)
    check_like(R_gt, "R_gt", ref, "points_3d")
    check_like(t_gt, "t_gt", ref, "points_3d")


def _correspondence_geometry(
    pixels: torch.Tensor,
    pixel_depth: torch.Tensor,
    points_3d: torch.Tensor,
    K: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pairwise 3-D (metres) and 2-D (pixels) distances of pixels and points, and which
    pixels have depth and which points are in front of the camera."""
    has_depth = torch.isfinite(pixel_depth) & (pixel_depth > 0)
    depth = torch.where(has_depth, pixel_depth, torch.ones_like(pixel_depth))
    img_points = backproject_pixels(pixels, depth, K)
    cam_points = transform_points(points_3d, R_gt, t_gt)
    in_front = cam_points[..., 2] > 0
    safe_cam = torch.where(in_front[..., None], cam_points, torch.ones_like(cam_points))
    uv, _ = project_points(safe_cam, K)
    exact = "donot_use_mm_for_euclid_dist"  # the matmul form loses digits at 3.75 cm
    d3 = torch.cdist(img_points, safe_cam, compute_mode=exact)
    d2 = torch.cdist(pixels, uv, compute_mode=exact)
    return d3, d2, has_depth, in_front


def offset_loss(
    points_3d: torch.Tensor,
    offsets: torch.Tensor,
    pixels: torch.Tensor,
    pixel_depth: torch.Tensor,
    K: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    *,
    mu: float = 0.5,
    valid: torch.Tensor | None = None,
    reduction: Reduction = "mean",
) -> torch.Tensor:
    r"""Offset loss for Deformable Correspondence Tuning.

    For each correspondence (point :math:`x`, offset :math:`\delta`, pixel
    :math:`(u, v)` with depth :math:`z`):

    .. math::

        \ell = \big\| R_{gt} (x + \delta) + t_{gt} - z K^{-1} (u, v, 1)^\top \big\|
        + \mu \|\delta\|,

    the distance (metres) of the moved point from the pixel's back-projection in the
    camera frame, plus a penalty on the offset length. The default ``mu = 0.5`` is the
    ratio of the Diff2I2P release's weights (0.2 on the offset norm, 0.4 on the residual).
    Correspondences whose pixel has no valid depth (:math:`\le 0` or not finite) or that
    ``valid`` marks False are excluded (they contribute 0 and get a zero gradient). The
    gradient of a norm at exactly zero is 0 (its subgradient).

    Args:
        points_3d: :math:`(B, M, 3)` matched points (world/cloud frame).
        offsets: :math:`(B, M, 3)` predicted offsets :math:`\delta`.
        pixels: :math:`(B, M, 2)` matched pixels ``(u, v)``.
        pixel_depth: :math:`(B, M)` ground-truth depth at the pixels.
        K: :math:`(3, 3)` or :math:`(B, 3, 3)` intrinsics.
        R_gt: :math:`(B, 3, 3)` ground-truth camera-from-world rotations.
        t_gt: :math:`(B, 3)` ground-truth translations.
        mu: weight of :math:`\|\delta\|`.
        valid: optional bool :math:`(B, M)`: real (not padded) correspondences.
        reduction: ``"mean"`` (over the counted correspondences of the whole batch; 0 when
            there are none), ``"sum"`` or ``"none"`` (:math:`(B, M)`, 0 where not counted).

    Returns:
        A scalar, or :math:`(B, M)` for ``reduction="none"``.

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: non-float inputs, dtype/device mismatch, non-bool ``valid``, or an
            unknown ``reduction``.

    Example:
        >>> B, M = 2, 10
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> R, t = torch.eye(3).expand(B, 3, 3), torch.zeros(B, 3)
        >>> loss = offset_loss(torch.randn(B, M, 3), torch.zeros(B, M, 3),
        ...     torch.rand(B, M, 2) * 100, torch.ones(B, M) * 3, K, R, t)
        >>> loss.shape
        torch.Size([])
    """
    _check_choice(reduction, "reduction", _REDUCTIONS)
    dims: dict[str, int] = {}
    check_shape(points_3d, "points_3d", ("B", "M", 3), dims)
    check_float(points_3d, "points_3d")
    check_shape(offsets, "offsets", ("B", "M", 3), dims)
    check_shape(pixels, "pixels", ("B", "M", 2), dims)
    check_shape(pixel_depth, "pixel_depth", ("B", "M"), dims)
    for x, n in ((offsets, "offsets"), (pixels, "pixels"), (pixel_depth, "pixel_depth")):
        check_like(x, n, points_3d, "points_3d")
    _check_pose_gt(R_gt, t_gt, dims, points_3d)
    check_intrinsics(K, dims["B"], points_3d, ref_name="points_3d")
    usable = torch.isfinite(pixel_depth) & (pixel_depth > 0)
    if valid is not None:
        check_shape(valid, "valid", ("B", "M"), dims)
        if valid.dtype != torch.bool:
            raise ValueError(f"valid: expected a bool tensor, got dtype {valid.dtype}")
        usable = usable & valid.to(usable.device)
    # sanitise the excluded entries first: a NaN there would poison the gradient
    depth = torch.where(usable, pixel_depth, torch.ones_like(pixel_depth))
    target = backproject_pixels(pixels, depth, K)
    moved = transform_points(points_3d + offsets, R_gt, t_gt)
    residual = torch.where(usable[..., None], moved - target, torch.zeros_like(target))
    safe_offsets = torch.where(usable[..., None], offsets, torch.zeros_like(offsets))
    per_corr = torch.linalg.vector_norm(residual, dim=-1) + mu * torch.linalg.vector_norm(
        safe_offsets, dim=-1
    )
    if reduction == "none":
        return per_corr
    if reduction == "sum":
        return per_corr.sum()
    return per_corr.sum() / usable.sum().clamp_min(1).to(per_corr.dtype)


class CircleLoss(nn.Module):
    """Module form of :func:`circle_loss`, holding its options.

    Args:
        pos_margin: see :func:`circle_loss`.
        neg_margin: see :func:`circle_loss`.
        pos_optimal: see :func:`circle_loss`.
        neg_optimal: see :func:`circle_loss`.
        log_scale: see :func:`circle_loss`.
        reduction: see :func:`circle_loss`.
        masking: see :func:`circle_loss`.

    Example:
        >>> loss_fn = CircleLoss(log_scale=24.0)
        >>> pos = torch.eye(4, dtype=torch.bool)
        >>> loss_fn(torch.rand(4, 4), pos, ~pos).shape
        torch.Size([])
    """

    def __init__(
        self,
        pos_margin: float = 0.1,
        neg_margin: float = 1.4,
        pos_optimal: float = 0.1,
        neg_optimal: float = 1.4,
        log_scale: float = 24.0,
        reduction: Reduction = "mean",
        masking: Masking = "strict",
    ) -> None:
        super().__init__()
        _check_choice(reduction, "reduction", _REDUCTIONS)
        _check_choice(masking, "masking", _MASKINGS)
        self.pos_margin, self.neg_margin = pos_margin, neg_margin
        self.pos_optimal, self.neg_optimal = pos_optimal, neg_optimal
        self.log_scale, self.reduction, self.masking = log_scale, reduction, masking

    def forward(
        self,
        dist: torch.Tensor,
        pos_mask: torch.Tensor,
        neg_mask: torch.Tensor,
        pos_scales: torch.Tensor | None = None,
        neg_scales: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """See :func:`circle_loss`."""
        return circle_loss(
            dist,
            pos_mask,
            neg_mask,
            pos_scales=pos_scales,
            neg_scales=neg_scales,
            pos_margin=self.pos_margin,
            neg_margin=self.neg_margin,
            pos_optimal=self.pos_optimal,
            neg_optimal=self.neg_optimal,
            log_scale=self.log_scale,
            reduction=self.reduction,
            masking=self.masking,
        )


class CoarseCircleLoss(nn.Module):
    """Module form of :func:`coarse_circle_loss`, holding its options.

    Args:
        pos_overlap: see :func:`coarse_circle_loss`.
        neg_overlap: see :func:`coarse_circle_loss`.
        pos_scale: see :func:`coarse_circle_loss`.
        log_scale: see :func:`coarse_circle_loss`.
        reduction: see :func:`coarse_circle_loss`.
        masking: see :func:`coarse_circle_loss`.

    Example:
        >>> o = torch.eye(5, 4) * 0.9
        >>> CoarseCircleLoss()(torch.randn(5, 8), torch.randn(4, 8), o, o).shape
        torch.Size([])
    """

    def __init__(
        self,
        pos_overlap: float = 0.3,
        neg_overlap: float = 0.2,
        pos_scale: Literal["sqrt", "linear", "none"] = "sqrt",
        log_scale: float = 40.0,
        reduction: Reduction = "mean",
        masking: Masking = "strict",
    ) -> None:
        super().__init__()
        _check_choice(pos_scale, "pos_scale", _POS_SCALES)
        _check_choice(reduction, "reduction", _REDUCTIONS)
        _check_choice(masking, "masking", _MASKINGS)
        self.pos_overlap, self.neg_overlap = pos_overlap, neg_overlap
        self.pos_scale, self.log_scale, self.reduction = pos_scale, log_scale, reduction
        self.masking = masking

    def forward(
        self,
        feats_2d: torch.Tensor,
        feats_3d: torch.Tensor,
        overlap_2d: torch.Tensor,
        overlap_3d: torch.Tensor,
        valid_2d: torch.Tensor | None = None,
        valid_3d: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """See :func:`coarse_circle_loss`."""
        return coarse_circle_loss(
            feats_2d,
            feats_3d,
            overlap_2d,
            overlap_3d,
            valid_2d=valid_2d,
            valid_3d=valid_3d,
            pos_overlap=self.pos_overlap,
            neg_overlap=self.neg_overlap,
            pos_scale=self.pos_scale,
            log_scale=self.log_scale,
            reduction=self.reduction,
            masking=self.masking,
        )


class FineCircleLoss(nn.Module):
    """Module form of :func:`fine_circle_loss`, holding its options.

    Args:
        pos_radius_3d: see :func:`fine_circle_loss`.
        pos_radius_2d: see :func:`fine_circle_loss`.
        neg_radius_3d: see :func:`fine_circle_loss`.
        neg_radius_2d: see :func:`fine_circle_loss`.
        squared: see :func:`fine_circle_loss`.
        log_scale: see :func:`fine_circle_loss`.
        reduction: see :func:`fine_circle_loss`.
        masking: see :func:`fine_circle_loss`.

    Example:
        >>> loss_fn = FineCircleLoss(squared=False)
        >>> loss_fn.squared
        False
    """

    def __init__(
        self,
        pos_radius_3d: float = 0.0375,
        pos_radius_2d: float = 8.0,
        neg_radius_3d: float = 0.1,
        neg_radius_2d: float = 12.0,
        squared: bool = True,
        log_scale: float = 24.0,
        reduction: Reduction = "mean",
        masking: Masking = "strict",
    ) -> None:
        super().__init__()
        _check_choice(reduction, "reduction", _REDUCTIONS)
        _check_choice(masking, "masking", _MASKINGS)
        self.pos_radius_3d, self.pos_radius_2d = pos_radius_3d, pos_radius_2d
        self.neg_radius_3d, self.neg_radius_2d = neg_radius_3d, neg_radius_2d
        self.squared, self.log_scale, self.reduction = squared, log_scale, reduction
        self.masking = masking

    def forward(
        self,
        feats_2d: torch.Tensor,
        feats_3d: torch.Tensor,
        pixels: torch.Tensor,
        pixel_depth: torch.Tensor,
        points_3d: torch.Tensor,
        K: torch.Tensor,
        R_gt: torch.Tensor,
        t_gt: torch.Tensor,
        valid_2d: torch.Tensor | None = None,
        valid_3d: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """See :func:`fine_circle_loss`."""
        return fine_circle_loss(
            feats_2d,
            feats_3d,
            pixels,
            pixel_depth,
            points_3d,
            K,
            R_gt,
            t_gt,
            valid_2d=valid_2d,
            valid_3d=valid_3d,
            pos_radius_3d=self.pos_radius_3d,
            pos_radius_2d=self.pos_radius_2d,
            neg_radius_3d=self.neg_radius_3d,
            neg_radius_2d=self.neg_radius_2d,
            squared=self.squared,
            log_scale=self.log_scale,
            reduction=self.reduction,
            masking=self.masking,
        )


class OffsetLoss(nn.Module):
    """Module form of :func:`offset_loss`, holding ``mu`` and ``reduction``.

    Args:
        mu: see :func:`offset_loss`.
        reduction: see :func:`offset_loss`.

    Example:
        >>> OffsetLoss(mu=0.2).mu
        0.2
    """

    def __init__(self, mu: float = 0.5, reduction: Reduction = "mean") -> None:
        super().__init__()
        _check_choice(reduction, "reduction", _REDUCTIONS)
        self.mu, self.reduction = mu, reduction

    def forward(
        self,
        points_3d: torch.Tensor,
        offsets: torch.Tensor,
        pixels: torch.Tensor,
        pixel_depth: torch.Tensor,
        K: torch.Tensor,
        R_gt: torch.Tensor,
        t_gt: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """See :func:`offset_loss`."""
        return offset_loss(
            points_3d,
            offsets,
            pixels,
            pixel_depth,
            K,
            R_gt,
            t_gt,
            mu=self.mu,
            valid=valid,
            reduction=self.reduction,
        )
