"""Tests for diffreg_ops.dct: Deformable Correspondence Tuning."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import diffreg_ops as dro

from .helpers import gradcheck

K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 520.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _inputs(
    B: int = 2, M: int = 6, C3: int = 4, C2: int = 3, seed: int = 0
) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    f3 = torch.randn(B, M, C3, generator=g, dtype=torch.float64)
    f2 = torch.randn(B, M, C2, generator=g, dtype=torch.float64)
    points = torch.randn(B, M, 3, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 3.0])
    pixels = torch.rand(B, M, 2, generator=g, dtype=torch.float64) * 400
    return f3, f2, points, pixels


def _weights(C: int, H: int, seed: int = 1) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(H, C, generator=g, dtype=torch.float64),
        torch.randn(H, generator=g, dtype=torch.float64),
        torch.randn(3, H, generator=g, dtype=torch.float64),
        torch.randn(3, generator=g, dtype=torch.float64),
    )


def test_initial_offsets_are_zero() -> None:
    dct = dro.DeformableCorrespondenceTuning(4, 3, hidden_dim=16).double()
    f3, f2, points, pixels = _inputs()
    out = dct(f3, f2, points, pixels, K)
    assert out.shape == (2, 6, 3) and (out == 0).all()
    assert dct.hidden.in_features == 4 + 3 + 6 and dct.hidden.out_features == 16


def test_input_is_features_point_and_pixel_ray() -> None:
    # identity first layer: the hidden units are relu([F_x; F_y; x; K^-1 (u, v, 1)]);
    # the last layer reads back the point and the ray
    f3, f2, points, pixels = _inputs()
    pixels = pixels + torch.tensor([330.0, 250.0], dtype=torch.float64)  # rays x, y > 0
    C = 4 + 3 + 6
    w1, b1 = torch.eye(C, dtype=torch.float64), torch.zeros(C, dtype=torch.float64)
    read_ray = torch.zeros(3, C, dtype=torch.float64)
    read_ray[:, -3:] = torch.eye(3, dtype=torch.float64)
    out = dro.deformable_correspondence_tuning(
        f3, f2, points, pixels, K, w1, b1, read_ray, torch.zeros(3, dtype=torch.float64)
    )
    torch.testing.assert_close(out, dro.pixel_rays(pixels, K))
    read_point = torch.zeros(3, C, dtype=torch.float64)
    read_point[:, 7:10] = torch.eye(3, dtype=torch.float64)
    out = dro.deformable_correspondence_tuning(
        f3, f2, points, pixels, K, w1, b1, read_point, torch.zeros(3, dtype=torch.float64)
    )
    torch.testing.assert_close(out, points.clamp_min(0))


@pytest.mark.parametrize("scale_by_extent", [False, True])
def test_gradcheck(scale_by_extent: bool) -> None:
    f3, f2, points, pixels = _inputs(M=5)
    w1, b1, w2, b2 = _weights(13, 8)
    Kb = K.expand(2, 3, 3).clone()

    def fn(*args: torch.Tensor) -> torch.Tensor:
        return dro.deformable_correspondence_tuning(
            *args[:4], args[4], *args[5:], scale_by_extent=scale_by_extent
        )

    assert gradcheck(fn, (f3, f2, points, pixels, Kb, w1, b1, w2, b2))


def test_scale_by_extent_and_valid_mask() -> None:
    f3, f2, points, pixels = _inputs(M=7)
    w = _weights(13, 8)
    plain = dro.deformable_correspondence_tuning(f3, f2, points, pixels, K, *w)
    scaled = dro.deformable_correspondence_tuning(
        f3, f2, points, pixels, K, *w, scale_by_extent=True
    )
    extent = points.amax(1, keepdim=True) - points.amin(1, keepdim=True)
    torch.testing.assert_close(scaled, plain * extent)
    # padded matches: zero offsets, and they do not count in the extent
    valid = torch.ones(2, 7, dtype=torch.bool)
    valid[:, -2:] = False
    far = points.clone()
    far[:, -2:] = 1e3
    masked = dro.deformable_correspondence_tuning(
        f3, f2, far, pixels, K, *w, scale_by_extent=True, valid=valid
    )
    cut = dro.deformable_correspondence_tuning(
        f3[:, :5], f2[:, :5], points[:, :5], pixels[:, :5], K, *w, scale_by_extent=True
    )
    torch.testing.assert_close(masked[:, :5], cut)
    assert (masked[:, 5:] == 0).all()


def test_module_learns_from_zero_init() -> None:
    torch.manual_seed(0)
    dct = dro.DeformableCorrespondenceTuning(4, 3, hidden_dim=32, scale_by_extent=True).double()
    f3, f2, points, pixels = _inputs(M=20)
    target = torch.full_like(points, 0.05)
    opt = torch.optim.Adam(dct.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        opt.zero_grad()
        loss = (dct(f3, f2, points, pixels, K) - target).square().mean()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.2 * losses[0]


def test_batch_of_one_and_empty() -> None:
    dct = dro.DeformableCorrespondenceTuning(4, 3).double()
    f3, f2, points, pixels = _inputs(B=1, M=0)
    assert dct(f3, f2, points, pixels, K).shape == (1, 0, 3)


def test_errors() -> None:
    f3, f2, points, pixels = _inputs()
    dct = dro.DeformableCorrespondenceTuning(4, 3).double()
    with pytest.raises(dro.ShapeError, match="weight_1"):
        dro.DeformableCorrespondenceTuning(5, 3).double()(f3, f2, points, pixels, K)
    with pytest.raises(dro.ShapeError, match="pixels"):
        dct(f3, f2, points, pixels[:, :3], K)
    with pytest.raises(dro.ShapeError, match="K"):
        dct(f3, f2, points, pixels, K[:2])
    with pytest.raises(ValueError, match="valid: expected a bool"):
        dct(f3, f2, points, pixels, K, valid=torch.ones(2, 6))
    with pytest.raises(ValueError, match="hidden_dim"):
        dro.DeformableCorrespondenceTuning(4, 3, hidden_dim=0)


def test_device(device: torch.device) -> None:
    dct = dro.DeformableCorrespondenceTuning(4, 3, scale_by_extent=True)
    torch.nn.init.normal_(dct.out.weight)
    f3, f2, points, pixels = (x.float() for x in _inputs())
    ref = dct(f3, f2, points, pixels, K.float())
    dct.to(device)
    out = dct(*(x.to(device) for x in (f3, f2, points, pixels)), K.float().to(device))
    torch.testing.assert_close(out.cpu(), ref)


def test_offset_loss_lives_in_dct_and_stays_importable_from_losses() -> None:
    from diffreg_ops import dct, losses

    assert dro.offset_loss is dct.offset_loss is losses.offset_loss
    assert dro.OffsetLoss is dct.OffsetLoss is losses.OffsetLoss


# ---------------------------------------------------------------- the equivariant head


def _neighbour_inputs(
    B: int = 2, M: int = 5, k: int = 6, C: int = 4, seed: int = 0
) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    f2 = torch.randn(B, M, C, generator=g, dtype=torch.float64)
    fn = torch.randn(B, M, k, C, generator=g, dtype=torch.float64)
    x = torch.randn(B, M, 3, generator=g, dtype=torch.float64)
    nbrs = x[:, :, None] + 0.1 * torch.randn(B, M, k, 3, generator=g, dtype=torch.float64)
    nbrs[:, :, 0] = x  # the point itself, as the reference model passes it
    return f2, fn, x, nbrs


def _neighbour_weights(C: int, H: int, seed: int = 1) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(H, 3 * C + 1, generator=g, dtype=torch.float64),
        torch.randn(H, generator=g, dtype=torch.float64),
        torch.randn(1, H, generator=g, dtype=torch.float64),
    )


def test_neighbour_offsets_are_the_softmax_combination() -> None:
    f2, fn, x, nbrs = _neighbour_inputs()
    w1, b1, w2 = _neighbour_weights(4, 8)
    out = dro.neighbour_correspondence_tuning(f2, fn, x, nbrs, w1, b1, w2, radius=0.2)
    rel = nbrs - x[:, :, None]
    inputs = torch.cat(
        [
            f2[:, :, None].expand_as(fn),
            fn,
            f2[:, :, None] * fn,
            rel.norm(dim=-1, keepdim=True) / 0.2,
        ],
        -1,
    )
    a = (torch.relu(inputs @ w1.T + b1) @ w2.T)[..., 0].softmax(-1)
    torch.testing.assert_close(out, (a[..., None] * rel).sum(2))
    # zero last layer: uniform weights, the point moves to its neighbours' centroid
    zero = dro.neighbour_correspondence_tuning(f2, fn, x, nbrs, w1, b1, torch.zeros_like(w2))
    torch.testing.assert_close(x + zero, nbrs.mean(2))


def test_neighbour_offsets_stay_in_the_hull_and_can_reach_a_neighbour() -> None:
    # the first hidden unit reads the distance: a large weight on it picks the farthest
    f2, fn, x, nbrs = _neighbour_inputs(M=7, k=5)
    C, H = 4, 3
    w1 = torch.zeros(H, 3 * C + 1, dtype=torch.float64)
    w1[0, -1] = 1.0
    w2 = torch.zeros(1, H, dtype=torch.float64)
    w2[0, 0] = 1e4
    out = dro.neighbour_correspondence_tuning(f2, fn, x, nbrs, w1, torch.zeros(H).double(), w2)
    d = (nbrs - x[:, :, None]).norm(dim=-1)
    far = torch.gather(nbrs, 2, d.argmax(-1)[..., None, None].expand(-1, -1, 1, 3))[:, :, 0]
    torch.testing.assert_close(x + out, far)
    assert ((x + out - x).norm(dim=-1) <= d.amax(-1) + 1e-12).all()


def test_neighbour_gradcheck() -> None:
    f2, fn, x, nbrs = _neighbour_inputs(M=3, k=4, C=3)
    w1, b1, w2 = _neighbour_weights(3, 5)

    def fn_(*args: torch.Tensor) -> torch.Tensor:
        return dro.neighbour_correspondence_tuning(*args, radius=0.15)

    assert gradcheck(fn_, (f2, fn, x, nbrs.clone(), w1, b1, w2))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_neighbour_offsets_turn_with_the_cloud(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    f2, fn, x, nbrs = _neighbour_inputs(seed=seed)
    w = _neighbour_weights(4, 8, seed=seed + 1)
    R = dro.axis_angle_to_matrix(torch.randn(1, 3, generator=g, dtype=torch.float64))[0]
    t = torch.randn(3, generator=g, dtype=torch.float64)
    out = dro.neighbour_correspondence_tuning(f2, fn, x, nbrs, *w)
    moved = dro.neighbour_correspondence_tuning(f2, fn, x @ R.T + t, nbrs @ R.T + t, *w)
    torch.testing.assert_close(moved, out @ R.T)


def test_neighbour_valid_mask_and_module() -> None:
    f2, fn, x, nbrs = _neighbour_inputs(M=6)
    nct = dro.NeighbourCorrespondenceTuning(4, hidden_dim=8, radius=0.2).double()
    assert nct.hidden.in_features == 13 and nct.out.bias is None
    valid = torch.ones(2, 6, dtype=torch.bool)
    valid[:, -2:] = False
    out = nct(f2, fn, x, nbrs, valid=valid)
    full = dro.neighbour_correspondence_tuning(
        f2, fn, x, nbrs, nct.hidden.weight, nct.hidden.bias, nct.out.weight, radius=0.2
    )
    torch.testing.assert_close(out[:, :4], full[:, :4])
    assert (out[:, 4:] == 0).all()


def test_neighbour_module_learns_which_neighbour() -> None:
    # the neighbour whose feature equals the pixel's is the target
    torch.manual_seed(0)
    f2, fn, x, nbrs = _neighbour_inputs(B=4, M=30, k=6)
    pick = torch.randint(0, 6, (4, 30))
    fn = fn.clone()
    fn[torch.arange(4)[:, None], torch.arange(30), pick] = f2
    target = nbrs[torch.arange(4)[:, None], torch.arange(30), pick]
    nct = dro.NeighbourCorrespondenceTuning(4, hidden_dim=32).double()
    opt = torch.optim.Adam(nct.parameters(), lr=1e-2)
    first = (x + nct(f2, fn, x, nbrs) - target).norm(dim=-1).mean().item()
    for _ in range(150):
        opt.zero_grad()
        loss = (x + nct(f2, fn, x, nbrs) - target).norm(dim=-1).mean()
        loss.backward()
        opt.step()
    assert loss.item() < 0.25 * first


def test_neighbour_toolchain() -> None:
    f2, fn, x, nbrs = _neighbour_inputs()
    w = _neighbour_weights(4, 8)
    ref = dro.neighbour_correspondence_tuning(f2, fn, x, nbrs, *w)
    batched = torch.func.vmap(
        lambda *a: dro.neighbour_correspondence_tuning(*(t[None] for t in a[:4]), *w)[0]
    )(f2, fn, x, nbrs)
    torch.testing.assert_close(batched, ref)
    g = torch.func.grad(lambda p: dro.neighbour_correspondence_tuning(f2, fn, p, nbrs, *w).sum())(x)
    x_ = x.clone().requires_grad_()
    dro.neighbour_correspondence_tuning(f2, fn, x_, nbrs, *w).sum().backward()
    torch.testing.assert_close(g, x_.grad)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = dro.neighbour_correspondence_tuning(*(t.float() for t in (f2, fn, x, nbrs, *w)))
    assert low.dtype == torch.float32  # the points' dtype; only the MLP runs in bf16
    torch.testing.assert_close(low.double(), ref, atol=0.02, rtol=0.05)


def test_neighbour_errors() -> None:
    f2, fn, x, nbrs = _neighbour_inputs()
    w1, b1, w2 = _neighbour_weights(4, 8)
    with pytest.raises(dro.ShapeError, match="neighbour_points"):
        dro.neighbour_correspondence_tuning(f2, fn, x, nbrs[:, :, :3], w1, b1, w2)
    with pytest.raises(dro.ShapeError, match="weight_1"):
        dro.neighbour_correspondence_tuning(f2, fn, x, nbrs, w1[:, :5], b1, w2)
    with pytest.raises(dro.ShapeError, match="weight_2"):
        dro.neighbour_correspondence_tuning(f2, fn, x, nbrs, w1, b1, w2.T)
    with pytest.raises(ValueError, match="radius"):
        dro.neighbour_correspondence_tuning(f2, fn, x, nbrs, w1, b1, w2, radius=0.0)
    with pytest.raises(ValueError, match="neighbour_feats"):
        dro.neighbour_correspondence_tuning(f2, fn.float(), x, nbrs, w1, b1, w2)
    with pytest.raises(ValueError, match="hidden_dim"):
        dro.NeighbourCorrespondenceTuning(4, hidden_dim=0)


def test_neighbour_device(device: torch.device) -> None:
    nct = dro.NeighbourCorrespondenceTuning(4, hidden_dim=8)
    args = [t.float() for t in _neighbour_inputs()]
    ref = nct(*args)
    out = nct.to(device)(*(t.to(device) for t in args))
    torch.testing.assert_close(out.cpu(), ref)


@pytest.mark.parametrize("backend", ["aot_eager", "inductor"])
def test_neighbour_compiles_in_one_graph_and_equals_eager(backend: str) -> None:
    torch._dynamo.reset()
    f2, fn, x, nbrs = _neighbour_inputs()
    nct = dro.NeighbourCorrespondenceTuning(4, hidden_dim=8).double()
    x = x.clone().requires_grad_()

    def run(m: torch.nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = m(f2, fn, x, nbrs)
        return out, torch.autograd.grad(out.square().sum(), x)[0]

    compiled = torch.compile(nct, backend=backend, fullgraph=True)
    for c, e in zip(run(compiled, x), run(nct, x), strict=True):
        torch.testing.assert_close(c, e, rtol=1e-10, atol=1e-12)
