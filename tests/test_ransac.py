"""Tests of the batched PnP-RANSAC (diffreg_ops.ransac)."""

from __future__ import annotations

import cv2
import pytest
import torch

import diffreg_ops as dro

from .test_pnp import make_problem

F64 = torch.float64


def with_outliers(frac: float, B: int = 4, N: int = 200, seed: int = 0, planar: bool = False):
    x, uv, K, R, t = make_problem(B=B, N=N, noise=1.0, seed=seed, planar=planar)
    g = torch.Generator().manual_seed(seed + 100)
    out = torch.zeros(B, N, dtype=torch.bool)
    out[:, : int(frac * N)] = True
    out = out[:, torch.randperm(N, generator=g)]
    junk = torch.rand(B, N, 2, generator=g, dtype=F64) * torch.tensor([640.0, 480.0], dtype=F64)
    return x, torch.where(out[..., None], junk, uv), K, R, t, out


def _opencv_recovers(x, uv, K, R) -> bool:
    ok, rvec, _, _ = cv2.solvePnPRansac(
        x.numpy(), uv.numpy(), K.numpy(), None, reprojectionError=8.0, iterationsCount=1000
    )
    if not ok:
        return False
    R_cv = torch.from_numpy(cv2.Rodrigues(rvec)[0])[None]
    return float(dro.rotation_angle_between(R_cv, R[None])) < 1.0


@pytest.mark.parametrize("frac", [0.3, 0.5])
@pytest.mark.parametrize("planar", [False, True])
def test_recovers_the_pose_where_opencv_does(frac: float, planar: bool) -> None:
    x, uv, K, R, _t, out = with_outliers(frac, planar=planar, seed=1)
    sol = dro.pnp_ransac(x, uv, K, generator=torch.Generator().manual_seed(0))
    err = dro.rotation_angle_between(sol.R, R)
    oracle = dro.bpnp(x, uv, K, (~out).to(F64))  # the optimum on the true inliers
    recovered = 0
    for b in range(x.shape[0]):
        if _opencv_recovers(x[b], uv[b], K, R[b]):
            recovered += 1
            assert bool(sol.converged[b])
            assert float(err[b]) < 0.5
            assert float(dro.rotation_angle_between(sol.R[b], oracle.R[b])) < 0.05
            assert float((sol.t[b] - oracle.t[b]).norm()) < 0.01  # metres, scene at 6-8 m
            # nearly all true inliers found; outliers only where they fall on the model
            assert int((sol.inliers[b] & ~out[b]).sum()) >= 0.95 * int((~out[b]).sum())
            assert int((sol.inliers[b] & out[b]).sum()) <= 0.05 * int(out[b].sum())
    assert recovered >= 3
    assert torch.equal(sol.num_inliers, sol.inliers.sum(-1))


def test_deterministic_given_a_generator() -> None:
    x, uv, K, _, _, _ = with_outliers(0.4, seed=2)
    a = dro.pnp_ransac(x, uv, K, generator=torch.Generator().manual_seed(5))
    b = dro.pnp_ransac(x, uv, K, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.R, b.R) and torch.equal(a.inliers, b.inliers)


def test_final_pose_is_differentiable_wrt_inliers_only() -> None:
    x, uv, K, _, _, _ = with_outliers(0.3, B=2, N=60, seed=3)
    xr, uvr = x.clone().requires_grad_(), uv.clone().requires_grad_()
    sol = dro.pnp_ransac(xr, uvr, K, generator=torch.Generator().manual_seed(0))
    (sol.t.sum() + sol.rvec.sum()).backward()
    for g in (xr.grad, uvr.grad):
        assert torch.isfinite(g).all()
        assert float(g[~sol.inliers].abs().max()) == 0.0
        assert float(g[sol.inliers].abs().sum()) > 0.0


def test_float32_and_shared_K() -> None:
    x, uv, K, R, _, _ = with_outliers(0.3, seed=4)
    sol = dro.pnp_ransac(
        x.float(), uv.float(), K.float(), generator=torch.Generator().manual_seed(0)
    )
    assert sol.R.dtype == torch.float32
    assert float(dro.rotation_angle_between(sol.R.double(), R).max()) < 0.5


def test_bad_input() -> None:
    x, uv, K, _, _, _ = with_outliers(0.3, N=20)
    with pytest.raises(dro.ShapeError, match="sample_size"):
        dro.pnp_ransac(x[:, :5], uv[:, :5], K)
    with pytest.raises(ValueError, match="threshold"):
        dro.pnp_ransac(x, uv, K, threshold=0.0)
    with pytest.raises(ValueError, match="sample_size"):
        dro.pnp_ransac(x, uv, K, sample_size=3)
    with pytest.raises(ValueError, match="confidence"):
        dro.pnp_ransac(x, uv, K, confidence=1.0)
    with pytest.raises(dro.ShapeError, match="points_2d"):
        dro.pnp_ransac(x, uv[:, :10], K)
    with pytest.raises(ValueError, match="hessian: expected one of 'exact', 'gauss_newton'"):
        dro.pnp_ransac(x, uv, K, hessian="newton")


