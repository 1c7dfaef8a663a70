"""The guided second pass (``guided_sigma``, ``guided_fine_sigma``): matching again under the
first pass's PnP pose, and the fine level's reprojection prior."""

from __future__ import annotations

import dataclasses
import itertools

import pytest
import torch

import diffreg_ops as dro
from diffreg_ops import ShapeError
from diffreg_ops.models import ModelConfig, ReferenceModel, fine_match, reprojection_prior_logits
from diffreg_ops.models import model as model_module
from diffreg_ops.models.config import INFERENCE_KEYS

from .test_models_coarse_pose import TINY, _pair

K1 = torch.tensor([[[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]], dtype=torch.float64)


def test_reprojection_prior_is_the_gaussian_pixel_distance_under_the_pose() -> None:
    g = torch.Generator().manual_seed(0)
    R = dro.axis_angle_to_matrix(0.1 * torch.randn(1, 3, generator=g, dtype=torch.float64))
    t = torch.tensor([[0.1, -0.2, 2.0]], dtype=torch.float64)
    pts = torch.rand(1, 2, 5, 3, generator=g, dtype=torch.float64)
    pix = 100 * torch.rand(1, 2, 4, 2, generator=g, dtype=torch.float64)
    logits = reprojection_prior_logits(pix, pts, K1, R, t, 3.0)
    assert logits.shape == (1, 2, 4, 5)
    uv, _ = dro.project_points(pts.reshape(1, 10, 3), K1, R, t)
    uv = uv.reshape(1, 2, 5, 2)
    for k, i, j in [(0, 0, 0), (1, 3, 4), (0, 2, 1)]:
        want = -float((pix[0, k, i] - uv[0, k, j]).square().sum()) / (2 * 9.0)
        assert float(logits[0, k, i, j]) == pytest.approx(want, rel=1e-12)
    # a point behind the camera is never preferred
    behind = pts.clone()
    behind[0, 1, 2] = torch.tensor([0.0, 0.0, -5.0], dtype=torch.float64)
    low = reprojection_prior_logits(pix, behind, K1, R, t, 3.0)
    assert bool((low[0, 1, :, 2] == -1e4).all())
    torch.testing.assert_close(low[0, 0], logits[0, 0])
    with pytest.raises(ValueError, match="sigma"):
        reprojection_prior_logits(pix, pts, K1, R, t, 0.0)
    with pytest.raises(ShapeError, match="points"):
        reprojection_prior_logits(pix, pts[..., :2], K1, R, t, 3.0)


def test_a_strong_prior_decides_the_fine_matches() -> None:
    g = torch.Generator().manual_seed(1)
    f2 = torch.nn.functional.normalize(torch.randn(1, 16, 4, generator=g), dim=-1)
    f3 = torch.nn.functional.normalize(torch.randn(1, 10, 4, generator=g), dim=-1)
    grid = torch.rand(16, 2, generator=g)
    pixel_sets = torch.arange(8).reshape(1, 2, 4)
    point_sets = torch.arange(10).reshape(1, 2, 5)
    score = torch.ones(1, 2)
    prior = torch.full((1, 2, 4, 5), -100.0)
    prior[0, 0, 3, 1] = 0.0  # pixel 3 and point 1 in pair 0, pixel 6 and point 8 in pair 1
    prior[0, 1, 2, 3] = 0.0
    c = fine_match(f2, f3, pixel_sets, point_sets, score, grid, 1, prior=prior)
    assert c.pixel_idx.tolist() == [[3, 6]] and c.point_idx.tolist() == [[1, 8]]
    # no prior, or a flat one: the features decide
    plain = fine_match(f2, f3, pixel_sets, point_sets, score, grid, 1)
    flat = fine_match(f2, f3, pixel_sets, point_sets, score, grid, 1, prior=torch.zeros(1, 2, 4, 5))
    assert torch.equal(plain.pixel_idx, flat.pixel_idx)
    with pytest.raises(ShapeError, match="prior"):
        fine_match(f2, f3, pixel_sets, point_sets, score, grid, 1, prior=prior[..., :4])


def test_the_guided_pass_refines_from_the_first_pose_on_new_matches(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    torch.manual_seed(0)
    b = _pair()
    model = ReferenceModel(ModelConfig(**TINY, coarse_pnp=16.0)).eval()
    args = (b.image, b.points, b.K, b.depth)
    gen = lambda: torch.Generator().manual_seed(0)
    first = model.register(*args, generator=gen())
    real = model_module.pnp_ransac
    calls: list[dict] = []

    def ransac(*a, **kw):  # type: ignore[no-untyped-def]
        sol = real(*a, **kw)
        calls.append({**kw, "R": sol.R})
        return sol

    monkeypatch.setattr(model_module, "pnp_ransac", ransac)
    for fine_sigma in (0.0, 4.0):
        calls.clear()
        model.config = ModelConfig(
            **TINY, coarse_pnp=16.0, guided_sigma=0.02, guided_fine_sigma=fine_sigma
        )
        reg = model.register(*args, generator=gen())
        # the first pass as before (its fine level's PnP, seeded by the coarse PnP), then
        # the guided pass refining from that pose
        assert len(calls) == 2
        torch.testing.assert_close(calls[0]["R"], first.R)
        R0, t0 = calls[1]["pose_init"]
        assert torch.equal(R0, first.R) and torch.equal(t0, first.t)
        assert calls[1]["threshold"] == model.config.verify_threshold
        assert reg.pixels.shape == first.pixels.shape and bool(reg.converged.all())
        torch.testing.assert_close(reg.R, calls[1]["R"])
    # a verified pose is not guided again; --no-verify's path is
    calls.clear()
    model.config = dataclasses.replace(model.config, coarse_verify=0.3)
    model.register(*args, generator=gen())
    assert all(c.get("pose_init") is not None for c in calls) and len(calls) == 1
    calls.clear()
    model.register(*args, verify=False, generator=gen())
    assert len(calls) == 2
    # more passes: each refines from the pose of the one before
    calls.clear()
    model.config = dataclasses.replace(model.config, coarse_verify=0.0, guided_passes=3)
    reg = model.register(*args, generator=gen())
    assert len(calls) == 4
    for before, after in itertools.pairwise(calls):
        assert torch.equal(after["pose_init"][0], before["R"])
    torch.testing.assert_close(reg.R, calls[-1]["R"])


def test_the_guided_settings_are_checked_inference_keys() -> None:
    assert {"guided_sigma", "guided_fine_sigma", "guided_passes"} <= set(INFERENCE_KEYS)
    with pytest.raises(ValueError, match="guided_passes"):
        ModelConfig(guided_sigma=0.02, guided_passes=0)
    with pytest.raises(ValueError, match="guided_sigma"):
        ModelConfig(guided_sigma=-0.1)
    with pytest.raises(ValueError, match="guided_fine_sigma"):
        ModelConfig(guided_sigma=0.02, guided_fine_sigma=-1.0)
    with pytest.raises(ValueError, match="guided_fine_sigma"):
        ModelConfig(guided_fine_sigma=4.0)  # needs the guided pass


def test_the_reprojection_prior_compiles_to_the_eager_values() -> None:
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(2, 3, 5, 3, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 1.0])
    pix = 100 * torch.rand(2, 3, 4, 2, generator=g, dtype=torch.float64)
    K, R = K1.expand(2, 3, 3), torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    t = torch.zeros(2, 3, dtype=torch.float64)
    want = reprojection_prior_logits(pix, pts, K, R, t, 3.0)
    torch._dynamo.reset()
    got = torch.compile(reprojection_prior_logits)(pix, pts, K, R, t, 3.0)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
