"""Batched closed-form PnP initialisation (private; used by the PnP solver and RANSAC).

Two linear estimators are computed for every sample, and the one with the lower
reprojection cost (fewest points behind the camera first) is kept:

* a weighted DLT of the 3x4 projection matrix on normalised image coordinates, valid for
  6 or more points in general position;
* a weighted plane-induced homography: the points are expressed in the frame of their best
  fitting plane (weighted PCA) and the homography to the normalised image is decomposed
  into a pose. Exact for planar scenes (where the DLT is singular) and a fallback for 4-5
  points; for non-planar scenes it is only a candidate.

Everything is batched over the leading dimension and laid out as (B, k, N) (points last,
so elementwise work is vectorised along N). Nothing raises on degenerate input: singular
systems give finite, possibly meaningless poses that the caller flags.
"""

from __future__ import annotations

import torch

__all__ = [
    "horn_rotation",
    "initial_pose",
    "is_finite",
    "nearest_rotation",
    "reprojection_cost",
    "traced",
]


def traced() -> bool:
    """Whether the PnP code runs under ``torch.compile`` or a ``torch.func`` transform.

    There it avoids every host synchronisation that only picks a faster path (it takes the
    path that is valid for every sample instead), and the solver runs under ``no_grad``:
    inductor cannot trace inference tensors ("Cannot set version_counter for inference
    tensor"). Eager calls keep ``inference_mode`` (cheaper dispatch of the small ops)."""
    return torch.compiler.is_compiling() or torch._C._are_functorch_transforms_active()


def is_finite(a: torch.Tensor) -> torch.Tensor:
    """``torch.isfinite`` in two ops instead of four (``a - a`` is 0 exactly where ``a`` is
    finite, NaN for NaN and inf); for the solver's many small per-sample checks."""
    return (a - a) == 0


def nearest_rotation(M: torch.Tensor, iters: int = 8) -> torch.Tensor:
    """The rotation factor of the polar decomposition of ``M`` (B, 3, 3), ``det M > 0``.

    This is the rotation closest to ``M`` in Frobenius norm. Computed by the scaled Newton
    iteration ``M <- (g M + M^-T / g) / 2`` with ``g = |det M|^(-1/3)``, where ``M^-T`` is
    the cofactor matrix over the determinant (columns ``b x c, c x a, a x b`` for
    ``M = [a b c]``): a few elementwise ops on (B, 3, 3), several times faster than a
    batched SVD for the thousands of tiny matrices RANSAC makes. Converges quadratically;
    8 iterations reach round-off for any condition number below ~1e6. Small batches use
    one batched 4x4 ``eigh`` instead (fewer kernel launches, see :func:`horn_rotation`).
    """
    if M.shape[0] <= 256:
        return horn_rotation(M)
    for _ in range(iters):
        a, b, c = M[..., 0], M[..., 1], M[..., 2]
        cof = torch.stack(
            [torch.cross(b, c, dim=-1), torch.cross(c, a, dim=-1), torch.cross(a, b, dim=-1)], -1
        )
        det = (a * cof[..., 0]).sum(-1)
        det = torch.where(det.abs() > 1e-300, det, torch.full_like(det, 1e-300))
        g = det.abs().pow(-1.0 / 3.0)[..., None, None]
        M = 0.5 * (g * M + cof / (det[..., None, None] * g))
    return M


