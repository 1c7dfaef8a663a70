"""Batched PnP-RANSAC whose final pose is a differentiable :func:`~diffreg_ops.bpnp` solve.

Hypothesise-and-verify, batched over samples x hypotheses (no Python loop over either):
minimal sets of ``sample_size`` correspondences are drawn from a ``torch.Generator``, each is
solved in closed form (the better of a DLT and a plane homography, so planar scenes work),
every hypothesis is scored on all correspondences with the MSAC score
``sum_i min(e_i^2, threshold^2)`` (``e_i`` the reprojection error in pixels, points behind
the camera count as outliers), and the best one per sample is refined by
:func:`~diffreg_ops.bpnp` on its inliers, re-selecting the inliers after each refinement.
The last refinement is the returned pose, so it is differentiable wrt the inlier
correspondences (the inlier mask itself is a hard selection and carries no gradient).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ._checks import check_choice, check_correspondences, check_pose, check_shape
from ._pnp_init import initial_pose
from .pnp import Hessian, bpnp

__all__ = ["RansacSolution", "pnp_ransac"]


class RansacSolution(NamedTuple):
    """The result of :func:`pnp_ransac`.

    Attributes:
        R: :math:`(B, 3, 3)` rotations (``x_cam = R x + t``).
        t: :math:`(B, 3)` translations.
        rvec: :math:`(B, 3)` axis-angle of ``R``.
        inliers: :math:`(B, N)` bool, the correspondences the final pose was fitted to:
            those within ``threshold`` pixels of (and in front of) the previous round's pose.
        num_inliers: :math:`(B,)` int64 count of ``inliers``.
        cost: :math:`(B,)` the final :func:`bpnp` cost over the inliers (pixels squared).
        converged: :math:`(B,)` bool, the final refinement converged on at least 4 inliers.
    """

    R: torch.Tensor
    t: torch.Tensor
    rvec: torch.Tensor
    inliers: torch.Tensor
    num_inliers: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor


def _squared_errors(
    x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> torch.Tensor:
    """Squared reprojection errors (inf behind the camera); x (B,3,N), R (B,H,3,3) -> (B,H,N)."""
    X = R @ x[:, None] + t[..., None]
    z = X[:, :, 2]
    front = z > 0
    proj = (K[:, None, :2] @ X) / torch.where(front, z, torch.ones_like(z))[:, :, None]
    err = (proj - uv[:, None]).square().sum(2)
    return torch.where(front, err, torch.full_like(err, float("inf")))


def _draw_minimal_sets(
    B: int, H: int, N: int, k: int, device: torch.device, generator: torch.Generator | None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(B, H, k) indices, and where a set repeats an index (None: never).

    Small N: the top k of random keys, distinct by construction. Large N: drawn with
    replacement, the sets with a repeated index drawn again once; the few that still
    repeat one (about (k^2 / 2N)^2 of them, 2e-4 at N = 1000) are flagged for the caller
    to discard. No host sync (a redraw-until-distinct loop would cost one per pass)."""
    if N <= 256:
        keys = torch.rand(B, H, N, generator=generator, device=device)
        return keys.topk(k, dim=-1).indices, None

    def repeats(idx: torch.Tensor) -> torch.Tensor:
        s = idx.sort(-1).values
        return (s[..., 1:] == s[..., :-1]).any(-1)

    idx = torch.randint(0, N, (B, H, k), generator=generator, device=device)
    fresh = torch.randint(0, N, (B, H, k), generator=generator, device=device)
    idx = torch.where(repeats(idx)[..., None], fresh, idx)
    return idx, repeats(idx)


