"""BPnP: batched Perspective-n-Point with exact implicit-function gradients.

Forward: minimise the weighted reprojection error in pixels

.. math:: C(R, t) = \\sum_i w_i \\,\\| \\pi(K (R x_i + t)) - u_i \\|^2

for every sample of a batch at once: closed-form initialisation (the better of a DLT and a
plane homography, see ``_pnp_init``) or ``pose_init``, Levenberg-Marquardt with per-sample
accept/reject and the local update ``R <- Exp(dw) R, t <- t + dt``, then undamped
Gauss-Newton polish steps, so that the gradient of ``C`` vanishes to working precision
(``_pnp_solver``).

Backward: the implicit function theorem in the 6-D tangent space at the solution
(``_pnp_backward``): one batched 6x6 solve and one closed-form vector-Jacobian product of
the stationarity condition, linear in N in time and memory. The backward is itself
differentiable (double backward), and the layer works under ``torch.compile`` and the
``torch.func`` transforms (docs/pnp.rst, "Compiled and transformed models").

This module validates the input, isolates invalid samples and holds the public API.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
from torch import nn

from ._checks import check_choice, check_correspondences, check_like, check_shape
from ._pnp_backward import BPnPFunction
from ._pnp_init import is_finite, traced

__all__ = ["BPnP", "PnPSolution", "bpnp"]

# the backward's Hessian; the arguments stay typed `str`, as callers pass configuration strings
Hessian = Literal["exact", "gauss_newton"]


class PnPSolution(NamedTuple):
    """The result of :func:`bpnp`.

    Attributes:
        R: :math:`(B, 3, 3)` camera-from-world rotations, ``x_cam = R x + t``.
        t: :math:`(B, 3)` translations.
        rvec: :math:`(B, 3)` axis-angle of ``R``.
        cost: :math:`(B,)` ``sum_i w_i ||pi(K (R x_i + t)) - u_i||^2`` at the solution, in
            pixels squared; ``inf`` where the sample's input is invalid.
        converged: :math:`(B,)` bool: the sample's input was valid, the solver reached a
            stationary point with all weighted points in front of the camera, and the pose
            is locally unique (well-conditioned Hessian). Where False, ``R`` and ``t`` are
            finite but meaningless and carry zero gradient.
    """

    R: torch.Tensor
    t: torch.Tensor
    rvec: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor


def _dummy_problem(N: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
    """A well-posed stand-in for samples with invalid input (so no NaN reaches the solver)."""
    i = torch.arange(N, dtype=dtype, device=device)
    x = torch.stack([torch.sin(1.3 * i), torch.cos(2.1 * i), 0.5 * torch.sin(0.7 * i + 1.0)], -1)
    uv = x[:, :2] / (x[:, 2:] + 5.0)
    return x, uv, torch.eye(3, dtype=dtype, device=device)


def bpnp(
    points_3d: torch.Tensor,
    points_2d: torch.Tensor,
    K: torch.Tensor,
    weights: torch.Tensor | None = None,
    *,
    pose_init: tuple[torch.Tensor, torch.Tensor] | None = None,
    max_iters: int = 50,
    polish_iters: int = 4,
    hessian: str = "exact",
) -> PnPSolution:
    """Batched PnP with exact implicit-function gradients.

    Minimises ``sum_i w_i ||pi(K (R x_i + t)) - u_i||^2`` over the pose for every sample of
    the batch (no Python loop over samples), and differentiates the minimiser exactly by the
    implicit function theorem: gradients flow from ``R``, ``t`` (and ``rvec``, ``cost``) to
    ``points_3d``, ``points_2d``, ``K`` and ``weights``. Computation is in float64 whatever
    the input dtype (and under ``torch.autocast``, which leaves float64 alone); the outputs
    come back in the input dtype, float32 for bfloat16 and float16 input.

    Args:
        points_3d: :math:`(B, N, 3)` world points, ``N >= 4``.
        points_2d: :math:`(B, N, 2)` pixels ``(u, v) = (column, row)``.
        K: :math:`(B, 3, 3)` or :math:`(3, 3)` pinhole intrinsics.
        weights: optional :math:`(B, N)` non-negative weights (default 1). A point of
            weight 0 may lie behind the camera; its weight then gets zero gradient (with
            any positive weight the sample would have no valid solution).
        pose_init: optional ``(R (B, 3, 3), t (B, 3))`` starting pose; default: closed-form
            (the better of a DLT and a plane homography per sample, so planar scenes work).
        max_iters: Levenberg-Marquardt iterations at most (the loop stops early when every
            sample has converged).
        polish_iters: undamped Gauss-Newton steps after LM (makes the solution stationary
            to round-off, which the implicit function theorem needs).
        hessian: ``"exact"`` (default; exact gradients) or ``"gauss_newton"`` (drops the
            second-order residual terms in the backward: cheaper, slightly biased).

    Returns:
        A :class:`PnPSolution` ``(R, t, rvec, cost, converged)``. Samples whose input is
        invalid (non-finite values, fewer than 4 positive weights) or whose geometry is
        degenerate (collinear or coincident points, points behind the camera) come back with
        ``converged=False``, finite ``R``, ``t`` and zero gradient; the other samples are
        unaffected. A singular K (``fx fy = 0``) counts as invalid input.

        The backward is differentiable again (``create_graph=True``: exact second
        derivatives with ``hessian="exact"``), and ``torch.func.grad``, ``jacrev``,
        ``jacfwd`` and ``vmap`` apply. If the iteration budget runs out with samples
        unconverged while a gradient is wanted, a ``UserWarning`` says how many (they get
        a zero gradient). Under ``torch.compile`` and ``torch.func`` a negative weight
        cannot raise (that would need a host sync): its sample comes back unconverged.

    Raises:
        ShapeError: wrong ranks or sizes, mismatched ``B`` or ``N``, or ``N < 4``.
        ValueError: non-float dtypes, dtype/device mismatch, negative weights, or an
            unknown ``hessian``.

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> x = torch.rand(2, 20, 3) + torch.tensor([0.0, 0.0, 4.0])
        >>> uv = (x @ K.T)[..., :2] / x[..., 2:]
        >>> sol = bpnp(x, uv, K)
        >>> sol.R.shape, sol.t.shape, sol.converged.tolist()
        (torch.Size([2, 3, 3]), torch.Size([2, 3]), [True, True])
    """
    check_choice(hessian, "hessian", Hessian)
    dims, Kb = check_correspondences(points_3d, points_2d, K, min_points=4, what="PnP")
    B, N = dims["B"], dims["N"]
    # (under torch.compile and torch.func no check may read a value: see _check_weights)
    trace = traced()
    if weights is not None:
        check_shape(weights, "weights", ("B", "N"), dims)
        check_like(weights, "weights", points_3d, "points_3d")
        if not trace and bool((weights < 0).any()):
            raise ValueError("weights: must be non-negative")
    if max_iters < 0 or polish_iters < 0:
        raise ValueError("max_iters, polish_iters: must be non-negative")
    if pose_init is not None:
        check_shape(pose_init[0], "pose_init[0]", ("B", 3, 3), dims)
        check_shape(pose_init[1], "pose_init[1]", ("B", 3), dims)

    dtype, dev, f64 = points_3d.dtype, points_3d.device, torch.float64
    x, uv = (points_3d, points_2d) if dtype == f64 else (points_3d.to(f64), points_2d.to(f64))
    # a single K stays an expanded view (the solver then builds its constants once)
    Kd = K.to(f64).expand(B, 3, 3) if K.dim() == 2 else Kb.to(f64)
    w = None if weights is None else weights.to(f64)  # None: unit weights (no multiplies)

    # samples with invalid input are replaced by a well-posed stand-in and flagged: a sum
    # is non-finite where an input is (or where the sum overflows, at |values| ~ 1e308,
    # which is flagged too), one pass over each input; K / (fx fy) is where K is singular
    with torch.no_grad():
        probe = x.sum((1, 2)) + uv.sum((1, 2)) + Kd.sum((1, 2)) / (Kd[:, 0, 0] * Kd[:, 1, 1])
        if w is not None:
            probe = probe + w.sum(-1)
        valid = is_finite(probe)
        if w is not None:
            valid = valid & ((w > 0).sum(-1) >= 4)
            if trace:  # (a negative weight, where it cannot raise: an invalid sample)
                valid = valid & (w >= 0).all(-1)
        # (one host sync in eager: the substitution below is skipped when all are valid)
        all_valid = not trace and bool(valid.all())
    if not all_valid:
        dx, duv, dK = _dummy_problem(N, f64, dev)
        x = torch.where(valid[:, None, None], x, dx)
        uv = torch.where(valid[:, None, None], uv, duv)
        Kd = torch.where(valid[:, None, None], Kd, dK)
        if w is not None:
            w = torch.where(valid[:, None], w, torch.ones_like(w))
    R0 = t0 = None  # None: the closed-form initialisation, run by the solver
    if pose_init is not None:
        with torch.no_grad():
            R0, t0 = pose_init[0].detach().to(f64), pose_init[1].detach().to(f64)
            ok = torch.isfinite(R0).flatten(1).all(-1) & torch.isfinite(t0).all(-1) & valid
            R0 = torch.where(ok[:, None, None], R0, torch.eye(3, dtype=f64, device=dev))
            t0 = torch.where(ok[:, None], t0, torch.zeros_like(t0))

    # the cost at the solution comes out of the solver, differentiable (envelope theorem);
    # samples that run out of iterations get a zero gradient: warn when one is wanted
    warn = torch.is_grad_enabled() and any(
        a is not None and a.requires_grad for a in (points_3d, points_2d, K, weights)
    )
    R, t, rvec, cost, converged, _, _ = BPnPFunction.apply(
        x, uv, Kd, w, R0, t0, max_iters, polish_iters, hessian, warn
    )
    if not all_valid:
        converged = converged & valid
        R = torch.where(valid[:, None, None], R, torch.eye(3, dtype=f64, device=dev))
        t = torch.where(valid[:, None], t, torch.zeros_like(t))
        rvec = torch.where(valid[:, None], rvec, torch.zeros_like(rvec))
        cost = torch.where(valid, cost, torch.full_like(cost, float("inf")))
    # half-precision input comes back in float32: a pose rounded to 8 or 11 bits would lose
    # the accuracy of the float64 solve for nothing
    out = dtype if dtype in (torch.float32, f64) else torch.float32
    if out != f64:
        R, t, rvec, cost = R.to(out), t.to(out), rvec.to(out), cost.to(out)
    return PnPSolution(R, t, rvec, cost, converged)


class BPnP(nn.Module):
    """:func:`bpnp` as a module holding the solver options.

    Args:
        max_iters: Levenberg-Marquardt iterations at most.
        polish_iters: undamped Gauss-Newton steps after LM.
        hessian: ``"exact"`` or ``"gauss_newton"`` (for the backward).

    Example:
        >>> layer = BPnP()
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> x = torch.rand(1, 10, 3) + torch.tensor([0.0, 0.0, 4.0])
        >>> layer(x, (x @ K.T)[..., :2] / x[..., 2:], K).t.shape
        torch.Size([1, 3])
    """

    def __init__(self, max_iters: int = 50, polish_iters: int = 4, hessian: str = "exact") -> None:
        super().__init__()
        check_choice(hessian, "hessian", Hessian)
        self.max_iters = max_iters
        self.polish_iters = polish_iters
        self.hessian = hessian

    def forward(
        self,
        points_3d: torch.Tensor,
        points_2d: torch.Tensor,
        K: torch.Tensor,
        weights: torch.Tensor | None = None,
        pose_init: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> PnPSolution:
        return bpnp(
            points_3d,
            points_2d,
            K,
            weights,
            pose_init=pose_init,
            max_iters=self.max_iters,
            polish_iters=self.polish_iters,
            hessian=self.hessian,
        )

    def extra_repr(self) -> str:
        return (
            f"max_iters={self.max_iters}, polish_iters={self.polish_iters}, "
            f"hessian={self.hessian!r}"
        )