def _quaternion_basis() -> torch.Tensor:
    """(9, 16) ``C`` with ``R(q).flatten() = (q q^T).flatten() @ C.T`` for a unit quaternion
    ``q = (w, x, y, z)``; so ``tr(R(q)^T M) = q^T N q`` with ``N.flatten() = M.flatten() @ C``."""
    W, X, Y, Z = 0, 1, 2, 3
    terms = {
        0: [(W, W, 1), (X, X, 1), (Y, Y, -1), (Z, Z, -1)],
        1: [(X, Y, 2), (W, Z, -2)],
        2: [(X, Z, 2), (W, Y, 2)],
        3: [(X, Y, 2), (W, Z, 2)],
        4: [(W, W, 1), (X, X, -1), (Y, Y, 1), (Z, Z, -1)],
        5: [(Y, Z, 2), (W, X, -2)],
        6: [(X, Z, 2), (W, Y, -2)],
        7: [(Y, Z, 2), (W, X, 2)],
        8: [(W, W, 1), (X, X, -1), (Y, Y, -1), (Z, Z, 1)],
    }
    C = torch.zeros(9, 4, 4, dtype=torch.float64)
    for entry, products in terms.items():
        for k, m, v in products:  # symmetrised
            C[entry, k, m] += 0.5 * v
            C[entry, m, k] += 0.5 * v
    return C.reshape(9, 16)


_QUATERNION = _quaternion_basis()


def horn_rotation(M: torch.Tensor) -> torch.Tensor:
    """The rotation maximising ``tr(R^T M)`` for (B, 3, 3) ``M`` (any sign of ``det M``):
    the quaternion of the largest eigenvalue of the symmetric 4x4 ``N`` with
    ``tr(R(q)^T M) = q^T N q`` (Horn, 1987). For ``det M > 0`` this is the polar factor."""
    C = _QUATERNION.to(M)
    N = (M.reshape(-1, 9) @ C).view(-1, 4, 4)
    q = torch.linalg.eigh(N)[1][..., 3]  # eigenvalues ascending
    return ((q[:, :, None] * q[:, None, :]).view(-1, 16) @ C.T).view(-1, 3, 3)


def _pinhole_inverse(K: torch.Tensor) -> torch.Tensor:
    """The top two rows (B, 2, 3) of ``K^-1`` for pinhole intrinsics
    ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (B, 3, 3), in closed form (a LAPACK inverse of
    tiny matrices costs more than these few elementwise ops):
    ``[[1/fx, -s/(fx fy), (s cy - cx fy)/(fx fy)], [0, 1/fy, -cy/fy]]``."""
    fx, s, cx, _, fy, cy = K[:, :2].reshape(-1, 6).unbind(1)
    ifx, ify = fx.reciprocal(), fy.reciprocal()
    sxy = s * ifx * ify
    return torch.stack(
        [ifx, -sxy, cy * sxy - cx * ifx, torch.zeros_like(fx), ify, -cy * ify], -1
    ).view(-1, 2, 3)


def _det3(M: torch.Tensor) -> torch.Tensor:
    """Determinants of (..., 3, 3) matrices, as the triple product of the columns (a few
    elementwise ops; ``torch.det`` runs an LU per matrix)."""
    return (M[..., 0] * torch.linalg.cross(M[..., 1], M[..., 2])).sum(-1)


def _weighted_centre(
    x: torch.Tensor, w: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | float]:
    if w is None:  # unit weights
        return x.mean(-1), float(x.shape[-1])
    wsum = w.sum(-1).clamp_min(torch.finfo(w.dtype).tiny)
    return (x * w[:, None, :]).sum(-1) / wsum[:, None], wsum


def _dlt_matrix_map(k: int) -> torch.Tensor:
    """(9k^2, 9k^2): the flattened DLT normal matrix of :func:`_dlt_matrix` as a linear map
    of the flattened moments (entries 0 and +-1: each output sums at most two moments)."""
    n = 3 * k
    M = torch.zeros(n, n, n, n, dtype=torch.float64)  # [moment i, j; output a, b]
    for i in range(k):
        for j in range(k):
            for bi, bj, gi, gj, sg in [
                (0, 0, 0, 0, 1), (1, 1, 0, 0, 1),  # S
                (0, 2, 0, 1, -1), (1, 2, 0, 2, -1),  # -S_x, -S_y
                (2, 0, 1, 0, -1), (2, 1, 2, 0, -1),  # -S_x^T, -S_y^T
                (2, 2, 1, 1, 1), (2, 2, 2, 2, 1),  # S_xx + S_yy
            ]:  # fmt: skip
                M[gi * k + i, gj * k + j, bi * k + i, bj * k + j] += sg
    return M.reshape(n * n, n * n)


