"""The per-pair metric functions: IR, FMR, PIR, RMSE, RR, RRE and RTE.

Batched: IR, PIR, RMSE, RRE and RTE give one value per pair, FMR and RR the fraction of the
pairs past their threshold. The definitions, ours and the published ones that the keyword
options select, are in :mod:`diffreg_ops.metrics`.
"""

from __future__ import annotations

from typing import Literal

import torch

from .._checks import (
    ShapeError,
    check_bool_mask,
    check_choice,
    check_float,
    check_intrinsics,
    check_like,
    check_pose,
    check_shape,
)
from ..camera import backproject_pixels, rotation_angle_between, transform_points

__all__ = [
    "feature_matching_recall",
    "inlier_ratio",
    "patch_inlier_ratio",
    "registration_recall",
    "registration_rmse",
    "relative_rotation_error",
    "relative_translation_error",
]


InvalidDepth = Literal["exclude", "outlier"]
RotationErrorMethod = Literal["angle", "clipped_trace"]
RmseKind = Literal["rms", "mean_distance"]


def _fraction(hits: torch.Tensor, counted: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    n = counted.sum(-1)
    return (hits & counted).sum(-1).to(dtype) / n.clamp_min(1).to(dtype)


def inlier_ratio(
    points_3d: torch.Tensor,
    pixels: torch.Tensor,
    pixel_depth: torch.Tensor,
    K: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    *,
    threshold: float = 0.05,
    valid: torch.Tensor | None = None,
    invalid_depth: InvalidDepth = "exclude",
    depth_limit: float | None = None,
) -> torch.Tensor:
    r"""Inlier ratio of 2-D/3-D correspondences under the ground-truth pose.

    A correspondence is an inlier when the point, moved to the camera frame by
    ``(R_gt, t_gt)``, is closer than ``threshold`` to its pixel back-projected with the
    pixel's depth. A pixel's depth is invalid where it is :math:`\le 0`, not finite, or
    beyond ``depth_limit``. With ``invalid_depth="exclude"`` (ours) such correspondences
    leave both counts: the ratio is over the correspondences that can be checked. With
    ``"outlier"`` (2D3D-MATR's ``eval.py``) they stay in the denominator and their pixel is
    back-projected with depth 0, to the camera centre, as ``vision3d``'s ``back_project``
    does: an outlier unless the point lies within ``threshold`` of the camera centre
    (a non-finite depth is always an outlier). Entries that ``valid`` marks False never
    count. A pair with no counted correspondence has IR 0.

    Args:
        points_3d: :math:`(B, M, 3)` matched points (world/cloud frame).
        pixels: :math:`(B, M, 2)` matched pixels ``(u, v)``.
        pixel_depth: :math:`(B, M)` depth at the pixels (metres).
        K: :math:`(3, 3)` or :math:`(B, 3, 3)` intrinsics.
        R_gt: :math:`(B, 3, 3)` ground-truth camera-from-world rotations.
        t_gt: :math:`(B, 3)` ground-truth translations.
        threshold: inlier distance in metres (5 cm).
        valid: optional bool :math:`(B, M)`: real (not padded) correspondences.
        invalid_depth: ``"exclude"`` or ``"outlier"`` (see above).
        depth_limit: depths strictly beyond it (metres) are invalid (``None``: no limit;
            2D3D-MATR uses 6 m).

    Returns:
        :math:`(B,)` inlier ratios in ``[0, 1]``.

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: non-float inputs, dtype/device mismatch, non-bool ``valid``, an unknown
            ``invalid_depth`` or a ``depth_limit`` that is not > 0.

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> R, t = torch.eye(3)[None], torch.zeros(1, 3)
        >>> p = torch.tensor([[[0.0, 0.0, 2.0], [0.5, 0.0, 2.0], [0.0, 0.0, 7.0]]])
        >>> uv = torch.tensor([[[320.0, 240.0], [320.0, 240.0], [320.0, 240.0]]])
        >>> z = torch.tensor([[2.0, 2.0, 7.0]])
        >>> inlier_ratio(p, uv, z, K, R, t)
        tensor([0.6667])
        >>> inlier_ratio(p, uv, z, K, R, t, depth_limit=6.0)
        tensor([0.5000])
        >>> inlier_ratio(p, uv, z, K, R, t, invalid_depth="outlier", depth_limit=6.0)
        tensor([0.3333])
    """
    check_choice(invalid_depth, "invalid_depth", InvalidDepth)
    if depth_limit is not None and not depth_limit > 0:
        raise ValueError(f"depth_limit: must be > 0 or None, got {depth_limit}")
    dims: dict[str, int] = {}
    check_shape(points_3d, "points_3d", ("B", "M", 3), dims)
    check_float(points_3d, "points_3d")
    check_shape(pixels, "pixels", ("B", "M", 2), dims)
    check_shape(pixel_depth, "pixel_depth", ("B", "M"), dims)
    check_like(pixels, "pixels", points_3d, "points_3d")
    check_like(pixel_depth, "pixel_depth", points_3d, "points_3d")
    check_pose(R_gt, t_gt, ("R_gt", "t_gt"), dims, points_3d, "points_3d")
    check_intrinsics(K, dims["B"], points_3d, ref_name="points_3d")
    finite = torch.isfinite(pixel_depth)
    has_depth = finite & (pixel_depth > 0)
    if depth_limit is not None:
        has_depth = has_depth & (pixel_depth <= depth_limit)
    counted = has_depth if invalid_depth == "exclude" else torch.ones_like(has_depth)
    if valid is not None:
        check_bool_mask(valid, "valid", ("B", "M"), dims)
        counted = counted & valid
    # "outlier": depth 0 puts the pixel at the camera centre, as the reference does
    fill = 1.0 if invalid_depth == "exclude" else 0.0
    depth = torch.where(has_depth, pixel_depth, torch.full_like(pixel_depth, fill))
    target = backproject_pixels(pixels, depth, K)
    residual = torch.linalg.vector_norm(transform_points(points_3d, R_gt, t_gt) - target, dim=-1)
    return _fraction((residual < threshold) & finite, counted, points_3d.dtype)


def feature_matching_recall(inlier_ratios: torch.Tensor, *, threshold: float = 0.1) -> torch.Tensor:
    """Fraction of pairs whose inlier ratio is at least ``threshold`` (10 %).

    Args:
        inlier_ratios: :math:`(P,)` (any shape) per-pair inlier ratios.
        threshold: the inlier-ratio threshold.

    Returns:
        A scalar in ``[0, 1]``.

    Raises:
        ValueError: an empty or non-float ``inlier_ratios``.

    Example:
        >>> feature_matching_recall(torch.tensor([0.05, 0.1, 0.5, 0.0]))
        tensor(0.5000)
    """
    _check_nonempty(inlier_ratios, "inlier_ratios")
    return (inlier_ratios >= threshold).to(inlier_ratios.dtype).mean()


def _check_nonempty(x: torch.Tensor, name: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    check_float(x, name)
    if x.numel() == 0:
        raise ValueError(f"{name}: needs at least one pair, got an empty tensor")


def patch_inlier_ratio(
    overlaps: torch.Tensor,
    *,
    threshold: float = 0.3,
    valid: torch.Tensor | None = None,
    pair_indices: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Fraction of predicted patch pairs whose ground-truth overlap exceeds ``threshold``.

    Ours: ``overlaps`` is the smaller of the two sides' overlaps of each prediction and a
    prediction counts as often as it is made. 2D3D-MATR's ``eval.py`` counts the
    **unique** predicted pairs that are ground-truth pairs, i.e. whose overlap is
    :math:`> 0` on both sides: ``threshold=0.0`` with ``pair_indices`` given.

    Args:
        overlaps: :math:`(B, P)` ground-truth overlap of each predicted patch pair (gather
            it from a dense :math:`(M, N)` overlap matrix at the predicted indices).
        threshold: 0.3 (strictly greater counts).
        valid: optional bool :math:`(B, P)`: real (not padded) predictions. A pair with
            no counted prediction has PIR 0.
        pair_indices: optional ``(rows, cols)``, two integer :math:`(B, P)` tensors: the
            image-patch and point-patch index of each prediction. When given, a patch pair
            predicted more than once counts once.

    Returns:
        :math:`(B,)` ratios in ``[0, 1]``.

    Raises:
        ShapeError: ``overlaps`` is not 2-D, or ``valid``/``pair_indices`` have another
            shape.
        ValueError: non-float ``overlaps``, non-bool ``valid``, non-integer or negative
            ``pair_indices``, or a device mismatch.

    Example:
        >>> patch_inlier_ratio(torch.tensor([[0.9, 0.31, 0.3, 0.0]]))
        tensor([0.5000])
        >>> rows, cols = torch.tensor([[0, 0, 1, 2]]), torch.tensor([[5, 5, 6, 7]])
        >>> patch_inlier_ratio(torch.tensor([[0.2, 0.2, 0.6, 0.0]]), threshold=0.0,
        ...                    pair_indices=(rows, cols))  # unique pairs (0,5) (1,6) (2,7)
        tensor([0.6667])
    """
    dims: dict[str, int] = {}
    check_shape(overlaps, "overlaps", ("B", "P"), dims)
    check_float(overlaps, "overlaps")
    counted = torch.ones_like(overlaps, dtype=torch.bool)
    if valid is not None:
        check_bool_mask(valid, "valid", ("B", "P"), dims)
        counted = valid
    if pair_indices is not None:
        counted = _first_occurrence(pair_indices, counted, dims)
    return _fraction(overlaps > threshold, counted, overlaps.dtype)


def _first_occurrence(
    pair_indices: tuple[torch.Tensor, torch.Tensor], counted: torch.Tensor, dims: dict[str, int]
) -> torch.Tensor:
    """``counted``, restricted to the first counted prediction of each ``(row, col)`` pair."""
    if not isinstance(pair_indices, tuple | list) or len(pair_indices) != 2:
        raise ValueError("pair_indices: expected a (rows, cols) pair of tensors")
    rows, cols = pair_indices
    for x, name in ((rows, "pair_indices[0]"), (cols, "pair_indices[1]")):
        check_shape(x, name, ("B", "P"), dims)
        if x.dtype.is_floating_point or x.dtype.is_complex or x.dtype == torch.bool:
            raise ValueError(f"{name}: expected an integer tensor, got dtype {x.dtype}")
        if x.device != counted.device:
            raise ValueError(f"{name}: device {x.device} does not match overlaps' device")
        if x.numel() and int(x.min()) < 0:
            raise ValueError(f"{name}: expected indices >= 0, got {int(x.min())}")
    if dims["P"] == 0:
        return counted
    key = rows.long() * (int(cols.max()) + 1) + cols.long()
    # entries that do not count get keys of their own, above every real one
    own = torch.arange(dims["P"], device=key.device) + int(key.max()) + 1
    key = torch.where(counted, key, own)
    # sort each row's keys (stable: the first prediction of a pair stays first) and keep
    # the entries whose key differs from the one before
    sorted_key, order = torch.sort(key, dim=-1, stable=True)
    first_sorted = torch.ones_like(sorted_key, dtype=torch.bool)
    first_sorted[:, 1:] = sorted_key[:, 1:] != sorted_key[:, :-1]
    first = torch.zeros_like(first_sorted).scatter_(-1, order, first_sorted)
    return first & counted


def registration_rmse(
    points: torch.Tensor,
    R_est: torch.Tensor,
    t_est: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    *,
    valid: torch.Tensor | None = None,
    kind: RmseKind = "rms",
) -> torch.Tensor:
    r"""RMSE between the cloud moved by the estimated and by the ground-truth pose.

    :math:`\sqrt{\tfrac{1}{N} \sum_i \|T_{gt} p_i - T_{est} p_i\|^2}` over the whole input
    cloud (or the points ``valid`` marks True), as ``vision3d`` and 2D3D-MATR's
    ``eval.py`` compute it. ``kind="mean_distance"`` gives
    :math:`\tfrac{1}{N} \sum_i \|T_{gt} p_i - T_{est} p_i\|` instead, which
    GeoTransformer calls RMSE (never larger than the RMS). NaN where no point counts, or
    where the estimate is not finite (a failed solve): such pairs fail
    :func:`registration_recall`.

    Args:
        points: :math:`(B, N, 3)` the input cloud (world/cloud frame).
        R_est: :math:`(B, 3, 3)` estimated camera-from-world rotations.
        t_est: :math:`(B, 3)` estimated translations.
        R_gt: :math:`(B, 3, 3)` ground-truth rotations.
        t_gt: :math:`(B, 3)` ground-truth translations.
        valid: optional bool :math:`(B, N)`: real (not padded) points.
        kind: ``"rms"`` or ``"mean_distance"``.

    Returns:
        :math:`(B,)` RMSE in metres.

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: non-float inputs, dtype/device mismatch, non-bool ``valid``, an unknown
            ``kind``.

    Example:
        >>> p = torch.randn(1, 100, 3)
        >>> R, t = torch.eye(3)[None], torch.zeros(1, 3)
        >>> registration_rmse(p, R, t + torch.tensor([[0.0, 0.0, 0.2]]), R, t)
        tensor([0.2000])
    """
    check_choice(kind, "kind", RmseKind)
    dims: dict[str, int] = {}
    check_shape(points, "points", ("B", "N", 3), dims)
    check_float(points, "points")
    check_pose(R_est, t_est, ("R_est", "t_est"), dims, points, "points")
    check_pose(R_gt, t_gt, ("R_gt", "t_gt"), dims, points, "points")
    diff = transform_points(points, R_gt, t_gt) - transform_points(points, R_est, t_est)
    per_point = diff.square().sum(-1)
    if kind == "mean_distance":
        per_point = per_point.sqrt()
    if valid is None:
        mean = per_point.mean(-1)
    else:
        check_bool_mask(valid, "valid", ("B", "N"), dims)
        total = torch.where(valid, per_point, torch.zeros_like(per_point)).sum(-1)
        mean = total / valid.sum(-1).to(per_point.dtype)  # 0/0 = NaN where no point counts
    return mean.sqrt() if kind == "rms" else mean


def registration_recall(rmse: torch.Tensor, *, threshold: float = 0.1) -> torch.Tensor:
    """Fraction of pairs registered with RMSE below ``threshold`` (10 cm).

    NaN RMSE (a failed estimate) counts as a failure.

    Args:
        rmse: :math:`(P,)` (any shape) per-pair RMSE in metres.
        threshold: metres.

    Returns:
        A scalar in ``[0, 1]``.

    Raises:
        ValueError: an empty or non-float ``rmse``.

    Example:
        >>> registration_recall(torch.tensor([0.01, 0.2, float("nan"), 0.09]))
        tensor(0.5000)
    """
    _check_nonempty(rmse, "rmse")
    return (rmse < threshold).to(rmse.dtype).mean()


def relative_rotation_error(
    R_est: torch.Tensor, R_gt: torch.Tensor, *, method: RotationErrorMethod = "angle"
) -> torch.Tensor:
    r"""Relative rotation error in degrees: the angle of :math:`R_{est}^\top R_{gt}`.

    ``method="angle"`` (ours) computes it with :func:`~diffreg_ops.rotation_angle_between`
    (``atan2`` of the skew part and the trace), accurate to round-off near 0 and 180
    degrees; for a rotation it equals the reference formula below. ``"clipped_trace"`` is
    the reference formula itself, as ``vision3d`` computes it:
    :math:`\arccos(\mathrm{clip}((\mathrm{tr}(R_{est}^\top R_{gt}) - 1) / 2, -1, 1))`.
    The two differ for estimates that are not quite orthonormal: where the trace exceeds
    3 the clipped formula reads 0 degrees, whatever the skew part says.

    Args:
        R_est: :math:`(*, 3, 3)` estimated rotations.
        R_gt: :math:`(*, 3, 3)` ground-truth rotations.
        method: ``"angle"`` or ``"clipped_trace"``.

    Returns:
        :math:`(*)` errors in degrees, in ``[0, 180]``.

    Raises:
        ShapeError: the last two dimensions are not ``(3, 3)``.
        ValueError: non-float input, dtype/device mismatch, or an unknown ``method``.

    Example:
        >>> R = diffreg_ops.axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.radians(10)]]))
        >>> round(relative_rotation_error(R, torch.eye(3)[None]).item(), 4)
        10.0
        >>> round(relative_rotation_error(R, torch.eye(3)[None], method="clipped_trace").item(), 4)
        10.0
    """
    check_choice(method, "method", RotationErrorMethod)
    angle = rotation_angle_between(R_est, R_gt)  # also checks the inputs
    if method == "angle":
        return angle
    M = R_est.transpose(-1, -2) @ R_gt
    cos = 0.5 * (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0)
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


def relative_translation_error(t_est: torch.Tensor, t_gt: torch.Tensor) -> torch.Tensor:
    """Relative translation error :math:`\\|t_{gt} - t_{est}\\|` in metres.

    Args:
        t_est: :math:`(*, 3)` estimated translations (camera-from-world).
        t_gt: :math:`(*, 3)` ground-truth translations, same shape.

    Returns:
        :math:`(*)` errors in metres.

    Raises:
        ShapeError: the last dimension is not 3 or the shapes differ.
        ValueError: non-float input or dtype/device mismatch.

    Example:
        >>> relative_translation_error(torch.tensor([[0.0, 3.0, 4.0]]), torch.zeros(1, 3))
        tensor([5.])
    """
    for x, n in ((t_est, "t_est"), (t_gt, "t_gt")):
        if not isinstance(x, torch.Tensor) or x.dim() < 1 or x.shape[-1] != 3:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ShapeError(f"{n}: expected shape (*, 3), got {got}")
    check_float(t_est, "t_est")
    if t_est.shape != t_gt.shape:
        raise ShapeError(
            f"t_gt: expected shape {tuple(t_est.shape)} (as t_est), got {tuple(t_gt.shape)}"
        )
    check_like(t_gt, "t_gt", t_est, "t_est")
    return torch.linalg.vector_norm(t_gt - t_est, dim=-1)
