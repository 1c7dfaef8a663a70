"""The BPnP solver: state buffers, Levenberg-Marquardt, retraction and rotation log.

:func:`solve` is the forward of :func:`~diffreg_ops.bpnp` on already validated, points-last
float64 input: the closed-form initialisation (or a given pose), Levenberg-Marquardt with
per-sample accept/reject, undamped Gauss-Newton polish, and the per-sample ``converged``
flag. Every line in the loop is a batched op on tiny tensors, so the code is written for
few ops (each costs a dispatch), not for few flops: buffers and their views are made once
per solve, and elementwise ops write into them with ``out=``.

All derivatives are taken in the camera-frame chart ``R <- Exp(dw) R, t <- Exp(dw) t + dt``
(``xi = (dw, dt)``); :mod:`diffreg_ops._pnp_backward` differentiates the solution.

One piece (~850 lines): the state layout, the linearisation's buffers and the loop are one design;
its out-of-place copy for torch.compile and torch.func (``_lm_step``) mirrors that loop.
"""

from __future__ import annotations

import contextlib
import math
from typing import NamedTuple

import torch

from ._pnp_init import initial_pose, is_finite, traced

__all__ = [
    "HAT",
    "VEE",
    "Linearization",
    "Solution",
    "Steps",
    "grad_free",
    "homogeneous",
    "is_stationary",
    "levenberg_marquardt",
    "linearize",
    "moment_map",
    "rotation_log",
    "shared_moment_map",
    "solve",
    "traced",
    "well_conditioned",
]


class Linearization(NamedTuple):
    """The cost's local model at a pose, per sample."""

    cost: torch.Tensor  # (B,)
    grad: torch.Tensor  # (B, 6)  dC/dxi
    hess: torch.Tensor  # (B, 6, 6)  Gauss-Newton Hessian
    front: torch.Tensor  # (B,)  every weighted point has Z > 0


# ------------------------------------------------------------------ solver state
#
# The solver carries each sample's state in one row of a (B, width) buffer, so that the
# per-sample accept/reject is one `where`; every field is a view into it, made once. The
# layout: [R | t] (row-major), then the linearisation at that pose: Gauss-Newton Hessian,
# gradient, cost (in this order: the moment map writes these three as one block), the
# smallest depth of a weighted point (cheirality: > 0), and the damping.
_STATE_LAYOUT = (("Rt", 12), ("hess", 36), ("grad", 6), ("cost", 1), ("minz", 1), ("lam", 1))
_STATE_SIZES = [size for _, size in _STATE_LAYOUT]
_STATE_OFFSET = {name: sum(_STATE_SIZES[:k]) for k, (name, _) in enumerate(_STATE_LAYOUT)}
_STATE_WIDTH = sum(_STATE_SIZES)
_PACKED = slice(_STATE_OFFSET["hess"], _STATE_OFFSET["cost"] + 1)  # what the moment map writes


class _State(NamedTuple):
    buf: torch.Tensor  # (B, width) see _STATE_LAYOUT
    Rt: torch.Tensor  # (B, 3, 4)
    R: torch.Tensor  # (B, 3, 3)
    t: torch.Tensor  # (B, 3)
    packed: torch.Tensor  # (B, 43): hess, grad, cost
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
    """A zeroed state for the batch of ``like``, with its views."""
    B = like.shape[0]
    buf = like.new_zeros(B, _STATE_WIDTH)
    Rt_flat, hess_flat, grad, cost_col, minz_col, lam_col = buf.split_with_sizes(_STATE_SIZES, 1)
    Rt, hess = Rt_flat.view(B, 3, 4), hess_flat.view(B, 6, 6)
    R, t_col = Rt.split_with_sizes([3, 1], 2)
    return _State(
        buf=buf,
        Rt=Rt,
        R=R,
        t=t_col.view(B, 3),
        packed=buf[:, _PACKED],
        hess=hess,
        diag=hess.diagonal(dim1=-2, dim2=-1),
        grad=grad,
        grad_col=grad.view(B, 6, 1),
        cost=cost_col.view(B),
        cost_col=cost_col,
        minz=minz_col.view(B),
        lam=lam_col.view(B),
        lam_col=lam_col,
    )


def _as_linearization(st: _State) -> Linearization:
    return Linearization(st.cost, st.grad, st.hess, st.minz > 0)