def test_invalid_sample_is_flagged_and_isolated() -> None:
    # a singular K (fx = 0) and a NaN point: finite outputs, converged=False, and the
    # other samples as in a batch without them
    x, uv, K, _, _, _ = with_outliers(0.3, B=3, seed=6)
    ref = dro.pnp_ransac(x, uv, K, generator=torch.Generator().manual_seed(1))
    for kind in ("singular_K", "nan_point"):
        xb, Kb = x.clone(), K.expand(3, 3, 3).clone()
        if kind == "singular_K":
            Kb[1, 0, 0] = 0.0
        else:
            xb[1, 5, 2] = float("nan")
        sol = dro.pnp_ransac(xb, uv, Kb, generator=torch.Generator().manual_seed(1))
        assert sol.converged.tolist() == [True, False, True]
        assert bool(torch.isfinite(sol.R).all()) and bool(torch.isfinite(sol.t).all())
        for b in (0, 2):
            assert torch.equal(sol.inliers[b], ref.inliers[b])
            torch.testing.assert_close(sol.R[b], ref.R[b], atol=1e-9, rtol=0)


def test_pose_init_skips_the_hypotheses_and_refines_from_that_pose() -> None:
    x, uv, K, R, t, out = with_outliers(0.4, B=3, N=120, seed=6)
    # a rough pose: 0.3 degree and 1 cm off the truth (a few pixels)
    dR = dro.axis_angle_to_matrix(torch.tensor([[0.0, 0.005, 0.0]], dtype=F64))
    rough = (dR @ R, t + torch.tensor([0.01, 0.0, 0.0], dtype=F64))
    g = torch.Generator().manual_seed(0)
    state = g.get_state()
    sol = dro.pnp_ransac(x, uv, K, threshold=8.0, pose_init=rough, generator=g)
    assert torch.equal(g.get_state(), state)  # nothing drawn
    assert float(dro.rotation_angle_between(sol.R, R).max()) < 0.3
    assert not bool((sol.inliers & out).any())  # the outliers (junk pixels) stay out
    assert bool(sol.converged.all())
    # from a far pose, nothing reprojects within the threshold: no inliers, not converged
    far = (R, t + torch.tensor([0.0, 0.0, 50.0], dtype=F64))
    bad = dro.pnp_ransac(x, uv, K, threshold=2.0, pose_init=far, refine_rounds=1)
    assert int(bad.num_inliers.max()) < 4 and not bool(bad.converged.any())
    with pytest.raises(dro.ShapeError, match="pose_init"):
        dro.pnp_ransac(x, uv, K, pose_init=(R[:1], t[:1]))
    with pytest.raises(ValueError, match="pose_init"):
        dro.pnp_ransac(x, uv, K, pose_init=(R.float(), t.float()))


