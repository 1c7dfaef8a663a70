"""Tests for diffreg_ops.dct: Deformable Correspondence Tuning."""

from __future__ import annotations

import pytest
import torch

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