_DLT_MAP = {k: _dlt_matrix_map(k) for k in (3, 4)}


def _dlt_matrix(G: torch.Tensor, k: int) -> torch.Tensor:
    """The DLT normal matrix ``[[S, 0, -S_x], [0, S, -S_y], [-S_x, -S_y, S_xx + S_yy]]``
    from the moments ``G`` (B, 3k, 3k) of the rows ``(X, m_x X, m_y X)`` (one mm)."""
    n = 3 * k
    return (G.reshape(-1, n * n) @ _DLT_MAP[k].to(G)).view(-1, n, n)


def _moments(
    X: torch.Tensor, m: torch.Tensor, w: torch.Tensor | None, Y: torch.Tensor | None = None
) -> torch.Tensor:
    """``sum_i w_i y_i y_i^T`` for ``y = (X, m_x X, m_y X)``: (B, 3k, 3k), one bmm. ``Y``
    (B, 3k, N): a buffer whose first k rows already are ``X``."""
    B, k, N = X.shape
    if traced():  # (dynamo does not trace out= into views: out of place)
        Y = torch.cat([X, X * m[:, :1], X * m[:, 1:]], 1)
    else:
        if Y is None:
            Y = X.new_empty(B, 3 * k, N)
            Y[:, :k] = X
        torch.mul(X, m[:, :1], out=Y[:, k : 2 * k])
        torch.mul(X, m[:, 1:], out=Y[:, 2 * k :])
    Yw = Y if w is None else Y * w[:, None, :]
    return Yw @ Y.transpose(1, 2)


def _smallest_eigenvector(A: torch.Tensor, fast: bool = False) -> torch.Tensor:
    """The eigenvector of the smallest eigenvalue of the PSD ``A`` (B, n, n): by ``eigh``,
    or with ``fast`` by three steps of inverse iteration (batched LU solves, ~10x cheaper
    than eigh for tiny matrices; accurate when the smallest eigenvalue is well separated, as
    for minimal sets in RANSAC)."""
    if not fast:
        return torch.linalg.eigh(A)[1][..., 0]  # eigenvalues ascending; A is PSD
    n = A.shape[-1]
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    shift = 1e-10 * torch.diagonal(A, dim1=-2, dim2=-1).sum(-1).clamp_min(1e-300)
    LU, pivots, _ = torch.linalg.lu_factor_ex(A + shift[:, None, None] * eye)
    v = torch.linspace(1.0, 2.0, n, dtype=A.dtype, device=A.device).expand(A.shape[0], n)[..., None]
    for _ in range(3):
        v = torch.linalg.lu_solve(LU, pivots, v)
        v = v / v.norm(dim=-2, keepdim=True).clamp_min(1e-300)
    return torch.nan_to_num(v[..., 0])


def _null_vector(
    X: torch.Tensor, m: torch.Tensor, w: torch.Tensor | None, fast: bool = False
) -> torch.Tensor:
    """Least-squares null vector of the stacked DLT rows of ``m ~ P X``; X (B, k, N).

    Every point gives the rows ``[X, 0, -m_x X]`` and ``[0, X, -m_y X]``; their weighted
    normal matrix has the block form ``[[S, 0, -S_x], [0, S, -S_y], [-S_x, -S_y, S_2]]``
    with ``S_f = sum_i w_i f_i X_i X_i^T``, so it is assembled from the moments of
    ``(X, m_x X, m_y X)`` (one bmm) instead of materialising the rows. Returns the
    eigenvector of the smallest eigenvalue, (B, 3k) (see :func:`_smallest_eigenvector`).
    """
    A = _dlt_matrix(_moments(X, m, w), X.shape[1])
    return _smallest_eigenvector(A, fast)