def pnp_ransac(
    points_3d: torch.Tensor,
    points_2d: torch.Tensor,
    K: torch.Tensor,
    *,
    threshold: float = 8.0,
    num_hypotheses: int = 1024,
    sample_size: int = 6,
    refine_rounds: int = 2,
    max_iters: int = 50,
    hessian: str = "exact",
    confidence: float = 0.999,
    round_size: int = 64,
    generator: torch.Generator | None = None,
    chunk_elements: int = 1 << 22,
    pose_init: tuple[torch.Tensor, torch.Tensor] | None = None,
    mask: torch.Tensor | None = None,
    draw: bool | None = None,
    weights: torch.Tensor | None = None,
) -> RansacSolution:
    """Batched PnP-RANSAC with a differentiable final refinement.

    Args:
        points_3d: :math:`(B, N, 3)` world points.
        points_2d: :math:`(B, N, 2)` pixels ``(u, v)``.
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` intrinsics.
        threshold: inlier threshold on the reprojection error, in pixels.
        num_hypotheses: the most minimal-set hypotheses drawn per sample.
        sample_size: correspondences per minimal set (>= 4; 6 or more lets the DLT work on
            non-planar scenes, 4-5 rely on the plane homography).
        refine_rounds: rounds of (bpnp on the inliers, re-select the inliers); >= 1.
        max_iters: Levenberg-Marquardt iterations of each refinement.
        hessian: ``"exact"`` or ``"gauss_newton"``, for the refinement's backward.
        confidence: hypotheses are drawn in rounds of ``round_size`` until, for every
            sample, an all-inlier minimal set has been drawn with this probability given the
            best inlier ratio so far (the standard adaptive stopping rule), or
            ``num_hypotheses`` is reached.
        round_size: hypotheses per round.
        generator: a ``torch.Generator`` on the points' device, for reproducible draws.
        chunk_elements: hypotheses are scored in chunks of about this many (sample,
            hypothesis, point) entries, which bounds the memory.
        pose_init: ``(R (B, 3, 3), t (B, 3))``, a pose found by other means (e.g. a
            rigid fit of depth-lifted matches, odometry): by default no hypotheses are
            drawn, and the refinement rounds start from this pose and its inliers.
        mask: :math:`(B, N)` bool, the correspondences that may be inliers (e.g. those a
            depth check kept); the others are never counted nor refined on, like
            non-finite ones. Default: all.
        draw: draw minimal-set hypotheses. Default: only without ``pose_init``. With
            ``pose_init`` and ``draw=True``, the given pose is scored as the first
            hypothesis, and a drawn one replaces it only where its MSAC score is lower
            (a rough pose that may be wrong, e.g. from coarse matches, cannot then keep
            the refinement away from a pose that more correspondences agree with).
        weights: :math:`(B, N)` non-negative confidences of the correspondences (e.g. match
            scores): the refinements fit the inliers with these :func:`bpnp` weights, and
            the last one is differentiable wrt them. The hypotheses are scored
            unweighted. Default: every inlier weighs 1.

    Returns:
        A :class:`RansacSolution`; gradients flow from ``R``, ``t``, ``rvec`` and ``cost`` to
        the inlier correspondences through :func:`bpnp`. Its poses have :func:`bpnp`'s
        dtype (the input's; float32 for half-precision input), also under autocast.

    Raises:
        ShapeError: wrong shapes, or fewer points than ``sample_size``.
        ValueError: non-float or mismatched dtypes/devices, or bad options.

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> x = torch.rand(2, 50, 3) + torch.tensor([0.0, 0.0, 4.0])
        >>> uv = (x @ K.T)[..., :2] / x[..., 2:]
        >>> uv[:, :10] += 100.0  # 20 % outliers
        >>> sol = pnp_ransac(x, uv, K, generator=torch.Generator().manual_seed(0))
        >>> sol.inliers.shape, sol.num_inliers.tolist()
        (torch.Size([2, 50]), [40, 40])
    """
    check_choice(hessian, "hessian", Hessian)  # (before the hypotheses, not at the refinement)
    if sample_size < 4:
        raise ValueError(f"sample_size: must be >= 4, got {sample_size}")
    dims, Kb = check_correspondences(
        points_3d, points_2d, K, min_points=sample_size, what=f"RANSAC (sample_size={sample_size})"
    )
    B, N = dims["B"], dims["N"]
    if not threshold > 0:
        raise ValueError(f"threshold: must be positive, got {threshold}")
    if num_hypotheses < 1 or refine_rounds < 1 or round_size < 1:
        raise ValueError("num_hypotheses, refine_rounds, round_size: must be >= 1")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: must be in (0, 1), got {confidence}")
    if pose_init is not None:
        check_pose(*pose_init, ("pose_init[0]", "pose_init[1]"), dims, points_3d, "points_3d")
    if draw is None:
        draw = pose_init is None
    elif not draw and pose_init is None:
        raise ValueError("draw: False needs a pose_init to refine from")
    if weights is not None:
        check_shape(weights, "weights", ("B", "N"), dims)
        if weights.dtype != points_3d.dtype or weights.device != points_3d.device:
            raise ValueError(
                f"weights: expected {points_3d.dtype} on {points_3d.device}, got "
                f"{weights.dtype} on {weights.device}"
            )
    if mask is not None:
        check_shape(mask, "mask", ("B", "N"), dims)
        if mask.dtype != torch.bool or mask.device != points_3d.device:
            raise ValueError(
                f"mask: expected bool on {points_3d.device}, got {mask.dtype} on {mask.device}"
            )
    dev, f64 = points_3d.device, torch.float64

    # (the hypotheses are scored in float32 on purpose: autocast must not lower it further)
    with torch.no_grad(), torch.autocast(dev.type, enabled=False):
        x = points_3d.detach().to(f64).transpose(1, 2)  # (B, 3, N)
        uv = points_2d.detach().to(f64).transpose(1, 2)
        Kd = Kb.detach().to(f64)
        usable = torch.isfinite(x).all(1) & torch.isfinite(uv).all(1)  # finite, not masked
        if mask is not None:
            usable = usable & mask
        x = torch.where(usable[:, None], x, torch.zeros_like(x))
        uv = torch.where(usable[:, None], uv, torch.zeros_like(uv))
        Kd = torch.where(torch.isfinite(Kd), Kd, torch.eye(3, dtype=f64, device=dev))
        # (a singular K, fx fy = 0, too: such a sample's hypotheses are meaningless, and the
        # final bpnp flags it)
        singular = (Kd[:, 0, 0] * Kd[:, 1, 1] == 0)[:, None, None]
        Kd = torch.where(singular, torch.eye(3, dtype=f64, device=dev), Kd)

        k, thr2 = sample_size, threshold * threshold
        n_valid = usable.sum(-1).clamp_min(1)
        # scoring in float32 (it only ranks hypotheses), with P = K [R | t] per hypothesis
        xh = torch.cat([x, torch.ones_like(x[:, :1])], 1).float()[:, None]  # (B, 1, 4, N)
        uvf = uv.float()[:, None]
        best_score = torch.full((B,), float("inf"), dtype=torch.float32, device=dev)
        best_count = torch.zeros(B, dtype=torch.long, device=dev)
        R0 = torch.eye(3, dtype=f64, device=dev).expand(B, 3, 3).clone()
        t0 = torch.zeros(B, 3, dtype=f64, device=dev)
        step = max(1, chunk_elements // max(1, B * N))

        def msac(P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """MSAC scores and inlier counts (B, H) of the projections P (B, H, 3, 4)."""
            H = P.shape[1]
            score = torch.empty(B, H, dtype=torch.float32, device=dev)
            count = torch.empty(B, H, dtype=torch.long, device=dev)
            for h0 in range(0, H, step):
                proj = P[:, h0 : h0 + step] @ xh  # (B, h, 3, N)
                z = proj[:, :, 2]
                ok = (z > 0) & usable[:, None]
                zs = torch.where(ok, z, torch.ones_like(z))
                err = (proj[:, :, 0] / zs - uvf[:, :, 0]).square() + (
                    proj[:, :, 1] / zs - uvf[:, :, 1]
                ).square()
                err = torch.where(ok, err, torch.full_like(err, float("inf")))
                score[:, h0 : h0 + step] = err.clamp_max(thr2).sum(-1)
                count[:, h0 : h0 + step] = (err < thr2).sum(-1)
            return score, count

        drawn = 0 if draw else num_hypotheses
        if pose_init is not None:
            R0 = pose_init[0].detach().to(device=dev, dtype=f64)
            t0 = pose_init[1].detach().to(device=dev, dtype=f64)
            if draw:  # the given pose is the hypothesis to beat
                s0, c0 = msac((Kd @ torch.cat([R0, t0[..., None]], -1)).float()[:, None])
                best_score, best_count = s0[:, 0], c0[:, 0]
        while drawn < num_hypotheses:
            H = min(round_size, num_hypotheses - drawn)
            idx, repeated = _draw_minimal_sets(B, H, N, k, dev, generator)  # (B, H, k)
            flat = idx.reshape(B, 1, H * k)
            xs = torch.gather(x, 2, flat.expand(B, 3, H * k)).reshape(B, 3, H, k).transpose(1, 2)
            us = torch.gather(uv, 2, flat.expand(B, 2, H * k)).reshape(B, 2, H, k).transpose(1, 2)
            Kh = Kd[:, None].expand(B, H, 3, 3).reshape(B * H, 3, 3)
            ones = torch.ones(B * H, k, dtype=f64, device=dev)
            Rh, th = initial_pose(
                xs.reshape(B * H, 3, k), us.reshape(B * H, 2, k), Kh, ones, fast=True
            )
            Rh, th = Rh.reshape(B, H, 3, 3), th.reshape(B, H, 3)
            P = (Kd[:, None] @ torch.cat([Rh, th[..., None]], -1)).float()  # (B, H, 3, 4)
            score, count = msac(P)
            if repeated is not None:  # (a set with a repeated index is not a minimal set)
                score = torch.where(repeated, float("inf"), score)
            s_best, h_best = score.min(-1)
            better = s_best < best_score
            ar = torch.arange(B, device=dev)
            R0 = torch.where(better[:, None, None], Rh[ar, h_best], R0)
            t0 = torch.where(better[:, None], th[ar, h_best], t0)
            best_count = torch.where(better, count[ar, h_best], best_count)
            best_score = torch.where(better, s_best, best_score)
            drawn += H
            # adaptive termination: enough draws for an all-inlier set with this confidence
            # (the one host sync of a round)
            ratio = (best_count.double() / n_valid).clamp(1e-12, 1 - 1e-12)
            needed = math.log(1 - confidence) / torch.log1p(-(ratio**k)).clamp_max(-1e-300)
            if bool((needed <= drawn).all()):
                break
        inliers = (_squared_errors(x, uv, Kd, R0[:, None], t0[:, None])[:, 0] < thr2) & usable

    weights_dtype = points_3d.dtype
    sol = None
    for round_ in range(refine_rounds):
        w = inliers.to(weights_dtype)
        last = round_ == refine_rounds - 1
        if weights is not None:
            w = w * (weights if last else weights.detach())
        if last:
            sol = bpnp(
                points_3d, points_2d, K, w, pose_init=(R0, t0), max_iters=max_iters, hessian=hessian
            )
        else:
            with torch.no_grad():
                sol = bpnp(
                    points_3d.detach(), points_2d.detach(), Kb.detach(), w,
                    pose_init=(R0, t0), max_iters=max_iters, hessian=hessian,
                )  # fmt: skip
        with torch.no_grad():
            ok = sol.converged
            R0 = torch.where(ok[:, None, None], sol.R.detach().to(f64), R0)
            t0 = torch.where(ok[:, None], sol.t.detach().to(f64), t0)
            if not last:
                err = _squared_errors(x, uv, Kd, R0[:, None], t0[:, None])[:, 0]
                inliers = torch.where(ok[:, None], (err < thr2) & usable, inliers)
    assert sol is not None  # refine_rounds >= 1
    return RansacSolution(sol.R, sol.t, sol.rvec, inliers, inliers.sum(-1), sol.cost, sol.converged)
