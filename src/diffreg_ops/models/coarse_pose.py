"""A pose from the coarse matches alone, with 2-D / 3-D matches and the library's PnP.

A coarse match claims that an image patch and a point node show the same piece of surface,
so the node projects near the patch: the patch's centre pixel and the node's position are
a 2-D / 3-D match, good to about half a patch. :func:`coarse_pnp` runs
:func:`~diffreg_ops.pnp_ransac` on the best-scoring patch pairs as such matches. Their
inlier share is that of the coarse level (about half of the best pairs are right, and most
of the others are neighbours of right ones), far above the fine matches' (an inlier ratio
of about 13 %), so RANSAC finds the right pose far more often. The pose then seeds the
fine level's PnP-RANSAC (``pose_init``), which refines it with :func:`~diffreg_ops.bpnp`
on the fine matches it reprojects closely.

It is the 2-D counterpart of the depth's verification
(:func:`~diffreg_ops.models.verify_patch_pairs`), which fits a rigid motion to the
depth-lifted patch centres: no depth, no 3-D fit. :func:`rank_by_pose` is the counterpart
of that verification's re-ranking: the patch pairs whose node the coarse pose projects
onto their patch are matched first.
"""

from __future__ import annotations

import torch

from .._checks import check_shape
from ..camera import project_points
from ..ransac import RansacSolution, pnp_ransac
from ._geometry import gather

__all__ = ["coarse_pnp", "patch_centre_pixels", "rank_by_pose"]


def patch_centre_pixels(patch_idx: torch.Tensor, width: int, patch: int) -> torch.Tensor:
    """Centre pixels ``(u, v)`` of row-major ``patch`` x ``patch`` image patches.

    Args:
        patch_idx: :math:`(...)` int64 patch indices.
        width: image width in pixels (a multiple of ``patch``).
        patch: patch size in pixels.

    Returns:
        :math:`(..., 2)` float32 pixel coordinates (pixel centres at integers).

    Example:
        >>> patch_centre_pixels(torch.tensor([0, 1, 20]), 160, 8)
        tensor([[ 3.5000,  3.5000],
                [11.5000,  3.5000],
                [ 3.5000, 11.5000]])
    """
    per_row = width // patch
    off = (patch - 1) / 2
    u = (patch_idx % per_row) * patch + off
    v = torch.div(patch_idx, per_row, rounding_mode="floor") * patch + off
    return torch.stack((u, v), dim=-1).to(torch.float32)


