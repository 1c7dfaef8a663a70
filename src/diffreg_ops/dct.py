r"""Deformable Correspondence Tuning (DCT): a learned 3-D offset per matched point.

For each 2-D/3-D match (pixel :math:`y = (u, v)` with feature :math:`F_y`, point
:math:`x` with feature :math:`F_x`) an MLP maps

.. math:: [F_x;\ F_y;\ x;\ K^{-1} (u, v, 1)^\top] \;\mapsto\; \delta x \in \mathbb{R}^3,

and the match is refined to :math:`(x + \delta x, y)` before PnP. The pixel enters as its
ray :math:`K^{-1}(u, v, 1)` (the camera-frame point at depth 1), so no depth is needed at
inference. (The Diff2I2P release feeds the pixel back-projected with the dataset's depth
map instead, which makes it depend on depth at test time.)

Option ``scale_by_extent`` multiplies each offset component by the extent (max - min) of
the matched points along that axis, as the release does (it uses the extent of the
image's back-projected points, which needs depth; we use the matched 3-D points). The last
layer is initialised to zero, so the initial offsets are exactly zero and training starts
from the unrefined matches.

:func:`neighbour_correspondence_tuning` is the equivariant head: the offset is a learnt
convex combination of the point's neighbours' relative positions, weighed by features and
distances only, so it turns with the cloud and can point the way the MLP cannot know.

:func:`offset_loss` supervises the offsets: the distance of each moved point from its
pixel's ground-truth back-projection, plus a penalty on the offset's length.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import (
    Reduction,
    check_bool_mask,
    check_choice,
    check_float,
    check_intrinsics,
    check_like,
    check_pose,
    check_shape,
)
from .camera import backproject_pixels, pixel_rays, transform_points

__all__ = [
    "DeformableCorrespondenceTuning",
    "NeighbourCorrespondenceTuning",
    "OffsetLoss",
    "deformable_correspondence_tuning",
    "neighbour_correspondence_tuning",
    "offset_loss",
]


def _extent(points: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Per-sample, per-axis extent (max - min) of the (valid) points: :math:`(B, 1, 3)`."""
    if points.shape[1] == 0:
        return points.new_zeros(points.shape[0], 1, 3)
    if valid is None:
        return points.amax(1, keepdim=True) - points.amin(1, keepdim=True)
    inf = torch.tensor(torch.inf, dtype=points.dtype, device=points.device)
    hi = torch.where(valid[..., None], points, -inf).amax(1, keepdim=True)
    lo = torch.where(valid[..., None], points, inf).amin(1, keepdim=True)
    # no valid point: extent 0 (its offsets are zeroed anyway)
    return torch.where(torch.isfinite(hi - lo), hi - lo, torch.zeros_like(hi))


