r"""Geometric verification of coarse matches with the image's own depth (``rgbd`` models).

A patch pair is a claim that an image patch and a point node show the same piece of
surface. With the image's depth, every image patch has a 3-D centre in the camera frame
(:func:`~diffreg_ops.models.lift_patches`), so a set of true patch pairs is related by one
rigid motion: the cloud-to-camera pose. :func:`rigid_ransac` finds the rigid motion that
the most candidate pairs agree with (3-pair Kabsch hypotheses, scored by the number of
pairs within ``threshold`` metres), and :func:`verify_patch_pairs` ranks the patch pairs
that agree with it first.

The motion only *selects* matches. The pose still comes from PnP on the 2-D/3-D
correspondences, so the verification changes which pairs reach PnP, not how the pose is
solved. :func:`refit_rigid` does the same at the fine level: it refits the verified motion
on the pixel-point matches whose depth-lifted pixels it maps closely, over shrinking radii,
so that PnP gets the matches that agree with the surface in 3-D, not only in the image.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .._checks import ShapeError, check_shape

__all__ = ["VerifiedPairs", "kabsch", "refit_rigid", "rigid_ransac", "verify_patch_pairs"]


class VerifiedPairs(NamedTuple):
    """Patch pairs ranked by :func:`verify_patch_pairs`.

    Attributes:
        patch_idx: :math:`(B, K)` int64 image patches.
        node_idx: :math:`(B, K)` int64 point nodes.
        consistent: :math:`(B, K)` bool, pairs within the threshold of the rigid motion.
        R: :math:`(B, 3, 3)` the rigid motion (cloud to camera).
        t: :math:`(B, 3)`.
    """

    patch_idx: torch.Tensor
    node_idx: torch.Tensor
    consistent: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor


def kabsch(
    src: torch.Tensor, dst: torch.Tensor, weight: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The rigid motion ``(R, t)`` minimising :math:`\sum_i w_i \|R s_i + t - d_i\|^2`.

    Kabsch / Umeyama without scale: the SVD of the weighted cross-covariance, with the sign
    of the last singular vector fixed so that ``det R = +1``.

    Args:
        src: :math:`(..., N, 3)` points.
        dst: :math:`(..., N, 3)` the points they map to.
        weight: :math:`(..., N)` non-negative weights (default: all ones). A set whose
            weights sum to 0 gives the identity motion (``R = I``, ``t = 0``).

    Returns:
        ``(R, t)``: :math:`(..., 3, 3)` and :math:`(..., 3)`.

    Raises:
        ShapeError: bad shapes.

    Example:
        >>> src = torch.randn(5, 3, dtype=torch.float64)
        >>> R = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64))[0]
        >>> R = R * torch.linalg.det(R)  # a rotation
        >>> R_fit, t_fit = kabsch(src, src @ R.T + 1.0)
        >>> bool(torch.allclose(R_fit, R)), bool(torch.allclose(t_fit, 1 + 0 * t_fit))
        (True, True)
    """
    if src.dim() < 2:
        raise ShapeError(f"src: expected shape (..., N, 3), got {tuple(src.shape)}")
    lead = tuple(src.shape[:-2])
    dims = check_shape(src, "src", (*lead, "N", 3))
    check_shape(dst, "dst", (*lead, "N", 3), dims)
    if weight is None:
        weight = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    check_shape(weight, "weight", (*lead, "N"), dims)
    w = weight[..., None]
    total = w.sum(-2, keepdim=True)
    empty = total <= 0
    w = torch.where(empty, torch.ones_like(w), w)
    total = w.sum(-2, keepdim=True)
    mu_s = (w * src).sum(-2, keepdim=True) / total
    mu_d = (w * dst).sum(-2, keepdim=True) / total
    cov = ((dst - mu_d) * w).transpose(-1, -2) @ (src - mu_s)  # (..., 3, 3)
    U, _, Vh = torch.linalg.svd(cov)
    sign = torch.linalg.det(U @ Vh)
    D = torch.ones((*sign.shape, 3), dtype=src.dtype, device=src.device)
    D[..., 2] = sign
    R = (U * D[..., None, :]) @ Vh
    t = mu_d[..., 0, :] - (R @ mu_s[..., 0, :, None])[..., 0]
    none = empty[..., 0, 0]  # no weight at all: the identity motion
    R = torch.where(none[..., None, None], torch.eye(3, dtype=R.dtype, device=R.device), R)
    return R, torch.where(none[..., None], torch.zeros_like(t), t)


