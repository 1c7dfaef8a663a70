"""Geometric verification of the coarse matches: Kabsch, rigid RANSAC, ranking, the model."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from diffreg_ops import (
    ShapeError,
    axis_angle_to_matrix,
    backproject_pixels,
    project_points,
    rotation_angle_between,
)
from diffreg_ops.models import (
    ModelConfig,
    ReferenceModel,
    kabsch,
    refit_rigid,
    rigid_ransac,
    verify_patch_pairs,
)

from .test_models import TINY, _batch

F64 = torch.float64


def _motion(seed: int, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    R = axis_angle_to_matrix(torch.randn(batch, 3, generator=g, dtype=F64))
    return R, torch.randn(batch, 3, generator=g, dtype=F64)


@given(st.integers(0, 10_000), st.integers(3, 30))
def test_kabsch_recovers_any_rigid_motion(seed: int, n: int) -> None:
    R, t = _motion(seed)
    src = torch.randn(1, n, 3, generator=torch.Generator().manual_seed(seed + 1), dtype=F64)
    R_fit, t_fit = kabsch(src, src @ R.transpose(1, 2) + t[:, None])
    torch.testing.assert_close(R_fit, R, atol=1e-8, rtol=0)
    torch.testing.assert_close(t_fit, t, atol=1e-8, rtol=0)


def test_kabsch_is_a_rotation_weighted_and_batched(dtype: torch.dtype) -> None:
    R, t = _motion(1, batch=4)
    g = torch.Generator().manual_seed(2)
    src = torch.randn(4, 12, 3, generator=g, dtype=F64)
    dst = src @ R.transpose(1, 2) + t[:, None]
    dst[:, :4] = torch.randn(4, 4, 3, generator=g, dtype=F64)  # outliers, weight 0 below
    w = torch.ones(4, 12, dtype=F64)
    w[:, :4] = 0
    R_fit, t_fit = kabsch(src.to(dtype), dst.to(dtype), w.to(dtype))
    assert R_fit.dtype == dtype and R_fit.shape == (4, 3, 3) and t_fit.shape == (4, 3)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(R_fit.double(), R, atol=tol, rtol=0)
    # a mirrored target still gives a proper rotation (det +1), never a reflection
    mirror = src * torch.tensor([1.0, 1.0, -1.0], dtype=F64)
    R_m, _ = kabsch(src, mirror)
    torch.testing.assert_close(torch.linalg.det(R_m), torch.ones(4, dtype=F64))
    # no weight at all: the identity
    R_0, _ = kabsch(src, dst, torch.zeros(4, 12, dtype=F64))
    torch.testing.assert_close(R_0, torch.eye(3, dtype=F64).expand(4, 3, 3))
    with pytest.raises(ShapeError, match="dst"):
        kabsch(src, dst[:, :5])
    with pytest.raises(ShapeError, match="weight"):
        kabsch(src, dst, w[:, :5])


def test_rigid_ransac_finds_the_motion_among_outliers(device: torch.device) -> None:
    R, t = _motion(3, batch=2)
    g = torch.Generator().manual_seed(4)
    src = torch.randn(2, 60, 3, generator=g, dtype=F64)
    noise = 0.005 * torch.randn(2, 60, 3, generator=g, dtype=F64)
    dst = src @ R.transpose(1, 2) + t[:, None] + noise
    out = torch.zeros(2, 60, dtype=torch.bool)
    out[:, :30] = True  # 50 % outliers
    dst[out] = torch.randn(60, 3, generator=g, dtype=F64) * 2
    valid = torch.ones(2, 60, dtype=torch.bool)
    valid[1, 30:40] = False  # never drawn nor counted
    R_fit, t_fit, inl = rigid_ransac(
        src.to(device), dst.to(device), 0.03, num_hypotheses=256, valid=valid.to(device),
        generator=torch.Generator(device=device).manual_seed(0),
    )  # fmt: skip
    assert float(rotation_angle_between(R_fit.cpu(), R).max()) < 0.5
    assert float((t_fit.cpu() - t).norm(dim=-1).max()) < 0.01
    inl = inl.cpu()
    assert not bool((inl & out).any())
    assert int(inl[0].sum()) == 30 and int(inl[1].sum()) == 20
    with pytest.raises(ValueError, match="threshold"):
        rigid_ransac(src, dst, 0.0)
    with pytest.raises(ValueError, match="at least 3"):
        rigid_ransac(src[:, :2], dst[:, :2], 0.1)
    with pytest.raises(ShapeError, match="valid"):
        rigid_ransac(src, dst, 0.1, valid=valid[:, :5])


def test_verify_patch_pairs_ranks_the_consistent_pairs_first() -> None:
    R, t = _motion(5)
    g = torch.Generator().manual_seed(6)
    nodes = torch.randn(1, 20, 3, generator=g, dtype=F64)
    centres = nodes @ R.transpose(1, 2) + t[:, None]  # patch i shows node i
    scores = 0.3 * torch.eye(20, dtype=F64)[None]
    wrong = torch.arange(20).roll(1)
    scores[0, torch.arange(20), wrong] = 0.9  # ... but the features prefer i -> i - 1
    scores[0, :8] = 0.3 * torch.eye(20, dtype=F64)[:8] + 0.6 * (
        torch.arange(20)[None] == torch.arange(8)[:, None]
    )  # for 8 patches the features are right: 8 votes for the truth, 12 for junk
    valid = torch.ones(1, 20, dtype=torch.bool)
    valid[0, 3] = False  # a patch without depth: never consistent
    v = verify_patch_pairs(
        scores, centres, nodes, 19, 0.01, candidates=20, num_hypotheses=512,
        patch_valid=valid, generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    assert v.patch_idx.shape == v.consistent.shape == (1, 19)
    assert float(rotation_angle_between(v.R, R).max()) < 1e-4
    # the 19 valid true pairs come first, whatever the features preferred
    assert bool(v.consistent.all()) and bool((v.patch_idx == v.node_idx).all())
    assert 3 not in v.patch_idx.tolist()
    with pytest.raises(ValueError, match="candidates"):
        verify_patch_pairs(scores, centres, nodes, 4, 0.1, candidates=2)
    with pytest.raises(ValueError, match="num"):
        verify_patch_pairs(scores, centres, nodes, 401, 0.1)
    with pytest.raises(ShapeError, match="centres"):
        verify_patch_pairs(scores, centres[:, :5], nodes, 4, 0.1)


def test_model_verification_refines_from_the_verified_motion() -> None:
    torch.manual_seed(0)
    cfg = {**TINY, "verify_candidates": 32, "verify_hypotheses": 64}
    model = ReferenceModel(ModelConfig(image_input="rgbd", coarse_verify=0.3, **cfg)).eval()
    b = _batch()
    reg = model.register(
        b.image, b.points, b.K, b.depth, generator=torch.Generator().manual_seed(0)
    )
    m = TINY["test_patches"] * TINY["per_patch"]
    assert reg.R.shape == (2, 3, 3) and reg.inliers.shape == (2, m)
    again = model.register(
        b.image, b.points, b.K, b.depth, generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(reg.R, again.R) and torch.equal(reg.patch_idx, again.patch_idx)
    # PnP-RANSAC draws no hypotheses: it refines from the verified motion
    model.config.ransac_hypotheses = 4096
    more = model.register(
        b.image, b.points, b.K, b.depth, generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(reg.R, more.R) and torch.equal(reg.inliers, more.inliers)
    with pytest.raises(ValueError, match="coarse_verify"):
        ModelConfig(coarse_verify=0.3)  # needs the depth: image_input = "rgbd"
    with pytest.raises(ValueError, match="coarse_verify"):
        ModelConfig(image_input="rgbd", coarse_verify=-1.0)


def test_refit_rigid_tightens_onto_the_pairs_that_agree(device: torch.device) -> None:
    R, t = _motion(8, batch=2)
    g = torch.Generator().manual_seed(9)
    src = torch.randn(2, 200, 3, generator=g, dtype=F64)
    dst = (
        src @ R.transpose(1, 2)
        + t[:, None]
        + 0.003 * torch.randn(2, 200, 3, generator=g, dtype=F64)
    )
    near = torch.zeros(2, 200, dtype=torch.bool)
    near[:, :60] = True  # 30 % of the pairs 6-10 cm off the surface: wrong, but close
    push = torch.randn(2, 200, 3, generator=g, dtype=F64)
    push = (
        push
        / push.norm(dim=-1, keepdim=True)
        * (0.06 + 0.04 * torch.rand(2, 200, 1, generator=g, dtype=F64))
    )
    dst = torch.where(near[..., None], dst + push, dst)
    valid = torch.ones(2, 200, dtype=torch.bool)
    valid[1, 150:] = False  # e.g. pixels without depth: never used
    dR = axis_angle_to_matrix(torch.tensor([[0.0, 0.03, 0.0]], dtype=F64))  # 1.7 deg off
    R0, t0 = dR @ R, t + torch.tensor([0.04, 0.0, 0.0], dtype=F64)  # and 4 cm
    dev = lambda *xs: [x.to(device) for x in xs]
    R_fit, t_fit, inl = refit_rigid(
        *dev(src, dst, R0, t0), (0.2, 0.1, 0.05), valid=valid.to(device)
    )
    R_fit, t_fit, inl = R_fit.cpu(), t_fit.cpu(), inl.cpu()
    assert float(rotation_angle_between(R_fit, R).max()) < 0.1
    assert float((t_fit - t).norm(dim=-1).max()) < 0.003
    assert not bool((inl & near).any()) and not bool((inl & ~valid).any())
    assert inl.sum(-1).tolist() == [140, 90]  # every right pair that may be used
    # one radius is one Kabsch fit on the pairs within it
    R1, t1, _ = refit_rigid(src, dst, R0, t0, (0.1,))
    within = (src @ R0.transpose(1, 2) + t0[:, None] - dst).norm(dim=-1) < 0.1
    R_k, t_k = kabsch(src, dst, within.to(F64))
    assert torch.equal(R1, R_k) and torch.equal(t1, t_k)
    # fewer than 3 pairs within the radius: the motion is kept
    far = (R0, t0 + 10.0)
    R2, t2, none = refit_rigid(src, dst, *far, (0.1,))
    assert torch.equal(R2, far[0]) and torch.equal(t2, far[1]) and not bool(none.any())
    with pytest.raises(ValueError, match="radii"):
        refit_rigid(src, dst, R0, t0, ())
    with pytest.raises(ValueError, match="radii"):
        refit_rigid(src, dst, R0, t0, (0.1, 0.0))
    with pytest.raises(ShapeError, match="valid"):
        refit_rigid(src, dst, R0, t0, (0.1,), valid=valid[:, :5])
    with pytest.raises(ShapeError, match="R"):
        refit_rigid(src, dst, R0[:1], t0, (0.1,))


def _record(monkeypatch: pytest.MonkeyPatch, module: object, fn: Any) -> list[Any]:
    """Patch ``module``'s ``fn`` with a wrapper that appends each result to the returned list."""
    results: list[Any] = []

    def wrapped(*args: Any, **kwargs: Any) -> Any:
        results.append(fn(*args, **kwargs))
        return results[-1]

    monkeypatch.setattr(module, fn.__name__, wrapped)
    return results