def deformable_correspondence_tuning(
    feats_3d: torch.Tensor,
    feats_2d: torch.Tensor,
    points_3d: torch.Tensor,
    pixels: torch.Tensor,
    K: torch.Tensor,
    weight_1: torch.Tensor,
    bias_1: torch.Tensor,
    weight_2: torch.Tensor,
    bias_2: torch.Tensor,
    *,
    scale_by_extent: bool = False,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""Offsets of matched points from a two-layer MLP (Linear-ReLU-Linear).

    ``offsets = W2 relu(W1 [F_x; F_y; x; K^-1 (u, v, 1)] + b1) + b2``, optionally scaled
    per axis by the extent of the matched points.

    Args:
        feats_3d: :math:`(B, M, C_3)` features of the matched points.
        feats_2d: :math:`(B, M, C_2)` features of the matched pixels.
        points_3d: :math:`(B, M, 3)` matched points.
        pixels: :math:`(B, M, 2)` matched pixels ``(u, v)``.
        K: :math:`(3, 3)` or :math:`(B, 3, 3)` intrinsics.
        weight_1: :math:`(H, C_3 + C_2 + 6)` first-layer weight.
        bias_1: :math:`(H,)` first-layer bias.
        weight_2: :math:`(3, H)` last-layer weight.
        bias_2: :math:`(3,)` last-layer bias.
        scale_by_extent: multiply the offsets by the per-axis extent of ``points_3d``.
        valid: optional bool :math:`(B, M)`: real (not padded) matches. Padded matches
            get zero offsets and do not count in the extent.

    Returns:
        :math:`(B, M, 3)` offsets :math:`\delta x` (in the points' frame).

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: non-float inputs, dtype/device mismatch, non-bool ``valid``.

    Example:
        >>> B, M, H = 2, 10, 16
        >>> w1, b1 = torch.randn(H, 4 + 5 + 6), torch.zeros(H)
        >>> w2, b2 = torch.randn(3, H), torch.zeros(3)
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> out = deformable_correspondence_tuning(torch.randn(B, M, 4), torch.randn(B, M, 5),
        ...     torch.randn(B, M, 3), torch.rand(B, M, 2) * 100, K, w1, b1, w2, b2)
        >>> out.shape
        torch.Size([2, 10, 3])
    """
    dims: dict[str, int] = {}
    check_shape(feats_3d, "feats_3d", ("B", "M", "C3"), dims)
    check_shape(feats_2d, "feats_2d", ("B", "M", "C2"), dims)
    check_shape(points_3d, "points_3d", ("B", "M", 3), dims)
    check_shape(pixels, "pixels", ("B", "M", 2), dims)
    check_float(points_3d, "points_3d")
    for x, n in ((feats_3d, "feats_3d"), (feats_2d, "feats_2d"), (pixels, "pixels")):
        check_like(x, n, points_3d, "points_3d")
    dims["IN"] = dims["C3"] + dims["C2"] + 6
    check_shape(weight_1, "weight_1", ("H", "IN"), dims)
    check_shape(bias_1, "bias_1", ("H",), dims)
    check_shape(weight_2, "weight_2", (3, "H"), dims)
    check_shape(bias_2, "bias_2", (3,), dims)
    for x, n in ((weight_1, "weight_1"), (bias_1, "bias_1"), (weight_2, "weight_2")):
        check_like(x, n, points_3d, "points_3d")
    check_like(bias_2, "bias_2", points_3d, "points_3d")
    check_intrinsics(K, dims["B"], points_3d, ref_name="points_3d")
    if valid is not None:
        check_bool_mask(valid, "valid", ("B", "M"), dims)
    rays = pixel_rays(pixels, K)
    inputs = torch.cat([feats_3d, feats_2d, points_3d, rays], -1)
    offsets = F.linear(F.relu(F.linear(inputs, weight_1, bias_1)), weight_2, bias_2)
    if scale_by_extent:
        offsets = offsets * _extent(points_3d, valid)
    if valid is not None:
        offsets = torch.where(valid[..., None], offsets, torch.zeros_like(offsets))
    return offsets


class DeformableCorrespondenceTuning(nn.Module):
    """DCT module: holds the MLP and calls :func:`deformable_correspondence_tuning`.

    The last layer's weight and bias start at zero, so the initial offsets are zero.

    Args:
        feat_dim_3d: :math:`C_3`, the point-feature size.
        feat_dim_2d: :math:`C_2`, the pixel-feature size.
        hidden_dim: :math:`H`, the hidden size (128 in the paper).
        scale_by_extent: scale the offsets by the extent of the matched points (as the
            authors' release).

    Raises:
        ValueError: a negative feature size or a non-positive ``hidden_dim``.

    Example:
        >>> dct = DeformableCorrespondenceTuning(32, 16)
        >>> B, M = 2, 50
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> offsets = dct(torch.randn(B, M, 32), torch.randn(B, M, 16), torch.randn(B, M, 3),
        ...     torch.rand(B, M, 2) * 100, K)
        >>> offsets.shape, bool((offsets == 0).all())
        (torch.Size([2, 50, 3]), True)
    """

    def __init__(
        self,
        feat_dim_3d: int,
        feat_dim_2d: int,
        hidden_dim: int = 128,
        *,
        scale_by_extent: bool = False,
    ) -> None:
        super().__init__()
        for v, n in ((feat_dim_3d, "feat_dim_3d"), (feat_dim_2d, "feat_dim_2d")):
            if v < 0:
                raise ValueError(f"{n}: must be >= 0, got {v}")
        if hidden_dim <= 0:
            raise ValueError(f"hidden_dim: must be > 0, got {hidden_dim}")
        self.feat_dim_3d, self.feat_dim_2d = feat_dim_3d, feat_dim_2d
        self.scale_by_extent = scale_by_extent
        self.hidden = nn.Linear(feat_dim_3d + feat_dim_2d + 6, hidden_dim)
        self.out = nn.Linear(hidden_dim, 3)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(
        self,
        feats_3d: torch.Tensor,
        feats_2d: torch.Tensor,
        points_3d: torch.Tensor,
        pixels: torch.Tensor,
        K: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Offsets :math:`(B, M, 3)`; see :func:`deformable_correspondence_tuning`."""
        return deformable_correspondence_tuning(
            feats_3d,
            feats_2d,
            points_3d,
            pixels,
            K,
            self.hidden.weight,
            self.hidden.bias,
            self.out.weight,
            self.out.bias,
            scale_by_extent=self.scale_by_extent,
            valid=valid,
        )


def neighbour_correspondence_tuning(
    feats_2d: torch.Tensor,
    neighbour_feats: torch.Tensor,
    points_3d: torch.Tensor,
    neighbour_points: torch.Tensor,
    weight_1: torch.Tensor,
    bias_1: torch.Tensor,
    weight_2: torch.Tensor,
    *,
    radius: float = 0.1,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""Offsets of matched points as a learnt convex combination of their neighbours.

    For a match (pixel feature :math:`F_y`, point :math:`x`) and the point's :math:`k`
    cloud neighbours :math:`x_j` with features :math:`F_j` (:math:`x` itself may be one
    of them),

    .. math::

        \delta x = \sum_j a_j (x_j - x), \qquad a = \operatorname{softmax}_j\, w_2^\top
        \operatorname{relu}\big(W_1 [F_y;\ F_j;\ F_y \odot F_j;\ \|x_j - x\| / r] + b_1\big).

    The weights see only features and distances, so the offset turns with the cloud: for
    any rigid motion :math:`(R, t)` of the points, :math:`\delta x \mapsto R\, \delta x`
    (the MLP of :func:`deformable_correspondence_tuning` sees the point's coordinates,
    not the pose that relates them to the pixel, so it cannot know which way to move).
    The moved point :math:`x + \delta x` lies in the convex hull of the neighbours.

    Args:
        feats_2d: :math:`(B, M, C)` features of the matched pixels.
        neighbour_feats: :math:`(B, M, k, C)` features of each matched point's neighbours.
        points_3d: :math:`(B, M, 3)` matched points.
        neighbour_points: :math:`(B, M, k, 3)` their neighbours.
        weight_1: :math:`(H, 3 C + 1)` first-layer weight.
        bias_1: :math:`(H,)` first-layer bias.
        weight_2: :math:`(1, H)` last-layer weight (a bias would cancel in the softmax).
        radius: :math:`r`, the unit of the neighbour distances (metres).
        valid: optional bool :math:`(B, M)`: real (not padded) matches; the others get
            zero offsets.

    Returns:
        :math:`(B, M, 3)` offsets :math:`\delta x` (in the points' frame and dtype, under
        autocast too: only the MLP runs in its precision).

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: non-float inputs, dtype/device mismatch, a non-bool ``valid`` or a
            ``radius`` that is not > 0.

    Example:
        >>> B, M, k, C, H = 2, 10, 8, 4, 16
        >>> x = torch.randn(B, M, 3)
        >>> nbrs = x[:, :, None] + 0.05 * torch.randn(B, M, k, 3)
        >>> w1, b1, w2 = torch.randn(H, 3 * C + 1), torch.zeros(H), torch.randn(1, H)
        >>> out = neighbour_correspondence_tuning(torch.randn(B, M, C),
        ...     torch.randn(B, M, k, C), x, nbrs, w1, b1, w2)
        >>> out.shape
        torch.Size([2, 10, 3])
    """
    dims: dict[str, int] = {}
    check_shape(feats_2d, "feats_2d", ("B", "M", "C"), dims)
    check_shape(neighbour_feats, "neighbour_feats", ("B", "M", "k", "C"), dims)
    check_shape(points_3d, "points_3d", ("B", "M", 3), dims)
    check_shape(neighbour_points, "neighbour_points", ("B", "M", "k", 3), dims)
    check_float(points_3d, "points_3d")
    for x, n in (
        (feats_2d, "feats_2d"),
        (neighbour_feats, "neighbour_feats"),
        (neighbour_points, "neighbour_points"),
        (weight_1, "weight_1"),
        (bias_1, "bias_1"),
        (weight_2, "weight_2"),
    ):
        check_like(x, n, points_3d, "points_3d")
    dims["IN"] = 3 * dims["C"] + 1
    check_shape(weight_1, "weight_1", ("H", "IN"), dims)
    check_shape(bias_1, "bias_1", ("H",), dims)
    check_shape(weight_2, "weight_2", (1, "H"), dims)
    if not radius > 0:
        raise ValueError(f"radius: must be > 0, got {radius}")
    if valid is not None:
        check_bool_mask(valid, "valid", ("B", "M"), dims)
    rel = neighbour_points - points_3d[:, :, None]  # (B, M, k, 3)
    f2 = feats_2d[:, :, None].expand_as(neighbour_feats)
    dist = torch.linalg.vector_norm(rel, dim=-1, keepdim=True) / radius
    inputs = torch.cat([f2, neighbour_feats, f2 * neighbour_feats, dist], -1)
    logits = F.linear(F.relu(F.linear(inputs, weight_1, bias_1)), weight_2)[..., 0]
    # the weights in the points' dtype: under autocast the MLP may run in half precision,
    # the combination of the relative positions does not
    offsets = (logits.softmax(-1).to(rel.dtype)[..., None] * rel).sum(-2)
    if valid is not None:
        offsets = torch.where(valid[..., None], offsets, torch.zeros_like(offsets))
    return offsets


class NeighbourCorrespondenceTuning(nn.Module):
    """DCT with the equivariant head: :func:`neighbour_correspondence_tuning` on kNN sets.

    Holds the two layers (the last one without bias: it would cancel in the softmax) and
    calls :func:`neighbour_correspondence_tuning`. Finding the neighbours is the caller's:
    the reference model takes each matched point's ``k`` nearest cloud points, the point
    itself among them, and L2-normalised fine features.

    Args:
        feat_dim: :math:`C`, the pixel- and point-feature size (one size for both).
        hidden_dim: :math:`H`, the hidden size.
        radius: the unit of the neighbour distances (metres).

    Raises:
        ValueError: a non-positive size or ``radius``.

    Example:
        >>> nct = NeighbourCorrespondenceTuning(8)
        >>> B, M, k = 2, 10, 4
        >>> x = torch.randn(B, M, 3)
        >>> out = nct(torch.randn(B, M, 8), torch.randn(B, M, k, 8), x,
        ...     x[:, :, None] + 0.05 * torch.randn(B, M, k, 3))
        >>> out.shape
        torch.Size([2, 10, 3])
    """

    def __init__(self, feat_dim: int, hidden_dim: int = 64, *, radius: float = 0.1) -> None:
        super().__init__()
        for v, n in ((feat_dim, "feat_dim"), (hidden_dim, "hidden_dim")):
            if v <= 0:
                raise ValueError(f"{n}: must be > 0, got {v}")
        if not radius > 0:
            raise ValueError(f"radius: must be > 0, got {radius}")
        self.feat_dim, self.radius = feat_dim, radius
        self.hidden = nn.Linear(3 * feat_dim + 1, hidden_dim)
        self.out = nn.Linear(hidden_dim, 1, bias=False)

    def forward(
        self,
        feats_2d: torch.Tensor,
        neighbour_feats: torch.Tensor,
        points_3d: torch.Tensor,
        neighbour_points: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Offsets :math:`(B, M, 3)`; see :func:`neighbour_correspondence_tuning`."""
        return neighbour_correspondence_tuning(
            feats_2d,
            neighbour_feats,
            points_3d,
            neighbour_points,
            self.hidden.weight,
            self.hidden.bias,
            self.out.weight,
            radius=self.radius,
            valid=valid,
        )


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
    check_choice(reduction, "reduction", Reduction)
    dims: dict[str, int] = {}
    check_shape(points_3d, "points_3d", ("B", "M", 3), dims)
    check_float(points_3d, "points_3d")
    check_shape(offsets, "offsets", ("B", "M", 3), dims)
    check_shape(pixels, "pixels", ("B", "M", 2), dims)
    check_shape(pixel_depth, "pixel_depth", ("B", "M"), dims)
    for x, n in ((offsets, "offsets"), (pixels, "pixels"), (pixel_depth, "pixel_depth")):
        check_like(x, n, points_3d, "points_3d")
    check_pose(R_gt, t_gt, ("R_gt", "t_gt"), dims, points_3d, "points_3d")
    check_intrinsics(K, dims["B"], points_3d, ref_name="points_3d")
    if valid is not None:
        check_bool_mask(valid, "valid", ("B", "M"), dims)
    # in the inputs' dtype under autocast too: in bfloat16 the residual of a good match
    # (millimetres of metres) is round-off, its gradient 30 % off
    with torch.autocast(points_3d.device.type, enabled=False):
        return _offset_loss(
            points_3d, offsets, pixels, pixel_depth, K, R_gt, t_gt, mu, valid, reduction
        )


def _offset_loss(
    points_3d: torch.Tensor,
    offsets: torch.Tensor,
    pixels: torch.Tensor,
    pixel_depth: torch.Tensor,
    K: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    mu: float,
    valid: torch.Tensor | None,
    reduction: str,
) -> torch.Tensor:
    usable = torch.isfinite(pixel_depth) & (pixel_depth > 0)
    if valid is not None:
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
        check_choice(reduction, "reduction", Reduction)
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
