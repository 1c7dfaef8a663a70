"""The BPnP backward: the implicit function theorem at the solver's solution.

At a stationary pose, ``g(xi; theta) = dC/dxi = 0`` (``xi = (dw, dt)`` in the camera-frame
chart, ``theta`` = points, pixels, K, weights). With ``H = dg/dxi`` the exact Hessian
(second-order residual terms included) and the output's upstream gradient ``G_xi`` in the
tangent space, ``v = H^{-1} G_xi`` and ``dL/dtheta = -d/dtheta (v . g(0; theta))``: one
batched 6x6 solve (:func:`pose_vjp`) and one closed-form vector-Jacobian product of the
stationarity condition (:func:`stationarity_vjp`), linear in N in time and memory. The
cost's gradient is the envelope theorem's: its pose term vanishes at a stationary point.

The first-order backward of an eager call is written in closed form inside inference
mode, for speed (:func:`pose_vjp`). Where the backward must itself be differentiable
(``create_graph=True``), or runs under ``torch.func`` or ``torch.compile``, the same closed
forms run in out-of-place ops on the inputs and on the saved solution
(:func:`pose_vjp_pure`): differentiating them, autograd reaches the inputs through the pose
by calling :class:`BPnPFunction`'s backward again, which gives the second-order terms of
the implicit function theorem (double backward).
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import torch

from ._pnp_init import traced
from ._pnp_solver import HAT, VEE, Solution, homogeneous, solve

__all__ = [
    "BPnPFunction",
    "Geometry",
    "Needs",
    "Upstream",
    "exact_hessian",
    "geometry",
    "geometry_at",
    "geometry_pure",
    "pose_jvp_pure",
    "pose_vjp",
    "pose_vjp_pure",
    "stationarity_vjp",
    "stationarity_vjp_pure",
]

# ------------------------------------------------------------------ residuals and derivatives
#
# All derivatives are taken in the camera-frame chart
#     X(xi) = Exp(dw) (R x + t) + dt,   i.e.   R <- Exp(dw) R,  t <- Exp(dw) t + dt,
# in which the residual Jacobian has a closed form in the normalised coordinates
# (x_n, y_n) = (X/Z, Y/Z). With e = (u - cx, v - cy) and d pi / dX = [[fx, s, -e_u],
# [0, fy, -e_v]] / Z, the rows of d pi / d xi = (d pi / dX) [-[X]_x, I] are
#     J_u = (-y_n e_u - s, fx + x_n e_u, s x_n - fx y_n, fx/Z, s/Z, -e_u/Z)
#     J_v = (-y_n e_v - fy, x_n e_v, fy x_n, 0, fy/Z, -e_v/Z).


class Geometry(NamedTuple):
    """Per-point quantities at a pose, shared by the second-order terms and the VJP."""

    # points are laid out last, (B, k, N), so elementwise work vectorises along N; the
    # rows come as views too (every indexing op costs a dispatch)
    inv_z: torch.Tensor  # (B, N), 1/|Z| (clamped; the callers check cheirality)
    iz_col: torch.Tensor  # (B, 1, N) the same
    n: torch.Tensor  # (B, 3, N) (X/Z, Y/Z, 1)
    n_xy: torch.Tensor  # (B, 2, N) its first two rows
    xn: torch.Tensor  # (B, N)
    yn: torch.Tensor  # (B, N)
    r: torch.Tensor  # (B, 2, N) residual (u, v) - (u, v)_obs
    p: torch.Tensor  # (B, 3, N) Z (d pi / dX)^T r = (fx r_u, s r_u + fy r_v, -(e . r))
    p_rows: tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # its rows, (B, N) each
    left: torch.Tensor  # (B, 4, N) (x_n, y_n, 1, 1/|Z|)
    # the buffer p lives in (for _second_order_terms, which fills the rest)
    right: torch.Tensor  # (B, 9, N) (n x p, p / |Z|, p)
    cross_rows: tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # rows 0-2 of `right`
    pz: torch.Tensor  # (B, 3, N) rows 3-5 of `right`
    K2: torch.Tensor  # (B, 2, 2) [[fx, s], [0, fy]]
    front: torch.Tensor | None = None  # (B, N) Z > 0, where known (see stationarity_vjp)


def geometry(
    x: torch.Tensor, uv_obs: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> Geometry:
    """The :class:`Geometry` of the points at the pose ``(R, t)``.

    Args:
        x: :math:`(B, 3, N)` world points, points last.
        uv_obs: :math:`(B, 2, N)` observed pixels.
        K: :math:`(B, 3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` rotations.
        t: :math:`(B, 3)` translations.

    Returns:
        The geometry, with ``front`` (which points have ``Z > 0``) set.
    """
    B, _, N = x.shape
    X = torch.baddbmm(t[:, :, None], R, x)
    # (bool-mask ops are several times slower than arithmetic on CPU, so none here: points
    # behind the camera get a finite stand-in depth |Z|; the callers check cheirality)
    left = x.new_empty(B, 4, N)
    n_xy, one, iz_col = left.split_with_sizes([2, 1, 1], 1)
    torch.abs(X[:, 2:], out=iz_col).clamp_min_(1e-12).reciprocal_()
    one.fill_(1.0)
    torch.mul(X[:, :2], iz_col, out=n_xy)
    return geometry_at(left, K, uv_obs=uv_obs)._replace(front=X[:, 2] > 0)


def geometry_at(
    left: torch.Tensor,
    K: torch.Tensor,
    r: torch.Tensor | None = None,
    uv_obs: torch.Tensor | None = None,
) -> Geometry:
    """The geometry from ``left = (x_n, y_n, 1, 1/|Z|)`` (B, 4, N) and the residual ``r``
    (B, 2, N), or with ``r`` None the pixels ``uv_obs`` (B, 2, N) it is computed from."""
    B, _, N = left.shape
    n_xy, iz_col = left[:, :2], left[:, 3:]
    xn, yn, _, inv_z = left.unbind(1)
    # (elementwise, not bmm: small-matrix bmm is slow, worse with out=)
    K2 = K[:, :2, :2].triu()  # (the model reads fx, s, fy, cx, cy of K, nothing else)
    fx, s, _, fy = K2.reshape(B, 4).split_with_sizes([1, 1, 1, 1], 1)
    if r is None:
        assert uv_obs is not None
        # r = e - uv_obs + (cx, cy) with e = K_2 n_xy = (u - cx, v - cy) of the projection
        r = left.new_empty(B, 2, N)
        ru, rv = r.unbind(1)
        torch.mul(xn, fx, out=ru).addcmul_(yn, s)
        torch.mul(yn, fy, out=rv)
        r.sub_(uv_obs).add_(K[:, :2, 2:])
    else:
        ru, rv = r.unbind(1)
    right = left.new_empty(B, 9, N)
    cross, pz, p = right.split_with_sizes([3, 3, 3], 1)
    p0, p1, p2 = p.unbind(1)
    c0, c1, c2 = cross.unbind(1)
    torch.mul(ru, fx, out=p0)
    torch.mul(rv, fy, out=p1).addcmul_(ru, s)
    # p_z = -(e . r) = -(n_xy . p_xy), as e = K_2 n_xy and p_xy = K_2^T r
    torch.mul(xn, p0, out=p2).addcmul_(yn, p1).neg_()
    return Geometry(
        inv_z,
        iz_col,
        left[:, :3],
        n_xy,
        xn,
        yn,
        r,
        p,
        (p0, p1, p2),
        left,
        right,
        (c0, c1, c2),
        pz,
        K2,
    )


def _jacobian(K: torch.Tensor, g: Geometry) -> tuple[torch.Tensor, torch.Tensor]:
    """The two (B, 6, N) residual Jacobian rows (u and v) wrt xi in the camera chart."""
    fx, fy, s = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 1, None]
    iz, xn, yn = g.inv_z, g.xn, g.yn
    eu, ev = xn * fx + yn * s, yn * fy  # (u - cx, v - cy) of the projection
    shape = iz.shape
    ju = [-yn * eu - s, fx + xn * eu, s * xn - fx * yn, fx * iz, s * iz, -eu * iz]
    jv = [-yn * ev - fy, xn * ev, fy * xn, torch.zeros_like(iz), fy * iz, -ev * iz]
    Ju = torch.stack([torch.broadcast_to(c, shape) for c in ju], 1)
    Jv = torch.stack([torch.broadcast_to(c, shape) for c in jv], 1)
    return Ju, Jv


def exact_hessian(
    x: torch.Tensor,
    uv_obs: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
) -> torch.Tensor:
    """The exact Hessian of the cost wrt ``xi`` (camera-frame chart) at ``xi = 0``, (B, 6, 6).

    ``x`` (B, 3, N) and ``uv_obs`` (B, 2, N) are laid out points-last.
    ``H = sum_i 2 w_i [J_i^T J_i + M_i]`` where ``M_i`` is the Hessian of ``r_i . q_i(xi)``
    and ``q_i`` is the second-order part of the residual:

    * through the rotation, ``Exp(dw) X = X + dw x X + 1/2 dw x (dw x X)``: with
      ``c = (d pi / dX)^T r`` (note ``c . X = 0``, the projection is scale invariant) this
      adds ``sym(c X^T)`` to the rotation block;
    * through the projection, ``sum_k r_k d^2 pi_k / dX^2 = e_z a^T + a e_z^T`` with
      ``a = (-m_0, -m_1, r . e) / Z^2`` and ``m = (fx r_u, s r_u + fy r_v)``; with
      ``L = dX / dxi = [-[X]_x, I]`` and ``L^T d = [X x d; d]`` this adds
      ``(L^T e_z)(L^T a)^T + (L^T a)(L^T e_z)^T``.
    """
    g = geometry(x, uv_obs, K, R, t)
    Ju, Jv = _jacobian(K, g)
    w2 = (2.0 * w)[:, None, :]
    H = (Ju * w2) @ Ju.transpose(1, 2) + (Jv * w2) @ Jv.transpose(1, 2)
    return H + _second_order_terms(K, w, g)


def _second_order_terms(K: torch.Tensor, w: torch.Tensor | None, g: Geometry) -> torch.Tensor:
    """``sum_i 2 w_i M_i``: the exact Hessian minus the Gauss-Newton one, (B, 6, 6).

    With ``n = (x_n, y_n, 1)`` and ``p`` of :class:`Geometry`: ``c = p / Z``,
    ``c X^T = p n^T``, ``a = -p / Z^2`` and ``beta = [X x a; a] = -(1/Z) [n x p; p / Z]``;
    the rows ``(Y, -X, 1) / Z``-weighted sums of ``[n x p; p/Z]`` and the moments
    ``sum 2 w p n^T`` all come from one bmm of ``(x_n, y_n, 1, 1/Z)`` against
    ``[n x p; p/Z; p]``."""
    B = g.left.shape[0]
    xn, yn = g.xn, g.yn
    p0, p1, p2 = g.p_rows
    c0, c1, c2 = g.cross_rows
    torch.mul(yn, p2, out=c0).sub_(p1)  # n x p
    torch.addcmul(p0, xn, p2, value=-1.0, out=c1)
    torch.mul(xn, p1, out=c2).addcmul_(yn, p0, value=-1.0)
    torch.mul(g.p, g.iz_col, out=g.pz)
    left = g.left if w is None else g.left * w[:, None]  # (x_n, y_n, 1, 1/Z), weighted
    T = torch.bmm(left, g.right.mT)  # (B, 4, 9)
    return (T.view(B, 36) @ _SECOND_ORDER_MAP.to(T)).view(B, 6, 6)


def _assemble_second_order(T: torch.Tensor) -> torch.Tensor:
    """M (B, 6, 6) from ``T = sum w (x_n, y_n, 1, 1/Z) [n x p; p/Z; p]^T`` (B, 4, 9): rows
    0, 1, 5 of ``alpha beta^T`` are ``-T[1], T[0], -T[3]`` (first six columns), and
    ``sum p n^T`` is ``T[:3, 6:9]^T``; with the factor 2 of ``2 w``."""
    T = 2.0 * T
    ab = T.new_zeros(T.shape[0], 6, 6)
    ab[:, 0] = -T[:, 1, :6]
    ab[:, 1] = T[:, 0, :6]
    ab[:, 5] = -T[:, 3, :6]
    M = ab + ab.transpose(-1, -2)
    cX = T[:, :3, 6:9]  # cX^T: [j, i] = sum 2 w n_j p_i
    M[:, :3, :3] += 0.5 * (cX + cX.transpose(-1, -2))
    return M


# the assembly is linear in T: applied as one (36, 36) matrix
_SECOND_ORDER_MAP = _assemble_second_order(torch.eye(36, dtype=torch.float64).view(36, 4, 9)).view(
    36, 36
)


class Needs(NamedTuple):
    """Which gradients :func:`stationarity_vjp` computes (the others come back None)."""

    points_3d: bool = True
    points_2d: bool = True
    K: bool = True
    weights: bool = True


_EVERY = Needs()


def stationarity_vjp(
    g: Geometry,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    v: torch.Tensor,
    needs: Needs = _EVERY,
    cost_grad: torch.Tensor | None = None,
    out: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """Closed-form gradient of ``S = sum_b v_b . g_b`` wrt (points, pixels, K, w).

    Args:
        g: the :class:`Geometry` at the pose ``R`` (and its ``t``).
        K: :math:`(B, 3, 3)` intrinsics.
        w: :math:`(B, N)` weights, or None for unit weights (its gradient is then None).
        R: :math:`(B, 3, 3)` the rotation at which ``g`` was computed.
        v: :math:`(B, 6)` the tangent-space vector ``(v_w, v_t)``.
        needs: the gradients to compute; the others come back None.
        cost_grad: optional :math:`(B,)`: the gradient is then that of
            ``S + sum_b cost_grad_b C_b`` (``C`` the cost, its partial derivatives at the
            fixed pose: ``dC/dw = |r|^2``, ``dC/du_obs = -2 w r``, ``dC/dX = 2 w c``).
        out: optional :math:`(B, N, 3)` and :math:`(B, N, 2)` tensors to write the
            gradients wrt the points and the pixels to (where they are needed).

    Returns:
        The gradients wrt the points :math:`(B, N, 3)`, the pixels :math:`(B, N, 2)`, K
        :math:`(B, 3, 3)` and the weights :math:`(B, N)`, or None each.

    Per point ``S_i = 2 w_i r_i . q_i`` with ``q = D a``, ``D = d pi / dX`` and
    ``a = v_w x X + v_t``; so ``dS/dw = 2 r . q``, ``dS/du_obs = -2 w q`` and
    ``dS/dX = 2 w (D^T q + G a - v_w x c)`` with ``c = D^T r`` and
    ``G = sum_k r_k d^2 pi_k / dX^2 = e_z a_c^T + a_c e_z^T``; ``dS/dx = R^T dS/dX``.
    In the variables of :class:`Geometry` (``b = a / Z``, ``c = p / Z``,
    ``a_c = -p / Z^2``): ``q = K_2 (b_{xy} - n_{xy} b_z)`` and
    ``dS/dX = (2 w / Z) ([K_2^T q; -e . q] - p b_z - v_w x p - e_z (p . b))``.
    The intrinsics enter through ``pi`` and ``D`` (fx, s, cx, fy, cy; the other entries of
    K are not used by the model and get zero). The tests check it against autograd through a
    plain restatement of ``S``.
    """
    p = g.p
    B, _, N = g.left.shape
    Awt = (v @ _HAT_T.to(v)).view(B, 3, 4)  # [hat(v_w) | v_t]
    b = torch.bmm(Awt, g.left)  # (v_w x X + v_t) / Z = v_w x n + v_t / Z
    bxy, bz = b.split_with_sizes([2, 1], 1)
    d = torch.addcmul(bxy, g.n_xy, bz, value=-1.0)  # q = K_2 d
    w2: torch.Tensor | float = 2.0 if w is None else (2.0 * w)[:, None]
    gc = None if cost_grad is None else cost_grad[:, None, None]
    grad_x = grad_uv = gK = grad_w = None
    # with unit weights and no cost gradient, dS/du_obs = -2 q: q is then computed times
    # -2 straight into the (B, N, 2) layout of that gradient (one bmm, no extra pass)
    direct_uv = w is None and gc is None and needs.points_2d
    if direct_uv:
        q_pf = g.left.new_empty(B, N, 2) if out is None else out[1]
        grad_uv = torch.bmm(d.mT, -2.0 * g.K2.mT, out=q_pf)
    q = None if direct_uv and not needs.K else g.K2 @ d
    if needs.weights and w is not None and q is not None:
        qw = q if gc is None else torch.addcmul(q, g.r, gc, value=0.5)
        grad_w = 2.0 * (g.r * qw).sum(1)
        # a point behind the camera (it has weight 0 in a converged sample) gets zero
        # gradient: with any positive weight the sample would have no valid solution, and
        # its residual is that of a stand-in depth |Z|
        if g.front is not None:
            grad_w = grad_w * g.front
    if needs.points_2d and not direct_uv and q is not None:
        qu = q if gc is None else torch.addcmul(q, g.r, gc)
        # one strided pass writes the (B, N, 2) layout
        grad_uv = q.new_empty(B, N, 2) if out is None else out[1]
        ws = -w2.transpose(1, 2) if isinstance(w2, torch.Tensor) else -w2
        torch.mul(qu.transpose(1, 2), ws, out=grad_uv)
    if needs.points_3d:
        # -G, accumulated in place (the sign goes on R): v_w x p + p b_z
        G = torch.bmm(Awt[:, :, :3], p).addcmul_(p, bz)
        if gc is not None:
            G.addcmul_(p, gc, value=-1.0)
        # - [K_2^T q; -e . q] with K_2^T q = K_2^T K_2 d =: u and e . q = n_xy . u; + p . b
        u = (g.K2.mT @ g.K2) @ d
        Gxy, G2 = G.split_with_sizes([2, 1], 1)
        Gxy.sub_(u)
        G2.add_(torch.linalg.vecdot(g.n_xy, u, dim=1)[:, None])
        G2.add_(torch.linalg.vecdot(p, b, dim=1)[:, None])
        if w is None:  # (the factor -2 goes on R)
            G *= g.iz_col
            R = -2.0 * R
        else:
            G *= (g.inv_z * (-2.0 * w))[:, None]
        if out is None:
            grad_x = G.transpose(1, 2) @ R
        else:
            grad_x = torch.bmm(G.transpose(1, 2), R, out=out[0])
    if needs.K and q is not None:
        left = torch.cat([q, g.r], 1)
        if isinstance(w2, torch.Tensor):
            left = left * w2
        P = (2.0 if w is None else 1.0) * (left @ torch.cat([g.n, d], 1).transpose(1, 2))
        gK = torch.zeros_like(K)
        gK[:, 0, 0] = P[:, 0, 0] + P[:, 2, 3]
        gK[:, 0, 1] = P[:, 0, 1] + P[:, 2, 4]
        gK[:, 0, 2] = P[:, 0, 2]
        gK[:, 1, 1] = P[:, 1, 1] + P[:, 3, 4]
        gK[:, 1, 2] = P[:, 1, 2]
        if gc is not None:
            gc1 = gc[:, 0]
            gK[:, 0] += gc1 * P[:, 2, :3]
            gK[:, 1, 1:] += gc1 * P[:, 3, 1:3]
    return grad_x, grad_uv, gK, grad_w


def _hat_t_basis() -> torch.Tensor:
    """(6, 12) with ``(v @ basis).view(3, 4) == [hat(v[:3]) | v[3:]]``."""
    E = torch.zeros(6, 3, 4, dtype=torch.float64)
    E[:3, :, :3] = HAT.view(3, 3, 3)
    E[3:, :, 3] = torch.eye(3, dtype=torch.float64)
    return E.reshape(6, 12)


_HAT_T = _hat_t_basis()


def _log_jacobian_t(phi: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """``J^T g`` for ``J = d log(Exp(dw) Exp(phi)) / d dw = J_l^{-1}(phi)`` (the inverse left
    Jacobian of SO(3)): ``J^T = I + [phi]_x / 2 + c [phi]_x^2`` with
    ``c = (1 - (th / 2) cot(th / 2)) / th^2`` (1/12 at 0, finite up to pi)."""
    th2 = (phi * phi).sum(-1, keepdim=True)
    small = th2 < 1e-6
    th = torch.where(small, torch.ones_like(th2), th2).sqrt()
    half = 0.5 * th
    c_big = (1.0 - half * torch.cos(half) / torch.sin(half)) / torch.where(small, 1.0, th2)
    c = torch.where(small, 1.0 / 12.0 + th2 / 720.0, c_big)
    pg = torch.linalg.cross(phi, g)
    return g + 0.5 * pg + c * torch.linalg.cross(phi, pg)


class Upstream(NamedTuple):
    """The upstream gradients of :func:`~diffreg_ops.bpnp`'s outputs (None: not used)."""

    R: torch.Tensor | None  # (B, 3, 3)
    t: torch.Tensor | None  # (B, 3)
    rvec: torch.Tensor | None  # (B, 3)
    cost: torch.Tensor | None  # (B,)