def test_model_fine_verification_keeps_the_matches_that_agree_in_3d(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import diffreg_ops.models.model as model_module

    torch.manual_seed(0)
    cfg = {**TINY, "verify_candidates": 32, "verify_hypotheses": 64}
    radii = (0.3, 0.1)
    model = ReferenceModel(
        ModelConfig(image_input="rgbd", coarse_verify=0.3, fine_verify=radii, **cfg)
    ).eval()
    b = _batch()
    calls = []

    def spy(*args, **kwargs):
        calls.append((args, kwargs, refit_rigid(*args, **kwargs)))
        return calls[-1][2]

    monkeypatch.setattr(model_module, "refit_rigid", spy)
    verified = _record(monkeypatch, model_module, verify_patch_pairs)
    reg = model.register(
        b.image, b.points, b.K, b.depth, generator=torch.Generator().manual_seed(0)
    )
    (src, dst, R0, t0, got_radii), kwargs, (_, _, kept) = calls[0]
    # it refits on the matched points and their pixels lifted with the image's depth
    assert torch.equal(src, reg.points_3d) and got_radii == radii
    assert R0 is verified[0].R and t0 is verified[0].t  # from the coarse verified motion
    z = dst[..., 2]
    torch.testing.assert_close(dst, backproject_pixels(reg.pixels, z, b.K))
    assert torch.equal(kwargs["valid"], z > 0)
    # and PnP refines only on the matches the refit motion keeps
    assert not bool((reg.inliers & ~kept).any())
    plain = ReferenceModel(dataclasses.replace(model.config, fine_verify=())).eval()
    plain.load_state_dict(model.state_dict())
    ver = plain.register(
        b.image, b.points, b.K, b.depth, generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(ver.patch_idx, reg.patch_idx)  # the coarse level is unchanged
    assert len(calls) == 1 and len(verified) == 2  # (the plain model verifies, never refits)
    with pytest.raises(ValueError, match="fine_verify"):
        ModelConfig(image_input="rgbd", fine_verify=(0.1,))  # needs coarse_verify
    with pytest.raises(ValueError, match="fine_verify"):
        ModelConfig(image_input="rgbd", coarse_verify=0.3, fine_verify=(0.1, -0.1))
    # TOML arrays become tuples, and to_dict gives plain lists back
    c = ModelConfig.from_dict(
        {"image_input": "rgbd", "coarse_verify": 0.3, "fine_verify": [0.1, 0.05]}
    )
    assert c.fine_verify == (0.1, 0.05) and c.to_dict()["fine_verify"] == [0.1, 0.05]


def test_model_verified_pose_rigid_is_the_refit_motion(monkeypatch: pytest.MonkeyPatch) -> None:
    import diffreg_ops.models.model as model_module

    torch.manual_seed(0)
    cfg = {**TINY, "verify_candidates": 32, "verify_hypotheses": 64}
    model = ReferenceModel(
        ModelConfig(
            image_input="rgbd",
            coarse_verify=0.3,
            fine_verify=(0.3, 0.1),
            verified_pose="rigid",
            **cfg,
        )
    ).eval()
    b = _batch()
    fits = _record(monkeypatch, model_module, refit_rigid)
    solved: list[int] = []
    monkeypatch.setattr(model_module, "pnp_ransac", lambda *a, **k: solved.append(1))
    reg = model.register(
        b.image, b.points, b.K, b.depth, generator=torch.Generator().manual_seed(0)
    )
    R0, t0, kept = fits[0]
    # the pose is the refit motion, its inliers the matches within the last radius; no PnP
    assert reg.R is R0 and reg.t is t0 and reg.inliers is kept and not solved
    assert bool(reg.converged.all()) and reg.converged.shape == (b.image.shape[0],)
    # without the verification (--no-verify) the learnt path's PnP gives the pose again
    monkeypatch.undo()
    free = model.register(
        b.image, b.points, b.K, b.depth, verify=False, generator=torch.Generator().manual_seed(0)
    )
    assert not torch.equal(free.R, reg.R)
    # with the coarse verification alone, the verified motion is the pose
    coarse_only = ReferenceModel(dataclasses.replace(model.config, fine_verify=())).eval()
    coarse_only.load_state_dict(model.state_dict())
    verified = _record(monkeypatch, model_module, verify_patch_pairs)
    reg = coarse_only.register(
        b.image, b.points, b.K, b.depth, generator=torch.Generator().manual_seed(0)
    )
    assert reg.R is verified[0].R and reg.t is verified[0].t
    uv, z = project_points(reg.points_3d, b.K, reg.R, reg.t)
    near = (uv - reg.pixels).norm(dim=-1) < coarse_only.config.verify_threshold
    assert torch.equal(reg.inliers, near & (z > 0)) and bool(reg.inliers.any())
    with pytest.raises(ValueError, match="verified_pose"):
        ModelConfig(image_input="rgbd", verified_pose="kabsch")