# ------------------------------------------------------------------ the linearisation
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
    """Per-solve constants of :func:`_linearize_into` (``xh`` (B, 4, N), ``uv`` (B, 2, N)),
    and the scratch buffers with the views into them that every linearisation writes (made
    once: every indexing op costs a dispatch). Rows are named by their entry of ``a``."""

    xh: torch.Tensor  # (B, 4, N) homogeneous points (x, 1)
    sw: torch.Tensor | None  # (B, N) sqrt of the weights; None: unit weights
    sw_col: torch.Tensor | None  # (B, 1, N)
    fx: torch.Tensor  # (B, 1)
    fy: torch.Tensor  # (B, 1)
    s: torch.Tensor  # (B, 1) skew
    cu: torch.Tensor  # (B, N) cx - u_obs: r_u = fx x_n + s y_n + cu
    cv: torch.Tensor  # (B, N) cy - v_obs: r_v = fy y_n + cv
    gmap: torch.Tensor  # (B, 121, 43): G -> (hess (36), grad (6), cost); (121, 43) if K is shared
    lift: torch.Tensor | None  # (B, N) see _lift; None: no zero weights to lift
    rows: torch.Tensor  # (B, 11, N) scratch for the rows a_i (in the order _ROW_ORDER)
    rows_t: torch.Tensor  # (B, N, 11) its transpose (a view)
    a_iz: torch.Tensor  # (B, N) the 1/Z row of `rows`
    a_xy: torch.Tensor  # (B, 2, N) the (x_n, y_n) rows
    a_y: torch.Tensor  # (B, N) the y_n row
    a_sq: torch.Tensor  # (B, 2, N) the (x_n^2, x_n y_n) rows
    a_y2: torch.Tensor  # (B, N) the y_n^2 row
    a_z: torch.Tensor  # (B, 2, N) the (x_n / Z, y_n / Z) rows
    a_r: torch.Tensor  # (B, 2, N) the residual rows
    a_ru: torch.Tensor  # (B, N) r_u
    a_rv: torch.Tensor  # (B, N) r_v
    xy: torch.Tensor  # (B, 2, N) unweighted (x_n, y_n): the rows a_xy, or scratch when weighted
    xn: torch.Tensor  # (B, N) its rows
    yn: torch.Tensor  # (B, N)
    xn_col: torch.Tensor  # (B, 1, N)
    X: torch.Tensor  # (B, 3, N) scratch: camera-frame points
    Z: torch.Tensor  # (B, N) its depth row
    XY: torch.Tensor  # (B, 2, N) its first two rows
    iz: torch.Tensor  # (B, N) 1/|Z|: the row a_iz (unit weights) or scratch
    iz_col: torch.Tensor  # (B, 1, N) the same
    zlift: torch.Tensor | None  # (B, N) scratch for Z + lift
    G: torch.Tensor  # (B, 11, 11) scratch: the moment matrix
    G_flat: torch.Tensor  # (B, 121), or (B, 1, 121) when gmap is per sample
    hat: torch.Tensor  # (3, 9) see _hat_basis
    sinc_scale: torch.Tensor  # (2,) 1 / pi, 1 / (2 pi)
    eye3: torch.Tensor  # (3, 3)