def pose_vjp(
    x: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    sol: Solution,
    upstream: Upstream,
    needs: Needs,
    hessian: str,
) -> tuple[torch.Tensor | None, ...]:
    """The gradients of the solution ``sol`` wrt the points, pixels, K and the weights.

    Args:
        x: :math:`(B, 3, N)` the points the solver ran on, points last (a view).
        uv: :math:`(B, 2, N)` the pixels.
        K: :math:`(B, 3, 3)` intrinsics.
        w: :math:`(B, N)` weights, or None for unit weights.
        sol: the solver's :class:`~diffreg_ops._pnp_solver.Solution`; where ``sol.rows`` is
            not None the geometry is read from them, else computed afresh.
        upstream: the outputs' upstream gradients.
        needs: the gradients to compute.
        hessian: ``"exact"`` or ``"gauss_newton"`` (drops the second-order terms).

    Returns:
        The gradients wrt the points :math:`(B, N, 3)`, the pixels :math:`(B, N, 2)`, K
        :math:`(B, 3, 3)` and the weights :math:`(B, N)` (None where not needed), made
        outside inference mode.
    """
    R, t, rvec, converged = sol.R, sol.t, sol.rvec, sol.converged
    grad_R, grad_t, grad_rvec, grad_cost = upstream
    # (inference mode: faster dispatch of the ~150 small ops; the gradients wrt the
    # points are written to tensors made outside it, those wrt K and w cloned out)
    B, _, N = x.shape
    out = (x.new_empty(B, N, 3), x.new_empty(B, N, 2))
    with torch.inference_mode():  # (only ever eager: see BPnPFunction.backward)
        if sol.rows is None:
            geo = geometry(x, uv, K, R, t)
        else:  # the solver's rows at the solution: (x_n, y_n, 1, 1/|Z|) first, r last
            geo = geometry_at(sol.rows[:, :4], K, r=sol.rows[:, 9:])
        if grad_R is None and grad_t is None and grad_rvec is None:
            v = torch.zeros_like(t).repeat(1, 2)
        else:
            # upstream gradient in the tangent space: dR = [dw]_x R, dt = dw x t + dt
            #   ->  dL/dw = vee(G_R R^T - R G_R^T) + t x G_t,  dL/dt = G_t
            g_w = torch.zeros_like(t)
            if grad_R is not None:
                g_w = (grad_R @ R.mT).flatten(1) @ VEE.to(R)
            if grad_rvec is not None:
                g_w = g_w + _log_jacobian_t(rvec, grad_rvec)
            if grad_t is None:
                g_xi = torch.cat([g_w, torch.zeros_like(t)], -1)
            else:
                g_xi = torch.cat([g_w + torch.linalg.cross(t, grad_t), grad_t], -1)
            if hessian == "exact":
                H = sol.hess_gn + _second_order_terms(K, w, geo)
            else:
                H = sol.hess_gn
            step, info = torch.linalg.solve_ex(H, g_xi[..., None])
            # samples that did not converge (or whose exact Hessian is singular) get zero
            # gradient: every term of the vjp is a multiple of v or of the cost's
            # upstream gradient, and the geometry is finite; the minus sign is the
            # implicit function theorem's
            v = torch.where(((info == 0) & converged)[:, None], step[..., 0], 0.0).neg_()
        if grad_cost is not None:
            grad_cost = torch.where(converged, grad_cost, 0.0)
        grads = stationarity_vjp(geo, K, w, R, v, needs, grad_cost, out)
    return tuple(g if g is None or not g.is_inference() else g.clone() for g in grads)


