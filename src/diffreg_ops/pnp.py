"""BPnP: batched Perspective-n-Point with exact implicit-function gradients.

Forward: minimise the weighted reprojection error in pixels

.. math:: C(R, t) = \\sum_i w_i \\,\\| \\pi(K (R x_i + t)) - u_i \\|^2

for every sample of a batch at once: closed-form initialisation (the better of a DLT and a
plane homography, see ``_pnp_init``) or ``pose_init``, Levenberg-Marquardt with per-sample
accept/reject and the local update ``R <- Exp(dw) R, t <- t + dt``, then undamped
Gauss-Newton polish steps, so that the gradient of ``C`` vanishes to working precision.

Backward: the implicit function theorem in the 6-D tangent space at the solution. With
``g(xi; theta) = dC/dxi`` (``xi = (dw, dt)``, ``theta`` = points, pixels, K, weights) and
``H = dg/dxi`` the exact Hessian (second-order residual terms included), the output's
upstream gradient ``G_xi`` gives ``v = H^{-1} G_xi`` and
``dL/dtheta = -d/dtheta (v . g(0; theta))``: one batched 6x6 solve and one vector-Jacobian
product of the stationarity condition, linear in N in time and memory.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from ._checks import ShapeError, check_float, check_intrinsics, check_like, check_shape
from ._pnp_init import initial_pose, is_finite

__all__ = ["BPnP", "PnPSolution", "bpnp"]

_HESSIANS = ("exact", "gauss_newton")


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


# ------------------------------------------------------------------ residuals and derivatives
#
# All derivatives are taken in the camera-frame chart
#     X(xi) = Exp(dw) (R x + t) + dt,   i.e.   R <- Exp(dw) R,  t <- Exp(dw) t + dt,
# in which the residual Jacobian has a closed form in the normalised coordinates
# (x_n, y_n) = (X/Z, Y/Z). With e = (u - cx, v - cy) and d pi / dX = [[fx, s, -e_u],
# [0, fy, -e_v]] / Z, the rows of d pi / d xi = (d pi / dX) [-[X]_x, I] are
#     J_u = (-y_n e_u - s, fx + x_n e_u, s x_n - fx y_n, fx/Z, s/Z, -e_u/Z)
#     J_v = (-y_n e_v - fy, x_n e_v, fy x_n, 0, fy/Z, -e_v/Z).


class _Linearization(NamedTuple):
    cost: torch.Tensor  # (B,)
    grad: torch.Tensor  # (B, 6)  dC/dxi
    hess: torch.Tensor  # (B, 6, 6)  Gauss-Newton Hessian
    front: torch.Tensor  # (B,)  every weighted point has Z > 0


# The solver carries each sample's state in one row of a (B, 57) buffer, so that the
# per-sample accept/reject is one `where` and every field is a view made once (each
# indexing op costs a dispatch): [R | t] (12, row-major), then the linearisation at that
# pose: Gauss-Newton Hessian (36), gradient (6), cost, the smallest depth of a weighted
# point (cheirality: > 0), and the damping.
_RT, _HESS, _GRAD, _COST, _MINZ, _LAM, _WIDTH = 0, 12, 48, 54, 55, 56, 57


class _State(NamedTuple):
    buf: torch.Tensor  # (B, 57)
    Rt: torch.Tensor  # (B, 3, 4)
    R: torch.Tensor  # (B, 3, 3)
    t: torch.Tensor  # (B, 3)
    t_col: torch.Tensor  # (B, 3, 1)
    packed: torch.Tensor  # (B, 43): hess, grad, cost (what the moment map writes)
    hess: torch.Tensor  # (B, 6, 6)
    diag: torch.Tensor  # (B, 6) its diagonal
    grad: torch.Tensor  # (B, 6)
    grad_col: torch.Tensor  # (B, 6, 1)
    cost: torch.Tensor  # (B,)
    cost_col: torch.Tensor  # (B, 1)
    minz: torch.Tensor  # (B,)
    lam: torch.Tensor  # (B,)
    lam_col: torch.Tensor  # (B, 1)


def _state(like: torch.Tensor) -> _State:
    B = like.shape[0]
    buf = like.new_zeros(B, _WIDTH)
    Rt_flat, hess_flat, grad, cost_col, _, lam_col = buf.split_with_sizes([12, 36, 6, 1, 1, 1], 1)
    Rt, hess = Rt_flat.view(B, 3, 4), hess_flat.view(B, 6, 6)
    R, t_col = Rt.split_with_sizes([3, 1], 2)
    cost, minz, lam = buf[:, _COST:].unbind(1)
    return _State(
        buf,
        Rt,
        R,
        t_col.view(B, 3),
        t_col,
        buf[:, _HESS:_MINZ],
        hess,
        hess.diagonal(dim1=-2, dim2=-1),
        grad,
        grad.view(B, 6, 1),
        cost,
        cost_col,
        minz,
        lam,
        lam_col,
    )


def _as_linearization(st: _State) -> _Linearization:
    return _Linearization(st.cost, st.grad, st.hess, st.minz > 0)


class _Geometry(NamedTuple):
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
    front: torch.Tensor | None = None  # (B, N) Z > 0, where known (see _stationarity_vjp)


def _geometry(
    x: torch.Tensor, uv_obs: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> _Geometry:
    """x (B, 3, N), uv_obs (B, 2, N)."""
    B, _, N = x.shape
    X = torch.baddbmm(t[:, :, None], R, x)
    # (bool-mask ops are several times slower than arithmetic on CPU, so none here: points
    # behind the camera get a finite stand-in depth |Z|; the callers check cheirality)
    left = x.new_empty(B, 4, N)
    n_xy, one, iz_col = left.split_with_sizes([2, 1, 1], 1)
    torch.abs(X[:, 2:], out=iz_col).clamp_min_(1e-12).reciprocal_()
    one.fill_(1.0)
    torch.mul(X[:, :2], iz_col, out=n_xy)
    return _geometry_at(left, K, uv_obs=uv_obs)._replace(front=X[:, 2] > 0)


def _geometry_at(
    left: torch.Tensor,
    K: torch.Tensor,
    r: torch.Tensor | None = None,
    uv_obs: torch.Tensor | None = None,
) -> _Geometry:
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
    return _Geometry(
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


def _jacobian(K: torch.Tensor, g: _Geometry) -> tuple[torch.Tensor, torch.Tensor]:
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


# The Jacobian rows are linear in the per-point monomials
#     phi = (1, x_n, y_n, x_n^2, x_n y_n, y_n^2, 1/Z, x_n/Z, y_n/Z),
# J_u = C_u(K) phi and J_v = C_v(K) phi, with C linear in (fx, fy, s). So the Gauss-Newton
# Hessian is C_u Phi C_u^T + C_v Phi C_v^T with the 9x9 moment matrix Phi = sum_i w_i phi_i
# phi_i^T, and the gradient is C_u (sum 2 w r_u phi) + C_v (sum 2 w r_v phi): one bmm over
# the points each, no Jacobian is materialised.
def _monomial_basis() -> torch.Tensor:
    """(3, 12, 9): the coefficients of (fx, fy, s) in [C_u; C_v]."""
    E = torch.zeros(3, 12, 9, dtype=torch.float64)
    FX, FY, S = 0, 1, 2
    for coef, row, col, val in [
        (S, 0, 0, -1), (FX, 0, 4, -1), (S, 0, 5, -1),  # J_u0 = -yn eu - s
        (FX, 1, 0, 1), (FX, 1, 3, 1), (S, 1, 4, 1),  # J_u1 = fx + xn eu
        (S, 2, 1, 1), (FX, 2, 2, -1),  # J_u2 = s xn - fx yn
        (FX, 3, 6, 1), (S, 4, 6, 1),  # J_u3 = fx/Z, J_u4 = s/Z
        (FX, 5, 7, -1), (S, 5, 8, -1),  # J_u5 = -eu/Z
        (FY, 6, 0, -1), (FY, 6, 5, -1),  # J_v0 = -yn ev - fy
        (FY, 7, 4, 1), (FY, 8, 1, 1),  # J_v1 = xn ev, J_v2 = fy xn
        (FY, 10, 6, 1), (FY, 11, 8, -1),  # J_v4 = fy/Z, J_v5 = -ev/Z
    ]:  # fmt: skip
        E[coef, row, col] = val
    return E


_BASIS = _monomial_basis()


def _lift(w: torch.Tensor) -> torch.Tensor:
    """+inf where the weight is 0, else 0: adding it to Z leaves only weighted points' depths."""
    return torch.zeros_like(w).masked_fill(w == 0, float("inf"))