def _moment_map_basis() -> torch.Tensor:
    """(16, 121 * 43): the map of :func:`moment_map` as a linear function of the outer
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


def moment_map(K: torch.Tensor) -> torch.Tensor:
    """(B, 121, 43): ``G.flatten(1) @ map = (hess.flatten(1), grad, cost)``."""
    k = torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 1], torch.ones_like(K[:, 0, 0])], -1)
    entries = (k[:, :, None] * k[:, None, :]).view(-1, 16) @ _MOMENT_MAP.to(K)
    cols = _MOMENT_MAP_COLS.to(K.device)
    return K.new_zeros(K.shape[0], 121 * 43).index_copy_(1, cols, entries).view(-1, 121, 43)


def grad_free() -> contextlib.AbstractContextManager[None]:
    """``inference_mode`` in eager, ``no_grad`` where :func:`~diffreg_ops._pnp_init.traced`
    (inductor cannot trace inference tensors)."""
    return torch.no_grad() if traced() else torch.inference_mode()


def shared_moment_map(K: torch.Tensor) -> torch.Tensor:
    """:func:`moment_map` (121, 43) of the first camera of ``K`` (B, 3, 3), for a batch
    that shares one K (read from the tensor: no host synchronisation)."""
    return moment_map(K[:1])[0]


def homogeneous(x: torch.Tensor) -> torch.Tensor:
    """(B, k, N) -> (B, k + 1, N): a row of ones appended."""
    xh = x.new_empty(x.shape[0], x.shape[1] + 1, x.shape[2])
    xh[:, :-1] = x
    xh[:, -1] = 1.0
    return xh


def _hat_basis() -> torch.Tensor:
    """(3, 9) with ``(w @ basis).view(3, 3) == hat(w)``."""
    E = torch.zeros(3, 3, 3, dtype=torch.float64)
    E[2, 1, 0], E[1, 2, 0], E[2, 0, 1], E[0, 2, 1], E[1, 0, 2], E[0, 1, 2] = 1, -1, -1, 1, 1, -1
    return E.permute(2, 0, 1).reshape(3, 9)


HAT = _hat_basis()


def linearize(
    x: torch.Tensor,
    uv_obs: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    t: torch.Tensor,
) -> Linearization:
    """Cost, gradient, Gauss-Newton Hessian and cheirality at (R, t); x (B,3,N), uv (B,2,N).

    ``w`` None means unit weights."""
    st = _state(x)
    st.R.copy_(R)
    st.t.copy_(t)
    _linearize_into(_prepare(homogeneous(x), uv_obs, K, w), st)
    return _as_linearization(st)


def _linearize_into(p: _Problem, st: _State) -> None:
    """Writes the linearisation at the pose ``st.Rt`` into ``st`` (hess, grad, cost, minz)."""
    a = p.rows
    xn, yn = p.xn, p.yn
    torch.bmm(st.Rt, p.xh, out=p.X)  # (homogeneous: no bias pass)
    # (bool-mask ops are several times slower than arithmetic on CPU, so none here: points
    # behind the camera get a finite stand-in depth |Z|; cheirality is checked by minz)
    # (elementwise ops with out= write straight into the rows; small-matrix bmm would not)
    iz = torch.abs(p.Z, out=p.iz).clamp_min_(1e-12).reciprocal_()
    torch.mul(p.XY, p.iz_col, out=p.xy)
    torch.addcmul(p.cu, p.fx, xn, out=p.a_ru).addcmul_(p.s, yn)
    torch.addcmul(p.cv, p.fy, yn, out=p.a_rv)
    if p.sw is not None and p.sw_col is not None:
        p.a_r.mul_(p.sw_col)
        torch.mul(p.xy, p.sw_col, out=p.a_xy)
        torch.mul(iz, p.sw, out=p.a_iz)
    torch.mul(p.a_xy, p.xn_col, out=p.a_sq)
    torch.mul(p.a_y, yn, out=p.a_y2)
    torch.mul(p.a_xy, p.iz_col, out=p.a_z)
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
VEE = _VEE_TRACE[:, :3].contiguous()  # (9, 3): R.flatten(1) @ VEE = vee(R - R^T)


# (0.5 vee(R - R^T), cos(angle)) = R.flatten(1) @ _HALF_VEE_TRACE + _COS_BIAS
_HALF_VEE_TRACE = 0.5 * _VEE_TRACE
_COS_BIAS = torch.tensor([0.0, 0.0, 0.0, -0.5], dtype=torch.float64)


def rotation_log(R: torch.Tensor) -> torch.Tensor:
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
    if not traced() and not bool(near_pi.any()):  # (traced: no sync, both regimes)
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


def _solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched ``A^{-1} b`` that never raises; zero where the system is singular."""
    sol, info = torch.linalg.solve_ex(A, b[..., None])
    sol = sol[..., 0]
    ok = (info == 0) & is_finite(sol.sum(-1))
    return torch.where(ok[:, None], sol, 0.0)