def _dlt(
    x: torch.Tensor,
    m: torch.Tensor,
    w: torch.Tensor | None,
    fast: bool = False,
    scratch: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """DLT pose, and the (unnormalised) second moments of the centred points (B, 3, 3).
    ``scratch``: an optional (B, 12, N) buffer for the rows."""
    c, _ = _weighted_centre(x, w)
    # moments of the centred points X = (x - c, 1)
    B, _, N = x.shape
    if traced():  # (out of place, see _moments)
        xc = x - c[:, :, None]
        G = _moments(torch.cat([xc, torch.ones_like(xc[:, :1])], 1), m, w)
    else:
        Y = x.new_empty(B, 12, N) if scratch is None else scratch
        torch.sub(x, c[:, :, None], out=Y[:, :3])
        Y[:, 3] = 1.0
        G = _moments(Y[:, :4], m, w, Y)
    # Jacobi scaling A' = D A D, D = diag(A)^(-1/2), for the conditioning (with the centring
    # this is what Hartley's normalisation does, for any scene scale): P = D P'
    A = _dlt_matrix(G, 4)
    d = torch.diagonal(A, dim1=-2, dim2=-1).clamp_min(torch.finfo(A.dtype).tiny).rsqrt()
    A = A * d[:, :, None] * d[:, None, :]
    if fast:
        P = _smallest_eigenvector(A, fast)
    else:
        # the scale is fixed by P'[2, 3] = 1 instead of |P'| = 1 (one 11x11 solve, several
        # times cheaper than eigh): with centred points P[2, 3] is the depth of the centroid
        # (times the unknown scale), never 0 for a scene in front of the camera
        sol, info = torch.linalg.solve_ex(A[:, :11, :11], -A[:, :11, 11:])
        P = torch.cat([sol[..., 0], torch.ones_like(sol[:, :1, 0])], -1)
        ok = (info == 0) & is_finite(sol.sum((1, 2)))
        # singular (degenerate) samples: the eigenvector instead (traced: for every sample,
        # no host sync)
        if traced() or not bool(ok.all()):
            P = torch.where(ok[:, None], P, _smallest_eigenvector(A))
    P = (P * d).view(-1, 3, 4)
    det = _det3(P[..., :3])
    P = torch.where(det[:, None, None] < 0, -P, P)
    R = nearest_rotation(P[..., :3])
    lam = det.abs().clamp_min(1e-300).pow(1.0 / 3.0)
    t = torch.baddbmm(P[..., 3:] / lam[:, None, None], R, c[..., None], alpha=-1.0)[..., 0]
    return R, t, G[:, :3, :3]


def _homography(
    x: torch.Tensor, m: torch.Tensor, w: torch.Tensor, fast: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    c, wsum = _weighted_centre(x, w)
    assert isinstance(wsum, torch.Tensor)  # (w is a tensor here)
    xc = x - c[:, :, None]
    cov = (xc * w[:, None, :]) @ xc.transpose(1, 2) / wsum[:, None, None]
    evals, vecs = torch.linalg.eigh(cov)
    e1, e2 = vecs[..., 2], vecs[..., 1]
    basis = torch.stack([e1, e2, torch.cross(e1, e2, dim=-1)], -1)  # columns, det = +1
    s = evals[..., 2].clamp_min(0).sqrt().clamp_min(1e-300)
    q = (basis.transpose(1, 2)[:, :2] @ xc) / s[:, None, None]  # (B, 2, N) plane coordinates
    Q = torch.cat([q, torch.ones_like(q[:, :1])], 1)
    H = _null_vector(Q, m, w, fast).reshape(-1, 3, 3)
    depth = (H[:, 2:] @ Q)[:, 0]
    H = H * torch.where((w * depth).sum(-1) < 0, -1.0, 1.0).to(H.dtype)[:, None, None]
    h1, h2, h3 = H[..., 0], H[..., 1], H[..., 2]
    lam = (0.5 * (h1.norm(dim=-1) + h2.norm(dim=-1))).clamp_min(1e-300)
    r1, r2 = h1 / lam[:, None], h2 / lam[:, None]
    Rp = nearest_rotation(torch.stack([r1, r2, torch.cross(r1, r2, dim=-1)], -1))
    R = Rp @ basis.transpose(-1, -2)
    t = s[:, None] * h3 / lam[:, None] - (R @ c[..., None])[..., 0]
    return R, t


def reprojection_cost(
    x: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted squared reprojection error in pixels, and the weight of points at z <= 0.

    Shapes: x (B, 3, N), uv (B, 2, N), K (B, 3, 3), w (B, N), R (B, 3, 3), t (B, 3)
    -> (B,), (B,). Points behind the camera are left out of the cost.
    """
    X = torch.baddbmm(t[:, :, None], R, x)
    z = X[:, 2]
    front = z > 0
    proj = (K[:, :2] @ X) / torch.where(front, z, torch.ones_like(z))[:, None]
    cost = (w * (proj - uv).square().sum(1) * front).sum(-1)
    behind = (w * ~front).sum(-1)
    return cost, behind


def initial_pose(
    x: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor | None,
    fast: bool = False,
    uv_h: torch.Tensor | None = None,
    scratch: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form pose for each sample: the better of DLT and plane homography.

    Args:
        x: (B, 3, N) world points. uv: (B, 2, N) pixels. K: (B, 3, 3). w: (B, N) >= 0,
            or None for unit weights.
        fast: null vectors by inverse iteration instead of eigh (for minimal sets).
        uv_h: optional (B, 3, N) homogeneous pixels ``(u, v, 1)``, if the caller has them
            (one matrix product then maps them to normalised coordinates).
        scratch: optional (B, 12, N) buffer for the DLT's rows (its contents are lost).

    Returns:
        (R (B, 3, 3), t (B, 3)), finite for every sample.
    """
    # normalised image coordinates m = K^-1 (u, v, 1) (the pinhole model reads fx, s, cx,
    # fy, cy of K: upper triangular with K[2, 2] = 1)
    Kinv = _pinhole_inverse(K)
    if uv_h is None:
        m = torch.baddbmm(Kinv[:, :2, 2:], Kinv[:, :2, :2], uv)
    else:
        m = torch.bmm(Kinv[:, :2], uv_h)
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    R_dlt, t_dlt, cov = _dlt(x, m, w, fast, scratch)
    candidates = [(R_dlt, t_dlt)]
    # the homography is only needed where the DLT may fail: fewer than 6 weighted points,
    # or (nearly) planar points (smallest / largest variance below 1e-3)
    evals = torch.linalg.eigvalsh(cov)
    flat = evals[:, 0] <= 1e-3 * evals[:, 2]
    few = (x.shape[-1] < 6) if w is None else ((w > 0).sum(-1) < 6)
    if traced() or bool((flat | few).any()):  # (traced: always, no host sync)
        if w is None:
            w = torch.ones_like(x[:, 0])
        candidates.append(_homography(x, m, w, fast))
    if len(candidates) == 1:  # nothing to choose from
        R, t = candidates[0]
        finite = is_finite(R.flatten(-2).sum(-1) + t.sum(-1))
        return (
            torch.where(finite[:, None, None], R, eye),
            torch.where(finite[:, None], t, torch.zeros_like(t)),
        )
    assert w is not None
    best = None
    for R, t in candidates:
        finite = torch.isfinite(R).flatten(-2).all(-1) & torch.isfinite(t).all(-1)
        R = torch.where(finite[:, None, None], R, eye)
        t = torch.where(finite[:, None], t, torch.zeros_like(t))
        cost, behind = reprojection_cost(x, uv, K, w, R, t)
        cost = torch.where(torch.isfinite(cost), cost, torch.full_like(cost, float("inf")))
        if best is None:
            best = (R, t, cost, behind)
            continue
        better = (behind < best[3]) | ((behind == best[3]) & (cost < best[2]))
        best = (
            torch.where(better[:, None, None], R, best[0]),
            torch.where(better[:, None], t, best[1]),
            torch.where(better, cost, best[2]),
            torch.where(better, behind, best[3]),
        )
    assert best is not None  # there is at least one candidate
    return best[0], best[1]
