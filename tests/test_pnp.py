"""Tests of the BPnP layer (diffreg_ops.pnp)."""

from __future__ import annotations

import math

import cv2
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import diffreg_ops as dro
from diffreg_ops import _pnp_backward as backward
from diffreg_ops import _pnp_solver as solver
from diffreg_ops._pnp_init import horn_rotation, initial_pose, is_finite, nearest_rotation

from .helpers import gradcheck

F64 = torch.float64


def make_problem(
    B: int = 2,
    N: int = 10,
    noise: float = 0.0,
    depth: tuple[float, float] = (6.0, 8.0),
    planar: bool = False,
    seed: int = 0,
    f: float = 800.0,
) -> tuple[torch.Tensor, ...]:
    """World points, noisy pixels, K and the ground-truth pose of B synthetic scenes."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[f, 0.0, 319.5], [0.0, f * 1.01, 239.5], [0.0, 0.0, 1.0]], dtype=F64)
    R = dro.axis_angle_to_matrix(0.6 * torch.randn(B, 3, generator=g, dtype=F64))
    t = torch.tensor([0.1, -0.2, 0.5], dtype=F64) * torch.randn(B, 3, generator=g, dtype=F64)
    uv = torch.rand(B, N, 2, generator=g, dtype=F64) * torch.tensor([640.0, 480.0], dtype=F64)
    lo, hi = depth
    z = lo + (hi - lo) * torch.rand(B, N, generator=g, dtype=F64)
    x_cam = dro.backproject_pixels(uv, z, K)
    if planar:  # a tilted plane through the middle of the depth range
        rays = dro.pixel_rays(uv, K)
        n = torch.tensor([0.2, -0.3, 1.0], dtype=F64)
        d = 0.5 * (lo + hi)
        x_cam = rays * (d / (rays @ n))[..., None]
        uv, _ = dro.project_points(x_cam, K)
    # the camera pose is (R, t_cam) with t_cam chosen so that x_cam = R x + t_cam
    t_cam = t + torch.tensor([0.0, 0.0, 0.0], dtype=F64)
    x = dro.transform_points(x_cam, *dro.invert_pose(R, t_cam))
    uv_obs = uv + noise * torch.randn(uv.shape, generator=g, dtype=F64)
    return x, uv_obs, K, R, t_cam


CASES = {
    "noise_free": {},
    "noise_1px": {"noise": 1.0},
    "near_camera": {"noise": 1.0, "depth": (1.0, 4.0)},
    "planar": {"noise": 1.0, "planar": True},
}


@pytest.mark.parametrize("case", [*list(CASES), "weighted"])
@pytest.mark.parametrize("wrt", ["points_3d", "points_2d", "K", "weights"])
def test_gradcheck_exact(case: str, wrt: str) -> None:
    x, uv, K, _, _ = make_problem(B=2, N=8, seed=1, **CASES.get(case, {"noise": 1.0}))
    w = torch.ones(2, 8, dtype=F64)
    if case == "weighted":
        w = 0.2 + torch.rand(2, 8, dtype=F64, generator=torch.Generator().manual_seed(3))
    inputs = {"points_3d": x, "points_2d": uv, "K": K.clone(), "weights": w}

    def fn(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        args = dict(inputs, **{wrt: a})
        sol = dro.bpnp(args["points_3d"], args["points_2d"], args["K"], args["weights"])
        assert bool(sol.converged.all())
        return sol.R, sol.t

    assert gradcheck(fn, [inputs[wrt]])


@pytest.mark.parametrize("wrt", ["points_3d", "K", "weights"])
def test_gradcheck_rvec_and_cost(wrt: str) -> None:
    """The rotation vector and the cost come out of the solver with their own backward
    (inverse left Jacobian of SO(3); envelope theorem for the cost)."""
    x, uv, K, _, _ = make_problem(B=2, N=8, seed=2, noise=1.0)
    w = 0.2 + torch.rand(2, 8, dtype=F64, generator=torch.Generator().manual_seed(7))
    inputs = {"points_3d": x, "K": K.clone(), "weights": w}

    def fn(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        args = dict(inputs, **{wrt: a})
        sol = dro.bpnp(args["points_3d"], uv, args["K"], args["weights"])
        assert bool(sol.converged.all())
        return sol.rvec, sol.cost

    assert gradcheck(fn, [inputs[wrt]])


def test_unit_weights_fast_path_matches_explicit_ones() -> None:
    """``weights=None`` skips every weight multiply; same solution and gradients as ones."""
    x, uv, K, _, _ = make_problem(B=3, N=40, noise=1.0, seed=16)
    ones = torch.ones(3, 40, dtype=F64)
    grads = []
    for w in (None, ones):
        xr, uvr = x.clone().requires_grad_(), uv.clone().requires_grad_()
        sol = dro.bpnp(xr, uvr, K, w)
        loss = (sol.R * torch.arange(9.0, dtype=F64).view(3, 3)).sum() + sol.t.sum()
        loss = loss + sol.rvec.sum() + sol.cost.sum()
        grads.append((sol, *torch.autograd.grad(loss, [xr, uvr])))
    (a, gxa, gua), (b, gxb, gub) = grads
    assert a.converged.tolist() == b.converged.tolist() == [True] * 3
    for u, v in ((a.R, b.R), (a.t, b.t), (a.cost, b.cost), (gxa, gxb), (gua, gub)):
        torch.testing.assert_close(u, v, rtol=1e-9, atol=1e-10)


def test_rotation_log_matches_matrix_to_axis_angle() -> None:
    g = torch.Generator().manual_seed(3)
    axis = torch.nn.functional.normalize(torch.randn(64, 3, dtype=F64, generator=g), dim=-1)
    for angle in (0.0, 1e-9, 1e-5, 0.3, 2.0, 2.5, math.pi - 1e-6, math.pi):
        R = dro.axis_angle_to_matrix(angle * axis)
        torch.testing.assert_close(solver.rotation_log(R), dro.matrix_to_axis_angle(R))
    # all regimes in one batch (the near-pi samples are selected per sample)
    angle = torch.rand(64, 1, dtype=F64, generator=g) * math.pi
    angle[::5] = math.pi
    angle[1::5] = 0.0
    R = dro.axis_angle_to_matrix(angle * axis)
    out = solver.rotation_log(R)
    torch.testing.assert_close(out, dro.matrix_to_axis_angle(R))
    torch.testing.assert_close(dro.axis_angle_to_matrix(out), R)


def _procrustes_rotation(M: torch.Tensor) -> torch.Tensor:
    """Reference: the rotation maximising tr(R^T M), by SVD with the determinant fix."""
    U, _, Vh = torch.linalg.svd(M)
    D = torch.ones_like(M[..., 0])
    D[..., 2] = torch.linalg.det(U @ Vh)
    return (U * D[..., None, :]) @ Vh


@pytest.mark.parametrize("B", [16, 300])  # Horn's eigh path and the Newton path
def test_nearest_rotation_is_the_procrustes_rotation(B: int) -> None:
    g = torch.Generator().manual_seed(5)
    M = torch.randn(B, 3, 3, dtype=F64, generator=g)
    M = M * torch.linalg.det(M).sign()[:, None, None]  # det > 0 (the Newton path's domain)
    near = 2.5 * dro.axis_angle_to_matrix(torch.randn(B, 3, dtype=F64, generator=g))
    near = near + 1e-3 * torch.randn(B, 3, 3, dtype=F64, generator=g)  # a DLT's M
    for A in (M, near):
        R = nearest_rotation(A)
        torch.testing.assert_close(R, _procrustes_rotation(A), rtol=0, atol=1e-10)
        torch.testing.assert_close(R @ R.mT, torch.eye(3, dtype=F64).expand_as(R))
        assert torch.linalg.det(R).sub(1).abs().max() < 1e-12


def test_horn_rotation_handles_negative_determinants() -> None:
    g = torch.Generator().manual_seed(6)
    M = torch.randn(64, 3, 3, dtype=F64, generator=g)
    M = M * -torch.linalg.det(M).sign()[:, None, None]  # det < 0
    R = horn_rotation(M)
    torch.testing.assert_close(R, _procrustes_rotation(M), rtol=0, atol=1e-10)
    assert torch.linalg.det(R).sub(1).abs().max() < 1e-12


def test_is_finite_matches_isfinite() -> None:
    a = torch.tensor([0.0, -1.5, 1e308, -1e308, 5e-324, math.inf, -math.inf, math.nan], dtype=F64)
    assert torch.equal(is_finite(a), torch.isfinite(a))
    assert torch.equal(is_finite(a.float()), torch.isfinite(a.float()))


def _solver_case(
    case: str, w: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, solver.Steps]:
    """A case of CASES (B=8, N=50) laid out for the solver, and the solver's steps from the
    closed-form start."""
    x, uv, K, _, _ = make_problem(B=8, N=50, seed=7, **CASES[case])
    xT, uvT, Kb = x.mT.contiguous(), uv.mT.contiguous(), K.expand(8, 3, 3)
    R0, t0 = initial_pose(xT, uvT, Kb, None)
    steps = solver.levenberg_marquardt(solver.homogeneous(xT), uvT, Kb, w, R0, t0, 50, 4)
    return xT, uvT, Kb, steps


@pytest.mark.parametrize("case", list(CASES))
def test_solver_decrement_reuse_agrees_with_a_fresh_solve(case: str) -> None:
    # the solver hands back its last (damped) decrement only where it may stand for the
    # undamped one; `converged`'s stationarity test must then decide as a fresh solve does
    steps = _solver_case(case)[3]
    lin, dec = steps.lin, steps.decrement
    assert dec is not None  # these problems all end with tiny damping
    fresh = solver.is_stationary(lin, 50, rtol=1e-8, atol=1e-16)
    reused = solver.is_stationary(lin, 50, rtol=1e-8, atol=1e-16, decrement=dec)
    assert torch.equal(fresh, reused) and bool(fresh.all())


@pytest.mark.parametrize("case", list(CASES))
def test_solver_rows_are_the_geometry_at_its_solution(case: str) -> None:
    # with unit weights the solver hands back its last per-point rows where they are at the
    # returned pose; the backward's geometry from them equals the one computed afresh
    xT, uvT, Kb, steps = _solver_case(case)
    Rt, rows = steps.Rt, steps.rows
    assert rows is not None
    got = backward.geometry_at(rows[:, :4], Kb, r=rows[:, 9:])
    ref = backward.geometry(xT, uvT, Kb, Rt[..., :3], Rt[..., 3])
    for name in ("left", "r", "p"):
        torch.testing.assert_close(getattr(got, name), getattr(ref, name), rtol=1e-12, atol=1e-9)
    w = torch.ones(8, 50, dtype=F64)  # weighted rows carry sqrt(w): not handed back
    assert _solver_case(case, w)[3].rows is None


def test_backward_from_the_solver_rows_equals_the_recomputed_one() -> None:
    # the solver hands its rows at the solution to the backward, which reads its geometry
    # from them; without them it recomputes the geometry: the same gradients
    x, uv, K, _, _ = make_problem(B=4, N=30, noise=1.0, seed=3)
    xh, uvh = solver.homogeneous(x.mT), solver.homogeneous(uv.mT)
    Kb = K.expand(4, 3, 3)
    sol = solver.solve(xh, uvh, Kb, None, None, 50, 4)
    assert sol.rows is not None and bool(sol.converged.all())
    g = torch.Generator().manual_seed(8)
    upstream = backward.Upstream(*(torch.randn(a.shape, generator=g, dtype=F64) for a in sol[:4]))
    needs = backward.Needs()
    reused = backward.pose_vjp(x.mT, uv.mT, Kb, None, sol, upstream, needs, "exact")
    recomputed = backward.pose_vjp(
        x.mT, uv.mT, Kb, None, sol._replace(rows=None), upstream, needs, "exact"
    )
    # the differentiable path (double backward, torch.func, compile): the same closed forms
    pure = backward.pose_vjp_pure(
        x, uv, Kb, None, sol.R, sol.t, sol.rvec, sol.converged, upstream, needs, "exact"
    )
    assert reused[3] is None and recomputed[3] is None  # unit weights: no weight gradient
    for a, b, c in zip(reused[:3], recomputed[:3], pure[:3], strict=True):
        assert a is not None and b is not None and c is not None
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(c, b, rtol=1e-9, atol=1e-12)
    # and with weights and the Gauss-Newton Hessian
    w = 0.5 + torch.rand(4, 30, dtype=F64, generator=g)
    sol = solver.solve(xh, uvh, Kb, w, None, 50, 4)
    for hess in ("exact", "gauss_newton"):
        fast = backward.pose_vjp(x.mT, uv.mT, Kb, w, sol, upstream, needs, hess)
        pure = backward.pose_vjp_pure(
            x, uv, Kb, w, sol.R, sol.t, sol.rvec, sol.converged, upstream, needs, hess
        )
        for a, c in zip(fast, pure, strict=True):
            assert a is not None and c is not None
            torch.testing.assert_close(c, a, rtol=1e-9, atol=1e-12)


def test_one_camera_and_per_sample_cameras_agree() -> None:
    # a (3, 3) K takes the map of one camera, a (B, 3, 3) K one map per sample
    x, uv, K, _, _ = make_problem(B=3, N=40, noise=1.0, seed=11)
    K = K.clone()
    K[0, 1] = 0.7  # with skew
    one = dro.bpnp(x, uv, K)
    per_sample = dro.bpnp(x, uv, K.expand(3, 3, 3).contiguous())
    torch.testing.assert_close(one.R, per_sample.R, rtol=0, atol=1e-12)
    torch.testing.assert_close(one.cost, per_sample.cost, rtol=1e-12, atol=0)
    shared = solver.shared_moment_map(K.expand(3, 3, 3))
    torch.testing.assert_close(shared, solver.moment_map(K[None])[0], rtol=0, atol=0)


def test_zero_weight_point_behind_the_camera_gets_zero_weight_gradient() -> None:
    x, uv, K, R, t = make_problem(B=2, N=12, noise=1.0, seed=5)
    x_cam = dro.transform_points(x, R, t)
    x_cam[0, 0] = torch.tensor([0.5, -0.3, -3.0], dtype=F64)  # behind the camera
    x = dro.transform_points(x_cam, *dro.invert_pose(R, t))
    w = torch.ones(2, 12, dtype=F64)
    w[0, 0] = 0.0
    wr = w.clone().requires_grad_()
    sol = dro.bpnp(x, uv, K, wr)
    assert bool(sol.converged.all())
    (sol.t.sum() + sol.R.sum()).backward()
    assert wr.grad is not None and bool(torch.isfinite(wr.grad).all())
    assert wr.grad[0, 0] == 0.0 and bool((wr.grad[0, 1:] != 0).all())


def test_well_conditioned_is_the_scaled_eigenvalue_test() -> None:
    g = torch.Generator().manual_seed(4)
    A = torch.randn(200, 6, 5, dtype=F64, generator=g)  # rank 5, plus a ridge
    scale = torch.logspace(-14, 0, 200, dtype=F64)
    H = A @ A.mT + scale[:, None, None] * torch.eye(6, dtype=F64)
    H[:, 0] *= 1e3  # badly scaled rows and columns: the test is Jacobi-scaled
    H[:, :, 0] *= 1e3
    d = torch.diagonal(H, dim1=-2, dim2=-1).rsqrt()
    ref = torch.linalg.eigvalsh(H * d[:, :, None] * d[:, None, :])[:, 0] > 1e-10
    assert torch.equal(solver.well_conditioned(H), ref)
    assert 0 < int(ref.sum()) < 200


def _loss_grads(hessian: str, x, uv, K, w) -> list[torch.Tensor]:
    leaves = [a.clone().requires_grad_() for a in (x, uv, K, w)]
    sol = dro.bpnp(*leaves, hessian=hessian)
    probe = torch.linspace(-1, 1, 9, dtype=F64)
    loss = (sol.R.flatten(1) * probe).sum() + (sol.t * probe[:3]).sum()
    return list(torch.autograd.grad(loss, leaves))


def test_gauss_newton_backward_is_close_but_biased() -> None:
    x, uv, K, _, _ = make_problem(B=2, N=30, noise=2.0, seed=4, depth=(2.0, 5.0))
    w = torch.ones(2, 30, dtype=F64)
    exact = _loss_grads("exact", x, uv, K, w)
    gn = _loss_grads("gauss_newton", x, uv, K, w)
    for e, g in zip(exact, gn, strict=True):
        rel = float((e - g).norm() / e.norm())
        assert 1e-7 < rel < 0.1
    # noise-free: the residuals vanish, so the second-order terms do too
    x, uv, K, _, _ = make_problem(B=2, N=30, seed=4)
    exact = _loss_grads("exact", x, uv, K, w)
    gn = _loss_grads("gauss_newton", x, uv, K, w)
    for e, g in zip(exact, gn, strict=True):
        torch.testing.assert_close(e, g, rtol=1e-6, atol=1e-9)


def test_gradients_match_central_differences_of_the_forward() -> None:
    x, uv, K, _, _ = make_problem(B=1, N=12, noise=1.0, seed=5)
    probe_R = torch.randn(1, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    probe_t = torch.randn(1, 3, dtype=F64, generator=torch.Generator().manual_seed(1))

    def loss(x: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        sol = dro.bpnp(x, uv, K)
        return (sol.R * probe_R).sum() + (sol.t * probe_t).sum()

    xr, uvr = x.clone().requires_grad_(), uv.clone().requires_grad_()
    gx, guv = torch.autograd.grad(loss(xr, uvr), [xr, uvr])
    h = 1e-6
    for idx in [(0, 0, 0), (0, 3, 2), (0, 11, 1)]:
        e = torch.zeros_like(x)
        e[idx] = h
        fd = (loss(x + e, uv) - loss(x - e, uv)) / (2 * h)
        assert abs(float(fd) - float(gx[idx])) <= 1e-6 * max(1.0, abs(float(fd)))
    for idx in [(0, 0, 0), (0, 7, 1)]:
        e = torch.zeros_like(uv)
        e[idx] = h
        fd = (loss(x, uv + e) - loss(x, uv - e)) / (2 * h)
        assert abs(float(fd) - float(guv[idx])) <= 1e-6 * max(1.0, abs(float(fd)))


def test_exact_hessian_and_gradient_match_autograd() -> None:
    x, uv, K, R, t = make_problem(B=2, N=20, noise=3.0, seed=6, depth=(1.5, 4.0))
    K = K.clone()
    K[0, 1] = 2.0  # skew
    Kb = K.expand(2, 3, 3)
    w = 0.5 + torch.rand(2, 20, dtype=F64, generator=torch.Generator().manual_seed(2))
    H = backward.exact_hessian(x.mT, uv.mT, Kb, w, R, t)
    lin = solver.linearize(x.mT, uv.mT, Kb, w, R, t)
    for b in range(2):

        def cost(xi: torch.Tensor, b: int = b) -> torch.Tensor:
            dR = dro.axis_angle_to_matrix(xi[:3])
            X = x[b] @ (dR @ R[b]).T + dR @ t[b] + xi[3:]
            proj = (X @ K[:2].T) / X[:, 2:]
            return (w[b] * (proj - uv[b]).square().sum(-1)).sum()

        zero = torch.zeros(6, dtype=F64)
        torch.testing.assert_close(H[b], torch.func.hessian(cost)(zero), rtol=1e-10, atol=1e-8)
        torch.testing.assert_close(lin.grad[b], torch.func.grad(cost)(zero), rtol=1e-10, atol=1e-8)


def _stationarity_reference(
    x: torch.Tensor,
    uv: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    v: torch.Tensor,
) -> torch.Tensor:
    """``sum_b v_b . dC_b/dxi`` at ``xi = 0``, with the gradient taken by autograd of the
    cost in the camera-frame chart (double backward keeps it differentiable in the inputs).
    x (B, 3, N), uv (B, 2, N)."""
    xi = torch.zeros(x.shape[0], 6, dtype=x.dtype, requires_grad=True)
    dR = dro.axis_angle_to_matrix(xi[:, :3])
    X = (dR @ R) @ x + ((dR @ t[..., None])[..., 0] + xi[:, 3:])[..., None]
    proj = (K[:, :2] @ X) / X[:, 2:]
    cost = (w * (proj - uv).square().sum(1)).sum()
    (g,) = torch.autograd.grad(cost, xi, create_graph=True)
    return (v * g).sum()


def test_closed_form_vjp_matches_autograd_of_the_stationarity() -> None:
    x, uv, _, R, t = make_problem(B=2, N=15, noise=2.0, seed=15, depth=(1.5, 4.0))
    K = torch.tensor([[700.0, 1.5, 300.0], [0.0, 720.0, 250.0], [0.0, 0.0, 1.0]], dtype=F64)
    Kb = K.expand(2, 3, 3).clone()
    w = 0.5 + torch.rand(2, 15, dtype=F64, generator=torch.Generator().manual_seed(4))
    v = torch.randn(2, 6, dtype=F64, generator=torch.Generator().manual_seed(5))
    leaves = [a.clone().requires_grad_() for a in (x, uv, Kb, w)]
    S = _stationarity_reference(leaves[0].mT, leaves[1].mT, *leaves[2:], R, t, v)
    expected = list(torch.autograd.grad(S, leaves))
    # the model reads only fx, s, cx, fy, cy of K (K[1, 0] is assumed zero)
    expected[2][:, 1, 0] = 0.0
    got = backward.stationarity_vjp(backward.geometry(x.mT, uv.mT, Kb, R, t), Kb, w, R, v)
    for e, g in zip(expected, got, strict=True):
        torch.testing.assert_close(g, e, rtol=1e-10, atol=1e-10)


@settings(max_examples=25)
@given(st.integers(0, 2**31 - 1), st.integers(6, 40), st.booleans())
def test_hypothesis_noise_free_pose_is_recovered(seed: int, N: int, planar: bool) -> None:
    x, uv, K, R, t = make_problem(B=1, N=N, seed=seed, planar=planar)
    sol = dro.bpnp(x, uv, K)
    assert bool(sol.converged.all())
    assert float(dro.rotation_angle_between(sol.R, R).max()) < 1e-7
    torch.testing.assert_close(sol.t, t, atol=1e-8, rtol=1e-8)
    assert float(sol.cost.max()) < 1e-12


def _opencv_cost(x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor) -> float:
    ok, rvec, tvec = cv2.solvePnP(
        x.numpy(), uv.numpy(), K.numpy(), None, flags=cv2.SOLVEPNP_ITERATIVE
    )
    assert ok
    proj, _ = cv2.projectPoints(x.numpy(), rvec, tvec, K.numpy(), None)
    return float(((proj[:, 0] - uv.numpy()) ** 2).sum())


@settings(max_examples=25)
@given(st.integers(0, 2**31 - 1), st.integers(8, 60), st.sampled_from([0.5, 1.0, 3.0]))
def test_hypothesis_noisy_cost_not_above_opencv(seed: int, N: int, noise: float) -> None:
    x, uv, K, _, _ = make_problem(B=1, N=N, noise=noise, seed=seed, depth=(3.0, 9.0))
    sol = dro.bpnp(x, uv, K)
    assert bool(sol.converged.all())
    ref = _opencv_cost(x[0], uv[0], K)
    assert float(sol.cost[0]) <= ref * (1 + 1e-9) + 1e-9


def test_rotation_error_equals_optimum_with_many_points() -> None:
    x, uv, K, R, _ = make_problem(B=4, N=1000, noise=1.0, seed=7)
    sol = dro.bpnp(x, uv, K)
    assert bool(sol.converged.all())
    # the optimum of the noisy problem: OpenCV's LM polished to convergence
    for b in range(4):
        assert float(sol.cost[b]) <= _opencv_cost(x[b], uv[b], K) * (1 + 1e-9)
    assert float(dro.rotation_angle_between(sol.R, R).max()) < 0.2


def test_batched_equals_per_sample_and_float32_close() -> None:
    x, uv, K, _, _ = make_problem(B=5, N=30, noise=1.0, seed=8)
    sol = dro.bpnp(x, uv, K)
    for b in range(5):
        one = dro.bpnp(x[b : b + 1], uv[b : b + 1], K)
        torch.testing.assert_close(one.R[0], sol.R[b], atol=1e-10, rtol=0)
        torch.testing.assert_close(one.t[0], sol.t[b], atol=1e-9, rtol=0)
    sol32 = dro.bpnp(x.float(), uv.float(), K.float())
    assert sol32.R.dtype == torch.float32 and sol32.cost.dtype == torch.float32
    assert bool(sol32.converged.all())
    torch.testing.assert_close(sol32.R, sol.R.float(), atol=1e-4, rtol=0)
    torch.testing.assert_close(sol32.t, sol.t.float(), atol=1e-3, rtol=0)
    torch.testing.assert_close(sol.rvec, dro.matrix_to_axis_angle(sol.R))


def test_float32_gradients_flow() -> None:
    x, uv, K, _, _ = make_problem(B=2, N=20, noise=1.0, seed=9)
    x32 = x.float().requires_grad_()
    sol = dro.bpnp(x32, uv.float(), K.float())
    (sol.t.sum() + sol.rvec.sum()).backward()
    assert x32.grad is not None and x32.grad.dtype == torch.float32
    assert torch.isfinite(x32.grad).all() and float(x32.grad.abs().sum()) > 0


def test_pose_init_and_module() -> None:
    x, uv, K, R, t = make_problem(B=3, N=25, noise=0.5, seed=10)
    ref = dro.bpnp(x, uv, K)
    init = dro.axis_angle_to_matrix(torch.full((3, 3), 0.02, dtype=F64)) @ R
    sol = dro.bpnp(x, uv, K, pose_init=(init, t + 0.05))
    torch.testing.assert_close(sol.R, ref.R, atol=1e-9, rtol=0)
    layer = dro.BPnP(hessian="gauss_newton", max_iters=30)
    assert "gauss_newton" in repr(layer)
    torch.testing.assert_close(layer(x, uv, K).t, ref.t)


def test_cost_is_the_weighted_reprojection_error_and_differentiable() -> None:
    x, uv, K, _, _ = make_problem(B=2, N=15, noise=1.0, seed=11)
    w = 0.5 + torch.rand(2, 15, dtype=F64, generator=torch.Generator().manual_seed(0))
    sol = dro.bpnp(x, uv, K, w)
    proj, _ = dro.project_points(x, K, sol.R, sol.t)
    torch.testing.assert_close(sol.cost, (w * (proj - uv).square().sum(-1)).sum(-1))
    # envelope theorem: dC*/duv = partial derivative at the fixed optimal pose
    uvr = uv.clone().requires_grad_()
    dro.bpnp(x, uvr, K, w).cost.sum().backward()
    torch.testing.assert_close(uvr.grad, -2 * w[..., None] * (proj - uv), atol=1e-8, rtol=1e-6)


# ------------------------------------------------------------------ degenerate samples


def _degenerate(
    kind: str, x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor, w: torch.Tensor, pose
):
    x, uv, w = x.clone(), uv.clone(), w.clone()
    if kind == "collinear":
        s = torch.linspace(-1, 1, x.shape[1], dtype=F64)
        x[1] = torch.stack([s, 2 * s, 0.5 * s], -1) + torch.tensor([0.0, 0.0, 7.0], dtype=F64)
    elif kind == "coincident":
        x[1] = x[1, :1].expand_as(x[1])
    elif kind == "zero_weights":
        w[1] = 0.0
    elif kind == "behind_camera":
        # every other point mirrored through the camera centre: the same pixels, but the
        # pose that explains them has half of the points behind the camera
        R, t = pose
        xc = dro.transform_points(x[1:2], R[1:2], t[1:2])
        xc[:, ::2] = -xc[:, ::2]
        x[1] = dro.transform_points(xc, *dro.invert_pose(R[1:2], t[1:2]))[0]
    elif kind == "nan_pixel":
        uv[1, 3, 0] = float("nan")
    elif kind == "inf_point":
        x[1, 2, 1] = float("inf")
    elif kind == "three_weights":
        w[1, 3:] = 0.0
    elif kind == "singular_K":
        K = K.expand(x.shape[0], 3, 3).clone()
        K[1, 0, 0] = 0.0
    return x, uv, K, w


@pytest.mark.parametrize(
    "kind",
    [
        "collinear",
        "coincident",
        "zero_weights",
        "behind_camera",
        "nan_pixel",
        "inf_point",
        "three_weights",
        "singular_K",
    ],
)
def test_degenerate_sample_is_flagged_finite_and_isolated(kind: str) -> None:
    x0, uv0, K, R, t = make_problem(B=3, N=12, noise=0.5, seed=12)
    w0 = torch.ones(3, 12, dtype=F64)
    ref = dro.bpnp(x0, uv0, K, w0)
    x, uv, K, w = _degenerate(kind, x0, uv0, K, w0, (R, t))
    leaves = [a.clone().requires_grad_() for a in (x, uv, w)]
    sol = dro.bpnp(leaves[0], leaves[1], K, leaves[2])
    assert sol.converged.tolist() == [True, False, True]
    for a in (sol.R, sol.t, sol.rvec):
        assert torch.isfinite(a).all()
    assert not torch.isnan(sol.cost).any()
    for b in (0, 2):
        torch.testing.assert_close(sol.R[b], ref.R[b], atol=1e-12, rtol=0)
        torch.testing.assert_close(sol.t[b], ref.t[b], atol=1e-12, rtol=0)
    loss = (
        sol.R.sum() + sol.t.sum() + sol.rvec.sum() + torch.where(sol.converged, sol.cost, 0).sum()
    )
    grads = torch.autograd.grad(loss, leaves)
    for gr in grads:
        assert torch.isfinite(gr).all()
        assert float(gr[1].abs().max()) == 0.0
    assert float(grads[0][0].abs().max()) > 0


def test_bad_input_raises_naming_the_argument() -> None:
    x, uv, K, _, _ = make_problem(B=2, N=6)
    with pytest.raises(dro.ShapeError, match="points_2d"):
        dro.bpnp(x, uv[:, :5], K)
    with pytest.raises(dro.ShapeError, match="points_2d"):
        dro.bpnp(x, uv[:1], K)
    with pytest.raises(dro.ShapeError, match="points_3d"):
        dro.bpnp(x[..., :2], uv, K)
    with pytest.raises(dro.ShapeError, match="N >= 4"):
        dro.bpnp(x[:, :3], uv[:, :3], K)
    with pytest.raises(dro.ShapeError, match="B >= 1"):
        dro.bpnp(x[:0], uv[:0], K)
    with pytest.raises(dro.ShapeError, match="K"):
        dro.bpnp(x, uv, K[:2])
    with pytest.raises(dro.ShapeError, match="weights"):
        dro.bpnp(x, uv, K, torch.ones(2, 5, dtype=F64))
    with pytest.raises(ValueError, match="weights: must be non-negative"):
        dro.bpnp(x, uv, K, -torch.ones(2, 6, dtype=F64))
    with pytest.raises(ValueError, match="points_3d: expected a floating-point"):
        dro.bpnp(x.long(), uv.long(), K)
    with pytest.raises(ValueError, match="points_2d: dtype"):
        dro.bpnp(x, uv.float(), K)
    with pytest.raises(ValueError, match="hessian"):
        dro.bpnp(x, uv, K, hessian="newton")
    with pytest.raises(ValueError, match="hessian"):
        dro.BPnP(hessian="bfgs")
    with pytest.raises(dro.ShapeError, match="pose_init"):
        dro.bpnp(x, uv, K, pose_init=(torch.eye(3, dtype=F64), torch.zeros(2, 3, dtype=F64)))


def test_gradient_descent_through_the_layer_recovers_the_points() -> None:
    """BPnP's demo: learn 3-D points so that the layer's pose matches a target pose."""
    x, uv, K, R, t = make_problem(B=1, N=10, seed=13)
    x_learn = x + 0.05 * torch.randn(x.shape, dtype=F64, generator=torch.Generator().manual_seed(0))
    x_learn.requires_grad_()
    opt = torch.optim.Adam([x_learn], lr=2e-3)
    first = None
    for _ in range(60):
        sol = dro.bpnp(x_learn, uv, K)
        loss = (sol.R - R).square().sum() + (sol.t - t).square().sum()
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = float(loss.detach())
    assert final < 0.05 * first
    assert math.isfinite(final)


def test_device_matches_cpu(device: torch.device) -> None:
    x, uv, K, _, _ = make_problem(B=3, N=50, noise=1.0, seed=14)
    cpu = dro.bpnp(x, uv, K)
    xd, uvd = x.to(device).requires_grad_(), uv.to(device).requires_grad_()
    on = dro.bpnp(xd, uvd, K.to(device))
    torch.testing.assert_close(on.R.cpu(), cpu.R, atol=1e-9, rtol=0)
    assert on.converged.device.type == device.type and bool(on.converged.all())
    (on.R.sum() + on.t.sum()).backward()
    assert xd.grad is not None and xd.grad.device.type == device.type