# The solver's linearisation reads everything from one moment matrix. With the per-point
# rows a = (1, x_n, y_n, x_n^2, x_n y_n, y_n^2, 1/Z, x_n/Z, y_n/Z, r_u, r_v) (the monomials
# phi and the residual) scaled by sqrt(w_i), G = sum_i a_i a_i^T (one bmm over the points)
# holds Phi = G[:9, :9], q = G[:9, 9:] and the cost G[9, 9] + G[10, 10]; the Hessian
# C_u Phi C_u^T + C_v Phi C_v^T, the gradient and the cost are then one fixed linear map of
# G (it depends only on K), applied by one more tiny bmm. The rows are stored in the order
# _ROW_ORDER, (x_n, y_n, 1, 1/Z) first: with unit weights these four are the `left` rows of
# _Geometry, so that the backward can start from the solver's last rows.
_ROW_ORDER = (1, 2, 0, 6, 3, 4, 5, 7, 8, 9, 10)  # stored row k is row _ROW_ORDER[k] above


class _Problem(NamedTuple):
    """Per-solve constants of :func:`_linearize_into` (xh (B,4,N), uv (B,2,N)), and the scratch
    buffers with the views into them that every linearisation writes (made once: every
    indexing op costs a dispatch)."""

    xh: torch.Tensor  # (B, 4, N) homogeneous points (x, 1)
    sw: torch.Tensor | None  # (B, N) sqrt of the weights; None: unit weights
    sw_col: torch.Tensor | None  # (B, 1, N)
    fx: torch.Tensor  # (B, 1)
    fy: torch.Tensor  # (B, 1)
    s: torch.Tensor | None  # (B, 1) skew; None: zero for every sample
    cu: torch.Tensor  # (B, N) cx - u_obs: r_u = fx x_n + s y_n + cu
    cv: torch.Tensor  # (B, N) cy - v_obs: r_v = fy y_n + cv
    gmap: torch.Tensor  # (B, 121, 43): G -> (hess (36), grad (6), cost); (121, 43) if K is shared
    lift: torch.Tensor | None  # (B, N) see _lift; None: no zero weights to lift
    rows: torch.Tensor  # (B, 11, N) scratch for the rows a_i (in the order _ROW_ORDER)
    rows_t: torch.Tensor  # (B, N, 11) its transpose (a view)
    views: tuple[torch.Tensor, ...]  # see _prepare
    xy: torch.Tensor  # (B, 2, N) (x_n, y_n): rows 0-1 of `rows`, or scratch when weighted
    xy_views: tuple[torch.Tensor, ...]  # x_n (B, N), y_n (B, N), x_n (B, 1, N)
    X: torch.Tensor  # (B, 3, N) scratch: camera-frame points
    Z: torch.Tensor  # (B, N) its depth row
    XY: torch.Tensor  # (B, 2, N) its first two rows
    iz: torch.Tensor  # (B, N) 1/|Z|: the row of `rows` (unit weights) or scratch
    iz_col: torch.Tensor  # (B, 1, N) the same
    zlift: torch.Tensor | None  # (B, N) scratch for Z + lift
    G: torch.Tensor  # (B, 11, 11) scratch: the moment matrix
    G_flat: torch.Tensor  # (B, 121), or (B, 1, 121) when gmap is per sample
    hat: torch.Tensor  # (3, 9) see _hat_basis
    sinc_scale: torch.Tensor  # (2,) 1 / pi, 1 / (2 pi)
    eye3: torch.Tensor  # (3, 3)


