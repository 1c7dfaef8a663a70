"""The fine level's window (3 x 3 patches around a patch pair's patch) and its pixel geometry."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from diffreg_ops.data import SyntheticPairs
from diffreg_ops.models import ModelConfig, PixelGeometry, ReferenceModel, patch_pixels
from diffreg_ops.models.geometric import _camera_points
from diffreg_ops.models.matching import _patch_of_fine
from diffreg_ops.models.train import PreparedPairs

from .helpers import TINY_RGBD as TINY


def test_window_one_is_the_patch_itself() -> None:
    owner = _patch_of_fine(8, 12, 4, torch.device("cpu"))  # 2 x 3 patches of 4 x 4 pixels
    sets = patch_pixels(torch.arange(6)[None], 8, 12, 4)
    assert sets.shape == (1, 6, 16)
    for p in range(6):
        assert owner[sets[0, p]].tolist() == [p] * 16


@settings(max_examples=60, deadline=None)
@given(
    ph=st.integers(3, 7),
    pw=st.integers(3, 7),
    cells=st.integers(1, 4),
    window=st.sampled_from([1, 3]),
    data=st.data(),
)
def test_window_is_the_centred_block_of_patches_moved_inside_the_image(
    ph: int, pw: int, cells: int, window: int, data: st.DataObject
) -> None:
    p = data.draw(st.integers(0, ph * pw - 1))
    hf, wf = ph * cells, pw * cells
    sets = patch_pixels(torch.tensor([[p]]), hf, wf, cells, window)[0, 0]
    assert sets.numel() == (window * cells) ** 2 == sets.unique().numel()
    assert 0 <= int(sets.min()) and int(sets.max()) < hf * wf
    owner = _patch_of_fine(hf, wf, cells, torch.device("cpu"))[sets]
    rows, cols = owner // pw, owner % pw
    # a whole block of window x window patches, holding the patch itself
    assert int(rows.max() - rows.min()) == int(cols.max() - cols.min()) == window - 1
    assert (owner == p).sum() == cells * cells
    # centred on it wherever the image allows
    r, c = p // pw, p % pw
    half = window // 2
    if half <= r < ph - half and half <= c < pw - half:
        assert int(rows.min()) == r - half and int(cols.min()) == c - half


def test_bad_windows_raise() -> None:
    with pytest.raises(ValueError, match="window"):
        patch_pixels(torch.tensor([[0]]), 8, 8, 4, window=2)
    with pytest.raises(ValueError, match="window"):
        patch_pixels(torch.tensor([[0]]), 8, 8, 4, window=3)  # only 2 x 2 patches
    with pytest.raises(ValueError, match="fine_window"):
        ModelConfig(fine_window=2)


def test_a_windowed_model_trains_and_matches_outside_the_patch() -> None:
    torch.manual_seed(0)
    b = PreparedPairs(SyntheticPairs(1, 2, seed=3, height=48, width=64), 256).batch([0, 1])
    model = ReferenceModel(ModelConfig(**TINY, fine_window=3))
    out = model(b.image, b.points, b.K, b.depth, b.R, b.t, generator=torch.Generator())
    assert torch.isfinite(out.loss) and float(out.fine.detach()) > 0
    out.loss.backward()
    assert model.image_encoder.fine_out.weight.grad is not None
    reg = model.eval().register(b.image, b.points, b.K, b.depth)
    # every matched pixel lies in the window of its patch pair's patch; some outside the patch
    patch = torch.gather(reg.patch_idx, 1, torch.arange(8).repeat_interleave(2)[None].expand(2, -1))
    col, row = reg.pixels[..., 0] // 8, reg.pixels[..., 1] // 8
    dr, dc = row - patch // 8, col - patch % 8
    assert bool(((dr.abs() <= 2) & (dc.abs() <= 2)).all())
    assert bool(((dr != 0) | (dc != 0)).any())


def test_pixel_geometry_describes_each_pixel_from_its_nearest_lifted_points() -> None:
    torch.manual_seed(0)
    K = torch.tensor([[[20.0, 0, 7.5], [0, 20, 7.5], [0, 0, 1]]], dtype=torch.float64)
    depth = 2.0 + torch.rand(1, 1, 16, 16, dtype=torch.float64)
    depth[0, 0, :4, :4] = 0.0  # the first 2 x 2 fine pixels have no depth
    geo = PixelGeometry(6, 0.1, k=1).double()
    torch.nn.init.normal_(geo.out.weight)
    # the lifted cloud is the fine pixels themselves, shuffled: each pixel's neighbour is itself
    pixels = _camera_points(depth, K, 2).flatten(1, 2)
    order = torch.randperm(64)
    feats = torch.randn(1, 64, 6, dtype=torch.float64)
    h = geo(depth, K, pixels[:, order], feats[:, order], stride=2)
    own = geo.out(geo.aggregate(feats, pixels, pixels, torch.arange(64)[None, :, None]))
    valid = (depth[0, 0, ::2, ::2] > 0).reshape(-1)
    assert torch.allclose(h[0, valid], own[0, valid])
    assert int((~valid).sum()) == 4 and not h[0, ~valid].any()
    # gain scales the output (a learning-rate multiplier of the zero-initialised map)
    loud = PixelGeometry(6, 0.1, k=1, gain=10.0).double()
    loud.load_state_dict(geo.state_dict())
    assert torch.allclose(loud(depth, K, pixels[:, order], feats[:, order]), 10 * h)
    with pytest.raises(ValueError, match="gain"):
        PixelGeometry(6, 0.1, gain=0.0)


def test_pixel_geometry_starts_at_zero_and_learns() -> None:
    torch.manual_seed(0)
    b = PreparedPairs(SyntheticPairs(1, 2, seed=3, height=48, width=64), 256).batch([0, 1])
    plain = ReferenceModel(ModelConfig(**TINY))
    geo = ReferenceModel(ModelConfig(**TINY, fine_geometry=True))
    missing, _ = geo.load_state_dict(plain.state_dict(), strict=False)
    assert missing and all(k.startswith("pixel_geometry.") for k in missing)
    args = (b.image, b.points, b.K, b.depth)
    a = plain.encode(*args, generator=torch.Generator().manual_seed(0))
    c = geo.encode(*args, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a.fine_2d, c.fine_2d)  # zero at the start: a trained model is unchanged
    out = geo(*args, b.R, b.t, generator=torch.Generator().manual_seed(0))
    out.loss.backward()
    assert geo.pixel_geometry is not None
    assert float(geo.pixel_geometry.out.weight.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="fine_geometry"):
        ModelConfig(fine_geometry=True)  # an RGB model has no lifted pixels
