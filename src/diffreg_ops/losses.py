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
The per-sample computation is in ``_circle_kernel``; :func:`~diffreg_ops.offset_loss`, which
supervises the offsets of Deformable Correspondence Tuning, is in :mod:`diffreg_ops.dct`.

One piece (~760 lines): one loss in three forms, sharing their checks, options and modules.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import (
    Reduction,
    ShapeError,
    check_bool_mask,
    check_choice,
    check_float,
    check_intrinsics,
    check_like,
    check_pose,
    check_shape,
)
from ._circle_kernel import (
    CircleParams,
    circle_per_sample,
    compute_dtype,
    shifted_circle_per_sample,
    shifted_weights,
)
from .camera import backproject_pixels, project_points, transform_points

# (offset_loss lives with the DCT it supervises; kept importable from here, where it was)
from .dct import OffsetLoss as OffsetLoss
from .dct import offset_loss as offset_loss

__all__ = [
    "CircleLoss",
    "CoarseCircleLoss",
    "FineCircleLoss",
    "circle_loss",
    "coarse_circle_loss",
    "fine_circle_loss",
]

Masking = Literal["strict", "shifted"]
PosScale = Literal["sqrt", "linear", "none"]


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
    check_choice(reduction, "reduction", Reduction)
    check_choice(masking, "masking", Masking)
    if not isinstance(dist, torch.Tensor) or dist.dim() not in (2, 3):
        got = tuple(dist.shape) if isinstance(dist, torch.Tensor) else type(dist).__name__
        raise ShapeError(f"dist: expected shape (M, N) or (B, M, N), got {got}")
    check_float(dist, "dist")
    if not log_scale > 0:
        raise ValueError(f"log_scale: must be > 0, got {log_scale}")
    shape = tuple(dist.shape)
    for m, name in ((pos_mask, "pos_mask"), (neg_mask, "neg_mask")):
        check_bool_mask(m, name, shape)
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
        per_sample = dist.sum((-1, -2)).to(compute_dtype(dist)) * 0.0
        return per_sample if reduction == "none" else per_sample.sum()
    if not batched:
        dist, pos_mask, neg_mask = dist[None], pos_mask[None], neg_mask[None]
        pos_scales = None if pos_scales is None else pos_scales[None]
        neg_scales = None if neg_scales is None else neg_scales[None]
    prm = CircleParams(
        float(pos_margin),
        float(neg_margin),
        float(pos_optimal),
        float(neg_optimal),
        float(log_scale),
    )
    if masking == "shifted":
        cdt = compute_dtype(dist)
        x = dist.to(cdt)
        sp = None if pos_scales is None else pos_scales.detach().to(cdt)
        sn = None if neg_scales is None else neg_scales.detach().to(cdt)
        w_p, w_n = shifted_weights(x, pos_mask, neg_mask, sp, sn, prm)
        loss, counted = shifted_circle_per_sample(x, pos_mask, neg_mask, w_p, w_n, prm)
        return _reduce_samples(loss, counted, reduction, batched)
    loss, counted = circle_per_sample(dist, pos_mask, neg_mask, pos_scales, neg_scales, prm)
    return _reduce_samples(loss, counted, reduction, batched)


def _unit_features(x: torch.Tensor) -> torch.Tensor:
    return F.normalize(x.to(compute_dtype(x)), dim=-1)


def _feature_distance(
    feats_a: torch.Tensor, feats_b: torch.Tensor, squared: bool, eps: float
) -> torch.Tensor:
    """``2 - 2 cos`` (squared) or ``sqrt(2 - 2 cos + eps)`` of L2-normalised features."""
    a, b = _unit_features(feats_a), _unit_features(feats_b)
    # not in autocast's bfloat16: 3 digits of cos would move the logits by ~0.1
    with torch.autocast(a.device.type, enabled=False):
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
    check_bool_mask(valid, name, spec if batched else spec[1:], dims)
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
    pos_scale: PosScale = "sqrt",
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
    check_choice(pos_scale, "pos_scale", PosScale)
    check_choice(masking, "masking", Masking)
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
            lo_pos = torch.where(pos, lo, torch.zeros_like(lo)).to(compute_dtype(feats_2d))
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
    check_choice(masking, "masking", Masking)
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
    check_pose(R_gt, t_gt, ("R_gt", "t_gt"), dims, points_3d, "points_3d")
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


class _LossModule(nn.Module):
    """The module form of a loss function: its options are attributes (those named in
    ``_OPTIONS``, then ``reduction`` and ``masking``), passed on to it as keywords."""

    _OPTIONS: ClassVar[tuple[str, ...]]

    def __init__(self, reduction: Reduction, masking: Masking) -> None:
        super().__init__()
        check_choice(reduction, "reduction", Reduction)
        check_choice(masking, "masking", Masking)
        self.reduction, self.masking = reduction, masking

    def _options(self) -> dict[str, Any]:
        options = {name: getattr(self, name) for name in self._OPTIONS}
        return {**options, "reduction": self.reduction, "masking": self.masking}


