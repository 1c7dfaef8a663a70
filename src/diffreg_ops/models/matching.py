"""Coarse-to-fine pixel-point matching in the spirit of 2D3D-MATR, and its ground truth.

**Coarse**: image patches against point patches by the dual softmax of their cosine
similarities; the ``num_patches`` best pairs. **Fine**: inside each matched pair, the
patch's fine pixels against the patch's points, dual softmax again, the ``per_patch`` best
entries. A correspondence's weight is the product of its coarse and fine scores, so every
feature that decides a match also receives the gradient of anything computed from the
weights (BPnP, CSD).

:func:`patch_overlaps` builds the ground truth of both levels from the ground-truth pose and
depth map: which fine pixel each visible point falls on, and from there the image-side and
point-side overlaps of every patch pair (the inputs of
:func:`~diffreg_ops.coarse_circle_loss`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from .._checks import check_shape
from ..camera import project_points, transform_points
from ..data.clouds import nearest_pixel_visibility
from ._geometry import fine_grid, gather, ray_depth
from .encoders import knn

__all__ = [
    "Correspondences",
    "PatchOverlaps",
    "coarse_match",
    "dual_softmax",
    "fine_match",
    "patch_overlaps",
    "patch_pixels",
    "pose_prior_logits",
    "reprojection_prior_logits",
    "set_features",
    "subpixel_expectation",
    "subpixel_loss",
    "subpixel_pixels",
]


def dual_softmax(sim: torch.Tensor, temperature: float) -> torch.Tensor:
    """Dual softmax scores ``softmax_rows(s / T) * softmax_cols(s / T)``.

    Args:
        sim: :math:`(..., M, N)` similarities.
        temperature: ``T > 0``.

    Returns:
        :math:`(..., M, N)` scores in ``[0, 1]``.

    Raises:
        ValueError: a non-positive temperature.

    Example:
        >>> dual_softmax(torch.randn(2, 4, 5), 0.1).shape
        torch.Size([2, 4, 5])
    """
    if temperature <= 0:
        raise ValueError(f"temperature: expected > 0, got {temperature}")
    s = sim / temperature
    return s.softmax(dim=-1) * s.softmax(dim=-2)


def pose_prior_logits(
    patch_rays: torch.Tensor,
    nodes: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    sigma: float,
) -> torch.Tensor:
    r"""Log-prior of patch pairs under a prior pose: :math:`-\|r_p - r_n\|^2 / (2 \sigma^2)`.

    ``r_p`` is image patch ``p``'s normalised ray :math:`K^{-1} (u, v, 1)` and ``r_n`` the
    ray :math:`(x/z, y/z)` of node ``n`` moved into the camera by the prior pose
    ``x = R n + t``. Nodes behind the camera (``z`` clamped at 1 mm) get very low values.
    Added (times the temperature) to the coarse similarities, it restricts the matching to
    pairs that the prior pose allows, as guided matching in structure from motion does.
    It knows nothing of occlusion: of two nodes on one ray, both are allowed.

    Args:
        patch_rays: :math:`(B, P, 2)` rays of the patch centres.
        nodes: :math:`(B, N_c, 3)` node positions in the cloud frame.
        R: :math:`(B, 3, 3)` prior cloud-to-camera rotation.
        t: :math:`(B, 3)` prior translation.
        sigma: ``> 0``, in units of ``x/z`` (a pixel is ``1 / f``).

    Returns:
        :math:`(B, P, N_c)`, ``<= 0``.

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: a non-positive ``sigma``.

    Example:
        >>> rays = torch.tensor([[[0.0, 0.0], [0.5, 0.0]]])
        >>> nodes = torch.tensor([[[0.0, 0.0, 2.0], [1.0, 0.0, 2.0]]])
        >>> pose_prior_logits(rays, nodes, torch.eye(3)[None], torch.zeros(1, 3), 0.5).exp()
        tensor([[[1.0000, 0.6065],
                 [0.6065, 1.0000]]])
    """
    dims = check_shape(patch_rays, "patch_rays", ("B", "P", 2))
    check_shape(nodes, "nodes", ("B", "Nc", 3), dims)
    check_shape(R, "R", ("B", 3, 3), dims)
    check_shape(t, "t", ("B", 3), dims)
    if not sigma > 0:
        raise ValueError(f"sigma: expected > 0, got {sigma}")
    node_rays = ray_depth(transform_points(nodes, R, t))[..., :2]
    return torch.cdist(patch_rays, node_rays).square() / (-2.0 * sigma * sigma)


def reprojection_prior_logits(
    pixels: torch.Tensor,
    points: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    sigma: float,
) -> torch.Tensor:
    r"""Log-prior of pixel-point pairs under a prior pose: :math:`-\|u_i - \pi(R x_j + t)\|^2
    / (2 \sigma^2)`, inside each patch pair.

    The fine-level counterpart of :func:`pose_prior_logits`: added (times the temperature)
    to the fine similarities of :func:`fine_match` (its ``prior``), it prefers, among the
    pixels and points of a patch pair, the pairs that the prior pose reprojects close to
    each other (guided matching). Points behind the camera get ``-1e4``.

    Args:
        pixels: :math:`(B, K, S, 2)` pixels ``(u, v)`` of each patch pair's image side.
        points: :math:`(B, K, G, 3)` points of each patch pair's cloud side (cloud frame).
        K: :math:`(B, 3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` prior cloud-to-camera rotation.
        t: :math:`(B, 3)` prior translation.
        sigma: ``> 0``, pixels.

    Returns:
        :math:`(B, K, S, G)`, ``<= 0``.

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: a non-positive ``sigma``.

    Example:
        >>> K = torch.tensor([[[100.0, 0, 50], [0, 100, 50], [0, 0, 1]]])
        >>> pix = torch.tensor([[[[50.0, 50.0], [60.0, 50.0]]]])
        >>> pts = torch.tensor([[[[0.0, 0.0, 1.0]]]])
        >>> eye, zero = torch.eye(3)[None], torch.zeros(1, 3)
        >>> reprojection_prior_logits(pix, pts, K, eye, zero, 10.0).exp()
        tensor([[[[1.0000],
                  [0.6065]]]])
    """
    dims = check_shape(pixels, "pixels", ("B", "K", "S", 2))
    check_shape(points, "points", ("B", "K", "G", 3), dims)
    check_shape(K, "K", ("B", 3, 3), dims)
    check_shape(R, "R", ("B", 3, 3), dims)
    check_shape(t, "t", ("B", 3), dims)
    if not sigma > 0:
        raise ValueError(f"sigma: expected > 0, got {sigma}")
    b, k, g = points.shape[:3]
    uv, z = project_points(points.reshape(b, k * g, 3), K, R, t)
    uv, z = uv.reshape(b, k, g, 2), z.reshape(b, k, g)
    d2 = (pixels[:, :, :, None, :] - uv[:, :, None, :, :]).square().sum(-1)
    logits = d2 / (-2.0 * sigma * sigma)
    return logits.masked_fill(~(z > 0)[:, :, None, :], -1e4)


class PatchOverlaps(NamedTuple):
    """Ground truth of the matching levels.

    Attributes:
        overlap_2d: :math:`(B, P, N_c)` fraction of image patch ``p``'s fine pixels (with
            valid depth) whose back-projection lies in point patch ``n``'s region (``n``
            is the nearest node, and a cloud point is within ``radius``).
        overlap_3d: :math:`(B, P, N_c)` fraction of point patch ``n``'s points that are
            visible and fall in image patch ``p``.
        point_pixel: :math:`(B, N)` int64 fine-pixel index of each visible point, -1 otherwise.
        pixel_valid: :math:`(B, P)` bool, image patches with at least one valid depth.
    """

    overlap_2d: torch.Tensor
    overlap_3d: torch.Tensor
    point_pixel: torch.Tensor
    pixel_valid: torch.Tensor


def _patch_of_fine(hf: int, wf: int, cells: int, device: torch.device) -> torch.Tensor:
    """``(hf * wf,)`` the coarse patch index of each fine pixel."""
    r = torch.arange(hf, device=device) // cells
    c = torch.arange(wf, device=device) // cells
    return (r[:, None] * (wf // cells) + c[None, :]).reshape(-1)


def patch_overlaps(
    points: torch.Tensor,
    groups: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    *,
    stride: int = 2,
    patch: int = 8,
    tolerance: float = 0.05,
    radius: float = 0.1,
) -> PatchOverlaps:
    """Ground-truth overlaps of image patches and point patches.

    A point is **visible** when it projects into the image in front of the camera and its
    depth agrees with the depth map (nearest pixel) within ``tolerance`` metres
    (``nearest_pixel_visibility`` of :mod:`diffreg_ops.data.clouds`, which says why this is
    not :func:`~diffreg_ops.data.cloud_visibility`).

    Args:
        points: :math:`(B, N, 3)` points (cloud frame).
        groups: :math:`(B, N_c, G)` indices of each point patch's points.
        depth: :math:`(B, 1, H, W)` ground-truth depth of the image, 0 where unknown.
        K: :math:`(B, 3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` ground-truth rotation.
        t: :math:`(B, 3)` ground-truth translation.
        stride: fine stride in pixels.
        patch: patch size in pixels (a multiple of ``stride``).
        tolerance: depth agreement, metres.
        radius: a pixel belongs to a point patch only if its back-projection is within
            ``radius`` metres of a cloud point.

    Returns:
        :class:`PatchOverlaps`.

    Raises:
        ShapeError: wrong shapes of ``points``, ``depth``, ``K``, ``R`` or ``t``.
        ValueError: if ``patch`` is not a multiple of ``stride``.

    Example:
        >>> K = torch.tensor([[[20.0, 0, 7.5], [0, 20, 7.5], [0, 0, 1]]])
        >>> pts = torch.rand(1, 40, 3) * torch.tensor([2.0, 2.0, 0.0]) + torch.tensor([-1, -1, 2.0])
        >>> groups = torch.arange(40).reshape(1, 4, 10)
        >>> depth = torch.full((1, 1, 16, 16), 2.0)
        >>> o = patch_overlaps(pts, groups, depth, K, torch.eye(3)[None], torch.zeros(1, 3))
        >>> o.overlap_2d.shape, o.point_pixel.shape
        (torch.Size([1, 4, 4]), torch.Size([1, 40]))
    """
    if patch % stride:
        raise ValueError(f"patch: expected a multiple of stride={stride}, got {patch}")
    b = points.shape[0]
    _, _, h, w = depth.shape
    hf, wf = h // stride, w // stride
    cells = patch // stride
    num_patches = (h // patch) * (w // patch)
    visible, pixel = nearest_pixel_visibility(points, depth, K, R, t, tolerance)
    fi = (pixel[..., 1] + stride // 2) // stride
    fj = (pixel[..., 0] + stride // 2) // stride
    fine_idx = fi.clamp(max=hf - 1) * wf + fj.clamp(max=wf - 1)
    point_pixel = torch.where(visible, fine_idx, torch.full_like(fine_idx, -1))

    patch_of_fine = _patch_of_fine(hf, wf, cells, points.device)
    g = groups.shape[-1]
    nc = groups.shape[1]
    member_pix = torch.gather(point_pixel, 1, groups.reshape(b, -1)).reshape(b, nc, g)
    member_vis = member_pix >= 0
    member_patch = patch_of_fine[member_pix.clamp_min(0)]
    # point side: share of each node's group falling in each patch
    o3 = torch.zeros(b, nc, num_patches, dtype=points.dtype, device=points.device)
    o3.scatter_add_(2, member_patch, member_vis.to(points.dtype))
    o3 = o3 / g
    # image side: fine pixels whose back-projection (ground-truth depth) lies in the node's
    # region (nearest node, and within ``radius`` of a point of the cloud)
    fine_depth = depth[:, 0, ::stride, ::stride][:, :hf, :wf].reshape(b, -1)
    grid = fine_grid(h, w, stride, points)
    rays = torch.cat(
        (
            (grid[None, :, 0] - K[:, None, 0, 2]) / K[:, None, 0, 0],
            (grid[None, :, 1] - K[:, None, 1, 2]) / K[:, None, 1, 1],
        ),
        dim=0,
    ).reshape(2, b, -1)
    cam = torch.stack((rays[0] * fine_depth, rays[1] * fine_depth, fine_depth), dim=-1)
    world = (cam - t[:, None]) @ R  # R^T (x - t), row vectors
    nodes = torch.gather(points, 1, groups[..., :1].expand(-1, -1, 3))  # nearest point of each node
    node_of = knn(world, nodes, 1)[..., 0]  # (B, P_f)
    nearest = gather(points, knn(world, points, 1)[..., 0])
    near = torch.linalg.vector_norm(world - nearest, dim=-1) < radius
    fine_valid = (fine_depth > 0).to(points.dtype)
    covered = fine_valid * near.to(points.dtype)
    o2 = torch.zeros(b, num_patches * nc, dtype=points.dtype, device=points.device)
    o2.scatter_add_(1, patch_of_fine[None] * nc + node_of, covered)
    valid_count = torch.zeros(b, num_patches, dtype=points.dtype, device=points.device)
    valid_count.scatter_add_(1, patch_of_fine.expand(b, -1), fine_valid)
    o2 = o2.reshape(b, num_patches, nc) / valid_count[..., None].clamp_min(1.0)
    return PatchOverlaps(o2, o3.transpose(1, 2), point_pixel, valid_count > 0)


def coarse_match(
    feats_2d: torch.Tensor, feats_3d: torch.Tensor, num: int, temperature: float = 0.1
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``num`` best image-patch / point-patch pairs of each sample.

    Args:
        feats_2d: :math:`(B, P, C)` L2-normalised patch features.
        feats_3d: :math:`(B, N_c, C)` L2-normalised node features.
        num: pairs per sample (at most ``P N_c``).
        temperature: dual-softmax temperature.

    Returns:
        ``(patch_idx, node_idx, score)``, each :math:`(B, num)`; ``score`` differentiable.

    Raises:
        ValueError: ``num`` out of range.

    Example:
        >>> f2 = torch.nn.functional.normalize(torch.randn(2, 6, 8), dim=-1)
        >>> f3 = torch.nn.functional.normalize(torch.randn(2, 5, 8), dim=-1)
        >>> p, n, s = coarse_match(f2, f3, 4)
        >>> p.shape, s.shape
        (torch.Size([2, 4]), torch.Size([2, 4]))
    """
    scores = dual_softmax(feats_2d @ feats_3d.transpose(1, 2), temperature)
    nc = scores.shape[-1]
    if not 1 <= num <= scores.shape[-2] * nc:
        raise ValueError(f"num: expected 1 <= num <= {scores.shape[-2] * nc}, got {num}")
    flat = scores.flatten(1)
    top = flat.detach().topk(num, dim=1).indices
    return top // nc, top % nc, torch.gather(flat, 1, top)