def rigid_ransac(
    src: torch.Tensor,
    dst: torch.Tensor,
    threshold: float,
    *,
    num_hypotheses: int = 1024,
    valid: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """RANSAC for the rigid motion most 3-D/3-D pairs agree with, refit on its inliers.

    Each hypothesis is the :func:`kabsch` fit of 3 pairs drawn without replacement among
    the valid ones; the one with the most pairs within ``threshold`` wins (ties: the first)
    and is refit on its inliers.

    Args:
        src: :math:`(B, N, 3)` points (e.g. point nodes, world frame).
        dst: :math:`(B, N, 3)` their claimed images (e.g. lifted patch centres, camera frame).
        threshold: metres, the inlier distance ``||R s + t - d||``.
        num_hypotheses: hypotheses per sample.
        valid: :math:`(B, N)` bool, pairs that may be drawn and counted (default: all).
        generator: the draws.

    Returns:
        ``(R, t, inliers)``: :math:`(B, 3, 3)`, :math:`(B, 3)` and :math:`(B, N)` bool,
        the pairs within ``threshold`` of the refit motion.

    Raises:
        ShapeError: bad shapes.
        ValueError: ``N < 3``, a non-positive ``threshold`` or ``num_hypotheses``.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> src = torch.randn(1, 40, 3, generator=g)
        >>> dst = src + torch.tensor([0.0, 0.0, 2.0])
        >>> dst[:, :10] = torch.randn(1, 10, 3, generator=g)  # 25 % outliers
        >>> R, t, inl = rigid_ransac(src, dst, 0.05, num_hypotheses=64, generator=g)
        >>> int(inl.sum()), bool(torch.allclose(t, torch.tensor([[0.0, 0.0, 2.0]]), atol=1e-5))
        (30, True)
    """
    dims = check_shape(src, "src", ("B", "N", 3))
    check_shape(dst, "dst", ("B", "N", 3), dims)
    b, n, _ = src.shape
    if n < 3:
        raise ValueError(f"src: needs at least 3 pairs, got {n}")
    if not threshold > 0:
        raise ValueError(f"threshold: expected > 0, got {threshold!r}")
    if num_hypotheses < 1:
        raise ValueError(f"num_hypotheses: expected >= 1, got {num_hypotheses}")
    if valid is None:
        valid = torch.ones(b, n, dtype=torch.bool, device=src.device)
    check_shape(valid, "valid", ("B", "N"), dims)
    # 3 distinct valid pairs per hypothesis: the 3 smallest of random keys (invalid: +inf)
    keys = torch.rand(b, num_hypotheses, n, generator=generator, device=src.device)
    keys = keys.masked_fill(~valid[:, None], float("inf"))
    pick = keys.topk(3, dim=-1, largest=False).indices  # (B, H, 3)
    take = lambda x: torch.gather(
        x[:, None].expand(-1, num_hypotheses, -1, -1), 2, pick[..., None].expand(-1, -1, -1, 3)
    )
    R, t = kabsch(take(src), take(dst))  # (B, H, 3, 3), (B, H, 3)
    moved = src[:, None] @ R.transpose(-1, -2) + t[..., None, :]  # (B, H, N, 3)
    close = ((moved - dst[:, None]).norm(dim=-1) < threshold) & valid[:, None]
    best = close.sum(-1).argmax(-1)  # (B,)
    inl = close[torch.arange(b, device=src.device), best]
    R, t = kabsch(src, dst, inl.to(src.dtype))
    inl = ((src @ R.transpose(-1, -2) + t[:, None] - dst).norm(dim=-1) < threshold) & valid
    return R, t, inl


def verify_patch_pairs(
    scores: torch.Tensor,
    centres: torch.Tensor,
    nodes: torch.Tensor,
    num: int,
    threshold: float,
    *,
    candidates: int = 256,
    num_hypotheses: int = 1024,
    patch_valid: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> VerifiedPairs:
    """The ``num`` best patch pairs, those consistent with one rigid motion first.

    The ``candidates`` best-scoring pairs vote for a rigid motion (:func:`rigid_ransac`
    from the nodes to the lifted patch centres). Then every pair of the full score matrix
    within ``threshold`` of that motion ranks before every pair that is not, and by score
    inside each group.

    Args:
        scores: :math:`(B, P, N_c)` matching scores in ``[0, 1]`` (e.g. dual softmax).
        centres: :math:`(B, P, 3)` camera-frame centres of the image patches.
        nodes: :math:`(B, N_c, 3)` point nodes (cloud frame).
        num: pairs to return.
        threshold: metres, the consistency distance.
        candidates: pairs that vote (at least 3).
        num_hypotheses: RANSAC hypotheses.
        patch_valid: :math:`(B, P)` bool, patches with depth (the others never vote nor
            count as consistent).
        generator: RANSAC's draws.

    Returns:
        :class:`VerifiedPairs` with ``K = num``.

    Raises:
        ShapeError: bad shapes.
        ValueError: ``num`` or ``candidates`` out of range.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> nodes = torch.randn(1, 6, 3, generator=g)
        >>> centres = nodes + torch.tensor([0.0, 0.0, 3.0])  # patch i shows node i
        >>> scores = torch.eye(6)[None] * 0.5 + 0.1 * torch.rand(1, 6, 6, generator=g)
        >>> v = verify_patch_pairs(scores, centres, nodes, 6, 0.05, candidates=8, generator=g)
        >>> bool((v.patch_idx == v.node_idx).all()), bool(v.consistent.all())
        (True, True)
    """
    dims = check_shape(scores, "scores", ("B", "P", "Nc"))
    check_shape(centres, "centres", ("B", "P", 3), dims)
    check_shape(nodes, "nodes", ("B", "Nc", 3), dims)
    b, p, nc = scores.shape
    if not 1 <= num <= p * nc:
        raise ValueError(f"num: expected 1 <= num <= {p * nc}, got {num}")
    if not 3 <= candidates <= p * nc:
        raise ValueError(f"candidates: expected 3 <= candidates <= {p * nc}, got {candidates}")
    if patch_valid is None:
        patch_valid = torch.ones(b, p, dtype=torch.bool, device=scores.device)
    flat = scores.detach().flatten(1)
    top = flat.topk(candidates, dim=1).indices
    cp, cn = top // nc, top % nc
    src = torch.gather(nodes, 1, cn[..., None].expand(-1, -1, 3))
    dst = torch.gather(centres, 1, cp[..., None].expand(-1, -1, 3))
    ok = torch.gather(patch_valid, 1, cp)
    R, t, _ = rigid_ransac(
        src, dst, threshold, num_hypotheses=num_hypotheses, valid=ok, generator=generator
    )
    moved = nodes @ R.transpose(-1, -2) + t[:, None]  # (B, Nc, 3)
    dist = torch.cdist(centres, moved)  # (B, P, Nc)
    consistent = (dist < threshold) & patch_valid[..., None]
    key = flat + 2.0 * consistent.flatten(1).to(flat.dtype)  # scores <= 1: consistent first
    idx = key.topk(num, dim=1).indices
    return VerifiedPairs(idx // nc, idx % nc, torch.gather(consistent.flatten(1), 1, idx), R, t)


def refit_rigid(
    src: torch.Tensor,
    dst: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    radii: tuple[float, ...],
    *,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Refit a rigid motion on the pairs it maps close, over shrinking radii.

    For each radius ``r`` in turn: the valid pairs with ``||R s + t - d|| < r`` under the
    current motion are refit by :func:`kabsch`, which gives the next motion (a sample with
    fewer than 3 such pairs keeps its motion). A coarse start (e.g. the motion of
    :func:`verify_patch_pairs`, good to a few centimetres) thus tightens onto the pairs that
    agree with it, as in ICP with fixed correspondences.

    Args:
        src: :math:`(B, N, 3)` points (e.g. matched cloud points).
        dst: :math:`(B, N, 3)` their claimed images (e.g. the depth-lifted matched pixels).
        R: :math:`(B, 3, 3)` the starting motion.
        t: :math:`(B, 3)`.
        radii: metres, one refit per radius (e.g. ``(0.1, 0.06, 0.04)``).
        valid: :math:`(B, N)` bool, pairs that may be used (default: all).

    Returns:
        ``(R, t, inliers)``: the last motion, and :math:`(B, N)` bool, the valid pairs within
        the last radius of it.

    Raises:
        ShapeError: bad shapes.
        ValueError: empty ``radii`` or a non-positive radius.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> src = torch.randn(1, 50, 3, generator=g)
        >>> dst = src + torch.tensor([0.0, 0.0, 2.0])
        >>> dst[:, :10] += 0.5  # 20 % outliers
        >>> t0 = torch.tensor([[0.02, 0.0, 2.0]])  # 2 cm off
        >>> R, t, inl = refit_rigid(src, dst, torch.eye(3)[None], t0, (0.1, 0.05))
        >>> int(inl.sum()), bool(torch.allclose(t, torch.tensor([[0.0, 0.0, 2.0]]), atol=1e-5))
        (40, True)
    """
    dims = check_shape(src, "src", ("B", "N", 3))
    check_shape(dst, "dst", ("B", "N", 3), dims)
    check_shape(R, "R", ("B", 3, 3), dims)
    check_shape(t, "t", ("B", 3), dims)
    if not radii or not all(r > 0 for r in radii):
        raise ValueError(f"radii: expected one or more positive radii, got {radii!r}")
    if valid is None:
        valid = torch.ones(src.shape[:2], dtype=torch.bool, device=src.device)
    check_shape(valid, "valid", ("B", "N"), dims)
    dist = lambda R, t: (src @ R.transpose(-1, -2) + t[:, None] - dst).norm(dim=-1)
    close = lambda R, t, r: (dist(R, t) < r) & valid
    for r in radii:
        inl = close(R, t, r)
        R_fit, t_fit = kabsch(src, dst, inl.to(src.dtype))
        enough = inl.sum(-1) >= 3
        R = torch.where(enough[:, None, None], R_fit, R)
        t = torch.where(enough[:, None], t_fit, t)
    return R, t, close(R, t, radii[-1])
