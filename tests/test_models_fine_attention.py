"""Attention inside each patch pair (models/fine_attention.py)."""

from __future__ import annotations

import os

import pytest
import torch

from diffreg_ops import ShapeError, axis_angle_to_matrix
from diffreg_ops.models import FineAttention, set_features


def _inputs(seed: int = 0, b: int = 2, k: int = 3, s: int = 6, g: int = 5, c: int = 8):
    gen = torch.Generator().manual_seed(seed)
    f2 = torch.randn(b, k, s, c, generator=gen, dtype=torch.float64)
    f3 = torch.randn(b, k, g, c, generator=gen, dtype=torch.float64)
    p2 = torch.rand(b, k, s, 3, generator=gen, dtype=torch.float64)
    p3 = torch.rand(b, k, g, 3, generator=gen, dtype=torch.float64)
    valid = torch.rand(b, k, s, generator=gen) > 0.3
    valid[..., 0] = True
    return f2, p2, f3, p3, valid


def _trained(seed: int = 0, c: int = 8) -> FineAttention:
    """A module whose output projections are not zero (as after some training)."""
    torch.manual_seed(seed)
    att = FineAttention(c, layers=1, heads=2).double().eval()
    for lin in (att.out_2d, att.out_3d):
        torch.nn.init.normal_(lin.weight, std=0.5)
    return att