# ------------------------------------------------------------------ the differentiable path
#
# The same closed forms as above, in out-of-place ops on the inputs themselves and on the
# solution (the saved outputs of BPnPFunction), so that autograd can differentiate the
# backward: its dependence on the inputs through the pose is routed through the Function
# again, which gives the second-order terms of the implicit function theorem. torch.func
# transforms and torch.compile run this path too (no out=, no in-place, no inference mode).


def geometry_pure(
    x: torch.Tensor, uv_obs: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> Geometry:
    """:func:`geometry` in out-of-place ops, with the second-order rows (``right``) filled.

    Args:
        x: :math:`(B, 3, N)` world points, points last.
        uv_obs: :math:`(B, 2, N)` observed pixels.
        K: :math:`(B, 3, 3)` intrinsics.
        R: :math:`(B, 3, 3)` rotations.
        t: :math:`(B, 3)` translations.

    Returns:
        The geometry, ``front`` set.
    """
    X = R @ x + t[:, :, None]
    Z = X[:, 2:]
    iz_col = Z.abs().clamp_min(1e-12).reciprocal()  # (stand-in depth |Z|, as geometry())
    n_xy = X[:, :2] * iz_col
    left = torch.cat([n_xy, torch.ones_like(iz_col), iz_col], 1)
    xn, yn = n_xy.unbind(1)
    K2 = K[:, :2, :2].triu()
    r = K2 @ n_xy + K[:, :2, 2:] - uv_obs
    p_xy = K2.mT @ r
    p0, p1 = p_xy.unbind(1)
    p2 = -(xn * p0 + yn * p1)
    p = torch.stack([p0, p1, p2], 1)
    cross_rows = (yn * p2 - p1, p0 - xn * p2, xn * p1 - yn * p0)  # n x p
    pz = p * iz_col
    right = torch.cat([torch.stack(cross_rows, 1), pz, p], 1)
    return Geometry(
        iz_col[:, 0], iz_col, left[:, :3], n_xy, xn, yn, r, p, (p0, p1, p2), left, right,
        cross_rows, pz, K2, front=Z[:, 0] > 0,
    )  # fmt: skip


def _hessian_pure(
    K: torch.Tensor, w: torch.Tensor | None, g: Geometry, exact: bool
) -> torch.Tensor:
    """The Gauss-Newton Hessian, plus the second-order terms where ``exact``, (B, 6, 6)."""
    Ju, Jv = _jacobian(K, g)
    w2 = 2.0 if w is None else (2.0 * w)[:, None, :]
    H = (Ju * w2) @ Ju.mT + (Jv * w2) @ Jv.mT
    if not exact:
        return H
    left = g.left if w is None else g.left * w[:, None]
    T = left @ g.right.mT  # (B, 4, 9), see _second_order_terms
    return H + (T.flatten(1) @ _SECOND_ORDER_MAP.to(T)).view(-1, 6, 6)


def stationarity_vjp_pure(
    g: Geometry,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    v: torch.Tensor,
    needs: Needs = _EVERY,
    cost_grad: torch.Tensor | None = None,
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """:func:`stationarity_vjp` in out-of-place ops (same arguments and results, no ``out``);
    its docstring has the formulas."""
    B = v.shape[0]
    p = g.p
    Awt = (v @ _HAT_T.to(v)).view(B, 3, 4)  # [hat(v_w) | v_t]
    b = Awt @ g.left
    bxy, bz = b[:, :2], b[:, 2:]
    d = bxy - g.n_xy * bz
    q = g.K2 @ d
    w2: torch.Tensor | float = 2.0 if w is None else (2.0 * w)[:, None]
    gc = None if cost_grad is None else cost_grad[:, None, None]
    grad_x = grad_uv = gK = grad_w = None
    if needs.weights and w is not None:
        qw = q if gc is None else q + 0.5 * gc * g.r
        grad_w = 2.0 * (g.r * qw).sum(1)
        if g.front is not None:
            grad_w = grad_w * g.front
    if needs.points_2d:
        qu = q if gc is None else q + gc * g.r
        grad_uv = -(w2 * qu).mT
    if needs.points_3d:
        G = Awt[:, :, :3] @ p + p * bz
        if gc is not None:
            G = G - gc * p
        u = (g.K2.mT @ g.K2) @ d
        Gz = G[:, 2:] + torch.linalg.vecdot(g.n_xy, u, dim=1)[:, None]
        Gz = Gz + torch.linalg.vecdot(p, b, dim=1)[:, None]
        G = torch.cat([G[:, :2] - u, Gz], 1) * (-w2 * g.iz_col)
        grad_x = G.mT @ R
    if needs.K:
        P = (torch.cat([q, g.r], 1) * w2) @ torch.cat([g.n, d], 1).mT  # (B, 4, 5)
        row0 = [P[:, 0, 0] + P[:, 2, 3], P[:, 0, 1] + P[:, 2, 4], P[:, 0, 2]]
        row1 = [P[:, 1, 1] + P[:, 3, 4], P[:, 1, 2]]
        if gc is not None:
            gc1 = gc[:, 0, 0]
            row0 = [a + gc1 * P[:, 2, k] for k, a in enumerate(row0)]
            row1 = [a + gc1 * P[:, 3, k + 1] for k, a in enumerate(row1)]
        zero = torch.zeros_like(row1[0])
        gK = torch.stack([*row0, zero, *row1, zero, zero, zero], -1).view(B, 3, 3)
    return grad_x, grad_uv, gK, grad_w


def pose_vjp_pure(
    x: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    t: torch.Tensor,
    rvec: torch.Tensor,
    converged: torch.Tensor,
    upstream: Upstream,
    needs: Needs,
    hessian: str,
) -> tuple[torch.Tensor | None, ...]:
    """:func:`pose_vjp` in differentiable ops, from the inputs and the solution itself.

    Args:
        x: :math:`(B, N, 3)` world points (the Function's input).
        uv: :math:`(B, N, 2)` pixels.
        K: :math:`(B, 3, 3)` intrinsics.
        w: :math:`(B, N)` weights, or None for unit weights.
        R: :math:`(B, 3, 3)` the solution (the Function's saved output, so that
            differentiating this backward reaches the inputs through the pose too).
        t: :math:`(B, 3)` the same.
        rvec: :math:`(B, 3)` the same.
        converged: :math:`(B,)` bool.
        upstream: the outputs' upstream gradients.
        needs: the gradients to compute.
        hessian: ``"exact"`` or ``"gauss_newton"``.

    Returns:
        The gradients wrt the points, the pixels, K and the weights (None where not
        needed), with a graph where grad mode is on (``create_graph=True``).
    """
    grad_R, grad_t, grad_rvec, grad_cost = upstream
    geo = geometry_pure(x.mT, uv.mT, K, R, t)
    if grad_R is None and grad_t is None and grad_rvec is None:
        v = torch.zeros_like(t).repeat(1, 2)
    else:
        g_w = torch.zeros_like(t)
        if grad_R is not None:
            g_w = (grad_R @ R.mT).flatten(1) @ VEE.to(R)
        if grad_rvec is not None:
            g_w = g_w + _log_jacobian_t(rvec, grad_rvec)
        if grad_t is None:
            g_xi = torch.cat([g_w, torch.zeros_like(t)], -1)
        else:
            g_xi = torch.cat([g_w + torch.linalg.cross(t, grad_t), grad_t], -1)
        H = _hessian_pure(K, w, geo, hessian == "exact")
        # (unconverged samples solve with I: a singular system would put NaN into the
        # second derivatives, even where the first ones are masked)
        eye = torch.eye(6, dtype=H.dtype, device=H.device)
        H = torch.where(converged[:, None, None], H, eye)
        step, info = torch.linalg.solve_ex(H, g_xi[..., None])
        v = -torch.where(((info == 0) & converged)[:, None], step[..., 0], 0.0)
    if grad_cost is not None:
        grad_cost = torch.where(converged, grad_cost, 0.0)
    return stationarity_vjp_pure(geo, K, w, R, v, needs, grad_cost)


def pose_jvp_pure(
    x: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    t: torch.Tensor,
    rvec: torch.Tensor,
    converged: torch.Tensor,
    tangents: tuple[torch.Tensor | None, ...],
    hessian: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Forward mode: the tangents of ``(R, t, rvec, cost)`` for the input tangents.

    The map from the input tangents to ``dg = (d g / d theta) dtheta`` is the transpose of
    :func:`stationarity_vjp_pure`; its six rows are that VJP at ``v = e_k``, and a seventh
    row (``v = 0``, unit cost gradient) gives the cost's envelope-theorem tangent. They are
    evaluated at once (the batch repeated 7 times), then ``dxi = -H^{-1} dg``,
    ``dR = [dw]_x R``, ``dt = dw x t + dt``, ``drvec = J_l^{-1}(rvec) dw``.

    Args:
        x: :math:`(B, N, 3)` world points; ``uv``, ``K``, ``w``, ``R``, ``t``, ``rvec``,
            ``converged`` as for :func:`pose_vjp_pure`.
        uv: :math:`(B, N, 2)` pixels.
        K: :math:`(B, 3, 3)` intrinsics.
        w: :math:`(B, N)` weights, or None.
        R: :math:`(B, 3, 3)` the solution.
        t: :math:`(B, 3)` the same.
        rvec: :math:`(B, 3)` the same.
        converged: :math:`(B,)` bool; the others get zero tangents.
        tangents: the tangents of ``(x, uv, K, w)``, None where zero.
        hessian: ``"exact"`` or ``"gauss_newton"``.

    Returns:
        The tangents of ``R`` :math:`(B, 3, 3)`, ``t`` :math:`(B, 3)`, ``rvec`` :math:`(B, 3)`
        and ``cost`` :math:`(B,)`.
    """
    B = x.shape[0]
    dx, duv, dK, dw = tangents
    if w is None:
        dw = None
    needs = Needs(dx is not None, duv is not None, dK is not None, dw is not None)

    def rep(a: torch.Tensor) -> torch.Tensor:  # the batch 7 times, row-major
        return a.repeat(7, *([1] * (a.dim() - 1)))

    Kr, Rr = rep(K), rep(R)
    basis = torch.eye(7, 6, dtype=x.dtype, device=x.device)
    v = basis.repeat_interleave(B, 0)  # row k of the 7 for every sample: e_k, then 0
    cost_grad = (1.0 - basis.sum(-1)).repeat_interleave(B, 0)
    geo = geometry_pure(rep(x).mT, rep(uv).mT, Kr, Rr, rep(t))
    rows = stationarity_vjp_pure(geo, Kr, None if w is None else rep(w), Rr, v, needs, cost_grad)
    total = x.new_zeros(7, B)
    for g, d in zip(rows, (dx, duv, dK, dw), strict=True):
        if g is not None and d is not None:
            total = total + (g.reshape(7, B, -1) * d.reshape(1, B, -1)).sum(-1)
    H = _hessian_pure(K, w, geometry_pure(x.mT, uv.mT, K, R, t), hessian == "exact")
    eye = torch.eye(6, dtype=H.dtype, device=H.device)
    H = torch.where(converged[:, None, None], H, eye)
    step, info = torch.linalg.solve_ex(H, total[:6].T[..., None])
    dxi = -torch.where(((info == 0) & converged)[:, None], step[..., 0], 0.0)
    d_w, d_t = dxi[:, :3], dxi[:, 3:]
    dR = (d_w @ HAT.to(d_w)).view(B, 3, 3) @ R
    dt = torch.linalg.cross(d_w, t) + d_t
    drvec = _log_jacobian_t(-rvec, d_w)  # (J^T at -phi is J at phi)
    dcost = torch.where(converged, total[6], 0.0)
    return dR, dt, drvec, dcost


# ------------------------------------------------------------------ the autograd Function


def _plain(*tensors: torch.Tensor | None) -> bool:
    """No functorch wrapper among ``tensors`` (the fast backward's out= and inference mode
    need plain tensors)."""
    wrapped = torch._C._functorch.is_functorch_wrapped_tensor
    return not any(a is not None and wrapped(a) for a in tensors)


class BPnPFunction(torch.autograd.Function):
    """(x, uv, K, w, R0, t0, ...) -> (R, t, rvec, cost, converged, hess_gn, rows).

    ``x`` (B, N, 3), ``uv`` (B, N, 2), ``K`` (B, 3, 3) (an expanded view where one K is
    shared) and ``w`` (B, N) (None: unit weights) are the differentiable float64 inputs of
    valid samples; ``R0`` (B, 3, 3), ``t0`` (B, 3) the starting pose, or None for the
    closed-form initialisation. The last two outputs are the solver's Gauss-Newton Hessian
    and its rows at the solution (``(B, 0, N)`` where they are not at the solution), saved
    for the fast backward; they are not differentiable.

    Backward: in eager first-order calls, the closed form of :func:`pose_vjp` (out= ops in
    inference mode, starting from the solver's rows); with ``create_graph=True``, under
    ``torch.func`` transforms or ``torch.compile``, :func:`pose_vjp_pure`, which autograd
    differentiates again (double backward). ``vmap`` folds the mapped dimension into the
    batch (samples are independent); ``jvp`` is the implicit function theorem forward.
    """

    @staticmethod
    def forward(
        x: torch.Tensor,
        uv: torch.Tensor,
        K: torch.Tensor,
        w: torch.Tensor | None,
        R0: torch.Tensor | None,
        t0: torch.Tensor | None,
        max_iters: int,
        polish_iters: int,
        hessian: str,
        warn: bool,
    ) -> tuple[torch.Tensor, ...]:
        with torch.no_grad():
            # points-last layout (B, k, N) for the solver, homogeneous (its transforms and
            # projections are then plain matrix products)
            xh, uvh = homogeneous(x.detach().mT), homogeneous(uv.detach().mT)
        init = None if R0 is None or t0 is None else (R0, t0)
        sol = solve(xh, uvh, K.detach(), None if w is None else w.detach(), init, max_iters,
                    polish_iters)  # fmt: skip
        rows = xh.new_empty(xh.shape[0], 0, xh.shape[2]) if sol.rows is None else sol.rows
        if warn and sol.exhausted and not traced():
            _warn_unconverged(sol.converged, max_iters)
        return sol.R, sol.t, sol.rvec, sol.cost, sol.converged, sol.hess_gn, rows

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple, output: tuple) -> None:
        x, uv, K, w, _, _, _, _, hessian, _ = inputs
        R, t, rvec, cost, converged, hess_gn, rows = output
        ctx.hessian = hessian
        ctx.mark_non_differentiable(converged, hess_gn, rows)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(x, uv, K, w, R, t, rvec, cost, converged, hess_gn, rows)
        ctx.save_for_forward(x, uv, K, w, R, t, rvec, converged)

    @staticmethod
    def backward(
        ctx: Any,
        grad_R: torch.Tensor | None,
        grad_t: torch.Tensor | None,
        grad_rvec: torch.Tensor | None,
        grad_cost: torch.Tensor | None,
        *_: Any,
    ) -> tuple:
        x, uv, K, w, R, t, rvec, cost, converged, hess_gn, rows = ctx.saved_tensors
        needs = Needs(*(bool(n) for n in ctx.needs_input_grad[:4]))
        upstream = Upstream(grad_R, grad_t, grad_rvec, grad_cost)
        if (
            torch.is_grad_enabled()
            or torch.compiler.is_compiling()
            or not _plain(x, uv, K, w, R, grad_R, grad_t, grad_rvec, grad_cost)
        ):
            grads = pose_vjp_pure(x, uv, K, w, R, t, rvec, converged, upstream, needs, ctx.hessian)
        else:
            sol = Solution(R, t, rvec, cost, converged, hess_gn, rows if rows.shape[1] else None)
            grads = pose_vjp(x.mT, uv.mT, K, w, sol, upstream, needs, ctx.hessian)
        return (*grads, None, None, None, None, None, None)

    @staticmethod
    def vmap(info: Any, in_dims: tuple, *args: Any) -> tuple[tuple, tuple]:
        V = info.batch_size

        def fold(a: Any, dim: int | None) -> Any:
            if not isinstance(a, torch.Tensor):
                return a
            a = a.expand(V, *a.shape) if dim is None else a.movedim(dim, 0)
            return a.reshape(V * a.shape[1], *a.shape[2:])

        out = BPnPFunction.apply(*(fold(a, d) for a, d in zip(args, in_dims, strict=True)))
        return tuple(o.reshape(V, o.shape[0] // V, *o.shape[1:]) for o in out), (0,) * len(out)

    @staticmethod
    def jvp(
        ctx: Any,
        dx: torch.Tensor | None,
        duv: torch.Tensor | None,
        dK: torch.Tensor | None,
        dw: torch.Tensor | None,
        *_: Any,
    ) -> tuple:
        x, uv, K, w, R, t, rvec, converged = ctx.saved_tensors
        tangents = pose_jvp_pure(x, uv, K, w, R, t, rvec, converged, (dx, duv, dK, dw), ctx.hessian)
        return (*tangents, None, None, None)


def _warn_unconverged(converged: torch.Tensor, max_iters: int) -> None:
    """Warn that samples ran out of iterations and will get a zero gradient (the solver's
    loop knows that it ran out without a sync; counting them costs one, only then)."""
    n = int((~converged).sum())
    if n:
        warnings.warn(
            f"bpnp: {n} of {converged.numel()} samples did not converge within "
            f"max_iters={max_iters} Levenberg-Marquardt iterations, so they get a zero "
            "gradient (converged=False); from a far initial pose, raise max_iters (hundreds)",
            UserWarning,
            stacklevel=2,
        )