class Correspondences(NamedTuple):
    """Pixel-point correspondences of a batch (a fixed number per sample).

    Attributes:
        point_idx: :math:`(B, M)` int64 index of the point.
        pixel_idx: :math:`(B, M)` int64 index of the fine pixel.
        pixels: :math:`(B, M, 2)` pixel coordinates ``(u, v)``.
        weight: :math:`(B, M)` coarse score x fine score (differentiable).
        patch_pair: :math:`(B, M)` int64 index of the patch pair that produced it.
    """

    point_idx: torch.Tensor
    pixel_idx: torch.Tensor
    pixels: torch.Tensor
    weight: torch.Tensor
    patch_pair: torch.Tensor


def patch_pixels(
    patch_idx: torch.Tensor, hf: int, wf: int, cells: int, window: int = 1
) -> torch.Tensor:
    """Fine-pixel indices of patches, or of windows of patches centred on them.

    With ``window = 1`` these are the patch's own ``cells x cells`` fine pixels. A larger
    (odd) ``window`` gives the ``window x window`` patches centred on it, moved inward at
    the image's border so that every window holds the same number of pixels. The points of
    a node's group spread wider than one image patch: on the ground-truth patch pairs of
    the shipped model, 38 % of the visible points project inside their patch and 94 %
    inside the 3 x 3 patches around it (docs/models.rst), so a fine level that only looks
    inside the patch cannot place the others.

    Args:
        patch_idx: :math:`(B, K)` int64 patch indices (row-major over the
            ``(hf / cells) x (wf / cells)`` patches).
        hf: fine-grid rows.
        wf: fine-grid columns.
        cells: fine pixels along a patch side.
        window: patches along the window's side, odd, at most the patch grid's smaller side.

    Returns:
        :math:`(B, K, S)` int64 fine-pixel indices, ``S = (window cells)^2``, row-major
        inside each window.

    Raises:
        ValueError: an even or too large ``window``.

    Example:
        >>> patch_pixels(torch.tensor([[0]]), 4, 4, 2).tolist()
        [[[0, 1, 4, 5]]]
        >>> patch_pixels(torch.tensor([[0]]), 6, 6, 2, window=3).shape  # moved inward
        torch.Size([1, 1, 36])
    """
    ph, pw = hf // cells, wf // cells
    if window < 1 or window % 2 == 0 or window > min(ph, pw):
        raise ValueError(
            f"window: expected an odd number of patches in [1, {min(ph, pw)}], got {window}"
        )
    half = window // 2
    pr = (patch_idx // pw - half).clamp(0, ph - window)
    pc = (patch_idx % pw - half).clamp(0, pw - window)
    dr = torch.arange(window * cells, device=patch_idx.device)
    rows = pr[..., None, None] * cells + dr[:, None]
    cols = pc[..., None, None] * cells + dr[None, :]
    return (rows * wf + cols).flatten(-2)


def set_features(feats: torch.Tensor, sets: torch.Tensor, centre: bool = True) -> torch.Tensor:
    """Features of index sets, L2-normalised, optionally centred on each set's mean first.

    Centring removes what every member of a set shares (a patch's context), so that the
    fine level compares what varies *inside* a patch pair. Without it, fine features
    computed by a network are dominated by that shared component at the start of training
    and the fine circle loss stalls where positives and negatives are equally far apart.

    Args:
        feats: :math:`(B, N, C)` features.
        sets: :math:`(B, K, S)` int64 indices into ``N``.
        centre: subtract each set's mean feature before normalising.

    Returns:
        :math:`(B, K, S, C)`.

    Example:
        >>> set_features(torch.randn(2, 10, 4), torch.randint(0, 10, (2, 3, 5))).shape
        torch.Size([2, 3, 5, 4])
    """
    x = gather(feats, sets)
    if centre:
        x = x - x.mean(dim=2, keepdim=True)
    return F.normalize(x, dim=-1)


def fine_match(
    fine_2d: torch.Tensor,
    fine_3d: torch.Tensor,
    pixel_sets: torch.Tensor,
    point_sets: torch.Tensor,
    coarse_score: torch.Tensor,
    grid: torch.Tensor,
    per_patch: int,
    temperature: float = 0.1,
    centre: bool = False,
    prior: torch.Tensor | None = None,
    features: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> Correspondences:
    """The ``per_patch`` best pixel-point pairs inside each matched patch pair.

    Args:
        fine_2d: :math:`(B, H_f W_f, C)` fine pixel features.
        fine_3d: :math:`(B, N, C)` point features.
        pixel_sets: :math:`(B, K, S)` fine-pixel indices of each matched image patch.
        point_sets: :math:`(B, K, G)` point indices of each matched point patch.
        coarse_score: :math:`(B, K)` scores of the patch pairs.
        grid: :math:`(H_f W_f, 2)` pixel coordinates of the fine pixels.
        per_patch: correspondences per patch pair (at most ``S G``).
        temperature: dual-softmax temperature.
        centre: centre the features on each set's mean (:func:`set_features`); they are
            L2-normalised inside each set either way.
        prior: :math:`(B, K, S, G)` log-prior of the pairs (e.g.
            :func:`reprojection_prior_logits`), added to the similarities over the
            temperature: the scores are those of ``sim + temperature * prior``.
        features: ``(f2, f3)``, :math:`(B, K, S, C)` and :math:`(B, K, G, C)` L2-normalised
            features of the sets' pixels and points to compare (e.g.
            :class:`~diffreg_ops.models.FineAttention`'s), in place of
            :func:`set_features` of ``fine_2d`` and ``fine_3d``.

    Returns:
        :class:`Correspondences` with ``M = K per_patch``.

    Raises:
        ValueError: ``per_patch`` out of range.

    Example:
        >>> f2 = torch.nn.functional.normalize(torch.randn(1, 16, 4), dim=-1)
        >>> f3 = torch.nn.functional.normalize(torch.randn(1, 10, 4), dim=-1)
        >>> grid = torch.rand(16, 2)
        >>> c = fine_match(f2, f3, torch.randint(0, 16, (1, 3, 4)), torch.randint(0, 10, (1, 3, 5)),
        ...                torch.rand(1, 3), grid, 2)
        >>> c.pixels.shape, c.weight.shape
        (torch.Size([1, 6, 2]), torch.Size([1, 6]))
    """
    b, k, s = pixel_sets.shape
    g = point_sets.shape[-1]
    if not 1 <= per_patch <= s * g:
        raise ValueError(f"per_patch: expected 1 <= per_patch <= {s * g}, got {per_patch}")
    if features is None:
        f2 = set_features(fine_2d, pixel_sets, centre)
        f3 = set_features(fine_3d, point_sets, centre)
    else:
        f2, f3 = features
        check_shape(f2, "features[0]", (b, k, s, "C"))
        check_shape(f3, "features[1]", (b, k, g, f2.shape[-1]))
    sim = f2 @ f3.transpose(-1, -2)
    if prior is not None:
        check_shape(prior, "prior", (b, k, s, g))
        sim = sim + temperature * prior
    scores = dual_softmax(sim, temperature).flatten(2)  # (B, K, S*G)
    top = scores.detach().topk(per_patch, dim=-1).indices
    fine_score = torch.gather(scores, 2, top)
    pix = torch.gather(pixel_sets, 2, top // g)
    pts = torch.gather(point_sets, 2, top % g)
    pair = torch.arange(k, device=top.device)[None, :, None].expand(b, k, per_patch)
    pixel_idx = pix.reshape(b, -1)
    return Correspondences(
        point_idx=pts.reshape(b, -1),
        pixel_idx=pixel_idx,
        pixels=grid[pixel_idx],
        weight=(coarse_score[..., None] * fine_score).reshape(b, -1),
        patch_pair=pair.reshape(b, -1),
    )


def subpixel_expectation(
    fine_2d: torch.Tensor,
    fine_3d: torch.Tensor,
    pixel_sets: torch.Tensor,
    point_sets: torch.Tensor,
    grid: torch.Tensor,
    temperature: float = 0.1,
    centre: bool = False,
) -> torch.Tensor:
    r"""Each point's expected pixel inside its patch pair: a soft-argmax over the fine pixels.

    For point :math:`j` of patch pair :math:`k`, :math:`h_{kji} = \mathrm{softmax}_i(f^{3D}_{kj}
    \cdot f^{2D}_{ki} / T)` over the pixels :math:`i` of the image patch (features as in
    :func:`fine_match`), and the expectation :math:`\sum_i h_{kji} g_{ki}` of their pixel
    coordinates :math:`g`: a continuous pixel (the sub-pixel refinement of LoFTR's and
    2D3D-MATR's fine levels, over the whole patch here), differentiable in the features.

    Args:
        fine_2d: :math:`(B, H_f W_f, C)` fine pixel features.
        fine_3d: :math:`(B, N, C)` point features.
        pixel_sets: :math:`(B, K, S)` fine-pixel indices of each image patch.
        point_sets: :math:`(B, K, G)` point indices of each point patch.
        grid: :math:`(H_f W_f, 2)` pixel coordinates of the fine pixels.
        temperature: softmax temperature.
        centre: centre the features on each set's mean (:func:`set_features`).

    Returns:
        :math:`(B, K, G, 2)` expected pixels ``(u, v)``.

    Raises:
        ValueError: a non-positive temperature.

    Example:
        >>> grid = torch.tensor([[0.0, 0.0], [2.0, 0.0]])
        >>> f2 = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
        >>> f3 = torch.tensor([[[0.0, 1.0]]])
        >>> uv = subpixel_expectation(f2, f3, torch.tensor([[[0, 1]]]), torch.tensor([[[0]]]),
        ...                           grid, temperature=0.01)
        >>> uv.round()
        tensor([[[[2., 0.]]]])
    """
    if temperature <= 0:
        raise ValueError(f"temperature: expected > 0, got {temperature}")
    f2 = set_features(fine_2d, pixel_sets, centre)
    f3 = set_features(fine_3d, point_sets, centre)
    heat = (f3 @ f2.transpose(-1, -2) / temperature).softmax(dim=-1)  # (B, K, G, S)
    return heat @ grid[pixel_sets]


def subpixel_loss(
    expected: torch.Tensor,
    points: torch.Tensor,
    point_sets: torch.Tensor,
    pixel_sets: torch.Tensor,
    point_pixel: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    *,
    stride: int = 2,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance, in fine pixels, between the expected pixels and the points' true projections.

    A point counts where it is visible (``point_pixel >= 0``) and its nearest fine pixel is
    one of its image patch's: only there can the expectation reach the true projection.

    Args:
        expected: :math:`(B, K, G, 2)` from :func:`subpixel_expectation`.
        points: :math:`(B, N, 3)` points (cloud frame).
        point_sets: :math:`(B, K, G)` point indices of each point patch.
        pixel_sets: :math:`(B, K, S)` fine-pixel indices of each image patch.
        point_pixel: :math:`(B, N)` fine-pixel index of each visible point, -1 otherwise
            (:class:`PatchOverlaps`).
        K: :math:`(B, 3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` ground-truth rotation.
        t: :math:`(B, 3)` ground-truth translation.
        stride: fine stride in pixels (the distance's unit).
        valid: :math:`(B, K)` bool, the patch pairs that count (default: all).

    Returns:
        ``(distance, counted)``: :math:`(B, K, G)` distances and the bool mask of the
        entries that count.

    Example:
        >>> K = torch.tensor([[[10.0, 0, 2], [0, 10, 2], [0, 0, 1]]])
        >>> pts = torch.tensor([[[0.0, 0.0, 1.0]]])
        >>> d, m = subpixel_loss(torch.tensor([[[[3.0, 2.0]]]]), pts, torch.tensor([[[0]]]),
        ...                      torch.tensor([[[3]]]), torch.tensor([[3]]), K,
        ...                      torch.eye(3)[None], torch.zeros(1, 3))
        >>> d, m
        (tensor([[[0.5000]]]), tensor([[[True]]]))
    """
    b, k, g = point_sets.shape
    flat = point_sets.reshape(b, -1)
    uv, _ = project_points(gather(points, flat), K, R, t)
    pix = torch.gather(point_pixel, 1, flat).reshape(b, k, g)
    inside = (pix[..., None] == pixel_sets[:, :, None, :]).any(-1) & (pix >= 0)
    if valid is not None:
        inside = inside & valid[..., None]
    dist = torch.linalg.vector_norm(expected - uv.reshape(b, k, g, 2), dim=-1) / stride
    return dist, inside


def subpixel_pixels(
    corr: Correspondences, expected: torch.Tensor, point_sets: torch.Tensor, per_patch: int
) -> torch.Tensor:
    """The expected pixel of each correspondence's point: :math:`(B, M, 2)`.

    Args:
        corr: the correspondences of :func:`fine_match` (``per_patch`` per patch pair).
        expected: :math:`(B, K, G, 2)` from :func:`subpixel_expectation` on the same pairs.
        point_sets: :math:`(B, K, G)` point indices of each point patch.
        per_patch: correspondences per patch pair.

    Returns:
        :math:`(B, M, 2)` pixels ``(u, v)``.
    """
    b = point_sets.shape[0]
    sets = point_sets.repeat_interleave(per_patch, dim=1)  # (B, M, G)
    slot = (sets == corr.point_idx[..., None]).to(torch.uint8).argmax(dim=-1)  # first match
    flat = expected.flatten(1, 2)  # (B, K G, 2)
    idx = corr.patch_pair * point_sets.shape[-1] + slot
    return torch.gather(flat, 1, idx[..., None].expand(b, -1, 2))