def _motion(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    R = axis_angle_to_matrix(torch.randn(1, 3, generator=g, dtype=torch.float64))[0]
    return R, torch.randn(3, generator=g, dtype=torch.float64)


def test_a_fresh_module_gives_the_centred_set_features() -> None:
    f2, p2, f3, p3, valid = _inputs()
    att = FineAttention(8, layers=2, heads=2).double()
    y2, y3 = att(f2, p2, f3, p3, valid)
    assert y2.shape == f2.shape and y3.shape == f3.shape and y2.dtype == torch.float64
    # set_features on identity sets: each patch pair's own members
    b, k, s, c = f2.shape
    sets = torch.arange(k * s).reshape(1, k, s).expand(b, -1, -1)
    torch.testing.assert_close(y2, set_features(f2.reshape(b, k * s, c), sets))
    g = f3.shape[2]
    sets = torch.arange(k * g).reshape(1, k, g).expand(b, -1, -1)
    torch.testing.assert_close(y3, set_features(f3.reshape(b, k * g, c), sets))


def test_the_attention_cannot_add_what_every_member_shares() -> None:
    f2, p2, f3, p3, valid = _inputs(7)
    att = _trained(3)
    for lin in (att.out_2d, att.out_3d):
        torch.nn.init.constant_(lin.bias, 10.0)  # a shared component, large
    y2, y3 = att(f2, p2, f3, p3, valid)
    fresh = FineAttention(8, layers=1, heads=2).double()
    x2, x3 = fresh(f2, p2, f3, p3, valid)  # the set features alone
    zero = torch.zeros(2, 3, 8, dtype=torch.float64)
    w = valid[..., None].double()
    torch.testing.assert_close(((y2 - x2) * w).sum(2), zero)
    torch.testing.assert_close((y3 - x3).mean(2), zero)
    assert float((y2 - x2).abs().max()) > 1e-3  # it does add something


def test_the_output_is_invariant_to_the_frame_of_either_side() -> None:
    f2, p2, f3, p3, valid = _inputs(1)
    att = _trained()
    a2, a3 = att(f2, p2, f3, p3, valid)
    R, t = _motion(2)
    R2, t2 = _motion(3)
    b2, b3 = att(f2, p2 @ R.T + t, f3, p3 @ R2.T + t2, valid)
    torch.testing.assert_close(a2, b2)
    torch.testing.assert_close(a3, b3)
    # and it does read the positions: moving one point changes the output
    p3b = p3.clone()
    p3b[0, 0, 0] += 0.5
    assert not torch.allclose(att(f2, p2, f3, p3b, valid)[1][0, 0], a3[0, 0])


def test_pixels_without_depth_are_attended_to_by_nobody() -> None:
    f2, p2, f3, p3, valid = _inputs(4)
    att = _trained(1)
    # what no token may read: the invalid pixels' content and positions (the centring of
    # the set still sees their features, so keep those and move the positions only)
    a2, a3 = att(f2, p2, f3, p3, valid)
    p2b = p2.clone()
    p2b[~valid] = 50.0
    b2, b3 = att(f2, p2b, f3, p3, valid)
    torch.testing.assert_close(b2[valid], a2[valid])
    torch.testing.assert_close(b3, a3)


def test_gradcheck_wrt_features_and_positions() -> None:
    f2, p2, f3, p3, valid = _inputs(5, b=1, k=2, s=4, g=3, c=4)
    torch.manual_seed(0)
    att = FineAttention(4, layers=1, heads=2).double().eval()
    torch.nn.init.normal_(att.out_2d.weight, std=0.5)
    torch.nn.init.normal_(att.out_3d.weight, std=0.5)
    inputs = [x.clone().requires_grad_() for x in (f2, p2, f3, p3)]
    assert torch.autograd.gradcheck(lambda *x: att(*x, valid), inputs)


def test_bad_input_is_named() -> None:
    f2, p2, f3, p3, valid = _inputs()
    att = FineAttention(8, layers=1, heads=2)
    with pytest.raises(ValueError, match="heads"):
        FineAttention(10, heads=4)
    with pytest.raises(ValueError, match="sigma"):
        FineAttention(8, heads=2, sigma=0.0)
    with pytest.raises(ShapeError, match="pos_2d"):
        att.double()(f2, p2[..., :2], f3, p3)
    with pytest.raises(ShapeError, match="feats_3d"):
        att.double()(f2, p2, f3[..., :4], p3)
    with pytest.raises(ShapeError, match="valid_2d"):
        att.double()(f2, p2, f3, p3, valid[..., :2])


def test_a_model_with_fresh_fine_attention_starts_where_the_plain_one_is() -> None:
    from diffreg_ops.models import ModelConfig, ReferenceModel

    from .helpers import TINY_RGBD
    from .test_models_coarse_pose import _pair

    torch.manual_seed(0)
    plain = ReferenceModel(ModelConfig(**TINY_RGBD))
    att = ReferenceModel(ModelConfig(**TINY_RGBD, fine_attention_layers=1, fine_attention_heads=2))
    missing, unexpected = att.load_state_dict(plain.state_dict(), strict=False)
    assert unexpected == [] and missing and all(k.startswith("fine_attention.") for k in missing)
    b = _pair()
    args = (b.image, b.points, b.K, b.depth, b.R, b.t)
    gen = lambda: torch.Generator().manual_seed(0)
    want, got = plain(*args, generator=gen()), att(*args, generator=gen())
    torch.testing.assert_close(got.fine, want.fine)
    torch.testing.assert_close(got.coarse, want.coarse)
    got.loss.backward()
    assert float(att.fine_attention.out_2d.weight.grad.abs().sum()) > 0  # it learns
    plain.eval(), att.eval()
    r0 = plain.register(*args[:4], generator=gen())
    r1 = att.register(*args[:4], generator=gen())
    assert torch.equal(r0.pixels, r1.pixels) and torch.equal(r0.points_3d, r1.points_3d)
    with pytest.raises(ValueError, match="fine_attention_layers"):
        ModelConfig(fine_attention_layers=1)  # RGB input: no lifted pixels
    with pytest.raises(ValueError, match="fine_attention_layers"):
        ModelConfig(**TINY_RGBD, fine_attention_layers=1, subpixel=True)


@pytest.mark.parametrize(
    "backend",
    [
        "aot_eager",
        pytest.param(
            "inductor",
            marks=pytest.mark.skipif(
                os.environ.get("DIFFREG_OPS_COMPILE_TESTS") != "1",
                reason="compiles for about 30 s; DIFFREG_OPS_COMPILE_TESTS=1 runs it",
            ),
        ),
    ],
)
def test_fine_attention_compiles_to_the_eager_values(backend: str) -> None:
    f2, p2, f3, p3, valid = _inputs(6)
    att = _trained(2)
    want = att(f2, p2, f3, p3, valid)
    torch._dynamo.reset()
    got = torch.compile(att, backend=backend)(f2, p2, f3, p3, valid)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-12)