def _moment_map_basis() -> torch.Tensor:
    """(16, 121 * 43): the map of :func:`_moment_map` as a linear function of the outer
    product ``k k^T`` (flattened) of ``k = (fx, fy, s, 1)``: its entries are the monomials
    ``(fx^2, fy^2, s^2, fx fy, fx s, fy s, fx, fy, s, 1)`` of the intrinsics (each used once,
    from the upper triangle)."""
    E = _BASIS.reshape(3, 2, 6, 9)  # (param, u/v, i, k): C_c = sum_p param_p E[p, c]
    M = torch.zeros(10, 11, 11, 43, dtype=torch.float64)
    # hess_ij = 2 sum_kl (Cu_ik Cu_jl + Cv_ik Cv_jl) Phi_kl, quadratic in the params
    quad = 2.0 * torch.einsum("pcik,qcjl->pqklij", E, E).reshape(3, 3, 9, 9, 36)
    for m, (p, q) in enumerate([(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]):
        M[m, :9, :9, :36] = quad[p, q] if p == q else quad[p, q] + quad[q, p]
    # grad_i = 2 sum_k (Cu_ik q_ku + Cv_ik q_kv), q_k = G[k, 9:]; linear in the params
    for p in range(3):
        M[6 + p, :9, 9, 36:42] = 2.0 * E[p, 0].T
        M[6 + p, :9, 10, 36:42] = 2.0 * E[p, 1].T
    M[9, 9, 9, 42] = 1.0  # cost
    M[9, 10, 10, 42] = 1.0
    # monomial m is the entry (i, j) of k k^T
    upper = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3), (3, 3)]
    order = list(_ROW_ORDER)
    M = M[:, order][:, :, order]  # in the stored order of the rows
    out = torch.zeros(4, 4, 11 * 11 * 43, dtype=torch.float64)
    for m, (i, j) in enumerate(upper):
        out[i, j] = M[m].reshape(-1)
    return out.reshape(16, -1)


# the map has ~200 non-zero entries in ~160 of its 121 * 43 columns: kept as those columns
_MOMENT_MAP_FULL = _moment_map_basis()
_MOMENT_MAP_COLS = _MOMENT_MAP_FULL.abs().sum(0).nonzero()[:, 0]
_MOMENT_MAP = _MOMENT_MAP_FULL[:, _MOMENT_MAP_COLS].contiguous()  # (16, ~160)
del _MOMENT_MAP_FULL


def _moment_map(K: torch.Tensor) -> torch.Tensor:
    """(B, 121, 43): ``G.flatten(1) @ map = (hess.flatten(1), grad, cost)``."""
    k = torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 1], torch.ones_like(K[:, 0, 0])], -1)
    entries = (k[:, :, None] * k[:, None, :]).view(-1, 16) @ _MOMENT_MAP.to(K)
    cols = _MOMENT_MAP_COLS.to(K.device)
    return K.new_zeros(K.shape[0], 121 * 43).index_copy_(1, cols, entries).view(-1, 121, 43)


