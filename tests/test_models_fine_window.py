"""The fine level's window: a patch pair's points matched against the 3 x 3 patches around it."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from diffreg_ops.data import SyntheticPairs
from diffreg_ops.models import ModelConfig, ReferenceModel, patch_pixels
from diffreg_ops.models.matching import _patch_of_fine
from diffreg_ops.models.train import PreparedPairs

TINY = dict(
    image_input="rgbd",
    coarse_dim=16,
    fine_dim=8,
    image_width=8,
    num_nodes=16,
    group_size=8,
    knn=8,
    train_patches=8,
    test_patches=8,
    per_patch=2,
    dct_hidden=16,
    ransac_hypotheses=32,
    train_hypotheses=32,
    gamma=0.0,
)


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
