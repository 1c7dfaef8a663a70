r"""Registration metrics of image-to-point-cloud registration, as the reference code computes them.

Per image/cloud pair:

* **IR** (:func:`inlier_ratio`): fraction of the predicted correspondences (point
  :math:`p`, pixel :math:`(u, v)` with depth :math:`z`) with
  :math:`\|R_{gt} p + t_{gt} - z K^{-1}(u, v, 1)^\top\| < 5` cm. Pixels without a valid
  depth (:math:`\le 0` or not finite) are excluded from both counts (the reference
  back-projects them to the camera centre, which counts them as outliers).
* **FMR** (:func:`feature_matching_recall`): fraction of pairs with IR :math:`\ge` 10 %.
* **PIR** (:func:`patch_inlier_ratio`): fraction of the predicted patch pairs whose
  overlap is :math:`>` 0.3.
* **RMSE** (:func:`registration_rmse`) over the whole input cloud,
  :math:`\sqrt{\mathrm{mean}\,\|T_{gt} p - T_{est} p\|^2}`, and **RR**
  (:func:`registration_recall`): fraction of pairs with RMSE :math:`<` 10 cm.
* **RRE** (:func:`relative_rotation_error`, degrees) and **RTE**
  (:func:`relative_translation_error`, metres).

:class:`RegistrationEvaluator` collects per-pair results, averages them per scene (RRE and
RTE over the registered pairs only, as the reference), then over scenes, and prints the
table in the layout of the paper's Table 1 (metrics as rows, scenes as columns, then the
mean).

The definitions above are ours. ``RegistrationEvaluator(protocol="2d3dmatr")`` and the
keyword options it lists in :class:`EvaluationProtocol` reproduce the published ones
(2D3D-MATR's ``eval.py`` on its ``vision3d`` library, whose numbers the papers' tables
report): pixels without valid depth, or deeper than the dataset's depth limit, count as
outliers in IR; PIR is the share of the *unique* predicted patch pairs that are
ground-truth pairs (overlap :math:`> 0` on both sides); RRE is the arccos of the clipped
trace; RRE/RTE of a scene where no pair registered are NaN, and so is their mean over
scenes (reported with a note, never averaged away).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from typing import Literal, NamedTuple, TextIO

import torch

from ._checks import (
    ShapeError,
    check_bool_mask,
    check_choice,
    check_float,
    check_intrinsics,
    check_like,
    check_pose,
    check_shape,
)
from .camera import backproject_pixels, rotation_angle_between, transform_points

__all__ = [
    "EvaluationProtocol",
    "RegistrationEvaluator",
    "SceneMetrics",
    "feature_matching_recall",
    "inlier_ratio",
    "patch_inlier_ratio",
    "registration_recall",
    "registration_rmse",
    "relative_rotation_error",
    "relative_translation_error",
]


def _fraction(hits: torch.Tensor, counted: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    n = counted.sum(-1)
    return (hits & counted).sum(-1).to(dtype) / n.clamp_min(1).to(dtype)


InvalidDepth = Literal["exclude", "outlier"]
RotationErrorMethod = Literal["angle", "clipped_trace"]
RmseKind = Literal["rms", "mean_distance"]
ErrorsOver = Literal["registered", "all"]
TableFormat = Literal["text", "markdown"]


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


ProtocolName = Literal["diffreg", "2d3dmatr"]


class EvaluationProtocol(NamedTuple):
    """The definitions an evaluation follows: keyword options of the metric functions and
    the evaluator's aggregation.

    Pass the fields to the per-pair functions (``inlier_ratio(..., invalid_depth=p.invalid_depth,
    depth_limit=p.depth_limit)``, ``patch_inlier_ratio(..., threshold=p.pir_threshold,
    pair_indices=... if p.pir_unique_pairs else None)``, ``relative_rotation_error(...,
    method=p.rre_method)``); :class:`RegistrationEvaluator` applies ``scenes_without_errors``.
    Build one with :meth:`named`.

    Attributes:
        name: ``"diffreg"`` (ours, the default) or ``"2d3dmatr"`` (the published one).
        invalid_depth: :func:`inlier_ratio`'s ``invalid_depth``.
        depth_limit: :func:`inlier_ratio`'s ``depth_limit`` (metres, or ``None``).
        pir_threshold: :func:`patch_inlier_ratio`'s ``threshold``.
        pir_unique_pairs: whether :func:`patch_inlier_ratio` gets ``pair_indices``.
        rre_method: :func:`relative_rotation_error`'s ``method``.
        scenes_without_errors: ``"skip"``: a scene where no pair registered is left out
            of the mean RRE/RTE over scenes; ``"nan"``: that mean is NaN, as in
            ``eval.py``.
    """

    name: str
    invalid_depth: InvalidDepth
    depth_limit: float | None
    pir_threshold: float
    pir_unique_pairs: bool
    rre_method: RotationErrorMethod
    scenes_without_errors: Literal["skip", "nan"]

    @classmethod
    def named(
        cls, name: ProtocolName = "diffreg", *, depth_limit: float | None = None
    ) -> EvaluationProtocol:
        """The protocol called ``name``.

        ``"diffreg"``: our definitions (IR over the pixels with valid depth, PIR as the
        share of predictions with overlap > 0.3, exact RRE, never-registered scenes left
        out of the mean RRE/RTE with a note). ``"2d3dmatr"``: 2D3D-MATR's ``eval.py``
        (invalid or too-far depths are IR outliers, with a 6 m depth limit unless
        ``depth_limit`` says otherwise; PIR over the unique predicted pairs that are
        ground-truth pairs, overlap > 0 on both sides; clipped-trace RRE; NaN RRE/RTE
        means).

        Args:
            name: ``"diffreg"`` or ``"2d3dmatr"``.
            depth_limit: override the protocol's depth limit (metres).

        Raises:
            ValueError: an unknown ``name`` or a ``depth_limit`` that is not > 0.

        Example:
            >>> EvaluationProtocol.named("2d3dmatr").depth_limit
            6.0
        """
        check_choice(name, "protocol", ProtocolName)
        if depth_limit is not None and not depth_limit > 0:
            raise ValueError(f"depth_limit: must be > 0 or None, got {depth_limit}")
        if name == "2d3dmatr":
            limit = 6.0 if depth_limit is None else float(depth_limit)
            return cls(name, "outlier", limit, 0.0, True, "clipped_trace", "nan")
        return cls(name, "exclude", depth_limit, 0.3, False, "angle", "skip")


class SceneMetrics(NamedTuple):
    """Aggregated metrics of one scene (or the mean over scenes).

    Fractions are in ``[0, 1]``; NaN where nothing was there to average (PIR never
    given, or RRE/RTE in a scene where no pair registered).
    """

    num_pairs: int
    patch_inlier_ratio: float
    inlier_ratio: float
    feature_matching_recall: float
    registration_recall: float
    rre: float
    rte: float


def _nanmean(values: Sequence[float]) -> float:
    kept = [v for v in values if not math.isnan(v)]
    return sum(kept) / len(kept) if kept else math.nan


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else math.nan


_Row = tuple[float, float, float, float, float]  # PIR, IR, RMSE, RRE, RTE of one pair


class RegistrationEvaluator:
    """Collects per-pair results, averages them per scene, then over scenes.

    Per scene: PIR and IR are the means over its pairs; FMR the fraction with
    IR :math:`\\ge` ``fmr_threshold``; RR the fraction with RMSE :math:`<`
    ``rmse_threshold``; RRE and RTE the means over the **registered** pairs (RMSE below
    the threshold), as the reference evaluation does (``errors_over="all"`` averages them
    over every pair with finite errors instead). Over scenes: the mean of the per-scene
    values. A scene where no pair registered has no RRE/RTE: under our protocol it is
    left out of their mean over scenes, under ``protocol="2d3dmatr"`` that mean is NaN,
    as ``eval.py`` computes it; either way :meth:`table` says so under the table. PIR is
    averaged over the scenes that were given one.

    The per-pair values are computed by the metric functions of this module; pass them
    the options of :attr:`protocol` (see :class:`EvaluationProtocol`).

    Args:
        fmr_threshold: inlier-ratio threshold of FMR (0.1).
        rmse_threshold: RMSE threshold of RR in metres (0.1).
        errors_over: ``"registered"`` or ``"all"`` (not with ``protocol="2d3dmatr"``).
        protocol: ``"diffreg"`` (ours), ``"2d3dmatr"`` (the published definitions), or an
            :class:`EvaluationProtocol`.
        depth_limit: override the protocol's IR depth limit (metres; with a protocol name).

    Raises:
        ValueError: an unknown ``errors_over`` or ``protocol``, ``errors_over="all"``
            with the 2D3D-MATR protocol, or a bad ``depth_limit``.

    Example:
        >>> ev = RegistrationEvaluator()
        >>> ev.add("chess", inlier_ratio=torch.tensor([0.5, 0.05]), rmse=torch.tensor([0.02, 0.3]),
        ...        rre=torch.tensor([1.0, 20.0]), rte=torch.tensor([0.03, 0.5]))
        >>> ev.add("fire", inlier_ratio=0.4, rmse=0.05, rre=2.0, rte=0.05)
        >>> s = ev.summary()
        >>> s.num_pairs, s.registration_recall, s.rre
        (3, 0.75, 1.5)
        >>> print(ev.table())  # doctest: +NORMALIZE_WHITESPACE
        Metric     chess  fire   Mean
        Pairs          2     1      3
        PIR (%)        -     -      -
        IR (%)      27.5  40.0   33.8
        FMR (%)     50.0 100.0   75.0
        RR (%)      50.0 100.0   75.0
        RRE (deg)   1.00  2.00   1.50
        RTE (m)    0.030 0.050  0.040
        >>> ev = RegistrationEvaluator(protocol="2d3dmatr")
        >>> ev.add("chess", inlier_ratio=0.5, rmse=0.02, rre=1.0, rte=0.03)
        >>> ev.add("fire", inlier_ratio=0.05, rmse=0.3, rre=20.0, rte=0.5)
        >>> print(ev.table())  # doctest: +NORMALIZE_WHITESPACE
        Metric     chess  fire  Mean
        Pairs          1     1     2
        PIR (%)        -     -     -
        IR (%)      50.0   5.0  27.5
        FMR (%)    100.0   0.0  50.0
        RR (%)     100.0   0.0  50.0
        RRE (deg)   1.00   nan   nan
        RTE (m)    0.030   nan   nan
        RRE/RTE: nan: no pair registered in fire; eval.py's mean over scenes is then nan too
    """

    def __init__(
        self,
        *,
        fmr_threshold: float = 0.1,
        rmse_threshold: float = 0.1,
        errors_over: ErrorsOver = "registered",
        protocol: ProtocolName | EvaluationProtocol = "diffreg",
        depth_limit: float | None = None,
    ) -> None:
        check_choice(errors_over, "errors_over", ErrorsOver)
        if isinstance(protocol, EvaluationProtocol):
            if depth_limit is not None:
                raise ValueError("depth_limit: give it to EvaluationProtocol.named, not here")
            self.protocol = protocol
        else:
            self.protocol = EvaluationProtocol.named(protocol, depth_limit=depth_limit)
        if self.protocol.scenes_without_errors == "nan" and errors_over != "registered":
            raise ValueError(
                f"errors_over: the {self.protocol.name!r} protocol averages RRE/RTE over the "
                f"registered pairs; got {errors_over!r}"
            )
        self.fmr_threshold = fmr_threshold
        self.rmse_threshold = rmse_threshold
        self.errors_over = errors_over
        self._pairs: dict[str, list[_Row]] = {}

    def reset(self) -> None:
        """Forget every pair added so far."""
        self._pairs.clear()

    def add(
        self,
        scene: str | Sequence[str],
        *,
        inlier_ratio: float | torch.Tensor | Sequence[float],
        rmse: float | torch.Tensor | Sequence[float],
        rre: float | torch.Tensor | Sequence[float],
        rte: float | torch.Tensor | Sequence[float],
        patch_inlier_ratio: float | torch.Tensor | Sequence[float] | None = None,
    ) -> None:
        """Add the results of one pair or of a batch of pairs.

        Args:
            scene: the scene name of all the pairs, or a sequence of :math:`P` names.
            inlier_ratio: :math:`(P,)` per-pair IR (a float for one pair).
            rmse: :math:`(P,)` per-pair RMSE in metres (NaN/inf = failed).
            rre: :math:`(P,)` per-pair RRE in degrees.
            rte: :math:`(P,)` per-pair RTE in metres.
            patch_inlier_ratio: optional :math:`(P,)` per-pair PIR.

        Raises:
            ValueError: the values do not all have :math:`P` entries.
        """
        columns = {
            "inlier_ratio": _as_floats(inlier_ratio),
            "rmse": _as_floats(rmse),
            "rre": _as_floats(rre),
            "rte": _as_floats(rte),
        }
        n = len(columns["inlier_ratio"])
        pir = [math.nan] * n if patch_inlier_ratio is None else _as_floats(patch_inlier_ratio)
        columns["patch_inlier_ratio"] = pir
        names = [scene] * n if isinstance(scene, str) else list(scene)
        for key, col in columns.items():
            if len(col) != len(names):
                raise ValueError(
                    f"{key}: expected {len(names)} values (one per pair), got {len(col)}"
                )
        for i, name in enumerate(names):
            row = (
                pir[i],
                columns["inlier_ratio"][i],
                columns["rmse"][i],
                columns["rre"][i],
                columns["rte"][i],
            )
            self._pairs.setdefault(str(name), []).append(row)

    def scenes(self) -> list[str]:
        """The scene names, in the order they were first added."""
        return list(self._pairs)

    def _scene(self, rows: list[_Row]) -> SceneMetrics:
        pir = _nanmean([r[0] for r in rows])
        ir = [r[1] for r in rows]
        registered = [r[2] < self.rmse_threshold for r in rows]
        if self.errors_over == "registered":
            err_rows = [r for r, ok in zip(rows, registered, strict=True) if ok]
        else:
            err_rows = [r for r in rows if math.isfinite(r[3]) and math.isfinite(r[4])]
        return SceneMetrics(
            num_pairs=len(rows),
            patch_inlier_ratio=pir,
            inlier_ratio=sum(ir) / len(ir),
            feature_matching_recall=sum(v >= self.fmr_threshold for v in ir) / len(ir),
            registration_recall=sum(registered) / len(rows),
            rre=_nanmean([r[3] for r in err_rows]),
            rte=_nanmean([r[4] for r in err_rows]),
        )

    def per_scene(self) -> dict[str, SceneMetrics]:
        """Aggregated metrics of every scene."""
        return {name: self._scene(rows) for name, rows in self._pairs.items()}

    def summary(self) -> SceneMetrics:
        """The mean of the per-scene metrics (``num_pairs`` is the total).

        RRE/RTE: under the ``"2d3dmatr"`` protocol NaN when a scene has none (no pair
        registered), as ``eval.py`` computes it; otherwise the mean over the scenes that
        have them. :meth:`scenes_without_errors` names those scenes.

        Raises:
            ValueError: no pair has been added.
        """
        scenes = list(self.per_scene().values())
        if not scenes:
            raise ValueError("RegistrationEvaluator: no pair has been added")
        errors = _mean if self.protocol.scenes_without_errors == "nan" else _nanmean
        return SceneMetrics(
            num_pairs=sum(s.num_pairs for s in scenes),
            patch_inlier_ratio=_nanmean([s.patch_inlier_ratio for s in scenes]),
            inlier_ratio=_mean([s.inlier_ratio for s in scenes]),
            feature_matching_recall=_mean([s.feature_matching_recall for s in scenes]),
            registration_recall=_mean([s.registration_recall for s in scenes]),
            rre=errors([s.rre for s in scenes]),
            rte=errors([s.rte for s in scenes]),
        )

    def scenes_without_errors(self) -> list[str]:
        """The scenes with no RRE/RTE (no registered pair, or, with ``errors_over="all"``,
        no pair with finite errors)."""
        return [n for n, m in self.per_scene().items() if math.isnan(m.rre) or math.isnan(m.rte)]

    def table(self, *, fmt: TableFormat = "text") -> str:
        """The results as a table: metrics as rows; the scenes, then the mean, as columns.

        Fractions are printed in percent with one decimal, RRE in degrees with two and
        RTE in metres with three; ``-`` where there is nothing to show (PIR never given,
        RRE/RTE of a scene without registered pairs under our protocol), ``nan`` where the
        ``"2d3dmatr"`` protocol's value is NaN. When a scene has no RRE/RTE, a line under
        the table names it and says what the mean over scenes did with it.

        Args:
            fmt: ``"text"`` (aligned columns) or ``"markdown"``.

        Raises:
            ValueError: an unknown ``fmt``, or no pair has been added.
        """
        check_choice(fmt, "fmt", TableFormat)
        columns = {**self.per_scene(), "Mean": self.summary()}
        nan_shown = self.protocol.scenes_without_errors == "nan"
        specs = [
            ("Pairs", "num_pairs", "{:d}", 1.0),
            ("PIR (%)", "patch_inlier_ratio", "{:.1f}", 100.0),
            ("IR (%)", "inlier_ratio", "{:.1f}", 100.0),
            ("FMR (%)", "feature_matching_recall", "{:.1f}", 100.0),
            ("RR (%)", "registration_recall", "{:.1f}", 100.0),
            ("RRE (deg)", "rre", "{:.2f}", 1.0),
            ("RTE (m)", "rte", "{:.3f}", 1.0),
        ]
        header = ["Metric", *columns]
        body = []
        for label, field, form, scale in specs:
            cells = [label]
            missing = "nan" if nan_shown and field in ("rre", "rte") else "-"
            for m in columns.values():
                v = getattr(m, field)
                if isinstance(v, int):
                    cells.append(form.format(v))
                else:
                    cells.append(missing if math.isnan(v) else form.format(v * scale))
            body.append(cells)
        notes = self._notes()
        if fmt == "markdown":
            lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(row) + " |" for row in body]
            return "\n".join(lines + (["", *notes] if notes else []))
        widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]

        def line(cells: list[str]) -> str:
            first = cells[0].ljust(widths[0])
            rest = [c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
            return " ".join([first, *rest])

        return "\n".join([line(r) for r in [header, *body]] + notes)

    def _notes(self) -> list[str]:
        missing = self.scenes_without_errors()
        if not missing:
            return []
        names = ", ".join(missing)
        why = "no pair registered" if self.errors_over == "registered" else "no finite errors"
        if self.protocol.scenes_without_errors == "nan":
            return [f"RRE/RTE: nan: {why} in {names}; eval.py's mean over scenes is then nan too"]
        return [f"RRE/RTE: {why} in {names}; the mean is over the other scenes"]

    def print_table(self, *, fmt: TableFormat = "text", file: TextIO | None = None) -> None:
        """Print :meth:`table` (to ``file``, default standard output)."""
        print(self.table(fmt=fmt), file=sys.stdout if file is None else file)


def _as_floats(x: float | torch.Tensor | Sequence[float]) -> list[float]:
    if isinstance(x, torch.Tensor):
        return [float(v) for v in x.detach().reshape(-1).tolist()]
    if isinstance(x, int | float):
        return [float(x)]
    return [float(v) for v in x]