def coarse_pnp(
    scores: torch.Tensor,
    nodes: torch.Tensor,
    K: torch.Tensor,
    width: int,
    patch: int,
    *,
    candidates: int = 256,
    threshold: float = 16.0,
    num_hypotheses: int = 16384,
    generator: torch.Generator | None = None,
) -> RansacSolution:
    """PnP-RANSAC on the ``candidates`` best patch pairs: patch centre pixel to node.

    Args:
        scores: :math:`(B, P, N_c)` coarse matching scores (image patches x nodes).
        nodes: :math:`(B, N_c, 3)` node positions (cloud frame).
        K: :math:`(B, 3, 3)` intrinsics.
        width: image width in pixels.
        patch: patch size in pixels.
        candidates: best-scoring pairs used as matches (at most ``P N_c``).
        threshold: RANSAC's inlier threshold in pixels (about a patch: a node projects
            anywhere on its patch).
        num_hypotheses: RANSAC hypotheses.
        generator: RANSAC's random draws.

    Returns:
        The :class:`~diffreg_ops.RansacSolution` over the candidate pairs.

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: ``candidates`` out of range.

    Example:
        >>> K = torch.tensor([[[100.0, 0, 31.5], [0, 100, 23.5], [0, 0, 1]]])
        >>> span, low = torch.tensor([1.0, 0.8, 0.5]), torch.tensor([-0.5, -0.4, 2.0])
        >>> nodes = torch.rand(1, 40, 3) * span + low
        >>> uv = (nodes @ K[0].T)[..., :2] / nodes[..., 2:]
        >>> patch = ((uv[..., 1] / 8).floor() * 8 + (uv[..., 0] / 8).floor()).long().clamp(0, 47)
        >>> scores = torch.zeros(1, 48, 40)
        >>> scores[0, patch[0], torch.arange(40)] = 1.0
        >>> sol = coarse_pnp(scores, nodes, K, 64, 8, candidates=40, threshold=8.0,
        ...                  generator=torch.Generator().manual_seed(0))
        >>> bool(sol.num_inliers[0] >= 30)
        True
    """
    dims = check_shape(scores, "scores", ("B", "P", "Nc"))
    check_shape(nodes, "nodes", ("B", "Nc", 3), dims)
    flat = scores.flatten(1)
    if not 6 <= candidates <= flat.shape[1]:
        raise ValueError(
            f"candidates: expected 6 <= candidates <= {flat.shape[1]}, got {candidates}"
        )
    nc = scores.shape[-1]
    top = flat.topk(candidates, dim=1).indices
    uv = patch_centre_pixels(top // nc, width, patch).to(nodes.dtype)
    return pnp_ransac(
        gather(nodes, top % nc),
        uv,
        K,
        threshold=threshold,
        num_hypotheses=num_hypotheses,
        generator=generator,
    )


def rank_by_pose(
    scores: torch.Tensor,
    nodes: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    K: torch.Tensor,
    width: int,
    patch: int,
    num: int,
    radius: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``num`` best patch pairs, those that a pose projects consistently first.

    A pair (patch, node) is consistent when the pose projects the node in front of the
    camera and within ``radius`` pixels of the patch's centre. The consistent pairs rank
    before all others, each group by score (as :func:`~diffreg_ops.models.verify_patch_pairs`
    ranks the pairs consistent with its rigid motion; here the pose is
    :func:`coarse_pnp`'s, and the test is in the image).

    Args:
        scores: :math:`(B, P, N_c)` coarse matching scores in ``[0, 1]``.
        nodes: :math:`(B, N_c, 3)` node positions (cloud frame).
        R: :math:`(B, 3, 3)` camera-from-cloud rotation.
        t: :math:`(B, 3)` translation.
        K: :math:`(B, 3, 3)` intrinsics.
        width: image width in pixels.
        patch: patch size in pixels.
        num: pairs to return, ``1 <= num <= P N_c``.
        radius: pixels.

    Returns:
        ``(patch_idx, node_idx, consistent)``, each :math:`(B, num)`.

    Raises:
        ShapeError: shapes that do not agree.
        ValueError: ``num`` out of range, or ``radius <= 0``.

    Example:
        >>> K = torch.tensor([[[100.0, 0, 31.5], [0, 100, 23.5], [0, 0, 1]]])
        >>> nodes = torch.tensor([[[0.0, 0.0, 2.0], [0.0, 0.0, -2.0]]])  # node 1: behind
        >>> scores = torch.tensor([[[0.1, 0.9]] * 48])  # node 1 scores higher everywhere
        >>> R, t = torch.eye(3)[None], torch.zeros(1, 3)
        >>> p, n, ok = rank_by_pose(scores, nodes, R, t, K, 64, 8, 5, radius=6.0)
        >>> n.tolist(), ok.tolist()  # node 0 projects to (31.5, 23.5), 5.7 px from 4 centres
        ([[0, 0, 0, 0, 1]], [[True, True, True, True, False]])
    """
    dims = check_shape(scores, "scores", ("B", "P", "Nc"))
    check_shape(nodes, "nodes", ("B", "Nc", 3), dims)
    b, p, nc = scores.shape
    if not 1 <= num <= p * nc:
        raise ValueError(f"num: expected 1 <= num <= {p * nc}, got {num}")
    if not radius > 0:
        raise ValueError(f"radius: expected > 0 pixels, got {radius!r}")
    uv, z = project_points(nodes, K, R.to(nodes.dtype), t.to(nodes.dtype))
    centres = patch_centre_pixels(torch.arange(p, device=scores.device), width, patch)
    dist = torch.cdist(centres.to(uv.dtype).expand(b, -1, -1), uv)  # (B, P, Nc)
    consistent = (dist < radius) & (z > 0)[:, None, :]
    flat = scores.detach().flatten(1)
    key = flat + 2.0 * consistent.flatten(1).to(flat.dtype)  # scores <= 1: consistent first
    idx = key.topk(num, dim=1).indices
    return idx // nc, idx % nc, torch.gather(consistent.flatten(1), 1, idx)
