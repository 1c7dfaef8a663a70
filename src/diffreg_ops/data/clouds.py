"""Point clouds from depth maps, and which cloud points an image's depth map sees.

Nothing here is specific to the synthetic scenes: the functions take depth maps,
intrinsics and poses of any source. :func:`fuse_depth_frames` back-projects depth frames
into one cloud, downsampled by :func:`voxel_downsample` (2.5 cm voxels, as 2D3D-MATR);
:func:`image_cloud_overlap` is the fraction of a cloud that a depth map sees.

"A cloud point is visible in the image" has two definitions, side by side below:

* :func:`cloud_visibility` (the four pixels around the projection, or their depth
  bilinear in ``1 / z``; 2.5 cm) decides which pairs exist and their overlap, so it must
  count surfaces seen at a grazing angle, whose depth changes by more than 2.5 cm in a pixel.
* ``nearest_pixel_visibility`` (the nearest pixel; 5 cm; not exported) is the matching
  ground truth of :func:`~diffreg_ops.models.patch_overlaps`, which needs the one pixel each
  point falls on, and the shipped checkpoints were trained on its labels.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .._checks import check_bool_mask, check_float, check_shape
from ..camera import backproject_pixels, project_points, transform_points

__all__ = [
    "cloud_visibility",
    "fuse_depth_frames",
    "image_cloud_overlap",
    "voxel_downsample",
]


def voxel_downsample(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """Replace the points in each cubic voxel by their centroid.

    Voxels are the cells of the grid ``floor(p / voxel_size)``; the result is ordered by
    voxel index (deterministic).

    Args:
        points: :math:`(N, 3)` points.
        voxel_size: edge length of the voxels (> 0).

    Returns:
        :math:`(M, 3)` centroids, ``M <= N``, same dtype and device.

    Raises:
        ShapeError: if ``points`` is not :math:`(N, 3)`.
        ValueError: if ``points`` is not floating point or ``voxel_size <= 0``.

    Example:
        >>> voxel_downsample(torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.1, 0, 0]]), 0.025)
        tensor([[0.0050, 0.0000, 0.0000],
                [0.1000, 0.0000, 0.0000]])
    """
    check_shape(points, "points", ("N", 3))
    check_float(points, "points")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size: expected a positive size, got {voxel_size}")
    if points.shape[0] == 0:
        return points.clone()
    cells = torch.floor(points / voxel_size).to(torch.int64)
    cells = cells - cells.min(0).values
    extent = cells.max(0).values + 1
    key = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    _, inverse, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
    sums = torch.zeros(counts.shape[0], 3, dtype=points.dtype, device=points.device)
    sums.index_add_(0, inverse, points)
    return sums / counts[:, None].to(points.dtype)


def _pixel_grid(height: int, width: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v], -1).reshape(-1, 2)


def fuse_depth_frames(
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    voxel_size: float = 0.025,
) -> torch.Tensor:
    """Back-project depth frames into one world-frame cloud and voxel-downsample it.

    Args:
        depth: :math:`(F, 1, H, W)` depth maps in metres (0 = invalid).
        K: :math:`(F, 3, 3)` or :math:`(3, 3)` intrinsics.
        R: :math:`(F, 3, 3)` camera-from-world rotations of the frames.
        t: :math:`(F, 3)` camera-from-world translations.
        voxel_size: voxel edge of the downsampling, in metres (2.5 cm as 2D3D-MATR).

    Returns:
        :math:`(M, 3)` world points.

    Raises:
        ShapeError: wrong shapes.
        ValueError: non-float or mismatched dtypes/devices, ``voxel_size <= 0``.

    Example:
        >>> from diffreg_ops.data import default_intrinsics
        >>> K = default_intrinsics(4, 4)
        >>> pts = fuse_depth_frames(torch.ones(2, 1, 4, 4, dtype=torch.float64), K,
        ...                         torch.eye(3, dtype=torch.float64).expand(2, 3, 3),
        ...                         torch.zeros(2, 3, dtype=torch.float64))
        >>> pts.shape[1]
        3
    """
    dims: dict[str, int] = {}
    check_shape(depth, "depth", ("F", 1, "H", "W"), dims)
    check_float(depth, "depth")
    check_shape(R, "R", ("F", 3, 3), dims)
    check_shape(t, "t", ("F", 3), dims)
    F, _, H, W = depth.shape
    uv = _pixel_grid(H, W, depth.dtype, depth.device).expand(F, H * W, 2)
    pts = backproject_pixels(uv, depth.reshape(F, H * W), K, R, t)
    valid = depth.reshape(F, H * W) > 0
    return voxel_downsample(pts[valid], voxel_size)


def cloud_visibility(
    points: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    tolerance: float = 0.025,
) -> torch.Tensor:
    """Which cloud points the depth map sees.

    A point is visible when, under the pose, it lies in front of the camera, its nearest
    pixel centre is in the image, and its depth ``z`` agrees within ``tolerance`` with the
    depth map there: with one of the four valid pixels around its projection, or with the
    depth interpolated bilinearly in ``1 / depth`` between them (exact on planes, so that
    grazing surfaces, whose depth changes by more than ``tolerance`` within half a pixel,
    count as seen).

    Args:
        points: :math:`(B, N, 3)` cloud points (cloud frame).
        depth: :math:`(B, 1, H, W)` depth maps (metres, 0 = invalid).
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` cloud-to-camera rotations.
        t: :math:`(B, 3)` cloud-to-camera translations.
        tolerance: depth agreement in metres (default: the 2.5 cm voxel size).

    Returns:
        :math:`(B, N)` bool.

    Raises:
        ShapeError: wrong shapes or mismatched batch sizes.
        ValueError: non-float or mismatched dtypes/devices, ``tolerance < 0``.

    Example:
        >>> from diffreg_ops.data import default_intrinsics
        >>> K = default_intrinsics(4, 4)
        >>> pts = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]], dtype=torch.float64)
        >>> cloud_visibility(pts, torch.ones(1, 1, 4, 4, dtype=torch.float64), K,
        ...                  torch.eye(3, dtype=torch.float64)[None],
        ...                  torch.zeros(1, 3, dtype=torch.float64))
        tensor([[ True, False]])
    """
    dims: dict[str, int] = {}
    check_shape(points, "points", ("B", "N", 3), dims)
    check_shape(depth, "depth", ("B", 1, "H", "W"), dims)
    check_float(points, "points")
    if not tolerance >= 0:
        raise ValueError(f"tolerance: expected a non-negative distance, got {tolerance}")
    if depth.dtype != points.dtype or depth.device != points.device:
        raise ValueError(
            f"depth: dtype/device {depth.dtype}/{depth.device} does not match the points' "
            f"{points.dtype}/{points.device}"
        )
    B = points.shape[0]
    H, W = depth.shape[-2:]
    uv, z = project_points(points, K, R, t)
    uv = torch.nan_to_num(uv, nan=-2.0, posinf=-2.0, neginf=-2.0)  # points at z = 0
    nearest = torch.round(uv)
    inside = (
        (z > 0)
        & (nearest[..., 0] >= 0)
        & (nearest[..., 0] <= W - 1)
        & (nearest[..., 1] >= 0)
        & (nearest[..., 1] <= H - 1)
    )
    # the four pixel centres around the projection (clamped at the border)
    u0 = torch.floor(uv[..., 0]).clamp(0, max(W - 2, 0))
    v0 = torch.floor(uv[..., 1]).clamp(0, max(H - 2, 0))
    fu = (uv[..., 0] - u0).clamp(0, 1)
    fv = (uv[..., 1] - v0).clamp(0, 1)
    flat_depth = depth.reshape(B, H * W)
    u1, v1 = (u0 + 1).clamp(max=W - 1), (v0 + 1).clamp(max=H - 1)
    corners = [(u0, v0, (1 - fu) * (1 - fv)), (u1, v0, fu * (1 - fv))]
    corners += [(u0, v1, (1 - fu) * fv), (u1, v1, fu * fv)]
    near_any = torch.zeros_like(inside)
    all_valid = torch.ones_like(inside)
    inv_depth = torch.zeros_like(z)
    for uc, vc, w in corners:
        d = torch.gather(flat_depth, 1, (vc * W + uc).to(torch.int64))
        valid = d > 0
        near_any |= valid & ((z - d).abs() <= tolerance)
        all_valid &= valid
        inv_depth = inv_depth + w * torch.where(valid, 1.0 / torch.where(valid, d, 1.0), 0.0)
    # 1/z is affine in the pixel coordinates on a plane: its bilinear interpolation is exact
    # there, where nearest-pixel depth is off by half a pixel's depth change (grazing views)
    interp = 1.0 / torch.where(all_valid, inv_depth, 1.0)
    interp_ok = all_valid & ((z - interp).abs() <= tolerance)
    return inside & (near_any | interp_ok)


class NearestPixelVisibility(NamedTuple):
    """Result of :func:`nearest_pixel_visibility`.

    Attributes:
        visible: :math:`(B, N)` bool.
        pixel: :math:`(B, N, 2)` int64 ``(u, v)``, the pixel centre nearest to each point's
            projection, clamped into the image (meaningful where ``visible``).
    """

    visible: torch.Tensor
    pixel: torch.Tensor


def nearest_pixel_visibility(
    points: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    tolerance: float = 0.05,
) -> NearestPixelVisibility:
    """Which cloud points the depth map sees at their nearest pixel, and that pixel.

    A point is visible when it lies more than 1 mm in front of the camera, its nearest
    pixel centre is in the image, and that pixel's depth is valid and within ``tolerance``
    (strictly) of the point's ``z``. The matching ground truth
    (:func:`~diffreg_ops.models.patch_overlaps`) uses it; see the module docstring for why
    it is not :func:`cloud_visibility`. ``K`` must not have skew.

    Args:
        points: :math:`(B, N, 3)` cloud points (cloud frame).
        depth: :math:`(B, 1, H, W)` depth maps (metres, 0 = invalid).
        K: :math:`(B, 3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` cloud-to-camera rotations.
        t: :math:`(B, 3)` cloud-to-camera translations.
        tolerance: depth agreement in metres.

    Returns:
        :class:`NearestPixelVisibility`.

    Raises:
        ShapeError: wrong shapes or mismatched batch sizes.
        ValueError: ``tolerance < 0``.

    Example:
        >>> K = torch.tensor([[[2.0, 0.0, 1.5], [0.0, 2.0, 1.5], [0.0, 0.0, 1.0]]])
        >>> pts = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]])
        >>> vis = nearest_pixel_visibility(pts, torch.ones(1, 1, 4, 4), K, torch.eye(3)[None],
        ...                                torch.zeros(1, 3))
        >>> vis.visible, vis.pixel.shape
        (tensor([[ True, False]]), torch.Size([1, 2, 2]))
    """
    dims: dict[str, int] = {}
    check_shape(points, "points", ("B", "N", 3), dims)
    check_shape(depth, "depth", ("B", 1, "H", "W"), dims)
    check_shape(K, "K", ("B", 3, 3), dims)
    check_shape(R, "R", ("B", 3, 3), dims)
    check_shape(t, "t", ("B", 3), dims)
    if not tolerance >= 0:
        raise ValueError(f"tolerance: expected a non-negative distance, got {tolerance}")
    b = points.shape[0]
    _, _, h, w = depth.shape
    x = transform_points(points, R, t)
    z = x[..., 2]
    zs = z.clamp_min(1e-6)
    u = K[:, None, 0, 0] * x[..., 0] / zs + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * x[..., 1] / zs + K[:, None, 1, 2]
    ui, vi = u.round().long(), v.round().long()
    inside = (z > 1e-3) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    ui, vi = ui.clamp(0, w - 1), vi.clamp(0, h - 1)
    d = torch.gather(depth.reshape(b, -1), 1, vi * w + ui)
    visible = inside & (d > 0) & ((d - z).abs() < tolerance)
    return NearestPixelVisibility(visible, torch.stack((ui, vi), dim=-1))


def image_cloud_overlap(
    points: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    tolerance: float = 0.025,
    points_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The fraction of cloud points that the depth map sees (:func:`cloud_visibility`).

    Args:
        points: :math:`(B, N, 3)` cloud points.
        depth: :math:`(B, 1, H, W)` depth maps.
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` cloud-to-camera rotations.
        t: :math:`(B, 3)` cloud-to-camera translations.
        tolerance: depth agreement in metres.
        points_mask: optional :math:`(B, N)` bool, ``True`` for real points (padding of
            :func:`~diffreg_ops.data.collate_samples`).

    Returns:
        :math:`(B,)` overlaps in ``[0, 1]``; 0 for a sample without points.

    Raises:
        ShapeError: wrong shapes.
        ValueError: bad dtypes/devices or ``tolerance``.

    Example:
        >>> from diffreg_ops.data import default_intrinsics
        >>> K = default_intrinsics(4, 4)
        >>> pts = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]], dtype=torch.float64)
        >>> image_cloud_overlap(pts, torch.ones(1, 1, 4, 4, dtype=torch.float64), K,
        ...                     torch.eye(3, dtype=torch.float64)[None],
        ...                     torch.zeros(1, 3, dtype=torch.float64))
        tensor([0.5000], dtype=torch.float64)
    """
    vis = cloud_visibility(points, depth, K, R, t, tolerance)
    if points_mask is None:
        mask = torch.ones_like(vis)
    else:
        check_bool_mask(points_mask, "points_mask", tuple(vis.shape))
        mask = points_mask
    count = mask.sum(1)
    seen = (vis & mask).sum(1)
    return seen.to(points.dtype) / count.clamp(min=1).to(points.dtype)
