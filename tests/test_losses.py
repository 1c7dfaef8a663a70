"""Tests for diffreg_ops.losses: circle losses and the offset loss."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given
from hypothesis import strategies as st
from pytorch_metric_learning.losses import CircleLoss as PMLCircleLoss

import diffreg_ops as dro
from diffreg_ops import _circle_kernel as circle_kernel
from diffreg_ops import losses as losses_module

from .helpers import docs_example, gradcheck

DEFAULTS = {"pos_margin": 0.1, "neg_margin": 1.4, "pos_optimal": 0.1, "neg_optimal": 1.4}


def reference_circle_loss(
    dist: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scales: torch.Tensor | None = None,
    neg_scales: torch.Tensor | None = None,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    pos_optimal: float = 0.1,
    neg_optimal: float = 1.4,
    log_scale: float = 24.0,
) -> torch.Tensor:
    """A plain restatement of the formula for one (M, N) sample: loops over rows and
    columns, log-sum-exp over the selected entries only, weights detached."""
    g = log_scale
    sp = torch.ones_like(dist) if pos_scales is None else pos_scales
    sn = torch.ones_like(dist) if neg_scales is None else neg_scales

    def direction(
        d: torch.Tensor, p: torch.Tensor, n: torch.Tensor, a: torch.Tensor, b: torch.Tensor
    ) -> list[torch.Tensor]:
        out = []
        for i in range(d.shape[0]):
            if not (p[i].any() and n[i].any()):
                continue
            dp, dn = d[i][p[i]], d[i][n[i]]
            wp = (torch.relu(dp - pos_optimal) * a[i][p[i]]).detach()
            wn = (torch.relu(neg_optimal - dn) * b[i][n[i]]).detach()
            lse_p = torch.logsumexp(g * wp * (dp - pos_margin), 0)
            lse_n = torch.logsumexp(g * wn * (neg_margin - dn), 0)
            out.append(torch.logaddexp(lse_p + lse_n, torch.zeros_like(lse_p)) / g)
        return out

    rows = direction(dist, pos, neg, sp, sn)
    cols = direction(dist.T, pos.T, neg.T, sp.T, sn.T)
    means = [torch.stack(v).mean() for v in (rows, cols) if v]
    if not means:
        return dist.sum() * 0.0
    return torch.stack(means).mean()


def random_problem(
    B: int,
    M: int,
    N: int,
    seed: int,
    dtype: torch.dtype = torch.float64,
    p_pos: float = 0.2,
    p_neg: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    dist = torch.rand(B, M, N, generator=g, dtype=dtype) * 2.0
    r = torch.rand(B, M, N, generator=g)
    return dist, r < p_pos, r > 1 - p_neg


@pytest.fixture(params=[1, 7, None], ids=["block1", "block7", "block-default"])
def block(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run a test with tiny row blocks too (many blocks, online column log-sum-exp)."""
    if request.param is not None:
        monkeypatch.setattr(circle_kernel, "_CPU_BLOCK_ENTRIES", request.param)


# --- circle_loss: value and gradient -------------------------------------------------------


@pytest.mark.parametrize("scales", ["none", "pos", "both"])
def test_circle_loss_matches_restatement(block: None, scales: str) -> None:
    B, M, N = 3, 9, 7
    dist, pos, neg = random_problem(B, M, N, seed=1)
    g = torch.Generator().manual_seed(2)
    sp = torch.rand(B, M, N, generator=g, dtype=torch.float64) if scales != "none" else None
    sn = torch.rand(B, M, N, generator=g, dtype=torch.float64) if scales == "both" else None
    x = dist.clone().requires_grad_()
    ours = dro.circle_loss(x, pos, neg, pos_scales=sp, neg_scales=sn, reduction="none")
    (g_ours,) = torch.autograd.grad(ours.sum(), x)
    y = dist.clone().requires_grad_()
    ref = torch.stack(
        [
            reference_circle_loss(
                y[b],
                pos[b],
                neg[b],
                None if sp is None else sp[b],
                None if sn is None else sn[b],
            )
            for b in range(B)
        ]
    )
    (g_ref,) = torch.autograd.grad(ref.sum(), y)
    torch.testing.assert_close(ours, ref, rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-12, atol=1e-15)