class CircleLoss(_LossModule):
    r"""Module form of :func:`circle_loss`, holding its options.

    Args:
        pos_margin: :math:`\Delta_p`.
        neg_margin: :math:`\Delta_n`.
        pos_optimal: :math:`O_p`.
        neg_optimal: :math:`O_n`.
        log_scale: :math:`\gamma > 0` (checked when called).
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.
        masking: ``"strict"`` or ``"shifted"``.

    Raises:
        ValueError: an unknown ``reduction`` or ``masking``.

    Example:
        >>> loss_fn = CircleLoss(log_scale=24.0)
        >>> pos = torch.eye(4, dtype=torch.bool)
        >>> loss_fn(torch.rand(4, 4), pos, ~pos).shape
        torch.Size([])
    """

    _OPTIONS = ("pos_margin", "neg_margin", "pos_optimal", "neg_optimal", "log_scale")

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
        super().__init__(reduction, masking)
        self.pos_margin, self.neg_margin = pos_margin, neg_margin
        self.pos_optimal, self.neg_optimal = pos_optimal, neg_optimal
        self.log_scale = log_scale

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
            **self._options(),
        )


class CoarseCircleLoss(_LossModule):
    r"""Module form of :func:`coarse_circle_loss`, holding its options.

    The margins and optima are :func:`coarse_circle_loss`'s defaults.

    Args:
        pos_overlap: positive threshold on both overlaps (inclusive).
        neg_overlap: negative threshold (exclusive).
        pos_scale: ``"sqrt"``, ``"linear"`` or ``"none"``.
        log_scale: :math:`\gamma` (40 in the paper).
        reduction: as in :func:`circle_loss`.
        masking: ``"strict"`` or ``"shifted"`` (2D3D-MATR's masks and loss).

    Raises:
        ValueError: an unknown ``pos_scale``, ``reduction`` or ``masking``.

    Example:
        >>> o = torch.eye(5, 4) * 0.9
        >>> CoarseCircleLoss()(torch.randn(5, 8), torch.randn(4, 8), o, o).shape
        torch.Size([])
    """

    _OPTIONS = ("pos_overlap", "neg_overlap", "pos_scale", "log_scale")

    def __init__(
        self,
        pos_overlap: float = 0.3,
        neg_overlap: float = 0.2,
        pos_scale: PosScale = "sqrt",
        log_scale: float = 40.0,
        reduction: Reduction = "mean",
        masking: Masking = "strict",
    ) -> None:
        check_choice(pos_scale, "pos_scale", PosScale)
        super().__init__(reduction, masking)
        self.pos_overlap, self.neg_overlap = pos_overlap, neg_overlap
        self.pos_scale, self.log_scale = pos_scale, log_scale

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
        inputs = (feats_2d, feats_3d, overlap_2d, overlap_3d)
        return coarse_circle_loss(*inputs, valid_2d=valid_2d, valid_3d=valid_3d, **self._options())


class FineCircleLoss(_LossModule):
    r"""Module form of :func:`fine_circle_loss`, holding its options.

    The margins and optima are :func:`fine_circle_loss`'s defaults.

    Args:
        pos_radius_3d: metres (3.75 cm).
        pos_radius_2d: pixels (8 px).
        neg_radius_3d: metres (10 cm).
        neg_radius_2d: pixels (12 px).
        squared: the squared feature distance :math:`2 - 2\cos`.
        log_scale: :math:`\gamma` (24 in the paper).
        reduction: as in :func:`circle_loss`.
        masking: ``"strict"`` or ``"shifted"``.

    Raises:
        ValueError: an unknown ``reduction`` or ``masking``.

    Example:
        >>> loss_fn = FineCircleLoss(squared=False)
        >>> loss_fn.squared
        False
    """

    _OPTIONS = (
        "pos_radius_3d",
        "pos_radius_2d",
        "neg_radius_3d",
        "neg_radius_2d",
        "squared",
        "log_scale",
    )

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
        super().__init__(reduction, masking)
        self.pos_radius_3d, self.pos_radius_2d = pos_radius_3d, pos_radius_2d
        self.neg_radius_3d, self.neg_radius_2d = neg_radius_3d, neg_radius_2d
        self.squared, self.log_scale = squared, log_scale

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
        inputs = (feats_2d, feats_3d, pixels, pixel_depth, points_3d, K, R_gt, t_gt)
        return fine_circle_loss(*inputs, valid_2d=valid_2d, valid_3d=valid_3d, **self._options())