def well_conditioned(H: torch.Tensor, tol: float = 1e-10) -> torch.Tensor:
    """The smallest eigenvalue of the Jacobi-scaled ``H`` exceeds ``tol``: by congruence with
    ``D^(1/2)`` (``D = diag H``), ``D^(-1/2) H D^(-1/2) - tol I`` is positive definite iff
    ``H - tol D`` is, i.e. iff its Cholesky factorisation exists (cheaper than ``eigvalsh``;
    a zero diagonal entry of the PSD ``H`` has a zero row, which fails it)."""
    # (a NaN or inf entry fails the factorisation: H is symmetric, so the entry is also
    # in the lower triangle, every entry of which enters a pivot, and LAPACK's potrf stops
    # at a NaN pivot; an inf diagonal entry gives inf - inf there)
    D = torch.diag_embed(torch.diagonal(H, dim1=-2, dim2=-1))
    return torch.linalg.cholesky_ex(torch.add(H, D, alpha=-tol))[1] == 0


def _newton_decrement(lin: Linearization) -> torch.Tensor:
    return (lin.grad * _solve(lin.hess, lin.grad)).sum(-1).abs()


def is_stationary(
    lin: Linearization,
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
    little enough to stand for it, see :func:`levenberg_marquardt`).
    """
    wsum = w if isinstance(w, int) else w.sum(-1)  # an int: that many unit weights
    dec = _newton_decrement(lin) if decrement is None else decrement.abs()
    return dec <= rtol * lin.cost + atol * wsum


# the solver's relative decrement tolerances: undamped polish below the first, stop below
# the second (see levenberg_marquardt)
_POLISH_RTOL, _STOP_RTOL = 1e-10, 1e-14


class Steps(NamedTuple):
    """The result of :func:`levenberg_marquardt`."""

    Rt: torch.Tensor  # (B, 3, 4) the pose [R | t]
    lin: Linearization  # at that pose
    # (B,) the Newton decrement there when the loop stopped with every sample's damping
    # tiny, else None (the caller computes it)
    decrement: torch.Tensor | None
    # with unit weights, the (B, 11, N) rows of _linearize_into where they hold every
    # sample's values at the returned pose, else None; their first four are the
    # backward's (x_n, y_n, 1, 1/|Z|), their last two the residual
    rows: torch.Tensor | None
    # the iteration budget ran out with samples still active (known without a sync)
    exhausted: bool = False


def levenberg_marquardt(
    xh: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    t: torch.Tensor,
    max_iters: int,
    polish_iters: int,
    rows: torch.Tensor | None = None,
) -> Steps:
    """The solver, on homogeneous points ``xh`` (B, 4, N) and pixels ``uv`` (B, 2, N),
    from the pose ``R`` (B, 3, 3), ``t`` (B, 3); ``rows``: an optional (B, 11, N) buffer for
    the per-point rows (see :class:`Steps`).

    Every line below is a batched op on tiny tensors, so the loop is written for few ops:
    they, not the arithmetic, are the cost at moderate N. Where :func:`traced`, the same
    iteration runs out of place (:func:`_lm_plan`, :func:`_lm_step`)."""
    if traced():
        return _levenberg_marquardt_pure(xh, uv, K, w, R, t, max_iters, polish_iters)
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
        if not bool(active.any()):  # the one host sync of an iteration
            return _finish(prob, st, new, stepped, decrement[:, 0], damp)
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
    # (the budget ran out with samples active; none was asked for: nothing ran out)
    exhausted = max_iters + polish_iters > 0
    return Steps(st.Rt, _as_linearization(st), None, None, exhausted)


# ------------------------------------------------------------------ the traced solver
#
# The iteration of levenberg_marquardt in out-of-place ops, for torch.compile and torch.func
# (dynamo does not trace out= into views). State: the pose Rt (B, 3, 4), its Linearization,
# the damping lam (B,) and alive (B,). One iteration is _lm_step (the step planned by the
# previous iteration, its accept/reject, the next plan) between two host syncs, so that a
# compiled solver is one graph per iteration.


class _PureProblem(NamedTuple):
    xh: torch.Tensor  # (B, 4, N)
    cu: torch.Tensor  # (B, N) cx - u_obs
    cv: torch.Tensor  # (B, N) cy - v_obs
    fx: torch.Tensor  # (B, 1)
    fy: torch.Tensor  # (B, 1)
    s: torch.Tensor  # (B, 1)
    sw: torch.Tensor | None  # (B, 1, N) sqrt of the weights; None: unit weights
    lift: torch.Tensor | None  # (B, N) see _lift
    gmap: torch.Tensor  # (121, 43), or (B, 121, 43) per sample
    rtol: torch.Tensor  # (2,) the decrement thresholds, see levenberg_marquardt
    atol: torch.Tensor  # (B, 2) or (2,)


def _linearize_pure(p: _PureProblem, Rt: torch.Tensor) -> Linearization:
    """:func:`_linearize_into` out of place."""
    X = Rt @ p.xh
    Z = X[:, 2]
    iz = Z.abs().clamp_min(1e-12).reciprocal()
    xn, yn = (X[:, :2] * iz[:, None]).unbind(1)
    ru = p.cu + p.fx * xn + p.s * yn
    rv = p.cv + p.fy * yn
    a = torch.stack(
        [xn, yn, torch.ones_like(xn), iz, xn * xn, xn * yn, yn * yn, xn * iz, yn * iz, ru, rv], 1
    )  # (B, 11, N) in the order _ROW_ORDER
    if p.sw is not None:
        a = a * p.sw
    G = (a @ a.mT).flatten(1)
    packed = G @ p.gmap if p.gmap.dim() == 2 else (G[:, None] @ p.gmap)[:, 0]
    hess, grad, cost = packed.split_with_sizes([36, 6, 1], 1)
    minz = (Z if p.lift is None else Z + p.lift).amin(-1)
    return Linearization(cost[:, 0], grad, hess.view(-1, 6, 6), minz)


def _retract_pure(Rt: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """``R <- Exp(dw) R, t <- Exp(dw) t + dt`` for ``step = (dw, dt)`` (B, 6), as
    :func:`_retract`."""
    dw = step[:, :3]
    W = (dw @ HAT.to(dw)).view(-1, 3, 3)
    theta = torch.linalg.vector_norm(dw, dim=-1)[:, None, None]
    a, b2 = torch.sinc(theta / math.pi), torch.sinc(theta / (2 * math.pi))
    eye = torch.eye(3, dtype=Rt.dtype, device=Rt.device)
    bW = b2 * W
    dR = eye + a * W + 0.5 * (bW @ bW)
    Rt = dR @ Rt
    return torch.cat([Rt[..., :3], Rt[..., 3:] + step[:, 3:, None]], -1)


class _PureState(NamedTuple):
    Rt: torch.Tensor  # (B, 3, 4)
    lin: Linearization  # at Rt (minz in its `front` slot)
    lam: torch.Tensor  # (B,)
    alive: torch.Tensor  # (B,)


class _Plan(NamedTuple):
    step: torch.Tensor  # (B, 6) the damped Newton step (to be subtracted)
    decrement: torch.Tensor  # (B,) its decrement
    active: torch.Tensor  # (B,) the samples that take it


def _lm_plan(p: _PureProblem, st: _PureState) -> tuple[_PureState, _Plan]:
    """The damped step at ``st``, and which samples take it (levenberg_marquardt's first
    half of an iteration)."""
    lin = st.lin
    diag = lin.hess.diagonal(dim1=-2, dim2=-1)
    damp = diag.clamp_min(1e-12 * diag.amax(-1, keepdim=True)) * st.lam[:, None]
    sol = torch.linalg.solve_ex(lin.hess + torch.diag_embed(damp), lin.grad[..., None])[0]
    sol = sol[..., 0].nan_to_num(0.0, 0.0, 0.0)
    decrement = torch.linalg.vecdot(lin.grad, sol)
    above = decrement[:, None] > p.atol + lin.cost[:, None] * p.rtol
    lam = st.lam * above[:, 0]
    active = above[:, 1] & st.alive
    return st._replace(lam=lam), _Plan(sol, decrement, active)


def _lm_step(p: _PureProblem, st: _PureState, plan: _Plan) -> tuple[_PureState, _Plan]:
    """The planned step, its per-sample accept/reject, and the next plan."""
    Rt_new = _retract_pure(st.Rt, -plan.step * plan.active[:, None])
    new = _linearize_pure(p, Rt_new)
    lin = st.lin
    accept = (new.cost <= lin.cost * (1 + 1e-12)) & (new.front > 0) & plan.active
    lam_rejected = torch.where(plan.active, (st.lam * 10).clamp_min(1e-6), st.lam)
    lam = torch.where(accept, st.lam * 0.1, lam_rejected)
    a3, a1 = accept[:, None, None], accept[:, None]
    st = _PureState(
        torch.where(a3, Rt_new, st.Rt),
        Linearization(
            torch.where(accept, new.cost, lin.cost),
            torch.where(a1, new.grad, lin.grad),
            torch.where(a3, new.hess, lin.hess),
            torch.where(accept, new.front, lin.front),
        ),
        lam,
        st.alive & (lam <= 1e12),
    )
    return _lm_plan(p, st)


def _levenberg_marquardt_pure(
    xh: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    R: torch.Tensor,
    t: torch.Tensor,
    max_iters: int,
    polish_iters: int,
) -> Steps:
    """:func:`levenberg_marquardt` out of place (no rows, no decrement handed back)."""
    cu, cv = (K[:, :2, 2:] - uv).unbind(1)
    wsum = float(xh.shape[-1]) if w is None else w.sum(-1)[:, None]
    p = _PureProblem(
        xh=xh,
        cu=cu,
        cv=cv,
        fx=K[:, 0, 0, None],
        fy=K[:, 1, 1, None],
        s=K[:, 0, 1, None],
        sw=None if w is None else w.sqrt()[:, None],
        lift=None if w is None else _lift(w),
        gmap=shared_moment_map(K) if K.stride(0) == 0 else moment_map(K),
        rtol=xh.new_tensor([_POLISH_RTOL, _STOP_RTOL]),
        atol=wsum * xh.new_tensor([1e-18, 1e-24]),
    )
    Rt = torch.cat([R, t[:, :, None]], -1)
    lin = _linearize_pure(p, Rt)
    st = _PureState(Rt, lin, torch.full_like(lin.cost, 1e-6), is_finite(lin.cost))
    st, plan = _lm_plan(p, st)
    exhausted = max_iters + polish_iters > 0  # (as levenberg_marquardt's)
    for _ in range(max_iters + polish_iters):
        if not bool(plan.active.any()):  # the one host sync of an iteration
            exhausted = False
            break
        st, plan = _lm_step(p, st, plan)
    return Steps(st.Rt, _as_pure_linearization(st.lin), None, None, exhausted)


def _as_pure_linearization(lin: Linearization) -> Linearization:
    """``front`` from the smallest depth (the pure state carries the depth there)."""
    return lin._replace(front=lin.front > 0)


def _finish(
    p: _Problem,
    st: _State,
    new: _State,
    stepped: bool,
    decrement: torch.Tensor,
    damp: torch.Tensor,
) -> Steps:
    """The loop's result once no sample is active, with the two shortcuts it allows.

    * ``decrement``: the damped decrement stands for the undamped one where the damping
      is at most 1e-6 of the diagonal: with Jacobi-scaled eigenvalues above 1e-10
      (``converged`` requires that) it is then at most 1e4 times smaller, which the looser
      stationarity test of ``converged`` absorbs;
    * ``rows``: ``p.rows`` hold every sample's (unweighted) values at ``st.Rt`` where the
      last linearisation was at ``st.Rt`` or at a trial pose equal to it, for every sample
      (a rejected step leaves them at the trial; a NaN pose compares unequal).

    Both tests are read in one host sync; where the solver is :func:`traced` neither is
    taken (no sync: the caller computes the decrement, the backward its geometry)."""
    lin = _as_linearization(st)
    if traced():
        return Steps(st.Rt, lin, None, None)
    damped = (damp > 1e-6 * st.diag).any()
    moved = (new.Rt != st.Rt).any() if stepped else torch.zeros_like(damped)
    if p.sw is not None:
        moved = torch.ones_like(damped)
    tests = torch.stack([damped, moved]).tolist()
    return Steps(st.Rt, lin, None if tests[0] else decrement, None if tests[1] else p.rows)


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
    # (the skew term is always applied: testing for a zero skew would cost a host sync)
    gmap = shared_moment_map(K) if shared else moment_map(K)
    G = xh.new_empty(B, 11, 11)
    X = xh.new_empty(B, 3, N)
    row = a.unbind(1)
    a_xy, _, _, a_sq, _, a_z, a_r = a.split_with_sizes([2, 1, 1, 2, 1, 2, 2], 1)
    xn, yn = xy.unbind(1)
    return _Problem(
        xh=xh,
        sw=sw,
        sw_col=sw_col,
        fx=fx,
        fy=fy,
        s=s,
        cu=cu,
        cv=cv,
        gmap=gmap,
        lift=lift,
        rows=a,
        rows_t=a.transpose(1, 2),
        a_iz=row[3],
        a_xy=a_xy,
        a_y=row[1],
        a_sq=a_sq,
        a_y2=row[6],
        a_z=a_z,
        a_r=a_r,
        a_ru=row[9],
        a_rv=row[10],
        xy=xy,
        xn=xn,
        yn=yn,
        xn_col=xy[:, :1],
        X=X,
        Z=X[:, 2],
        XY=X[:, :2],
        iz=iz,
        iz_col=iz[:, None],
        zlift=zlift,
        G=G,
        G_flat=G.view(B, 121) if shared else G.view(B, 1, 121),
        hat=HAT.to(xh),
        sinc_scale=xh.new_tensor([1 / math.pi, 0.5 / math.pi]),
        eye3=torch.eye(3, dtype=xh.dtype, device=xh.device),
    )


# ------------------------------------------------------------------ the forward


class Solution(NamedTuple):
    """The solver's result, per sample (see :func:`solve`)."""

    R: torch.Tensor  # (B, 3, 3), [I | 0] where not finite
    t: torch.Tensor  # (B, 3)
    rvec: torch.Tensor  # (B, 3) axis-angle of R
    cost: torch.Tensor  # (B,) inf where not finite
    converged: torch.Tensor  # (B,) bool
    hess_gn: torch.Tensor  # (B, 6, 6) Gauss-Newton Hessian at the solution
    rows: torch.Tensor | None  # (B, 11, N) the rows at the solution (see Steps.rows)
    exhausted: bool = False  # see Steps.exhausted