def test_circle_loss_options_match_restatement() -> None:
    dist, pos, neg = random_problem(1, 6, 8, seed=3)
    opts = {
        "pos_margin": 0.3,
        "neg_margin": 1.1,
        "pos_optimal": -0.2,
        "neg_optimal": 1.6,
        "log_scale": 10.0,
    }
    x = dist[0].clone().requires_grad_()
    ours = dro.circle_loss(x, pos[0], neg[0], **opts)
    ref = reference_circle_loss(x, pos[0], neg[0], **opts)
    torch.testing.assert_close(ours, ref, rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(
        torch.autograd.grad(ours, x)[0], torch.autograd.grad(ref, x)[0], rtol=1e-12, atol=1e-15
    )


def test_circle_loss_double_backward_matches_restatement() -> None:
    dist, pos, neg = random_problem(1, 5, 6, seed=4)
    v = torch.randn(5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def hvp(fn: object) -> torch.Tensor:
        x = dist[0].clone().requires_grad_()
        loss = fn(x, pos[0], neg[0])  # type: ignore[operator]
        (g,) = torch.autograd.grad(loss, x, create_graph=True)
        return torch.autograd.grad((g * v).sum(), x)[0]

    torch.testing.assert_close(
        hvp(dro.circle_loss), hvp(reference_circle_loss), rtol=1e-11, atol=1e-14
    )


def test_circle_loss_perfect_separation_has_no_masked_floor() -> None:
    # every positive below pos_optimal and every negative beyond neg_optimal: all logits
    # are 0, so a row with 1 positive and N-1 negatives gives log(1 + (N - 1)) / g. The
    # masked formulation would give log(1 + N^2) / g instead (exp(0) per masked entry).
    N, g = 12, 24.0
    eye = torch.eye(N, dtype=torch.bool)
    dist = torch.where(eye, 0.05, 1.8).to(torch.float64)
    loss = dro.circle_loss(dist, eye, ~eye, log_scale=g)
    assert loss.item() == pytest.approx(math.log(N) / g, rel=1e-14)


# --- parity with pytorch-metric-learning ---------------------------------------------------


def _pml_indices(pos: torch.Tensor, neg: torch.Tensor) -> tuple[torch.Tensor, ...]:
    a1, p = pos.nonzero(as_tuple=True)
    a2, n = neg.nonzero(as_tuple=True)
    return a1, p, a2, n


@pytest.mark.parametrize(("seed", "m", "gamma"), [(0, 0.25, 32.0), (1, 0.4, 8.0), (2, 0.1, 80.0)])
@pytest.mark.parametrize("exact_softplus", [True, False])
def test_circle_loss_equals_pytorch_metric_learning(
    seed: int, m: float, gamma: float, exact_softplus: bool
) -> None:
    g = torch.Generator().manual_seed(seed)
    M, N, C = 11, 9, 5
    a = torch.randn(M, C, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(N, C, generator=g, dtype=torch.float64, requires_grad=True)
    r = torch.rand(M, N, generator=g)
    pos, neg = r < 0.25, r > 0.45  # the entries in between are ignored by both
    pml = PMLCircleLoss(m=m, gamma=gamma)
    if exact_softplus:
        # torch's Softplus is linear above its threshold (20), i.e. off by up to e^-20;
        # ours is exact. With the threshold out of reach the two agree to round-off.
        pml.soft_plus = torch.nn.Softplus(beta=1, threshold=1e6)
    rows = pml(a, indices_tuple=_pml_indices(pos, neg), ref_emb=b)
    cols = pml(b, indices_tuple=_pml_indices(pos.T, neg.T), ref_emb=a)
    theirs = (rows + cols) / 2 / gamma  # ours is divided by the log scale
    d = 1.0 - F.normalize(a, dim=-1) @ F.normalize(b, dim=-1).T
    ours = dro.circle_loss(
        d,
        pos,
        neg,
        pos_optimal=-m,
        pos_margin=m,
        neg_optimal=1 + m,
        neg_margin=1 - m,
        log_scale=gamma,
    )
    rtol = 1e-13 if exact_softplus else 1e-8
    torch.testing.assert_close(ours, theirs, rtol=rtol, atol=1e-15)
    for x, y in zip(
        torch.autograd.grad(ours, (a, b)), torch.autograd.grad(theirs, (a, b)), strict=True
    ):
        torch.testing.assert_close(x, y, rtol=1e-11 if exact_softplus else 1e-7, atol=1e-14)


# --- degenerate rows, samples and inputs ---------------------------------------------------


def test_rows_without_positives_or_negatives_do_not_count(block: None) -> None:
    dist, pos, neg = random_problem(1, 6, 5, seed=5)
    pos, neg = pos.clone(), neg.clone()
    pos[0, 0] = False  # a row without positives
    neg[0, 1] = False  # a row without negatives
    pos[0, 2], neg[0, 2] = False, False  # an all-masked row
    x = dist.clone().requires_grad_()
    loss = dro.circle_loss(x, pos, neg)
    ref = reference_circle_loss(dist[0], pos[0], neg[0])
    torch.testing.assert_close(loss, ref, rtol=1e-13, atol=1e-15)
    (grad,) = torch.autograd.grad(loss, x)
    assert torch.isfinite(grad).all()
    # the all-masked row gets no gradient at all
    assert (grad[0, 2] == 0).all()


@pytest.mark.parametrize("case", ["no-positives", "no-negatives", "all-masked"])
def test_degenerate_sample_is_zero_and_does_not_poison_the_batch(block: None, case: str) -> None:
    dist, pos, neg = random_problem(2, 6, 5, seed=6)
    pos, neg = pos.clone(), neg.clone()
    if case in ("no-positives", "all-masked"):
        pos[1] = False
    if case in ("no-negatives", "all-masked"):
        neg[1] = False
    x = dist.clone().requires_grad_()
    per = dro.circle_loss(x, pos, neg, reduction="none")
    assert per[1].item() == 0.0
    (grad,) = torch.autograd.grad(per.sum(), x)
    assert torch.isfinite(grad).all() and (grad[1] == 0).all()
    # the mean is over samples that count: the healthy sample alone
    torch.testing.assert_close(dro.circle_loss(dist, pos, neg), per[0].detach())
    torch.testing.assert_close(per[0], reference_circle_loss(dist[0], pos[0], neg[0]))


def test_no_valid_row_at_all_is_zero_with_zero_gradient() -> None:
    x = torch.rand(4, 3, dtype=torch.float64, requires_grad=True)
    none = torch.zeros(4, 3, dtype=torch.bool)
    loss = dro.circle_loss(x, none, ~none)
    assert loss.item() == 0.0
    (grad,) = torch.autograd.grad(loss, x)
    assert (grad == 0).all()


def test_empty_matrix() -> None:
    x = torch.rand(2, 0, 3, requires_grad=True)
    m = torch.zeros(2, 0, 3, dtype=torch.bool)
    assert dro.circle_loss(x, m, m).item() == 0.0
    assert dro.circle_loss(x, m, m, reduction="none").shape == (2,)


def test_only_one_direction_valid_gives_that_direction() -> None:
    # 1 row with 1 positive and 2 negatives: the row is valid, no column is (each column
    # has a positive or a negative, never both), so the loss is the row's loss
    dist = torch.tensor([[0.5, 0.9, 1.0]], dtype=torch.float64)
    pos = torch.tensor([[True, False, False]])
    loss = dro.circle_loss(dist, pos, ~pos)
    torch.testing.assert_close(loss, reference_circle_loss(dist, pos, ~pos))
    assert loss.item() > 0


def test_far_negative_never_counts_as_positive(block: None) -> None:
    # GeoTransformer's -1e5 mask shift turns a negative beyond 1e5 into a positive
    dist, pos, neg = random_problem(1, 5, 6, seed=7)
    i, j = neg[0].nonzero()[0].tolist()
    base = dro.circle_loss(dist, pos, neg)
    for far in (1.5, 1e5 + 1.0, 1e6, 1e30, math.inf):
        d = dist.clone()
        d[0, i, j] = far
        x = d.requires_grad_()
        loss = dro.circle_loss(x, pos, neg)
        expected = dro.circle_loss(
            torch.where(torch.arange(30).reshape(1, 5, 6) == i * 6 + j, 1.5, dist), pos, neg
        )
        torch.testing.assert_close(loss, expected, rtol=1e-13, atol=0)
        (grad,) = torch.autograd.grad(loss, x)
        assert torch.isfinite(grad).all() and grad[0, i, j].item() == 0.0
    assert base.item() > 0


def test_ignored_entries_do_not_matter(block: None) -> None:
    dist, pos, neg = random_problem(2, 6, 7, seed=8)
    ignored = ~(pos | neg)
    x = dist.clone().requires_grad_()
    loss = dro.circle_loss(x, pos, neg)
    (grad,) = torch.autograd.grad(loss, x)
    assert (grad[ignored] == 0).all()
    for value in (0.0, 1e6, -1e6, math.inf, -math.inf):
        other = torch.where(ignored, value, dist)
        torch.testing.assert_close(
            dro.circle_loss(other, pos, neg), loss.detach(), rtol=1e-14, atol=0
        )


def test_large_distances_are_stable(block: None) -> None:
    # positives up to 1e6 away: finite loss and gradients, equal to the restatement
    dist, pos, neg = random_problem(1, 5, 6, seed=9)
    d = torch.where(pos, dist * 1e6, dist)
    x = d.clone().requires_grad_()
    loss = dro.circle_loss(x, pos, neg)
    (grad,) = torch.autograd.grad(loss, x)
    y = d[0].clone().requires_grad_()
    ref = reference_circle_loss(y, pos[0], neg[0])
    torch.testing.assert_close(loss, ref, rtol=1e-13, atol=0)
    torch.testing.assert_close(grad[0], torch.autograd.grad(ref, y)[0], rtol=1e-12, atol=0)
    d32 = d.float().requires_grad_()
    loss32 = dro.circle_loss(d32, pos, neg)
    assert torch.isfinite(loss32) and torch.isfinite(torch.autograd.grad(loss32, d32)[0]).all()
    torch.testing.assert_close(loss32.double(), ref, rtol=1e-5, atol=0)


@pytest.mark.parametrize("half", [torch.float16, torch.bfloat16])
def test_half_precision_inputs_are_computed_in_float32(half: torch.dtype) -> None:
    dist, pos, neg = random_problem(2, 8, 6, seed=10, dtype=torch.float32)
    dist = torch.where(neg & (torch.rand(2, 8, 6) < 0.3), 5e4, dist)  # far negatives
    xh = dist.to(half).requires_grad_()
    loss = dro.circle_loss(xh, pos, neg)
    assert loss.dtype == torch.float32
    (grad,) = torch.autograd.grad(loss, xh)
    assert grad.dtype == half and torch.isfinite(grad.float()).all()
    x32 = xh.detach().float().requires_grad_()
    ref = dro.circle_loss(x32, pos, neg)
    torch.testing.assert_close(loss, ref, rtol=1e-6, atol=0)
    torch.testing.assert_close(grad.float(), torch.autograd.grad(ref, x32)[0].to(half).float())


def test_float32_matches_float64() -> None:
    dist, pos, neg = random_problem(2, 16, 12, seed=11)
    torch.testing.assert_close(
        dro.circle_loss(dist.float(), pos, neg).double(),
        dro.circle_loss(dist, pos, neg),
        rtol=1e-5,
        atol=1e-7,
    )


def test_device(device: torch.device) -> None:
    dist, pos, neg = random_problem(2, 10, 8, seed=12, dtype=torch.float32)
    x = dist.to(device).requires_grad_()
    loss = dro.circle_loss(x, pos.to(device), neg.to(device))
    (grad,) = torch.autograd.grad(loss, x)
    xc = dist.clone().requires_grad_()
    ref = dro.circle_loss(xc, pos, neg)
    torch.testing.assert_close(loss.cpu(), ref.detach())
    torch.testing.assert_close(grad.cpu(), torch.autograd.grad(ref, xc)[0])


# --- invariants ----------------------------------------------------------------------------


@given(seed=st.integers(0, 2**31 - 1), M=st.integers(1, 9), N=st.integers(1, 9))
def test_invariant_to_permutations_and_transpose(seed: int, M: int, N: int) -> None:
    dist, pos, neg = random_problem(1, M, N, seed=seed)
    loss = dro.circle_loss(dist, pos, neg)
    g = torch.Generator().manual_seed(seed)
    pr, pc = torch.randperm(M, generator=g), torch.randperm(N, generator=g)
    permuted = dro.circle_loss(dist[:, pr][:, :, pc], pos[:, pr][:, :, pc], neg[:, pr][:, :, pc])
    transposed = dro.circle_loss(dist.mT, pos.mT, neg.mT)
    torch.testing.assert_close(permuted, loss, rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(transposed, loss, rtol=1e-13, atol=1e-15)
    assert loss.item() >= 0


@given(seed=st.integers(0, 2**31 - 1), B=st.integers(1, 3))
def test_batched_equals_per_sample(seed: int, B: int) -> None:
    dist, pos, neg = random_problem(B, 5, 4, seed=seed)
    per = dro.circle_loss(dist, pos, neg, reduction="none")
    singles = torch.stack([dro.circle_loss(dist[b], pos[b], neg[b]) for b in range(B)])
    torch.testing.assert_close(per, singles, rtol=1e-14, atol=0)
    torch.testing.assert_close(dro.circle_loss(dist, pos, neg, reduction="sum"), per.sum())


# --- input checks --------------------------------------------------------------------------


def test_circle_loss_input_errors() -> None:
    d = torch.rand(3, 4)
    m = torch.ones(3, 4, dtype=torch.bool)
    with pytest.raises(dro.ShapeError, match="dist"):
        dro.circle_loss(torch.rand(4), m, m)
    with pytest.raises(dro.ShapeError, match="pos_mask"):
        dro.circle_loss(d, m[:2], m)
    with pytest.raises(ValueError, match="neg_mask: expected a bool"):
        dro.circle_loss(d, m, m.float())
    with pytest.raises(dro.ShapeError, match="pos_scales"):
        dro.circle_loss(d, m, m, pos_scales=torch.rand(4, 3))
    with pytest.raises(ValueError, match="'mean', 'sum', 'none'"):
        dro.circle_loss(d, m, m, reduction="avg")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="log_scale"):
        dro.circle_loss(d, m, m, log_scale=0.0)
    with pytest.raises(ValueError, match="dist"):
        dro.circle_loss(d.long(), m, m)


def test_circle_loss_module() -> None:
    dist, pos, neg = random_problem(2, 5, 4, seed=13)
    mod = dro.CircleLoss(log_scale=16.0, reduction="none")
    torch.testing.assert_close(
        mod(dist, pos, neg), dro.circle_loss(dist, pos, neg, log_scale=16.0, reduction="none")
    )
    with pytest.raises(ValueError, match="reduction"):
        dro.CircleLoss(reduction="bad")  # type: ignore[arg-type]


# --- coarse_circle_loss --------------------------------------------------------------------


def _coarse_problem(seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    M, N, C = 10, 8, 6
    f2 = torch.randn(M, C, generator=g, dtype=torch.float64)
    f3 = torch.randn(N, C, generator=g, dtype=torch.float64)
    o2 = torch.rand(M, N, generator=g, dtype=torch.float64) ** 2
    o3 = torch.rand(M, N, generator=g, dtype=torch.float64) ** 2
    return f2, f3, o2, o3


@pytest.mark.parametrize("pos_scale", ["sqrt", "linear", "none"])
def test_coarse_circle_loss_definition(pos_scale: str) -> None:
    f2, f3, o2, o3 = _coarse_problem(0)
    a = f2.clone().requires_grad_()
    loss = dro.coarse_circle_loss(a, f3, o2, o3, pos_scale=pos_scale)  # type: ignore[arg-type]
    lo, hi = torch.minimum(o2, o3), torch.maximum(o2, o3)
    pos, neg = lo >= 0.3, hi < 0.2
    assert pos.any() and neg.any() and (~(pos | neg)).any()
    scale = {"sqrt": lo.sqrt(), "linear": lo, "none": torch.ones_like(lo)}[pos_scale]
    b = f2.clone().requires_grad_()
    cos = F.normalize(b, dim=-1) @ F.normalize(f3, dim=-1).T
    d = torch.sqrt(2 - 2 * cos + 1e-8)
    ref = reference_circle_loss(d, pos, neg, pos_scales=scale, log_scale=40.0)
    torch.testing.assert_close(loss, ref, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(
        torch.autograd.grad(loss, a)[0], torch.autograd.grad(ref, b)[0], rtol=1e-10, atol=1e-13
    )


def test_coarse_circle_loss_identical_features_have_finite_gradients() -> None:
    f = torch.randn(5, 4, dtype=torch.float64)
    a = f.clone().requires_grad_()
    b = f.clone().requires_grad_()
    o = torch.eye(5, dtype=torch.float64) * 0.9
    loss = dro.coarse_circle_loss(a, b, o, o)
    ga, gb = torch.autograd.grad(loss, (a, b))
    assert torch.isfinite(loss) and torch.isfinite(ga).all() and torch.isfinite(gb).all()


def test_coarse_circle_loss_batched_and_valid_masks() -> None:
    f2, f3, o2, o3 = _coarse_problem(1)
    single = dro.coarse_circle_loss(f2, f3, o2, o3)
    batched = dro.coarse_circle_loss(f2[None], f3[None], o2[None], o3[None], reduction="none")
    torch.testing.assert_close(batched, single[None])
    # padding: extra patches marked invalid change nothing
    f2p = torch.cat([f2, torch.randn(3, f2.shape[1], dtype=torch.float64)])
    o2p = torch.cat([o2, torch.full((3, o2.shape[1]), 0.9, dtype=torch.float64)])
    o3p = torch.cat([o3, torch.full((3, o3.shape[1]), 0.9, dtype=torch.float64)])
    valid = torch.arange(f2p.shape[0]) < f2.shape[0]
    padded = dro.coarse_circle_loss(f2p, f3, o2p, o3p, valid_2d=valid)
    torch.testing.assert_close(padded, single, rtol=1e-13, atol=0)


def test_coarse_circle_loss_errors() -> None:
    f2, f3, o2, o3 = _coarse_problem(2)
    with pytest.raises(ValueError, match="'sqrt', 'linear', 'none'"):
        dro.coarse_circle_loss(f2, f3, o2, o3, pos_scale="log")  # type: ignore[arg-type]
    with pytest.raises(dro.ShapeError, match="overlap_3d"):
        dro.coarse_circle_loss(f2, f3, o2, o3.T)
    with pytest.raises(dro.ShapeError, match="feats_3d"):
        dro.coarse_circle_loss(f2, f3[:, :3], o2, o3)
    mod = dro.CoarseCircleLoss(pos_scale="linear")
    torch.testing.assert_close(
        mod(f2, f3, o2, o3), dro.coarse_circle_loss(f2, f3, o2, o3, pos_scale="linear")
    )


# --- fine_circle_loss ----------------------------------------------------------------------

K_TEST = torch.tensor(
    [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64
)


def _fine_problem(seed: int, B: int = 2, M: int = 12) -> tuple[torch.Tensor, ...]:
    """Pixels that see the points (with noise), a few without depth, and a pose."""
    g = torch.Generator().manual_seed(seed)
    R = dro.axis_angle_to_matrix(torch.randn(B, 3, generator=g, dtype=torch.float64) * 0.2)
    t = torch.randn(B, 3, generator=g, dtype=torch.float64) * 0.3
    cam = torch.rand(B, M, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [0.4, 0.4, 1.0], dtype=torch.float64
    ) + torch.tensor([-0.2, -0.2, 2.0], dtype=torch.float64)
    Rinv, tinv = dro.invert_pose(R, t)
    points = dro.transform_points(cam, Rinv, tinv)  # world points
    uv, depth = dro.project_points(cam, K_TEST)
    pixels = uv + torch.randn(B, M, 2, generator=g, dtype=torch.float64) * 4.0
    depth = depth + torch.randn(B, M, generator=g, dtype=torch.float64) * 0.02
    depth[:, 0] = 0.0  # no depth
    depth[:, 1] = math.nan
    f2 = torch.randn(B, M, 8, generator=g, dtype=torch.float64)
    f3 = torch.randn(B, M, 8, generator=g, dtype=torch.float64)
    return f2, f3, pixels, depth, points, R, t


def _fine_masks_by_loop(
    pixels: torch.Tensor,
    depth: torch.Tensor,
    points: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    B, M, N = pixels.shape[0], pixels.shape[1], points.shape[1]
    pos = torch.zeros(B, M, N, dtype=torch.bool)
    neg = torch.zeros(B, M, N, dtype=torch.bool)
    Kinv = torch.linalg.inv(K_TEST)
    for b in range(B):
        for i in range(M):
            z = depth[b, i].item()
            has_depth = math.isfinite(z) and z > 0
            x_img = z * (Kinv @ torch.cat([pixels[b, i], torch.ones(1, dtype=torch.float64)]))
            for j in range(N):
                xc = R[b] @ points[b, j] + t[b]
                uv = (K_TEST @ xc)[:2] / xc[2]
                d2 = torch.linalg.norm(uv - pixels[b, i]).item()
                d3 = torch.linalg.norm(xc - x_img).item() if has_depth else math.nan
                pos[b, i, j] = has_depth and d3 < 0.0375 and d2 < 8.0
                neg[b, i, j] = (has_depth and d3 > 0.1) or d2 > 12.0
    return pos, neg


@pytest.mark.parametrize("squared", [True, False])
def test_fine_circle_loss_definition(squared: bool) -> None:
    f2, f3, pixels, depth, points, R, t = _fine_problem(0)
    pos, neg = _fine_masks_by_loop(pixels, depth, points, R, t)
    assert pos.any() and neg.any() and (~(pos | neg)).any()
    assert not pos[:, :2].any()  # no depth: never positive
    a = f2.clone().requires_grad_()
    loss = dro.fine_circle_loss(
        a, f3, pixels, depth, points, K_TEST, R, t, squared=squared, reduction="none"
    )
    b = f2.clone().requires_grad_()
    cos = F.normalize(b, dim=-1) @ F.normalize(f3, dim=-1).mT
    d = (2 - 2 * cos) if squared else torch.sqrt(2 - 2 * cos + 1e-8)
    ref = torch.stack([reference_circle_loss(d[k], pos[k], neg[k]) for k in range(2)])
    torch.testing.assert_close(loss, ref, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(
        torch.autograd.grad(loss.sum(), a)[0],
        torch.autograd.grad(ref.sum(), b)[0],
        rtol=1e-10,
        atol=1e-13,
    )


def test_fine_circle_loss_module_and_valid_masks() -> None:
    f2, f3, pixels, depth, points, R, t = _fine_problem(1)
    mod = dro.FineCircleLoss(squared=False, log_scale=20.0)
    torch.testing.assert_close(
        mod(f2, f3, pixels, depth, points, K_TEST, R, t),
        dro.fine_circle_loss(
            f2, f3, pixels, depth, points, K_TEST, R, t, squared=False, log_scale=20.0
        ),
    )
    valid_3d = torch.ones(2, points.shape[1], dtype=torch.bool)
    valid_3d[:, -3:] = False
    masked = dro.fine_circle_loss(
        f2, f3, pixels, depth, points, K_TEST, R, t, valid_3d=valid_3d, reduction="none"
    )
    cut = dro.fine_circle_loss(
        f2, f3[:, :-3], pixels, depth, points[:, :-3], K_TEST, R, t, reduction="none"
    )
    torch.testing.assert_close(masked, cut, rtol=1e-13, atol=0)
    with pytest.raises(dro.ShapeError, match="R_gt"):
        dro.fine_circle_loss(f2, f3, pixels, depth, points, K_TEST, R[0], t)


# --- offset_loss ---------------------------------------------------------------------------


def _offset_problem(seed: int) -> tuple[torch.Tensor, ...]:
    _, _, pixels, depth, points, R, t = _fine_problem(seed)
    g = torch.Generator().manual_seed(seed + 100)
    offsets = torch.randn(points.shape, generator=g, dtype=torch.float64) * 0.05
    return points, offsets, pixels, depth, R, t


def test_offset_loss_known_answer() -> None:
    R = torch.eye(3, dtype=torch.float64)[None]
    t = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    # the pixel (320, 240) at depth 3 is the camera point (0, 0, 3) = world (0, 0, 2)
    points = torch.tensor([[[0.0, 0.0, 2.0], [0.3, 0.0, 2.0]]], dtype=torch.float64)
    offsets = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.4, 0.0]]], dtype=torch.float64)
    pixels = torch.tensor([[[320.0, 240.0], [320.0, 240.0]]], dtype=torch.float64)
    depth = torch.tensor([[3.0, 3.0]], dtype=torch.float64)
    per = dro.offset_loss(points, offsets, pixels, depth, K_TEST, R, t, mu=0.5, reduction="none")
    torch.testing.assert_close(per, torch.tensor([[0.0, 0.5 + 0.5 * 0.4]], dtype=torch.float64))
    assert dro.offset_loss(points, offsets, pixels, depth, K_TEST, R, t).item() == pytest.approx(
        0.35
    )


def test_offset_loss_gradcheck() -> None:
    points, offsets, pixels, depth, R, t = _offset_problem(2)
    valid = torch.isfinite(depth) & (depth > 0)
    depth_ok = torch.where(valid, depth, 1.0)

    def fn(
        p: torch.Tensor, o: torch.Tensor, uv: torch.Tensor, z: torch.Tensor, tt: torch.Tensor
    ) -> torch.Tensor:
        return dro.offset_loss(p, o, uv, z, K_TEST, R, tt, mu=0.3, valid=valid, reduction="none")

    assert gradcheck(fn, (points, offsets, pixels, depth_ok, t))


def test_offset_loss_excludes_pixels_without_depth() -> None:
    points, offsets, pixels, depth, R, t = _offset_problem(3)
    o = offsets.clone().requires_grad_()
    per = dro.offset_loss(points, o, pixels, depth, K_TEST, R, t, reduction="none")
    assert (per[:, :2] == 0).all() and (per[:, 2:] > 0).all()
    loss = dro.offset_loss(points, o, pixels, depth, K_TEST, R, t)
    torch.testing.assert_close(loss, per[:, 2:].mean())
    (grad,) = torch.autograd.grad(loss, o)
    assert torch.isfinite(grad).all() and (grad[:, :2] == 0).all()
    total = dro.offset_loss(points, o, pixels, depth, K_TEST, R, t, reduction="sum")
    torch.testing.assert_close(total, per.sum())
    mod = dro.OffsetLoss(mu=0.2, reduction="none")
    torch.testing.assert_close(
        mod(points, o, pixels, depth, K_TEST, R, t),
        dro.offset_loss(points, o, pixels, depth, K_TEST, R, t, mu=0.2, reduction="none"),
    )


def test_offset_loss_zero_offsets_have_finite_gradient() -> None:
    points, _, pixels, depth, R, t = _offset_problem(4)
    o = torch.zeros_like(points, requires_grad=True)
    loss = dro.offset_loss(points, o, pixels, depth, K_TEST, R, t)
    (grad,) = torch.autograd.grad(loss, o)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_offset_loss_errors() -> None:
    points, offsets, pixels, depth, R, t = _offset_problem(5)
    with pytest.raises(dro.ShapeError, match="offsets"):
        dro.offset_loss(points, offsets[:, :3], pixels, depth, K_TEST, R, t)
    with pytest.raises(dro.ShapeError, match="t_gt"):
        dro.offset_loss(points, offsets, pixels, depth, K_TEST, R, t[:, :2])
    with pytest.raises(ValueError, match="reduction"):
        dro.offset_loss(points, offsets, pixels, depth, K_TEST, R, t, reduction="max")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="valid: expected a bool"):
        dro.offset_loss(points, offsets, pixels, depth, K_TEST, R, t, valid=depth)


def test_nan_distance_only_affects_its_sample() -> None:
    dist, pos, neg = random_problem(2, 5, 4, seed=14)
    d = dist.clone()
    d[0, 0, 0] = math.nan
    per = dro.circle_loss(d, pos, neg, reduction="none")
    assert math.isnan(per[0].item())
    torch.testing.assert_close(per[1], dro.circle_loss(dist[1], pos[1], neg[1]))


# --- masking="shifted": vision3d / GeoTransformer's circle loss, 2D3D-MATR's coarse masks ---


def shifted_reference_circle_loss(
    dist: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    pos_scales: torch.Tensor | None = None,
    neg_scales: torch.Tensor | None = None,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    pos_optimal: float = 0.1,
    neg_optimal: float = 1.4,
    log_scale: float = 24.0,
) -> torch.Tensor:
    """The references' loss on one (M, N) matrix, restated from their documented
    behaviour, one row and one column at a time: the masks enter the detached weights as a
    1e5 shift of the distance, the log-sum-exps take the whole row (column), softplus is
    torch's, and the loss is the mean of the mean row loss and the mean column loss over
    the rows (columns) with a positive and a negative (NaN when there are none)."""
    g = log_scale
    sp = torch.ones_like(dist) if pos_scales is None else pos_scales
    sn = torch.ones_like(dist) if neg_scales is None else neg_scales

    def line(
        d: torch.Tensor, p: torch.Tensor, n: torch.Tensor, a: torch.Tensor, b: torch.Tensor
    ) -> torch.Tensor:
        wp = (torch.relu(d - 1e5 * (~p).double() - pos_optimal) * a).detach()
        wn = (torch.relu(neg_optimal - (d + 1e5 * (~n).double())) * b).detach()
        z = torch.logsumexp(g * (d - pos_margin) * wp, 0) + torch.logsumexp(
            g * (neg_margin - d) * wn, 0
        )
        return F.softplus(z) / g

    def direction(
        d: torch.Tensor, p: torch.Tensor, n: torch.Tensor, a: torch.Tensor, b: torch.Tensor
    ) -> torch.Tensor:
        losses = [
            line(d[i], p[i], n[i], a[i], b[i])
            for i in range(d.shape[0])
            if p[i].any() and n[i].any()
        ]
        return torch.stack(losses).mean() if losses else torch.tensor(math.nan, dtype=d.dtype)

    return (direction(dist, pos, neg, sp, sn) + direction(dist.T, pos.T, neg.T, sp.T, sn.T)) / 2


@pytest.mark.parametrize("scales", ["none", "pos", "both"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shifted_circle_loss_equals_the_reference(scales: str, seed: int) -> None:
    dist, pos, neg = random_problem(1, 9, 11, seed=seed)
    pos[0, 0] = False  # a row without a positive: it does not count
    g = torch.Generator().manual_seed(seed + 10)
    sp = torch.rand(9, 11, generator=g, dtype=torch.float64) if scales != "none" else None
    sn = torch.rand(9, 11, generator=g, dtype=torch.float64) if scales == "both" else None
    x = dist[0].clone().requires_grad_()
    ours = dro.circle_loss(x, pos[0], neg[0], pos_scales=sp, neg_scales=sn, masking="shifted")
    y = dist[0].clone().requires_grad_()
    ref = shifted_reference_circle_loss(y, pos[0], neg[0], sp, sn)
    torch.testing.assert_close(ours, ref, rtol=1e-12, atol=0)
    torch.testing.assert_close(
        torch.autograd.grad(ours, x)[0], torch.autograd.grad(ref, y)[0], rtol=1e-10, atol=1e-15
    )


def test_shifted_circle_loss_options_and_double_backward() -> None:
    dist, pos, neg = random_problem(1, 6, 8, seed=5)
    opts = {
        "pos_margin": 0.3,
        "neg_margin": 1.1,
        "pos_optimal": -0.2,
        "neg_optimal": 1.6,
        "log_scale": 10.0,
    }
    v = torch.randn(6, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def value_grad_hvp(fn: object) -> tuple[torch.Tensor, ...]:
        x = dist[0].clone().requires_grad_()
        loss = fn(x)  # type: ignore[operator]
        (g,) = torch.autograd.grad(loss, x, create_graph=True)
        return loss, g, torch.autograd.grad((g * v).sum(), x)[0]

    ours = value_grad_hvp(lambda x: dro.circle_loss(x, pos[0], neg[0], masking="shifted", **opts))
    ref = value_grad_hvp(lambda x: shifted_reference_circle_loss(x, pos[0], neg[0], **opts))
    for a, b in zip(ours, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("scales", [False, True])
def test_shifted_circle_loss_gradcheck(scales: bool) -> None:
    # the weights are stop-gradient by definition: the differentiable path is the loss at
    # fixed weights, which is what autograd differentiates and gradcheck can check
    dist, pos, neg = random_problem(2, 4, 5, seed=6)
    sp = torch.rand(2, 4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    prm = circle_kernel.CircleParams(0.1, 1.4, 0.1, 1.4, 24.0)
    w_p, w_n = circle_kernel.shifted_weights(dist, pos, neg, sp if scales else None, None, prm)
    assert (w_p > 0).any() and (w_n > 0).any()

    def fn(x: torch.Tensor) -> torch.Tensor:
        return circle_kernel.shifted_circle_per_sample(x, pos, neg, w_p, w_n, prm)[0]

    assert gradcheck(fn, (dist,))
    assert torch.autograd.gradgradcheck(fn, (dist.clone().requires_grad_(),))
    # circle_loss(masking="shifted") differentiates exactly this path
    x = dist.clone().requires_grad_()
    loss = dro.circle_loss(
        x, pos, neg, pos_scales=sp if scales else None, masking="shifted", reduction="sum"
    )
    y = dist.clone().requires_grad_()
    torch.testing.assert_close(
        torch.autograd.grad(loss, x)[0], torch.autograd.grad(fn(y).sum(), y)[0]
    )


def test_shifted_coarse_path_gradcheck() -> None:
    f2, f3, o2, o3 = _coarse_problem(3)
    lo = torch.minimum(o2, o3)
    pos, neg = lo > 0.3, lo < 0.2
    prm = circle_kernel.CircleParams(0.1, 1.4, 0.1, 1.4, 40.0)
    d0 = losses_module._feature_distance(f2, f3, squared=False, eps=1e-8)
    w_p, w_n = circle_kernel.shifted_weights(
        d0[None], pos[None], neg[None], lo.sqrt()[None] * pos[None], None, prm
    )

    def fn(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        d = losses_module._feature_distance(a, b, squared=False, eps=1e-8)
        return circle_kernel.shifted_circle_per_sample(
            d[None], pos[None], neg[None], w_p, w_n, prm
        )[0]

    assert gradcheck(fn, (f2, f3))
    a, b = f2.clone().requires_grad_(), f3.clone().requires_grad_()
    loss = dro.coarse_circle_loss(a, b, o2, o3, masking="shifted")
    a2, b2 = f2.clone().requires_grad_(), f3.clone().requires_grad_()
    ref = fn(a2, b2)[0]
    torch.testing.assert_close(loss, ref)
    for u, w in zip(
        torch.autograd.grad(loss, (a, b)), torch.autograd.grad(ref, (a2, b2)), strict=True
    ):
        torch.testing.assert_close(u, w)


def test_shifted_circle_loss_has_the_masked_floor() -> None:
    # perfect separation: every weight is 0, so every logit is 0 and each whole-row
    # log-sum-exp is log N: the loss is log(1 + N^2) / g (0.38 for N = 96, g = 24)
    N = 96
    pos = torch.eye(N, dtype=torch.bool)
    dist = torch.where(pos, 0.05, 1.5).double()
    shifted = dro.circle_loss(dist, pos, ~pos, masking="shifted")
    assert shifted.item() == pytest.approx(math.log(1 + N**2) / 24, rel=1e-6)
    assert shifted.item() == pytest.approx(0.380, abs=5e-4)
    strict = dro.circle_loss(dist, pos, ~pos)
    assert strict.item() == pytest.approx(math.log(1 + 1 * (N - 1)) / 24, rel=1e-12)


def test_shifted_circle_loss_far_non_positive_leaks_in() -> None:
    dist, pos, neg = random_problem(1, 5, 6, seed=7)
    dist, pos, neg = dist[0], pos[0], neg[0]
    pos[:, 0], neg[:, 0] = True, False
    pos[2, 3], neg[2, 3] = False, False  # ignored ...
    far = dist.clone()
    far[2, 3] = 2e5  # ... but beyond the shift
    x = far.clone().requires_grad_()
    loss = dro.circle_loss(x, pos, neg, masking="shifted")
    (grad,) = torch.autograd.grad(loss, x)
    ref = shifted_reference_circle_loss(far, pos, neg)
    torch.testing.assert_close(loss, ref, rtol=1e-12, atol=0)
    assert grad[2, 3] > 0  # it is pushed like a positive
    near = dro.circle_loss(dist, pos, neg, masking="shifted")
    assert loss > near + 1e3
    # strict: an ignored entry never matters
    torch.testing.assert_close(dro.circle_loss(far, pos, neg), dro.circle_loss(dist, pos, neg))


def test_shifted_circle_loss_without_valid_rows_reports_instead_of_nan() -> None:
    dist, _, neg = random_problem(1, 4, 5, seed=8)
    dist, neg = dist[0], neg[0]
    no_pos = torch.zeros(4, 5, dtype=torch.bool)
    assert math.isnan(shifted_reference_circle_loss(dist, no_pos, neg).item())  # the reference
    x = dist.clone().requires_grad_()
    loss = dro.circle_loss(x, no_pos, neg, masking="shifted")
    (grad,) = torch.autograd.grad(loss, x)
    assert loss.item() == 0.0 and (grad == 0).all()
    # one row only: columns have a positive or a negative, never both (the reference: NaN)
    one = torch.tensor([[0.3, 1.0, 0.2]], dtype=torch.float64)
    p, n = torch.tensor([[True, False, False]]), torch.tensor([[False, True, True]])
    assert math.isnan(shifted_reference_circle_loss(one, p, n).item())
    rows_only = dro.circle_loss(one, p, n, masking="shifted")
    g = 24.0
    z = torch.logsumexp(g * (one - 0.1) * (one - 0.1).clamp_min(0) * p, -1) + torch.logsumexp(
        g * (1.4 - one) * (1.4 - one).clamp_min(0) * n, -1
    )
    torch.testing.assert_close(rows_only, (F.softplus(z) / g)[0])
    empty = dro.circle_loss(
        torch.zeros(0, 3, dtype=torch.float64),
        torch.zeros(0, 3, dtype=torch.bool),
        torch.zeros(0, 3, dtype=torch.bool),
        masking="shifted",
    )
    assert empty.item() == 0.0


def test_shifted_circle_loss_batched_dtypes_and_module(dtype: torch.dtype) -> None:
    dist, pos, neg = random_problem(3, 7, 6, seed=9)
    per = dro.circle_loss(dist.to(dtype), pos, neg, masking="shifted", reduction="none")
    assert per.dtype == dtype and per.shape == (3,)
    ref = torch.stack([shifted_reference_circle_loss(dist[b], pos[b], neg[b]) for b in range(3)])
    tol = {"rtol": 1e-12, "atol": 0.0} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-6}
    torch.testing.assert_close(per, ref.to(dtype), **tol)
    mean = dro.circle_loss(dist.to(dtype), pos, neg, masking="shifted")
    torch.testing.assert_close(mean, per.mean())
    mod = dro.CircleLoss(reduction="none", masking="shifted")
    assert mod.masking == "shifted"
    torch.testing.assert_close(mod(dist.to(dtype), pos, neg), per)


def test_shifted_against_strict_on_a_case() -> None:
    """The docs' circle-loss row: the two maskings on a nearly separated 64 x 64 case
    (positives at 0.1-0.5, negatives at 1.0-1.6, as late in training)."""
    g = torch.Generator().manual_seed(0)
    r = torch.rand(64, 64, generator=g)
    pos, neg = r < 0.05, r > 0.4
    u = torch.rand(64, 64, generator=g, dtype=torch.float64)
    dist = torch.where(pos, 0.1 + 0.4 * u, 1.0 + 0.6 * u)
    x = dist.clone().requires_grad_()
    strict = dro.circle_loss(x, pos, neg)
    (g_strict,) = torch.autograd.grad(strict, x)
    y = dist.clone().requires_grad_()
    shifted = dro.circle_loss(y, pos, neg, masking="shifted")
    (g_shifted,) = torch.autograd.grad(shifted, y)
    # the masked e^0 terms raise the value and dilute the gradient on the positives
    assert (shifted / strict - 1).item() == pytest.approx(0.226, abs=1e-3)
    ratio = (g_strict[pos].abs().sum() / g_shifted[pos].abs().sum()).item()
    assert ratio == pytest.approx(3.15, abs=0.01)


def test_shifted_coarse_circle_loss_equals_2d3dmatr(dtype: torch.dtype) -> None:
    f2, f3, o2, o3 = _coarse_problem(4)
    a = f2.clone().requires_grad_()
    loss = dro.coarse_circle_loss(a, f3, o2, o3, masking="shifted")
    # 2D3D-MATR: min overlaps scattered at the ground-truth pairs, positives min > 0.3 with
    # scale sqrt(min), negatives min < 0.2, distance sqrt(2 - 2 cos + 1e-8) of unit features
    lo = torch.minimum(o2, o3)
    pos, neg = lo > 0.3, lo < 0.2
    b = f2.clone().requires_grad_()
    d = torch.sqrt(2 - 2 * F.normalize(b, dim=-1) @ F.normalize(f3, dim=-1).T + 1e-8)
    ref = shifted_reference_circle_loss(
        d, pos, neg, pos_scales=torch.sqrt(lo * pos), log_scale=40.0
    )
    torch.testing.assert_close(loss, ref, rtol=1e-12, atol=0)
    torch.testing.assert_close(
        torch.autograd.grad(loss, a)[0], torch.autograd.grad(ref, b)[0], rtol=1e-10, atol=1e-14
    )
    low = dro.coarse_circle_loss(
        f2.to(dtype), f3.to(dtype), o2.to(dtype), o3.to(dtype), masking="shifted"
    )
    assert low.dtype == dtype
    torch.testing.assert_close(
        low,
        ref.detach().to(dtype),
        **(
            {"rtol": 1e-12, "atol": 0.0} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-6}
        ),
    )
    mod = dro.CoarseCircleLoss(masking="shifted")
    torch.testing.assert_close(mod(f2, f3, o2, o3), loss.detach())


def test_coarse_negatives_from_the_smaller_overlap() -> None:
    """The docs' coarse-negatives row: 2D3D-MATR's negatives test the smaller overlap, so
    pairs where only one side overlaps little are negatives too."""
    g = torch.Generator().manual_seed(0)
    M, N = 64, 48
    o2 = torch.where(torch.rand(M, N, generator=g) < 0.3, torch.rand(M, N, generator=g), 0.0)
    o3 = torch.where(o2 > 0, torch.rand(M, N, generator=g), 0.0)  # ground-truth pairs only
    lo, hi = torch.minimum(o2, o3), torch.maximum(o2, o3)
    ours, theirs = hi < 0.2, lo < 0.2
    assert (ours & ~theirs).sum().item() == 0  # theirs is a superset
    assert (theirs.sum() - ours.sum()).item() == 293  # of 3072 pairs; ours: 2194
    # the loss sees them: "shifted" differs from the strict loss on its own masks exactly
    # by those negatives
    f2 = torch.randn(M, 8, generator=g, dtype=torch.float64)
    f3 = torch.randn(N, 8, generator=g, dtype=torch.float64)
    d = losses_module._feature_distance(f2, f3, squared=False, eps=1e-8)
    scales = torch.sqrt(lo * (lo > 0.3)).double()
    shifted = dro.coarse_circle_loss(f2, f3, o2.double(), o3.double(), masking="shifted")
    with_theirs = dro.circle_loss(
        d, lo > 0.3, theirs, pos_scales=scales, log_scale=40.0, masking="shifted"
    )
    with_ours = dro.circle_loss(
        d, lo > 0.3, ours, pos_scales=scales, log_scale=40.0, masking="shifted"
    )
    torch.testing.assert_close(shifted, with_theirs)
    assert (shifted - with_ours).abs().item() > 1e-3


def test_shifted_fine_circle_loss() -> None:
    f2, f3, pixels, depth, points, R, t = _fine_problem(0)
    pos, neg = _fine_masks_by_loop(pixels, depth, points, R, t)
    a = f2.clone().requires_grad_()
    loss = dro.fine_circle_loss(
        a, f3, pixels, depth, points, K_TEST, R, t, reduction="none", masking="shifted"
    )
    b = f2.clone().requires_grad_()
    d = 2 - 2 * F.normalize(b, dim=-1) @ F.normalize(f3, dim=-1).mT  # 2D3D-MATR's squared distance
    ref = torch.stack([shifted_reference_circle_loss(d[k], pos[k], neg[k]) for k in range(2)])
    torch.testing.assert_close(loss, ref, rtol=1e-12, atol=0)
    torch.testing.assert_close(
        torch.autograd.grad(loss.sum(), a)[0],
        torch.autograd.grad(ref.sum(), b)[0],
        rtol=1e-10,
        atol=1e-14,
    )
    mod = dro.FineCircleLoss(reduction="none", masking="shifted")
    torch.testing.assert_close(mod(f2, f3, pixels, depth, points, K_TEST, R, t), loss.detach())


def test_masking_errors() -> None:
    dist, pos, neg = random_problem(1, 3, 3, seed=0)
    with pytest.raises(ValueError, match="masking: expected one of 'strict', 'shifted'"):
        dro.circle_loss(dist, pos, neg, masking="masked")  # type: ignore[arg-type]
    f2, f3, o2, o3 = _coarse_problem(0)
    with pytest.raises(ValueError, match="masking"):
        dro.coarse_circle_loss(f2, f3, o2, o3, masking="shift")  # type: ignore[arg-type]
    g2, g3, pixels, depth, points, R, t = _fine_problem(0)
    with pytest.raises(ValueError, match="masking"):
        dro.fine_circle_loss(g2, g3, pixels, depth, points, K_TEST, R, t, masking="")  # type: ignore[arg-type]
    for cls in (dro.CircleLoss, dro.CoarseCircleLoss, dro.FineCircleLoss):
        with pytest.raises(ValueError, match="masking"):
            cls(masking="none")  # type: ignore[call-arg, arg-type]


def test_docs_coming_from_example_runs(capsys: pytest.CaptureFixture[str]) -> None:
    """The runnable example of docs/losses.rst, "Coming from GeoTransformer / 2D3D-MATR"."""
    code = docs_example("losses.rst", "Coming from GeoTransformer / 2D3D-MATR")
    exec(compile(code, "docs/losses.rst", "exec"), {})
    assert capsys.readouterr().out