def test_pose_init_as_the_hypothesis_to_beat() -> None:
    x, uv, K, R, t, out = with_outliers(0.4, B=3, N=120, seed=6)
    # a wrong pose for sample 0 (20 degrees off), a rough but right one for the others
    wrong = dro.axis_angle_to_matrix(torch.tensor([[0.35, 0.0, 0.0]], dtype=F64))
    dR = dro.axis_angle_to_matrix(torch.tensor([[0.0, 0.002, 0.0]], dtype=F64))
    R0 = torch.cat([wrong @ R[:1], dR @ R[1:]])
    init = (R0, t.clone())
    refined = dro.pnp_ransac(x, uv, K, threshold=6.0, pose_init=init)
    g = torch.Generator().manual_seed(0)
    state = g.get_state()
    drawn = dro.pnp_ransac(x, uv, K, threshold=6.0, pose_init=init, draw=True, generator=g)
    assert not torch.equal(g.get_state(), state)  # hypotheses were drawn
    err_refined = dro.rotation_angle_between(refined.R, R)
    err_drawn = dro.rotation_angle_between(drawn.R, R)
    # the refinement alone stays away from the truth where the given pose was wrong; a
    # drawn hypothesis that more correspondences agree with replaces it
    assert float(err_refined[0]) > 5.0 and float(err_drawn[0]) < 0.3
    assert int(drawn.num_inliers[0]) > int(refined.num_inliers[0])
    assert not bool((drawn.inliers & out).any()) and bool(drawn.converged.all())
    # where the given pose was right, the same pose comes out either way
    torch.testing.assert_close(drawn.R[1:], refined.R[1:], atol=1e-6, rtol=0)
    # the given pose is scored as a hypothesis: against a single worse draw it is kept,
    # and the result is the refinement from it
    one = dro.pnp_ransac(
        x[1:], uv[1:], K, threshold=6.0, pose_init=(R0[1:], t[1:]), draw=True,
        num_hypotheses=1, generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    torch.testing.assert_close(one.R, refined.R[1:], atol=1e-9, rtol=0)
    assert torch.equal(one.inliers, refined.inliers[1:])
    with pytest.raises(ValueError, match="draw"):
        dro.pnp_ransac(x, uv, K, draw=False)


def test_weights_weigh_the_refinement_and_get_gradients() -> None:
    x, uv, K, R, t, out = with_outliers(0.3, B=2, N=100, seed=8)
    # a biased third of the inliers: 4 px off, inside the threshold
    biased = torch.zeros_like(out)
    biased[:, 1::3] = True
    biased &= ~out
    uv = torch.where(biased[..., None], uv + 4.0, uv)
    init = (R, t)
    plain = dro.pnp_ransac(x, uv, K, threshold=8.0, pose_init=init)
    ones = dro.pnp_ransac(
        x, uv, K, threshold=8.0, pose_init=init, weights=torch.ones_like(x[..., 0])
    )
    torch.testing.assert_close(ones.R, plain.R, atol=1e-12, rtol=0)
    assert torch.equal(ones.inliers, plain.inliers)
    # the biased matches weighed down: the pose moves towards the truth
    w = torch.where(biased, 0.01, 1.0).to(F64).requires_grad_()
    weighed = dro.pnp_ransac(x, uv, K, threshold=8.0, pose_init=init, weights=w)
    # (near the refinement on the unbiased inliers alone, far from the unweighted one)
    alone = dro.pnp_ransac(x, uv, K, threshold=8.0, pose_init=init, mask=~biased)
    near = (weighed.t - alone.t).norm(dim=-1)
    assert bool((near < 0.05 * (plain.t - alone.t).norm(dim=-1)).all())
    err_plain = dro.rotation_angle_between(plain.R, R) + (plain.t - t).norm(dim=-1)
    err_weighed = dro.rotation_angle_between(weighed.R, R) + (weighed.t - t).norm(dim=-1)
    assert bool((err_weighed < err_plain).all())
    # differentiable wrt the inliers' weights only
    (weighed.t.sum() + weighed.rvec.sum()).backward()
    assert w.grad is not None
    assert bool((w.grad[~weighed.inliers] == 0).all()) and bool(
        (w.grad[weighed.inliers] != 0).any()
    )
    with pytest.raises(dro.ShapeError, match="weights"):
        dro.pnp_ransac(x, uv, K, pose_init=init, weights=w[:, :10].detach())
    with pytest.raises(ValueError, match="weights"):
        dro.pnp_ransac(x, uv, K, pose_init=init, weights=w.detach().float())


def test_mask_excludes_correspondences_like_dropping_them() -> None:
    x, uv, K, R, t, _ = with_outliers(0.3, B=2, N=80, seed=7)
    keep = torch.ones(2, 80, dtype=torch.bool)
    keep[:, ::3] = False  # a third masked away, outliers and inliers alike
    rough = (R, t + torch.tensor([0.005, 0.0, 0.0], dtype=F64))
    sol = dro.pnp_ransac(x, uv, K, pose_init=rough, mask=keep)
    assert not bool((sol.inliers & ~keep).any())  # never an inlier
    assert int(sol.num_inliers.min()) > 30 and bool(sol.converged.all())
    # the same refinement as on the kept correspondences alone
    for b in range(2):
        sub = dro.pnp_ransac(
            x[b : b + 1, keep[b]], uv[b : b + 1, keep[b]], K,
            pose_init=(rough[0][b : b + 1], rough[1][b : b + 1]),
        )  # fmt: skip
        assert torch.equal(sub.inliers[0], sol.inliers[b, keep[b]])
        torch.testing.assert_close(sub.R[0], sol.R[b], atol=1e-9, rtol=0)
    # with hypotheses drawn too: masked correspondences are never counted
    drawn = dro.pnp_ransac(x, uv, K, mask=keep, generator=torch.Generator().manual_seed(0))
    assert not bool((drawn.inliers & ~keep).any()) and bool(drawn.converged.all())
    assert float(dro.rotation_angle_between(drawn.R, R).max()) < 0.5
    with pytest.raises(dro.ShapeError, match="mask"):
        dro.pnp_ransac(x, uv, K, mask=keep[:, :5])
    with pytest.raises(ValueError, match="mask"):
        dro.pnp_ransac(x, uv, K, mask=keep.double())