def solve(
    xh: torch.Tensor,
    uvh: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    pose_init: tuple[torch.Tensor, torch.Tensor] | None,
    max_iters: int,
    polish_iters: int,
) -> Solution:
    """The forward of :func:`~diffreg_ops.bpnp` on valid input.

    Args:
        xh: :math:`(B, 4, N)` float64 homogeneous points ``(x, 1)``, points last.
        uvh: :math:`(B, 3, N)` homogeneous pixels ``(u, v, 1)``.
        K: :math:`(B, 3, 3)` intrinsics (an expanded view where one K is shared).
        w: :math:`(B, N)` positive-or-zero weights, or None for unit weights.
        pose_init: ``(R (B, 3, 3), t (B, 3))``, or None: the closed-form initialisation.
        max_iters: Levenberg-Marquardt iterations at most.
        polish_iters: undamped Gauss-Newton steps after them.

    Returns:
        A :class:`Solution` of tensors made outside inference mode (autograd may save
        them); ``converged`` requires a finite, stationary, well-conditioned solution with
        every weighted point in front of the camera.
    """
    # (inference mode in eager: the solver's hundreds of small ops dispatch faster; its
    # outputs are cloned out of it; no_grad where traced, see grad_free)
    B, _, N = xh.shape
    uv = uvh[:, :2]
    # one scratch buffer for the rows of the initialisation's DLT and then of the solver,
    # which the backward starts from where they are at the solution (made outside
    # inference mode, so that autograd may save them)
    scratch = xh.new_empty(B, 12, N)
    with grad_free():
        if pose_init is None:
            R0, t0 = initial_pose(xh[:, :3], uv, K, w, uv_h=uvh, scratch=scratch)
        else:
            R0, t0 = pose_init
        steps = levenberg_marquardt(xh, uv, K, w, R0, t0, max_iters, polish_iters, scratch[:, :11])
        lin = steps.lin
        n_or_w = N if w is None else w
        stationary = is_stationary(lin, n_or_w, rtol=1e-8, atol=1e-16, decrement=steps.decrement)
        # NaN/inf anywhere in R, t or the cost
        finite = is_finite(steps.Rt.sum((1, 2)) + lin.cost)
        converged = finite & lin.front & stationary & well_conditioned(lin.hess)
        eye = torch.eye(3, 4, dtype=xh.dtype, device=xh.device)  # [I | 0]
        Rt = torch.where(finite[:, None, None], steps.Rt, eye)
        R, t = Rt[..., :3], Rt[..., 3]
        cost = torch.where(finite, lin.cost, float("inf"))
        out = (R, t, rotation_log(R), cost, converged, lin.hess)
    R, t, rvec, cost, converged, hess_gn = (a.clone() for a in out)
    rows = None if steps.rows is None else scratch[:, :11]
    return Solution(R, t, rvec, cost, converged, hess_gn, rows, steps.exhausted)
