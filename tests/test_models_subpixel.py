"""The sub-pixel fine level: each point's expected pixel, its loss, and its use in register."""

from __future__ import annotations

import torch

import diffreg_ops as dro
from diffreg_ops.data import SyntheticPairs
from diffreg_ops.models import (
    ModelConfig,
    ReferenceModel,
    fine_match,
    patch_pixels,
    subpixel_expectation,
    subpixel_loss,
    subpixel_pixels,
)
from diffreg_ops.models._geometry import fine_grid
from diffreg_ops.models.train import PreparedPairs

from .helpers import TINY_RGBD as TINY


def _sets(seed: int = 0):  # type: ignore[no-untyped-def]
    g = torch.Generator().manual_seed(seed)
    grid = fine_grid(16, 16, 2, torch.zeros(()))  # 8 x 8 fine pixels
    pixel_sets = patch_pixels(torch.tensor([[0, 3]]), 8, 8, 4)  # two 4 x 4 patches
    point_sets = torch.tensor([[[0, 1, 2], [3, 4, 5]]])
    f2 = torch.randn(1, 64, 6, generator=g, dtype=torch.float64)
    f3 = torch.randn(1, 6, 6, generator=g, dtype=torch.float64)
    return f2, f3, pixel_sets, point_sets, grid.double()


def test_expectation_is_the_patch_mean_for_flat_features_and_the_argmax_when_sharp() -> None:
    f2, f3, pixel_sets, point_sets, grid = _sets()
    flat = subpixel_expectation(torch.ones_like(f2), f3, pixel_sets, point_sets, grid)
    assert torch.allclose(flat, grid[pixel_sets].mean(2, keepdim=True).expand_as(flat))
    # a point whose feature is one pixel's: the expectation goes to that pixel
    f3 = f3.clone()
    f3[0, 4] = f2[0, pixel_sets[0, 1, 5]]
    sharp = subpixel_expectation(f2, f3, pixel_sets, point_sets, grid, temperature=1e-3)
    assert torch.allclose(sharp[0, 1, 1], grid[pixel_sets[0, 1, 5]], atol=1e-6)


def test_expectation_gradcheck() -> None:
    f2, f3, pixel_sets, point_sets, grid = _sets(1)
    f2.requires_grad_(True)
    f3.requires_grad_(True)

    def fn(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return subpixel_expectation(a, b, pixel_sets, point_sets, grid, 0.5, centre=True)

    assert torch.autograd.gradcheck(fn, (f2, f3))


def test_loss_is_zero_at_the_projection_and_counts_visible_points_in_the_patch() -> None:
    K = torch.tensor([[[10.0, 0, 7.5], [0, 10, 7.5], [0, 0, 1]]])
    R, t = torch.eye(3)[None], torch.zeros(1, 3)
    pts = torch.tensor([[[0.0, 0.0, 1.0], [-0.5, -0.5, 1.0], [0.25, 0.0, 1.0]]])
    uv, _ = dro.project_points(pts, K, R, t)  # (7.5, 7.5), (2.5, 2.5), (10, 7.5)
    point_sets = torch.tensor([[[0, 1, 2]]])
    pixel_sets = patch_pixels(torch.tensor([[3]]), 8, 8, 4)  # the patch of pixels 8..15
    fine = ((uv[0, :, 1] + 1) // 2) * 8 + (uv[0, :, 0] + 1) // 2
    point_pixel = fine.long()[None]
    point_pixel[0, 2] = -1  # not visible
    dist, counted = subpixel_loss(uv[:, None], pts, point_sets, pixel_sets, point_pixel, K, R, t)
    assert torch.equal(dist, torch.zeros(1, 1, 3))
    # point 0 falls on pixel (8, 8) of the patch; point 1 outside it; point 2 is hidden
    assert counted.tolist() == [[[True, False, False]]]
    moved = uv[:, None] + torch.tensor([3.0, 4.0])
    dist, _ = subpixel_loss(moved, pts, point_sets, pixel_sets, point_pixel, K, R, t, stride=2)
    assert torch.allclose(dist, torch.full((1, 1, 3), 2.5))  # 5 px = 2.5 fine pixels
    _, none = subpixel_loss(
        uv[:, None],
        pts,
        point_sets,
        pixel_sets,
        point_pixel,
        K,
        R,
        t,
        valid=torch.tensor([[False]]),
    )
    assert not none.any()


def test_subpixel_pixels_pick_each_match_points_expectation() -> None:
    f2, f3, pixel_sets, point_sets, grid = _sets(2)
    corr = fine_match(f2, f3, pixel_sets, point_sets, torch.ones(1, 2), grid, 2)
    expected = subpixel_expectation(f2, f3, pixel_sets, point_sets, grid)
    pix = subpixel_pixels(corr, expected, point_sets, 2)
    for m in range(corr.point_idx.shape[1]):
        k = int(corr.patch_pair[0, m])
        j = int((point_sets[0, k] == corr.point_idx[0, m]).nonzero()[0])
        assert torch.equal(pix[0, m], expected[0, k, j])


def test_training_adds_the_weighted_subpixel_loss_and_register_uses_the_expectation() -> None:
    torch.manual_seed(0)
    b = PreparedPairs(SyntheticPairs(1, 2, seed=3, height=48, width=64), 256).batch([0, 1])
    off = ReferenceModel(ModelConfig(**TINY))
    on = ReferenceModel(ModelConfig(**TINY, fine_subpixel=0.5))
    on.load_state_dict(off.state_dict())
    args = (b.image, b.points, b.K, b.depth, b.R, b.t)
    a = off(*args, generator=torch.Generator().manual_seed(0))
    c = on(*args, generator=torch.Generator().manual_seed(0))
    assert float(a.subpixel.detach()) == 0.0 and float(c.subpixel.detach()) > 0.0
    assert torch.allclose(c.loss, a.loss + 0.5 * c.subpixel)
    c.loss.backward()
    assert on.image_encoder.fine_out.weight.grad is not None
    grid_reg = off.eval().register(b.image, b.points, b.K, b.depth)
    on.config.subpixel = True
    sub_reg = on.eval().register(b.image, b.points, b.K, b.depth)
    assert torch.equal(grid_reg.patch_idx, sub_reg.patch_idx)  # same pairs
    # the grid pixels are even integers; the expectations are not
    assert torch.equal(grid_reg.pixels % 2, torch.zeros_like(grid_reg.pixels))
    assert not torch.equal(sub_reg.pixels, grid_reg.pixels)