@functools.lru_cache(maxsize=8)
def _shared_moment_map(
    fx: float, fy: float, s: float, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    """:func:`_moment_map` (121, 43) of one camera, cached: a batch with one K, call after
    call (a dataset's camera), builds its map once. Read-only."""
    with torch.inference_mode(False):  # (a normal tensor, usable in and out of it)
        K = torch.tensor([[fx, s, 0.0], [0.0, fy, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)
        return _moment_map(K[None])[0].to(device)


def _homogeneous(x: torch.Tensor) -> torch.Tensor:
    """(B, k, N) -> (B, k + 1, N): a row of ones appended."""
    xh = x.new_empty(x.shape[0], x.shape[1] + 1, x.shape[2])
    xh[:, :-1] = x
    xh[:, -1] = 1.0
    return xh


def _prepare(
    xh: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    rows: torch.Tensor | None = None,
) -> _Problem:
    """``xh`` (B, 4, N) homogeneous points, ``uv`` (B, 2, N); ``rows``: an optional
    (B, 11, N) buffer for the rows (else one is made)."""
    B, _, N = xh.shape
    cu, cv = (K[:, :2, 2:] - uv).unbind(1)
    a = xh.new_empty(B, 11, N) if rows is None else rows
    if w is None:
        sw = sw_col = lift = zlift = None
        a[:, 2] = 1.0
        xy = a[:, :2]
        iz = a[:, 3]
    else:
        sw = w.sqrt()
        sw_col = sw[:, None]
        lift = _lift(w)
        zlift = torch.empty_like(w)
        a[:, 2] = sw
        xy = xh.new_empty(B, 2, N)
        iz = torch.empty_like(w)
    fx, fy, s = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 1, None]
    # one K for the whole batch (expanded, stride 0): one map, applied by one mm
    shared = K.stride(0) == 0
    if shared:
        (fx0, s0), (_, fy0) = K[0, :2, :2].tolist()
        gmap = _shared_moment_map(fx0, fy0, s0, K.dtype, K.device)
        skew = s0 != 0
    else:
        gmap = _moment_map(K)
        skew = bool((s != 0).any())
    G = xh.new_empty(B, 11, 11)
    X = xh.new_empty(B, 3, N)
    # views: 1/|Z| slot, (x_n, y_n) slot, r_u, r_v, (r_u, r_v), (x_n^2, x_n y_n), y_n^2,
    # (x_n/Z, y_n/Z), row 1 (y_n, times sqrt(w))
    row = a.unbind(1)
    xy_slot, _, _, sq, _, z_slot, r = a.split_with_sizes([2, 1, 1, 2, 1, 2, 2], 1)
    views = (row[3], xy_slot, row[9], row[10], r, sq, row[6], z_slot, row[1])
    xy_views = (*xy.unbind(1), xy[:, :1])
    return _Problem(
        xh,
        sw,
        sw_col,
        fx,
        fy,
        s if skew else None,
        cu,
        cv,
        gmap,
        lift,
        a,
        a.transpose(1, 2),
        views,
        xy,
        xy_views,
        X,
        X[:, 2],
        X[:, :2],
        iz,
        iz[:, None],
        zlift,
        G,
        G.view(B, 121) if shared else G.view(B, 1, 121),
        _HAT.to(xh),
        xh.new_tensor([1 / math.pi, 0.5 / math.pi]),
        torch.eye(3, dtype=xh.dtype, device=xh.device),
    )


def _linearize(
    x: torch.Tensor,
    uv_obs: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    t: torch.Tensor,
) -> _Linearization:
    """Cost, gradient, Gauss-Newton Hessian and cheirality at (R, t); x (B,3,N), uv (B,2,N).

    ``w`` None means unit weights."""
    st = _state(x)
    st.R.copy_(R)
    st.t.copy_(t)
    _linearize_into(_prepare(_homogeneous(x), uv_obs, K, w), st)
    return _as_linearization(st)


def _linearize_into(p: _Problem, st: _State) -> None:
    """Writes the linearisation at the pose ``st.Rt`` into ``st`` (hess, grad, cost, minz)."""
    a = p.rows
    v_iz, v_xy, v_ru, v_rv, v_r, v_sq, v_y2, v_z, v_y = p.views
    xn, yn, xn_col = p.xy_views
    torch.bmm(st.Rt, p.xh, out=p.X)  # (homogeneous: no bias pass)
    # (bool-mask ops are several times slower than arithmetic on CPU, so none here: points
    # behind the camera get a finite stand-in depth |Z|; cheirality is checked by minz)
    # (elementwise ops with out= write straight into the rows; small-matrix bmm would not)
    iz = torch.abs(p.Z, out=p.iz).clamp_min_(1e-12).reciprocal_()
    torch.mul(p.XY, p.iz_col, out=p.xy)
    torch.addcmul(p.cu, p.fx, xn, out=v_ru)
    if p.s is not None:
        v_ru.addcmul_(p.s, yn)
    torch.addcmul(p.cv, p.fy, yn, out=v_rv)
    if p.sw is not None and p.sw_col is not None:
        v_r.mul_(p.sw_col)
        torch.mul(p.xy, p.sw_col, out=v_xy)
        torch.mul(iz, p.sw, out=v_iz)
    torch.mul(v_xy, xn_col, out=v_sq)
    torch.mul(v_y, yn, out=v_y2)
    torch.mul(v_xy, p.iz_col, out=v_z)
    torch.bmm(a, p.rows_t, out=p.G)
    if p.gmap.dim() == 2:
        torch.mm(p.G_flat, p.gmap, out=st.packed)
    else:
        torch.bmm(p.G_flat, p.gmap, out=st.packed.view(-1, 1, 43))
    # every weighted point in front: zero-weight points are lifted out of the minimum
    if p.lift is None or p.zlift is None:
        torch.amin(p.Z, -1, out=st.minz)
    else:
        torch.amin(torch.add(p.Z, p.lift, out=p.zlift), -1, out=st.minz)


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
    g = _geometry(x, uv_obs, K, R, t)
    Ju, Jv = _jacobian(K, g)
    w2 = (2.0 * w)[:, None, :]
    H = (Ju * w2) @ Ju.transpose(1, 2) + (Jv * w2) @ Jv.transpose(1, 2)
    return H + _second_order_terms(K, w, g)


def _second_order_terms(K: torch.Tensor, w: torch.Tensor | None, g: _Geometry) -> torch.Tensor:
    """``sum_i 2 w_i M_i``: the exact Hessian minus the Gauss-Newton one, (B, 6, 6).

    With ``n = (x_n, y_n, 1)`` and ``p`` of :class:`_Geometry`: ``c = p / Z``,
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


def _stationarity_vjp(
    x: torch.Tensor,
    uv_obs: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    t: torch.Tensor,
    v: torch.Tensor,
    geometry: _Geometry | None = None,
    needs: tuple[bool, bool, bool, bool] = (True, True, True, True),
    cost_grad: torch.Tensor | None = None,
    points_first: bool = False,
    out: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """Closed-form gradient of ``S = sum_b v_b . g_b`` wrt (x, uv_obs, K, w); ``None`` for
    the inputs whose entry in ``needs`` is False (and for ``w`` when it is None: unit
    weights). With ``cost_grad`` (B,) it is the gradient of ``S + sum_b cost_grad_b C_b``
    (``C`` the cost, its partial derivatives at the fixed pose: ``dC/dw = |r|^2``,
    ``dC/du_obs = -2 w r``, ``dC/dX = 2 w c``). With ``points_first`` the gradients wrt x
    and uv_obs come laid out (B, N, 3) and (B, N, 2); ``out`` (with ``points_first``) gives
    the (B, N, 3) and (B, N, 2) tensors to write them to (where they are needed).

    Per point ``S_i = 2 w_i r_i . q_i`` with ``q = D a``, ``D = d pi / dX`` and
    ``a = v_w x X + v_t``; so ``dS/dw = 2 r . q``, ``dS/du_obs = -2 w q`` and
    ``dS/dX = 2 w (D^T q + G a - v_w x c)`` with ``c = D^T r`` and
    ``G = sum_k r_k d^2 pi_k / dX^2 = e_z a_c^T + a_c e_z^T``; ``dS/dx = R^T dS/dX``.
    In the variables of :class:`_Geometry` (``b = a / Z``, ``c = p / Z``,
    ``a_c = -p / Z^2``): ``q = K_2 (b_{xy} - n_{xy} b_z)`` and
    ``dS/dX = (2 w / Z) ([K_2^T q; -e . q] - p b_z - v_w x p - e_z (p . b))``.
    The intrinsics enter through ``pi`` and ``D`` (fx, s, cx, fy, cy; the other entries of
    K are not used by the model and get zero). The tests check it against autograd through a
    plain restatement of ``S``.
    """
    g = _geometry(x, uv_obs, K, R, t) if geometry is None else geometry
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
    direct_uv = points_first and w is None and gc is None and needs[1]
    if direct_uv:
        q_pf = g.left.new_empty(B, N, 2) if out is None else out[1]
        grad_uv = torch.bmm(d.mT, -2.0 * g.K2.mT, out=q_pf)
    q = None if direct_uv and not needs[2] else g.K2 @ d
    if needs[3] and w is not None and q is not None:
        qw = q if gc is None else torch.addcmul(q, g.r, gc, value=0.5)
        grad_w = 2.0 * (g.r * qw).sum(1)
        # a point behind the camera (it has weight 0 in a converged sample) gets zero
        # gradient: with any positive weight the sample would have no valid solution, and
        # its residual is that of a stand-in depth |Z|
        if g.front is not None:
            grad_w = grad_w * g.front
    if needs[1] and not direct_uv and q is not None:
        qu = q if gc is None else torch.addcmul(q, g.r, gc)
        if points_first:  # one strided pass writes the (B, N, 2) layout
            grad_uv = q.new_empty(B, N, 2) if out is None else out[1]
            ws = -w2.transpose(1, 2) if isinstance(w2, torch.Tensor) else -w2
            torch.mul(qu.transpose(1, 2), ws, out=grad_uv)
        else:
            grad_uv = qu * (-w2) if isinstance(w2, torch.Tensor) else -w2 * qu
    if needs[0]:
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
        if not points_first:
            grad_x = R.transpose(1, 2) @ G
        elif out is None:
            grad_x = G.transpose(1, 2) @ R
        else:
            grad_x = torch.bmm(G.transpose(1, 2), R, out=out[0])
    if needs[2] and q is not None:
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


def _hat_basis() -> torch.Tensor:
    """(3, 9) with ``(w @ basis).view(3, 3) == hat(w)``."""
    E = torch.zeros(3, 3, 3, dtype=torch.float64)
    E[2, 1, 0], E[1, 2, 0], E[2, 0, 1], E[0, 2, 1], E[1, 0, 2], E[0, 1, 2] = 1, -1, -1, 1, 1, -1
    return E.permute(2, 0, 1).reshape(3, 9)


_HAT = _hat_basis()


def _hat_t_basis() -> torch.Tensor:
    """(6, 12) with ``(v @ basis).view(3, 4) == [hat(v[:3]) | v[3:]]``."""
    E = torch.zeros(6, 3, 4, dtype=torch.float64)
    E[:3, :, :3] = _HAT.view(3, 3, 3)
    E[3:, :, 3] = torch.eye(3, dtype=torch.float64)
    return E.reshape(6, 12)


_HAT_T = _hat_t_basis()


def _retract(p: _Problem, src: _State, step: torch.Tensor, sign: float, dst: _State) -> None:
    """``R <- Exp(dw) R, t <- Exp(dw) t + dt`` from ``src.Rt`` into ``dst.Rt``, for the
    step ``(dw, dt) = sign * step`` (``step`` (B, 6, 1)), for the solver's (detached) steps.

    Rodrigues with ``sin(th)/th = sinc(th/pi)`` and ``(1 - cos th)/th^2 =
    sinc(th/(2 pi))^2 / 2``, exact down to ``th = 0``; a few fused ops, as this runs in
    every solver iteration (:func:`~diffreg_ops.axis_angle_to_matrix` is the
    differentiable version).
    """
    dw = step[:, :3, 0]
    W = (dw @ p.hat).view(-1, 3, 3)  # (the sign goes on the odd term: hat(sign dw) = sign hat(dw))
    theta = torch.linalg.vector_norm(dw, dim=-1, keepdim=True)
    # a = sinc(th / pi) and sqrt(2 b) = sinc(th / (2 pi)) in one op
    a, b2 = torch.sinc(theta * p.sinc_scale).view(-1, 2, 1, 1).unbind(1)
    bW = b2 * W
    dR = torch.baddbmm(torch.addcmul(p.eye3, a, W, value=sign), bW, bW, alpha=0.5)
    torch.matmul(dR, src.Rt, out=dst.Rt)
    dst.t.add_(step[:, 3:, 0], alpha=sign)


def _vee_trace_basis() -> torch.Tensor:
    """(9, 4): ``R.flatten(1) @ basis = (vee(R - R^T), trace R)`` (one mm, no gathers)."""
    E = torch.zeros(9, 4, dtype=torch.float64)
    for k, (i, j) in enumerate([(7, 5), (2, 6), (3, 1)]):
        E[i, k], E[j, k] = 1.0, -1.0
    E[[0, 4, 8], 3] = 1.0
    return E


_VEE_TRACE = _vee_trace_basis()
_VEE = _VEE_TRACE[:, :3].contiguous()  # (9, 3): R.flatten(1) @ _VEE = vee(R - R^T)


# (0.5 vee(R - R^T), cos(angle)) = R.flatten(1) @ _HALF_VEE_TRACE + _COS_BIAS
_HALF_VEE_TRACE = 0.5 * _VEE_TRACE
_COS_BIAS = torch.tensor([0.0, 0.0, 0.0, -0.5], dtype=torch.float64)


def _rotation_log(R: torch.Tensor) -> torch.Tensor:
    """:func:`~diffreg_ops.matrix_to_axis_angle` of (B, 3, 3) rotations, without autograd,
    in a few ops: ``angle / (2 sin(angle)) vee(R - R^T)``, and for the samples whose angle
    exceeds 2 pi / 3 the axis from the symmetric part (that function's near-pi regime, with
    its sign convention at pi)."""
    hv_cos = torch.addmm(_COS_BIAS.to(R), R.flatten(1), _HALF_VEE_TRACE.to(R))
    # vee(R - R^T) / 2 = sin(angle) axis, and cos(angle)
    hv, cos = hv_cos.split_with_sizes([3, 1], 1)
    sin = torch.linalg.vector_norm(hv, dim=-1, keepdim=True)
    angle = torch.atan2(sin, cos)  # accurate over [0, pi]
    rvec = torch.where(sin > 0, angle / sin, 1.0) * hv  # (angle / sin(angle): 1 at angle 0)
    near_pi = cos[:, 0] < -0.5
    if not bool(near_pi.any()):
        return rvec
    # (R + R^T) / 2 - cos I = (1 - cos) axis axis^T: its column with the largest diagonal,
    # signed to agree with vee(R - R^T) (which vanishes at pi)
    M = 0.5 * (R + R.transpose(1, 2))
    diag = M.diagonal(dim1=1, dim2=2)
    diag.sub_(cos)
    col = torch.take_along_dim(M, diag.argmax(-1)[:, None, None].expand(-1, 3, 1), 2)[..., 0]
    signed = torch.where((col * hv).sum(-1, keepdim=True) < 0, -angle, angle)
    rvec_pi = col * (signed / torch.linalg.vector_norm(col, dim=-1, keepdim=True))
    return torch.where(near_pi[:, None], rvec_pi, rvec)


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


def _solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched ``A^{-1} b`` that never raises; zero where the system is singular."""
    sol, info = torch.linalg.solve_ex(A, b[..., None])
    sol = sol[..., 0]
    ok = (info == 0) & is_finite(sol.sum(-1))
    return torch.where(ok[:, None], sol, 0.0)


def _well_conditioned(H: torch.Tensor, tol: float = 1e-10) -> torch.Tensor:
    """The smallest eigenvalue of the Jacobi-scaled ``H`` exceeds ``tol``: by congruence with
    ``D^(1/2)`` (``D = diag H``), ``D^(-1/2) H D^(-1/2) - tol I`` is positive definite iff
    ``H - tol D`` is, i.e. iff its Cholesky factorisation exists (cheaper than ``eigvalsh``;
    a zero diagonal entry of the PSD ``H`` has a zero row, which fails it)."""
    # (a NaN or inf entry fails the factorisation: H is symmetric, so the entry is also
    # in the lower triangle, every entry of which enters a pivot, and LAPACK's potrf stops
    # at a NaN pivot; an inf diagonal entry gives inf - inf there)
    D = torch.diag_embed(torch.diagonal(H, dim1=-2, dim2=-1))
    return torch.linalg.cholesky_ex(torch.add(H, D, alpha=-tol))[1] == 0


def _newton_decrement(lin: _Linearization) -> torch.Tensor:
    return (lin.grad * _solve(lin.hess, lin.grad)).sum(-1).abs()


def _is_stationary(
    lin: _Linearization,
    w: torch.Tensor | int,
    rtol: float = 1e-14,
    atol: float = 1e-24,
    decrement: torch.Tensor | None = None,
) -> torch.Tensor:
    """The cost decrease a Newton step still promises is at round-off level.

    The decrement is computed from the gradient, not as a difference of costs, so at a true
    stationary point it is ~eps^2 * cost; the default tolerances (relative 1e-14, and 1e-24
    px^2 per unit weight for noise-free problems) are what the polish aims at, so that the
    implicit function theorem holds to working precision. ``converged`` uses looser ones.
    ``decrement``: the decrement at ``lin`` when the caller has it (undamped, or damped
    little enough to stand for it, see :func:`_levenberg_marquardt`).
    """
    wsum = w if isinstance(w, int) else w.sum(-1)  # an int: that many unit weights
    dec = _newton_decrement(lin) if decrement is None else decrement.abs()
    return dec <= rtol * lin.cost + atol * wsum


# the solver's relative decrement tolerances: undamped polish below the first, stop below
# the second (see _levenberg_marquardt)
_POLISH_RTOL, _STOP_RTOL = 1e-10, 1e-14


def _levenberg_marquardt(
    xh: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    t: torch.Tensor,
    max_iters: int,
    polish_iters: int,
    rows: torch.Tensor | None = None,
) -> tuple[torch.Tensor, _Linearization, torch.Tensor | None, torch.Tensor | None]:
    """The solver, on homogeneous points ``xh`` (B, 4, N) and pixels ``uv`` (B, 2, N);
    returns the pose as [R | t] (B, 3, 4), its linearisation, the Newton
    decrement there (B,) when the loop stopped with every sample's damping tiny (else None:
    the caller computes it), and, with unit weights, the (B, 11, N) rows of
    :func:`_linearize_into` when they hold every sample's values at the returned pose
    (else None). ``rows``: an optional buffer for them.

    Every line below is a batched op on tiny tensors, so the loop is written for few ops:
    they, not the arithmetic, are the cost at moderate N."""
    prob = _prepare(xh, uv, K, w, rows)
    # the current state, and the trial state of a step (see _State)
    st, new = _state(xh), _state(xh)
    st.R.copy_(R)
    st.t.copy_(t)
    st.lam.fill_(1e-6)  # damping relative to diag(H); 0 = Gauss-Newton
    _linearize_into(prob, st)
    alive = is_finite(st.cost)  # not failed
    wsum: torch.Tensor | float = float(xh.shape[-1]) if w is None else w.sum(-1)
    # the decrement thresholds (B, 2) are rtol * cost + atol: below the first, undamped
    # Gauss-Newton polish (drives the gradient to round-off, which the implicit function
    # theorem needs); below the second, the sample is done
    rtol = xh.new_tensor([_POLISH_RTOL, _STOP_RTOL])
    atol = (
        xh.new_tensor([1e-18 * wsum, 1e-24 * wsum])
        if isinstance(wsum, float)
        else wsum[:, None] * xh.new_tensor([1e-18, 1e-24])
    )
    eye = torch.eye(6, dtype=xh.dtype, device=xh.device)
    stepped = False  # the rows were last written at new.Rt (else at st.Rt)
    for _ in range(max_iters + polish_iters):
        damp = st.diag.clamp_min(1e-12 * st.diag.amax(-1, keepdim=True)).mul_(st.lam_col)
        # (H + lam D) s = g: the step is -s; a singular system gives inf/NaN, zeroed
        sol = torch.linalg.solve_ex(torch.addcmul(st.hess, eye, damp[:, :, None]), st.grad_col)[0]
        sol.nan_to_num_(0.0, 0.0, 0.0)
        # g^T (H + lam D)^-1 g: the Newton decrement, up to the (tiny) damping; (B, 1)
        decrement = torch.linalg.vecdot(st.grad_col, sol, dim=1)
        # above the thresholds (False for NaN: such a sample stops)
        above = decrement > torch.addcmul(atol, st.cost_col, rtol)
        st.lam.mul_(above[:, 0])
        active = above[:, 1] & alive
        if not bool(active.any()):
            # the damped decrement stands for the undamped one where the damping is at
            # most 1e-6 of the diagonal: with Jacobi-scaled eigenvalues above 1e-10
            # (`converged` requires that) it is then at most 1e4 times smaller, which the
            # looser stationarity test of `converged` absorbs
            tiny = not bool((damp > 1e-6 * st.diag).any())
            rows_out = _rows_at_pose(prob, st, new, stepped)
            return st.Rt, _as_linearization(st), decrement[:, 0] if tiny else None, rows_out
        # (samples that are not active take no step: their trial pose is their pose, so
        # the rows stay theirs)
        sol.mul_(active[:, None, None])
        _retract(prob, st, sol, -1.0, new)
        stepped = True
        _linearize_into(prob, new)
        accept = (new.cost <= st.cost * (1 + 1e-12)) & (new.minz > 0) & active  # NaN: no
        # the damping after the step: accepted 10x smaller, rejected 10x larger (at least
        # 1e-6); samples that are not active keep their state (a sample never depends on
        # others)
        torch.mul(st.lam, 0.1, out=new.lam)
        torch.where(active, (st.lam * 10).clamp_min_(1e-6), st.lam, out=st.lam)
        torch.where(accept[:, None], new.buf, st.buf, out=st.buf)
        alive = alive & (st.lam <= 1e12)
    return st.Rt, _as_linearization(st), None, _rows_at_pose(prob, st, new, stepped)


def _rows_at_pose(p: _Problem, st: _State, new: _State, stepped: bool) -> torch.Tensor | None:
    """``p.rows`` where they hold every sample's (unweighted) values at ``st.Rt``: the last
    linearisation was at ``st.Rt`` or at a trial pose equal to it, for every sample (a
    rejected step leaves them at the trial; a NaN pose compares unequal)."""
    if p.sw is not None or (stepped and not torch.equal(new.Rt, st.Rt)):
        return None
    return p.rows


def check_correspondences(
    points_3d: torch.Tensor, points_2d: torch.Tensor, K: torch.Tensor, min_points: int, what: str
) -> tuple[dict[str, int], torch.Tensor]:
    """Validate (B, N, 3) / (B, N, 2) correspondences and K; returns the dims and (B, 3, 3) K."""
    dims: dict[str, int] = {}
    check_shape(points_3d, "points_3d", ("B", "N", 3), dims)
    check_shape(points_2d, "points_2d", ("B", "N", 2), dims)
    check_float(points_3d, "points_3d")
    check_like(points_2d, "points_2d", points_3d, "points_3d")
    if dims["N"] < min_points:
        raise ShapeError(
            f"points_3d: {what} needs N >= {min_points} points, got shape {tuple(points_3d.shape)}"
        )
    if dims["B"] < 1:
        raise ShapeError(f"points_3d: {what} needs a batch of B >= 1, got shape (0, N, 3)")
    return dims, check_intrinsics(K, dims["B"], points_3d, ref_name="points_3d")


class _BPnPFunction(torch.autograd.Function):
    """(x, uv, K, w, R0, t0, xh, uvh) -> (R, t, rvec, cost, converged); backward by the
    implicit function theorem (and, for the cost, the envelope theorem: its pose term
    vanishes at a stationary point). ``x`` (B, N, 3) and ``uv`` (B, N, 2) are the
    differentiable inputs, ``xh`` (B, 4, N) and ``uvh`` (B, 3, N) their detached
    homogeneous points-last copies ``(x, 1)``, ``(u, v, 1)`` that the solver works on.
    ``w`` None means unit weights; ``R0``, ``t0`` None: the closed-form initialisation.
    (The ``forward(ctx, ...)`` form: with ``setup_context`` every call costs ~45 us more.)"""

    @staticmethod
    def forward(
        ctx: Any,
        x: torch.Tensor,
        uv: torch.Tensor,
        K: torch.Tensor,
        w: torch.Tensor | None,
        R0: torch.Tensor | None,
        t0: torch.Tensor | None,
        xh: torch.Tensor,
        uvh: torch.Tensor,
        max_iters: int,
        polish_iters: int,
        hessian: str,
    ) -> tuple[torch.Tensor, ...]:
        # (inference mode: the solver's hundreds of small ops dispatch faster; its outputs
        # are cloned out of it, so that autograd may save them)
        B, _, N = xh.shape
        uvT = uvh[:, :2]
        # one scratch buffer for the rows of the initialisation's DLT and then of the
        # solver, which the backward starts from where they are at the solution (made here,
        # outside inference mode, so that autograd may save them)
        scratch = xh.new_empty(B, 12, N)
        with torch.inference_mode():
            if R0 is None or t0 is None:
                R0, t0 = initial_pose(xh[:, :3], uvT, K, w, uv_h=uvh, scratch=scratch)
            Rt, lin, decrement, fresh = _levenberg_marquardt(
                xh, uvT, K, w, R0, t0, max_iters, polish_iters, scratch[:, :11]
            )
            n_or_w = N if w is None else w
            stationary = _is_stationary(lin, n_or_w, rtol=1e-8, atol=1e-16, decrement=decrement)
            # NaN/inf anywhere in R, t or the cost
            finite = is_finite(Rt.sum((1, 2)) + lin.cost)
            well_posed = _well_conditioned(lin.hess)
            converged = finite & lin.front & stationary & well_posed
            eye = torch.eye(3, 4, dtype=Rt.dtype, device=Rt.device)  # [I | 0]
            Rt = torch.where(finite[:, None, None], Rt, eye)
            R, t = Rt[..., :3], Rt[..., 3]
            cost = torch.where(finite, lin.cost, float("inf"))
            out = (R, t, _rotation_log(R), cost, converged, lin.hess)
        R, t, rvec, cost, converged, hess_gn = (a.clone() for a in out)
        rows = xh.new_empty(0) if fresh is None else scratch[:, :11]
        ctx.hessian = hessian
        ctx.mark_non_differentiable(converged)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(xh, uvh, K, w, R, t, rvec, converged, hess_gn, rows)
        return R, t, rvec, cost, converged

    @staticmethod
    @once_differentiable
    def backward(
        ctx: Any,
        grad_R: torch.Tensor | None,
        grad_t: torch.Tensor | None,
        grad_rvec: torch.Tensor | None,
        grad_cost: torch.Tensor | None,
        _grad_conv: Any,
    ) -> tuple:
        xh, uvh, K, w, R, t, rvec, converged, hess_gn, rows = ctx.saved_tensors
        x, uv = xh[:, :3], uvh[:, :2]
        n_x, n_uv, n_K, n_w = (bool(n) for n in ctx.needs_input_grad[:4])
        needs = (n_x, n_uv, n_K, n_w)
        # (inference mode: faster dispatch of the ~150 small ops; the gradients wrt the
        # points are written to tensors made outside it, those wrt K and w cloned out)
        B, _, N = x.shape
        out = (x.new_empty(B, N, 3), x.new_empty(B, N, 2))
        with torch.inference_mode():
            if rows.numel() == 0:
                geo = _geometry(x, uv, K, R, t)
            else:  # the solver's rows at the solution: (x_n, y_n, 1, 1/|Z|) first, r last
                geo = _geometry_at(rows[:, :4], K, r=rows[:, 9:])
            if grad_R is None and grad_t is None and grad_rvec is None:
                v = torch.zeros_like(t).repeat(1, 2)
            else:
                # upstream gradient in the tangent space: dR = [dw]_x R, dt = dw x t + dt
                #   ->  dL/dw = vee(G_R R^T - R G_R^T) + t x G_t,  dL/dt = G_t
                g_w = torch.zeros_like(t)
                if grad_R is not None:
                    g_w = (grad_R @ R.mT).flatten(1) @ _VEE.to(R)
                if grad_rvec is not None:
                    g_w = g_w + _log_jacobian_t(rvec, grad_rvec)
                if grad_t is None:
                    g_xi = torch.cat([g_w, torch.zeros_like(t)], -1)
                else:
                    g_xi = torch.cat([g_w + torch.linalg.cross(t, grad_t), grad_t], -1)
                if ctx.hessian == "exact":
                    H = hess_gn + _second_order_terms(K, w, geo)
                else:
                    H = hess_gn
                sol, info = torch.linalg.solve_ex(H, g_xi[..., None])
                # samples that did not converge (or whose exact Hessian is singular) get zero
                # gradient: every term of the vjp is a multiple of v or of the cost's
                # upstream gradient, and the geometry is finite; the minus sign is the
                # implicit function theorem's
                v = torch.where(((info == 0) & converged)[:, None], sol[..., 0], 0.0).neg_()
            if grad_cost is not None:
                grad_cost = torch.where(converged, grad_cost, 0.0)
            grads = _stationarity_vjp(
                x,
                uv,
                K,
                w,
                R,
                t,
                v,
                geo,
                needs,
                grad_cost,
                points_first=True,
                out=out,
            )
        grads_out = tuple(g if g is None or not g.is_inference() else g.clone() for g in grads)
        return (*grads_out, None, None, None, None, None, None, None)


# ------------------------------------------------------------------ public API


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
    the input dtype; the outputs come back in the input dtype.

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
    if hessian not in _HESSIANS:
        raise ValueError(f"hessian: expected one of {_HESSIANS}, got {hessian!r}")
    dims, Kb = check_correspondences(points_3d, points_2d, K, min_points=4, what="PnP")
    B, N = dims["B"], dims["N"]
    if weights is not None:
        check_shape(weights, "weights", ("B", "N"), dims)
        check_like(weights, "weights", points_3d, "points_3d")
        if bool((weights < 0).any()):
            raise ValueError("weights: must be non-negative")
    if max_iters < 0 or polish_iters < 0:
        raise ValueError("max_iters, polish_iters: must be non-negative")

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
        all_valid = bool(valid.all())
    if not all_valid:
        dx, duv, dK = _dummy_problem(N, f64, dev)
        x = torch.where(valid[:, None, None], x, dx)
        uv = torch.where(valid[:, None, None], uv, duv)
        Kd = torch.where(valid[:, None, None], Kd, dK)
        if w is not None:
            w = torch.where(valid[:, None], w, torch.ones_like(w))
    with torch.no_grad():
        # points-last layout (B, k, N) for the solver, homogeneous (its transforms and
        # projections are then plain matrix products)
        xh, uvh = _homogeneous(x.mT), _homogeneous(uv.mT)
        R0 = t0 = None  # the closed-form initialisation, run by the solver
        if pose_init is not None:
            R_init, t_init = pose_init
            check_shape(R_init, "pose_init[0]", ("B", 3, 3), dims)
            check_shape(t_init, "pose_init[1]", ("B", 3), dims)
            R0, t0 = R_init.detach().to(f64), t_init.detach().to(f64)
            ok = torch.isfinite(R0).flatten(1).all(-1) & torch.isfinite(t0).all(-1) & valid
            R0 = torch.where(ok[:, None, None], R0, torch.eye(3, dtype=f64, device=dev))
            t0 = torch.where(ok[:, None], t0, torch.zeros_like(t0))

    # the cost at the solution comes out of the solver, differentiable (envelope theorem)
    R, t, rvec, cost, converged = _BPnPFunction.apply(
        x, uv, Kd, w, R0, t0, xh, uvh, max_iters, polish_iters, hessian
    )
    if not all_valid:
        converged = converged & valid
        R = torch.where(valid[:, None, None], R, torch.eye(3, dtype=f64, device=dev))
        t = torch.where(valid[:, None], t, torch.zeros_like(t))
        rvec = torch.where(valid[:, None], rvec, torch.zeros_like(rvec))
        cost = torch.where(valid, cost, torch.full_like(cost, float("inf")))
    if dtype != f64:
        R, t, rvec, cost = R.to(dtype), t.to(dtype), rvec.to(dtype), cost.to(dtype)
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
        if hessian not in _HESSIANS:
            raise ValueError(f"hessian: expected one of {_HESSIANS}, got {hessian!r}")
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
