"""bpnp and pnp_ransac in PyTorch 2's toolchain: torch.compile, torch.func, double
backward, autocast, host synchronisations, and the unconverged-gradient warning.

The compiled cases use dynamo with the ``aot_eager`` backend (dynamo's graphs, graph breaks
and AOTAutograd's forward and backward graphs, without inductor's code generation, which
takes about a minute for bpnp on the CI's CPU); ``benchmarks/bm_pnp.py --compiled`` checks
inductor against eager at B=16, N=1000. The compiled functions are made once per module.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from typing import Any
from unittest import mock

import pytest
import torch
from torch._dynamo.utils import counters

import diffreg_ops as dro
from diffreg_ops import _pnp_solver as solver

from .helpers import count_syncs
from .test_pnp import make_problem
from .test_ransac import with_outliers

F64 = torch.float64


def _probe_loss(sol: Any) -> torch.Tensor:
    """A loss that reads every differentiable output (R, t, rvec, cost)."""
    weights = torch.arange(9.0, dtype=sol.R.dtype).view(3, 3)
    return (sol.R * weights).sum() + sol.t.sum() + 0.5 * sol.rvec.sum() + 1e-3 * sol.cost.sum()


def _value_and_grads(fn: Callable[..., Any], *inputs: torch.Tensor) -> list[torch.Tensor]:
    leaves = [a.detach().clone().requires_grad_() for a in inputs]
    sol = fn(*leaves)
    grads = torch.autograd.grad(_probe_loss(sol), leaves)
    return [sol.R, sol.t, sol.rvec, sol.cost, sol.converged.double(), *grads]


def _assert_rel_close(got: list[torch.Tensor], want: list[torch.Tensor], rtol: float) -> None:
    for a, b in zip(got, want, strict=True):
        assert a.dtype == b.dtype
        err = float((a - b).abs().max().detach() / b.abs().max().clamp_min(1e-300).detach())
        assert err <= rtol, err


# ------------------------------------------------------------------ torch.compile


class _UserModel(torch.nn.Module):
    """bpnp inside a user's module, with a learnt point offset before it."""

    def __init__(self) -> None:
        super().__init__()
        self.pnp = dro.BPnP()
        self.offset = torch.nn.Parameter(torch.zeros(3, dtype=F64))

    def forward(
        self, x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor, w: torch.Tensor
    ) -> dro.PnPSolution:
        return self.pnp(x + self.offset.to(x.dtype), uv, K, w)


def _bpnp_fn(
    x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor, w: torch.Tensor
) -> dro.PnPSolution:
    return dro.bpnp(x, uv, K, w)


