"""The RGB-D reference model's pose-invariant geometry: lifting, distance biases, encoders."""

from __future__ import annotations

import pytest
import torch

from diffreg_ops import axis_angle_to_matrix
from diffreg_ops.models import (
    CoarseAttention,
    DistanceEmbedding,
    ModelConfig,
    PointEncoder,
    ReferenceModel,
    lift_patches,
    lift_pixels,
)

from .helpers import count_syncs
from .test_models import TINY, _batch

K1 = torch.tensor([[[20.0, 0, 7.5], [0, 20, 7.5], [0, 0, 1]]])


def _rigid(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    R = axis_angle_to_matrix(torch.randn(1, 3, generator=g, dtype=torch.float64))
    return R, torch.randn(1, 3, generator=g, dtype=torch.float64)


def test_lift_patches_is_the_mean_back_projection() -> None:
    depth = torch.full((1, 1, 16, 16), 2.0, dtype=torch.float64)
    depth[:, :, :8, :8] = 0.0  # patch 0 has no depth
    depth[:, :, 8:, 8:] = 3.0
    c, ok = lift_patches(depth, K1.double(), 8)
    assert ok.tolist() == [[False, True, True, True]]
    # patch 1 (rows 0-7, columns 8-15) at z = 2: the mean pixel (11.5, 3.5)
    expected = torch.tensor([(11.5 - 7.5) / 20 * 2, (3.5 - 7.5) / 20 * 2, 2.0]).double()
    torch.testing.assert_close(c[0, 1], expected)
    assert float(c[0, 3, 2]) == 3.0
    # the placeholder of the patch without depth: the mean of the valid centres
    torch.testing.assert_close(c[0, 0], c[0, 1:].mean(0))


def test_lift_pixels_lies_on_the_valid_pixels_and_is_deterministic() -> None:
    g = torch.Generator().manual_seed(0)
    depth = 1.0 + torch.rand(2, 1, 16, 16, generator=g)
    depth[0, :, :, :4] = 0.0
    K = K1.expand(2, 3, 3)
    a = lift_pixels(depth, K, 20, generator=torch.Generator().manual_seed(1))
    b = lift_pixels(depth, K, 20, generator=torch.Generator().manual_seed(1))
    assert a.shape == (2, 20, 3) and torch.equal(a, b)
    assert bool((a[..., 2] > 0).all())
    # each point back-projects a pixel of the stride-2 grid at its depth
    u = a[..., 0] / a[..., 2] * 20 + 7.5
    v = a[..., 1] / a[..., 2] * 20 + 7.5
    torch.testing.assert_close(u, u.round(), atol=1e-4, rtol=0)
    assert bool((u.round() % 2 == 0).all()) and bool((v.round() % 2 == 0).all())
    assert bool((u[0] >= 4).all())  # never a pixel without depth
    torch.testing.assert_close(
        a[..., 2], depth[torch.arange(2)[:, None], 0, v.round().long(), u.round().long()]
    )
    # without replacement while there are enough valid pixels (6 x 8 of them in image 0)
    assert len({tuple(p.tolist()) for p in a[0]}) == 20
    # no depth at all: copies of the camera centre
    assert bool((lift_pixels(torch.zeros(1, 1, 16, 16), K1, 5) == 0).all())
    with pytest.raises(ValueError, match="num"):
        lift_pixels(depth, K, 0)


@pytest.mark.parametrize("batch", [1, 4])
def test_lift_pixels_reads_the_host_once_per_batch(batch: int) -> None:
    depth = 1.0 + torch.rand(batch, 1, 16, 16, generator=torch.Generator().manual_seed(0))
    depth[0] = 0.0  # one image without depth, one with fewer valid pixels than draws
    if batch > 1:
        depth[1, :, 2:] = 0.0
    with count_syncs() as c:
        lift_pixels(depth, K1.expand(batch, 3, 3), 20, generator=torch.Generator())
    assert c == {"Tensor.tolist": 1}


def test_distance_embedding_is_invariant_to_rigid_motion() -> None:
    emb = DistanceEmbedding(heads=3).double()
    p = torch.rand(1, 9, 3, dtype=torch.float64)
    R, t = _rigid(0)
    q = p @ R.transpose(1, 2) + t[:, None]
    torch.testing.assert_close(emb(p), emb(q))
    valid = torch.ones(1, 9, dtype=torch.bool)
    valid[0, 4] = False
    bias = emb(p, valid)
    assert bias.shape == (1, 3, 9, 9)
    assert bool((bias[..., 4] == -1e4).all()) and bool((bias[..., 3] > -1e3).all())


def test_geometric_attention_is_invariant_to_the_frames_of_both_sides() -> None:
    torch.manual_seed(0)
    att = CoarseAttention(16, layers=1, heads=2, geometric=True).double().eval()
    f2, f3 = torch.randn(2, 10, 16).double(), torch.randn(2, 7, 16).double()
    p2, p3 = torch.rand(2, 10, 3).double(), torch.rand(2, 7, 3).double()
    valid = torch.rand(2, 10) > 0.2
    a2, a3 = att(f2, p2, f3, p3, valid)
    R, t = _rigid(1)
    R2, t2 = _rigid(2)
    b2, b3 = att(f2, p2 @ R.transpose(1, 2) + t[:, None], f3, p3 @ R2.transpose(1, 2) + t2, valid)
    torch.testing.assert_close(a2, b2)
    torch.testing.assert_close(a3, b3)
    # invalid image patches change nothing for the others
    f2b = f2.clone()
    f2b[~valid] = 100.0
    c2, c3 = att(f2b, p2, f3, p3, valid)
    torch.testing.assert_close(c2[valid], a2[valid])
    torch.testing.assert_close(c3, a3)
    with pytest.raises(ValueError, match="rays_2d"):
        att(f2, p2[..., :2], f3, p3, valid)


def test_relative_point_encoder_is_translation_invariant_with_given_nodes() -> None:
    torch.manual_seed(0)
    enc = PointEncoder(16, 8, num_nodes=6, group_size=8, k=8, absolute=False).double()
    pts = torch.rand(2, 64, 3).double()
    nodes = torch.rand(2, 5, 3).double()
    valid = torch.tensor([[True, True, False, True, True], [True] * 5])
    a = enc(pts, nodes, valid)
    shift = torch.tensor([0.3, -2.0, 5.0]).double()
    b = enc(pts + shift, nodes + shift, valid)
    torch.testing.assert_close(a.coarse, b.coarse)
    torch.testing.assert_close(a.fine, b.fine)
    assert a.coarse.shape == (2, 5, 16) and a.groups.shape == (2, 5, 8)
    # an invalid node is nobody's neighbour: moving it changes no valid node's feature
    far = nodes.clone()
    far[0, 2] = torch.tensor([9.0, 9.0, 9.0])
    c = enc(pts, far, valid)
    torch.testing.assert_close(c.coarse[valid], a.coarse[valid])
    with pytest.raises(Exception, match="nodes"):
        enc(pts, nodes[..., :2])


def test_rgbd_model_trains_registers_and_needs_the_depth() -> None:
    torch.manual_seed(0)
    model = ReferenceModel(ModelConfig(image_input="rgbd", gamma=0.01, **TINY))
    b = _batch()
    out = model(
        b.image, b.points, b.K, b.depth, b.R, b.t, generator=torch.Generator().manual_seed(0)
    )
    assert torch.isfinite(out.loss)
    out.loss.backward()
    stem = model.image_encoder.stem[0].weight
    assert stem.shape[1] == 7  # RGB, rays, inverse depth, validity
    assert float(stem.grad[:, 5:].abs().sum()) > 0  # the depth channels are read
    for name, p in model.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
    model.eval()
    reg = model.register(b.image, b.points, b.K, b.depth)
    assert reg.R.shape == (2, 3, 3) and reg.pixels.shape[-1] == 2
    again = model.register(b.image, b.points, b.K, b.depth)
    assert torch.equal(reg.R, again.R)  # the lifting is deterministic at inference
    with pytest.raises(ValueError, match="depth"):
        model.register(b.image, b.points, b.K)


def test_rgbd_coarse_features_do_not_depend_on_the_cloud_frame_origin() -> None:
    torch.manual_seed(0)
    model = ReferenceModel(ModelConfig(image_input="rgbd", **TINY)).eval()
    b = _batch()
    gen = lambda: torch.Generator().manual_seed(0)
    with torch.no_grad():
        e = model.encode(b.image, b.points, b.K, b.depth, gen())
        moved = model.encode(
            b.image, b.points + torch.tensor([1.0, -0.5, 2.0]), b.K, b.depth, gen()
        )
    torch.testing.assert_close(e.coarse_3d, moved.coarse_3d, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(e.coarse_2d, moved.coarse_2d, atol=1e-5, rtol=1e-4)


def test_image_input_is_checked() -> None:
    with pytest.raises(ValueError, match="image_input"):
        ModelConfig(image_input="depth")