def _ransac_fn(x: torch.Tensor, uv: torch.Tensor, K: torch.Tensor) -> dro.RansacSolution:
    return dro.pnp_ransac(x, uv, K, generator=torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def compiled() -> Iterator[dict[str, Callable[..., Any]]]:
    torch._dynamo.reset()
    counters.clear()
    model = _UserModel()
    yield {
        "bpnp": torch.compile(_bpnp_fn, backend="aot_eager"),
        "module": torch.compile(model, backend="aot_eager"),
        "eager_module": model,
        "ransac": torch.compile(_ransac_fn, backend="aot_eager"),
    }
    torch._dynamo.reset()


def _break_lines() -> set[str]:
    """The first lines of the graph-break reasons dynamo recorded."""
    return {reason.splitlines()[0] for reason in counters["graph_break"]}


def test_compiled_bpnp_equals_eager_and_breaks_only_at_the_solver_sync(
    compiled: dict[str, Callable[..., Any]],
) -> None:
    """Weighted, with a negative weight in sample 1: eager raises a ValueError (a host
    sync); compiled, that sample comes back unconverged, and the others as in eager."""
    x, uv, K, _, _ = make_problem(B=4, N=200, noise=1.0, seed=1)
    w = 0.5 + torch.rand(4, 200, dtype=F64, generator=torch.Generator().manual_seed(1))
    w[1, 7] = -1.0
    with pytest.raises(ValueError, match="weights: must be non-negative"):
        dro.bpnp(x, uv, K, w)
    counters["graph_break"].clear()
    got = _value_and_grads(compiled["bpnp"], x, uv, K, w)
    assert got[4].tolist() == [1.0, 0.0, 1.0, 1.0]  # converged
    keep = [0, 2, 3]
    want = _value_and_grads(_bpnp_fn, x[keep], uv[keep], K, w[keep])
    _assert_rel_close([a[keep] for a in got[:5]], want[:5], 1e-6)
    _assert_rel_close([got[5][keep], got[6][keep], got[8][keep]], [want[5], want[6], want[8]], 1e-6)
    assert float(got[5][1].abs().max()) == 0.0  # the invalid sample: no gradient
    # the data-dependent breaks only: the solver's early stop (one .item() per
    # iteration), and the autograd.Function's apply (its forward is that loop)
    reasons = _break_lines()
    assert reasons, "dynamo recorded no graph break"
    allowed = ("Unsupported Tensor.item()", "Unsupported custom jvp")
    assert all(r.startswith(allowed) for r in reasons), reasons


def test_compiled_module_float32_equals_eager(compiled: dict[str, Callable[..., Any]]) -> None:
    x, uv, K, _, _ = (a.float() for a in make_problem(B=4, N=200, noise=1.0, seed=2))
    w = 0.5 + torch.rand(4, 200, generator=torch.Generator().manual_seed(2))
    got = _value_and_grads(compiled["module"], x, uv, K, w)
    _assert_rel_close(got, _value_and_grads(compiled["eager_module"], x, uv, K, w), 1e-4)


def test_compiled_ransac_equals_eager(compiled: dict[str, Callable[..., Any]]) -> None:
    x, uv, K, _, _, _ = with_outliers(0.3, B=4, N=200, seed=1)
    outs = []
    for fn in (compiled["ransac"], _ransac_fn):
        xr = x.clone().requires_grad_()
        sol = fn(xr, uv, K)
        (g,) = torch.autograd.grad(_probe_loss(sol), xr)
        outs.append([sol.R, sol.t, sol.cost, sol.inliers.double(), g])
    _assert_rel_close(outs[0], outs[1], 1e-6)
    assert bool(outs[0][3].sum(-1).gt(100).all())


# ------------------------------------------------------------------ double backward


def _gradgradcheck_bpnp(wrt: str, weighted: bool, seed: int = 1) -> bool:
    x, uv, K, _, _ = make_problem(B=2, N=8, noise=1.0, seed=seed)
    w = 0.2 + torch.rand(2, 8, dtype=F64, generator=torch.Generator().manual_seed(3))
    inputs: dict[str, Any] = {
        "points_3d": x, "points_2d": uv, "K": K.clone(), "weights": w if weighted else None
    }  # fmt: skip

    def fn(a: torch.Tensor) -> tuple[torch.Tensor, ...]:
        sol = dro.bpnp(**dict(inputs, **{wrt: a}))
        assert bool(sol.converged.all())
        return sol.R, sol.t, sol.rvec, sol.cost

    start = inputs[wrt]
    assert start is not None
    # gradgradcheck draws its grad_outputs from the global RNG: seed it, or the check
    # depends on the tests that ran before. The second derivative is exact to about 1e-7
    # of the Jacobian's largest entry (the solver's convergence); with some draws an entry
    # of 1e-2 among entries of 1e5 then misses the elementwise atol=1e-5 (measured: 3 of
    # 20 draws wrt points_3d, each off by at most 1.5e-3 at every finite-difference step).
    torch.manual_seed(0)
    return torch.autograd.gradgradcheck(fn, [start.clone().requires_grad_()])


@pytest.mark.parametrize("wrt", ["points_3d", "points_2d", "K", "weights"])
def test_gradgradcheck_weighted(wrt: str) -> None:
    assert _gradgradcheck_bpnp(wrt, weighted=True)


@pytest.mark.parametrize("wrt", ["points_3d", "points_2d"])
def test_gradgradcheck_unit_weights(wrt: str) -> None:
    assert _gradgradcheck_bpnp(wrt, weighted=False, seed=2)


def test_double_backward_is_not_zero_and_matches_differences() -> None:
    """The second derivative of a gradient penalty: nonzero, and equal to the central
    difference of the first-order gradient (the case gradgradcheck once missed as zeros)."""
    x, uv, K, _, _ = make_problem(B=2, N=10, noise=1.0, seed=6)
    d = torch.randn(x.shape, dtype=F64, generator=torch.Generator().manual_seed(1))

    def penalty(a: torch.Tensor, create_graph: bool) -> tuple[torch.Tensor, torch.Tensor]:
        (g,) = torch.autograd.grad(_probe_loss(dro.bpnp(a, uv, K)), a, create_graph=create_graph)
        return g.square().sum(), g

    xr = x.clone().requires_grad_()
    pen, _ = penalty(xr, True)
    (hvp,) = torch.autograd.grad(pen, xr)
    h = 1e-6
    fd = [penalty((x + s * h * d).requires_grad_(), False)[0] for s in (1.0, -1.0)]
    directional = float((fd[0] - fd[1]) / (2 * h))
    assert abs(float((hvp * d).sum())) > 1e-3
    assert abs(float((hvp * d).sum()) - directional) <= 1e-5 * abs(directional)


def test_pnp_ransac_refinement_double_backward() -> None:
    x, uv, K, _, _, _ = with_outliers(0.3, B=2, N=60, seed=3)
    xr = x.clone().requires_grad_()
    sol = dro.pnp_ransac(xr, uv, K, generator=torch.Generator().manual_seed(0))
    (g,) = torch.autograd.grad(_probe_loss(sol), xr, create_graph=True)
    assert g.requires_grad
    (gg,) = torch.autograd.grad(g.square().sum(), xr)
    assert torch.isfinite(gg).all() and float(gg.abs().sum()) > 0
    assert float(gg[~sol.inliers].abs().max()) == 0.0  # outliers: no gradient at any order


# ------------------------------------------------------------------ torch.func


def _pose_vector(sol: Any) -> torch.Tensor:
    return torch.cat([sol.R.flatten(1), sol.t, sol.rvec, sol.cost[:, None]], -1)


def test_func_grad_jacrev_jacfwd_agree_with_autograd() -> None:
    x, uv, K, _, _ = make_problem(B=2, N=10, noise=1.0, seed=7)
    w = 0.5 + torch.rand(2, 10, dtype=F64, generator=torch.Generator().manual_seed(2))

    def loss(a: torch.Tensor, b: torch.Tensor, k: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return _probe_loss(dro.bpnp(a, b, k, c))

    leaves = [a.clone().requires_grad_() for a in (x, uv, K, w)]
    ref = torch.autograd.grad(loss(*leaves), leaves)
    got = torch.func.grad(loss, argnums=(0, 1, 2, 3))(x, uv, K, w)
    for a, b in zip(got, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)

    def pose(a: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return _pose_vector(dro.bpnp(a, uv, k, w))

    J = torch.autograd.functional.jacobian(pose, (x, K))
    for jac in (torch.func.jacrev, torch.func.jacfwd):
        got_J = jac(pose, argnums=(0, 1))(x, K)
        for a, b in zip(got_J, J, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)


def test_vmap_is_the_batched_result() -> None:
    x, uv, K, _, _ = make_problem(B=6, N=20, noise=1.0, seed=8)
    xs, uvs = x.view(2, 3, 20, 3), uv.view(2, 3, 20, 2)
    mapped = torch.func.vmap(lambda a, b: tuple(dro.bpnp(a, b, K)))(xs, uvs)
    batched = dro.bpnp(x, uv, K)
    for a, b in zip(mapped, batched, strict=True):
        torch.testing.assert_close(a.flatten(0, 1), b, rtol=0, atol=1e-12)
    # and the per-example gradients of vmap(grad)
    per_example = torch.func.vmap(torch.func.grad(lambda a, b: _probe_loss(dro.bpnp(a, b, K))))
    g = per_example(xs, uvs)
    for i in range(2):
        xr = xs[i].clone().requires_grad_()
        (ref,) = torch.autograd.grad(_probe_loss(dro.bpnp(xr, uvs[i], K)), xr)
        torch.testing.assert_close(g[i], ref, rtol=1e-9, atol=1e-12)


def test_func_grad_through_pnp_ransac_refinement() -> None:
    x, uv, K, _, _, _ = with_outliers(0.3, B=2, N=60, seed=5)

    def loss(a: torch.Tensor) -> torch.Tensor:
        return _probe_loss(dro.pnp_ransac(a, uv, K, generator=torch.Generator().manual_seed(0)))

    xr = x.clone().requires_grad_()
    (ref,) = torch.autograd.grad(loss(xr), xr)
    # (under torch.func the solver takes its sync-free path, which stops at another point
    # within its tolerance: the gradients then agree to the ~1e-9 of docs/pnp.rst)
    got = torch.func.grad(loss)(x)
    assert float((got - ref).norm() / ref.norm()) <= 1e-8

    # jacrev; jacfwd maps its tangents with vmap, which refuses RANSAC's random draws
    # unless told that they are the same for every tangent
    def t_of(a: torch.Tensor) -> torch.Tensor:
        return dro.pnp_ransac(a, uv, K, generator=torch.Generator().manual_seed(0)).t

    J = torch.autograd.functional.jacobian(t_of, x)
    for got_J in (torch.func.jacrev(t_of)(x), torch.func.jacfwd(t_of, randomness="same")(x)):
        assert float((got_J - J).norm() / J.norm()) <= 1e-8
    with pytest.raises(RuntimeError, match="random"):
        torch.func.jacfwd(t_of)(x)


# ------------------------------------------------------------------ mixed precision


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_autocast_bfloat16(dtype: torch.dtype) -> None:
    """Under CPU bf16 autocast the solvers compute in float64 (autocast leaves float64
    alone); float32 input gives the float32 result exactly, bf16 input comes back float32,
    within the rounding of its input of the float32 result."""
    x, uv, K, _, _ = make_problem(B=3, N=100, noise=1.0, seed=9)
    x32, uv32, K32 = x.float(), uv.float(), K.float()
    ref = dro.bpnp(x32, uv32, K32)
    xa, uva = x32.to(dtype).requires_grad_(), uv32.to(dtype)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        sol = dro.bpnp(xa, uva, K32.to(dtype))
        rs = dro.pnp_ransac(xa, uva, K32.to(dtype), generator=torch.Generator().manual_seed(0))
        _probe_loss(sol).backward()
    assert sol.R.dtype == sol.t.dtype == rs.R.dtype == torch.float32
    assert xa.grad is not None and xa.grad.dtype == dtype
    assert bool(sol.converged.all()) and bool(rs.converged.all())
    if dtype == torch.float32:
        torch.testing.assert_close(sol.R, ref.R, rtol=0, atol=0)
        torch.testing.assert_close(rs.R, dro.pnp_ransac(x32, uv32, K32).R, rtol=0, atol=1e-6)
    else:  # bf16 points (8 bits of mantissa, ~2 cm at 6 m) move the pose by ~0.1 deg
        angle = dro.rotation_angle_between(sol.R.double(), ref.R.double())
        assert float(angle.max().detach()) < 0.5
        assert float((sol.t - ref.t).norm(dim=-1).max().detach()) < 0.05


# ------------------------------------------------------------------ host synchronisations


def _bpnp_syncs(B: int, N: int, seed: int = 0) -> tuple[int, int, int]:
    """(forward syncs, backward syncs, linearisations) of one bpnp call."""
    x, uv, K, _, _ = make_problem(B=B, N=N, noise=1.0, seed=seed)
    xr = x.requires_grad_()
    lin = solver._linearize_into
    with mock.patch.object(solver, "_linearize_into", wraps=lin) as spy, count_syncs() as fwd:
        sol = dro.bpnp(xr, uv, K)
        loss = _probe_loss(sol)
    with count_syncs() as bwd:
        loss.backward()
    return sum(fwd.values()), sum(bwd.values()), spy.call_count


def test_bpnp_host_syncs_do_not_grow_with_batch_or_points() -> None:
    """One sync per solver iteration plus a constant (docs/pnp.rst has the count); none in
    the backward."""
    counts = {size: _bpnp_syncs(*size) for size in [(2, 50), (16, 1000)]}
    for fwd, bwd, linearisations in counts.values():
        assert bwd == 0
        # the first linearisation is before the loop; each later one is one iteration
        # with one sync, and the last check of the loop one more
        iterations = linearisations - 1
        assert fwd <= iterations + 1 + 6, counts
    # the same problem repeated in the batch: the same count
    x, uv, K, _, _ = make_problem(B=2, N=50, noise=1.0, seed=0)
    with count_syncs() as small:
        dro.bpnp(x, uv, K)
    with count_syncs() as big:
        dro.bpnp(x.repeat(32, 1, 1), uv.repeat(32, 1, 1), K)
    assert small == big
    assert "Tensor.tolist" not in small or small["Tensor.tolist"] <= 1


def test_pnp_ransac_host_syncs_per_round() -> None:
    x, uv, K, _, _, _ = with_outliers(0.3, B=4, N=200, seed=2)
    xr = x.requires_grad_()
    with count_syncs() as fwd:
        sol = dro.pnp_ransac(xr, uv, K, generator=torch.Generator().manual_seed(0))
    with count_syncs() as bwd:
        _probe_loss(sol).backward()
    assert sum(bwd.values()) == 0
    assert 0 < sum(fwd.values()) <= 60, fwd


# ------------------------------------------------------------------ unconverged samples


def test_warns_when_samples_run_out_of_iterations() -> None:
    x, uv, K, R, t = make_problem(B=3, N=20, noise=1.0, seed=10)
    t_far = t.clone()
    t_far[0] += torch.tensor([20.0, -10.0, 300.0], dtype=F64)  # one view starts far away
    xr = x.clone().requires_grad_()
    with pytest.warns(UserWarning, match=r"1 of 3 samples did not converge within max_iters=3"):
        sol = dro.bpnp(xr, uv, K, pose_init=(R, t_far), max_iters=3)
    assert sol.converged.tolist() == [False, True, True]
    (g,) = torch.autograd.grad(_probe_loss(sol), xr)
    assert float(g[0].abs().max()) == 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # the default budget converges it; without a gradient wanted there is no warning
        assert bool(dro.bpnp(xr, uv, K, pose_init=(R, t_far)).converged.all())
        with torch.no_grad():
            dro.bpnp(xr, uv, K, pose_init=(R, t_far), max_iters=3)
