"""The pose from the coarse matches alone (``coarse_pnp``): 2-D / 3-D matches, PnP-RANSAC."""

from __future__ import annotations

import pytest
import torch

import diffreg_ops as dro
from diffreg_ops.data import SyntheticPairs
from diffreg_ops.models import (
    ModelConfig,
    ReferenceModel,
    coarse_pnp,
    patch_centre_pixels,
    rank_by_pose,
)
from diffreg_ops.models import model as model_module
from diffreg_ops.models.train import PreparedPairs

from .helpers import TINY_RGBD

TINY = {**TINY_RGBD, "verify_candidates": 16}


def _pair():  # type: ignore[no-untyped-def]
    """One small synthetic RGB-D pair, prepared as a batch."""
    return PreparedPairs(SyntheticPairs(1, 1, seed=3, height=48, width=64), 256).batch([0])


def test_patch_centre_pixels_are_the_centres_of_their_patches() -> None:
    idx = torch.arange(6 * 8)
    uv = patch_centre_pixels(idx, 64, 8)
    assert torch.equal((uv[:, 1] // 8) * 8 + uv[:, 0] // 8, idx.float())
    assert torch.equal(uv % 8, torch.full_like(uv, 3.5))  # pixels 0..7 have centre 3.5


def _scene(outliers: int, seed: int = 0):  # type: ignore[no-untyped-def]
    """Nodes on a tilted surface, the patch each projects into as its best-scoring pair."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[[146.0, 0, 79.5], [0, 146, 59.5], [0, 0, 1]]])
    nodes = torch.rand(1, 200, 3, generator=g) * torch.tensor([3.0, 2.0, 1.0])
    nodes = nodes + torch.tensor([-1.5, -1.0, 3.0])
    R = dro.axis_angle_to_matrix(torch.tensor([[0.05, -0.1, 0.02]]))
    t = torch.tensor([[0.1, -0.05, 0.2]])
    uv, _ = dro.project_points(nodes, K, R, t)
    inside = (uv[0, :, 0] > 0) & (uv[0, :, 0] < 159) & (uv[0, :, 1] > 0) & (uv[0, :, 1] < 119)
    nodes = nodes[:, inside]
    uv = uv[:, inside]
    n = nodes.shape[1]
    patch = (uv[..., 1] // 8).long() * 20 + (uv[..., 0] // 8).long()
    wrong = torch.randperm(n, generator=g)[:outliers]
    patch[0, wrong] = torch.randint(0, 300, (outliers,), generator=g)
    scores = torch.full((1, 300, n), 1e-3)
    scores[0, patch[0], torch.arange(n)] = 1.0
    return scores, nodes, K, R, t


def test_coarse_pnp_recovers_the_pose_to_a_fraction_of_a_patch() -> None:
    scores, nodes, K, R, t = _scene(outliers=40)
    n = nodes.shape[1]
    sol = coarse_pnp(
        scores,
        nodes,
        K,
        160,
        8,
        candidates=n,
        threshold=8.0,
        generator=torch.Generator().manual_seed(0),
    )
    # each match is off by up to half a patch (4 px): the pose is good to a few cm
    rmse = dro.metrics.registration_rmse(nodes, sol.R, sol.t, R, t)
    assert float(rmse) < 0.05
    assert int(sol.num_inliers) >= n - 40 - 5


def test_coarse_pnp_checks_candidates() -> None:
    scores, nodes, K, _, _ = _scene(outliers=0)
    with pytest.raises(ValueError, match="candidates"):
        coarse_pnp(scores, nodes, K, 160, 8, candidates=5)
    with pytest.raises(dro.ShapeError, match="nodes"):
        coarse_pnp(scores, nodes[:, :-1], K, 160, 8)


def test_rank_by_pose_puts_the_pairs_the_pose_projects_onto_their_patch_first() -> None:
    scores, nodes, K, R, t = _scene(outliers=40, seed=1)
    n = nodes.shape[1]
    # scores that favour wrong pairs: every pair of node j with patch (j * 7) % 300 best
    wrong = scores.clone()
    wrong[0, (torch.arange(n) * 7) % 300, torch.arange(n)] = 1.5 / 2  # below 1, above 1e-3
    pi, ni, ok = rank_by_pose(wrong.clamp(max=1.0), nodes, R, t, K, 160, 8, n, radius=6.0)
    uv, _ = dro.project_points(nodes, K, R, t)
    centre = patch_centre_pixels(pi[0], 160, 8)
    dist = (centre - uv[0, ni[0]]).norm(dim=-1)
    # under the true pose every node has a patch within 5.7 px (the 4 nearest centres):
    # all n returned pairs are consistent, and each is within the radius
    assert bool(ok.all()) and float(dist.max()) < 6.0
    # the consistent pairs come first, each group by score
    _, _, ok_all = rank_by_pose(wrong, nodes, R, t, K, 160, 8, 300 * n, radius=6.0)
    first_false = int((~ok_all[0]).int().argmax())
    assert bool(ok_all[0, :first_false].all()) and not bool(ok_all[0, first_false:].any())
    with pytest.raises(ValueError, match="radius"):
        rank_by_pose(scores, nodes, R, t, K, 160, 8, 4, radius=0.0)
    with pytest.raises(ValueError, match="num"):
        rank_by_pose(scores, nodes, R, t, K, 160, 8, 0, radius=4.0)


def test_register_ranks_the_patch_pairs_by_the_coarse_pose(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    torch.manual_seed(0)
    b = _pair()
    model = ReferenceModel(ModelConfig(**TINY, coarse_pnp=16.0, coarse_verify=0.0)).eval()
    gen = lambda: torch.Generator().manual_seed(0)
    plain = model.register(b.image, b.points, b.K, b.depth, generator=gen())
    model.config = ModelConfig(**TINY, coarse_pnp=16.0, coarse_verify=0.0, coarse_rank=1e4)
    ranked = model.register(b.image, b.points, b.K, b.depth, generator=gen())
    # a radius beyond the image: every pair whose node is in front is consistent, so the
    # ranking is the scores' (no node is behind the camera at this scene's coarse pose)
    assert torch.equal(plain.patch_idx, ranked.patch_idx)
    assert torch.equal(plain.node_idx, ranked.node_idx)
    # the fine level runs on the pairs rank_by_pose returns, ranked by the coarse PnP's pose
    poses: list[torch.Tensor] = []
    real_coarse = model_module.coarse_pnp

    def coarse(*args, **kw):  # type: ignore[no-untyped-def]
        sol = real_coarse(*args, **kw)
        poses.append(sol.R)
        return sol

    def fake_rank(scores, nodes, R, t, K, width, patch, num, radius):  # type: ignore[no-untyped-def]
        poses.append(R)
        idx = torch.arange(num)[None]
        return idx % scores.shape[1], idx % scores.shape[2], torch.ones_like(idx, dtype=torch.bool)

    monkeypatch.setattr(model_module, "coarse_pnp", coarse)
    monkeypatch.setattr(model_module, "rank_by_pose", fake_rank)
    got = model.register(b.image, b.points, b.K, b.depth, generator=gen())
    num = TINY["test_patches"]
    assert torch.equal(got.patch_idx, torch.arange(num)[None] % 24)  # 6 x 8 patches
    assert len(poses) == 2 and torch.equal(poses[0], poses[1])
    with pytest.raises(ValueError, match="coarse_rank"):
        ModelConfig(coarse_rank=-1.0)


def _calls(monkeypatch: pytest.MonkeyPatch) -> tuple[list[str], list[object]]:
    """Record coarse_pnp calls and the pose_init each pnp_ransac of register gets."""
    seen: list[str] = []
    inits: list[object] = []
    real_coarse, real_ransac = model_module.coarse_pnp, model_module.pnp_ransac

    def coarse(*args, **kw):  # type: ignore[no-untyped-def]
        seen.append("coarse_pnp")
        return real_coarse(*args, **kw)

    def ransac(*args, **kw):  # type: ignore[no-untyped-def]
        inits.append(kw.get("pose_init"))
        return real_ransac(*args, **kw)

    monkeypatch.setattr(model_module, "coarse_pnp", coarse)
    monkeypatch.setattr(model_module, "pnp_ransac", ransac)
    return seen, inits


@pytest.mark.parametrize("coarse_verify", [0.0, 0.3])
def test_register_seeds_the_fine_pnp_with_the_coarse_pose(
    monkeypatch: pytest.MonkeyPatch, coarse_verify: float
) -> None:
    torch.manual_seed(0)
    b = _pair()
    model = ReferenceModel(ModelConfig(**TINY, coarse_pnp=16.0, coarse_verify=coarse_verify))
    model.eval()
    seen, inits = _calls(monkeypatch)
    model.register(b.image, b.points, b.K, b.depth, generator=torch.Generator().manual_seed(0))
    # with the 3-D verification on, it decides; switched off (or absent), the coarse PnP does
    assert seen == ([] if coarse_verify else ["coarse_pnp"])
    assert inits[-1] is not None
    seen.clear()
    inits.clear()
    model.register(
        b.image, b.points, b.K, b.depth, verify=False, generator=torch.Generator().manual_seed(0)
    )
    assert seen == ["coarse_pnp"] and inits[-1] is not None


def test_coarse_pnp_is_an_inference_key_that_must_be_non_negative() -> None:
    from diffreg_ops.models.config import INFERENCE_KEYS

    assert "coarse_pnp" in INFERENCE_KEYS and "subpixel" in INFERENCE_KEYS
    run = ModelConfig(coarse_dim=16).with_inference_settings(ModelConfig(coarse_pnp=5.0))
    assert run.coarse_dim == 16 and run.coarse_pnp == 5.0  # architecture kept, settings taken
    with pytest.raises(ValueError, match="coarse_pnp"):
        ModelConfig(coarse_pnp=-1.0)
    with pytest.raises(ValueError, match="fine_subpixel"):
        ModelConfig(fine_subpixel=-1.0)


def test_register_passes_the_seed_mode_and_the_match_weights_to_the_fine_pnp(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    torch.manual_seed(0)
    b = _pair()
    model = ReferenceModel(ModelConfig(**TINY, coarse_pnp=16.0, coarse_verify=0.0)).eval()
    real_ransac = model_module.pnp_ransac
    calls: list[dict] = []

    def ransac(*args, **kw):  # type: ignore[no-untyped-def]
        calls.append(kw)
        return real_ransac(*args, **kw)

    monkeypatch.setattr(model_module, "pnp_ransac", ransac)
    outs = {}
    for seed_mode, weighted in [("refine", False), ("hypothesis", True)]:
        model.config = ModelConfig(
            **TINY, coarse_pnp=16.0, coarse_seed=seed_mode, fine_weighted=weighted
        )
        outs[seed_mode] = model.register(
            b.image, b.points, b.K, b.depth, generator=torch.Generator().manual_seed(0)
        )
    refine, hypothesis = calls[-2], calls[-1]
    # "refine": the coarse pose is refined from, unweighted; "hypothesis": drawn hypotheses
    # must beat it, and the refinement weighs each inlier by its match weight
    assert refine["draw"] is False and refine["weights"] is None
    assert hypothesis["draw"] is True and hypothesis["pose_init"] is not None
    torch.testing.assert_close(hypothesis["weights"], outs["hypothesis"].weight)
    for key in ("coarse_seed", "fine_weighted"):
        from diffreg_ops.models.config import INFERENCE_KEYS

        assert key in INFERENCE_KEYS
    with pytest.raises(ValueError, match="coarse_seed"):
        ModelConfig(coarse_seed="best")


def test_coarse_temperature_ranks_the_patch_pairs_at_inference_only() -> None:
    torch.manual_seed(0)
    b = _pair()
    cfg = {**TINY, "coarse_verify": 0.0, "coarse_pnp": 0.0}
    model = ReferenceModel(ModelConfig(**cfg)).eval()
    gen = lambda: torch.Generator().manual_seed(0)
    plain = model.register(b.image, b.points, b.K, b.depth, generator=gen())
    model.config = ModelConfig(**cfg, coarse_temperature=model.config.temperature)
    same = model.register(b.image, b.points, b.K, b.depth, generator=gen())
    assert torch.equal(plain.patch_idx, same.patch_idx) and torch.equal(plain.R, same.R)
    # a sharper dual softmax: the patch pairs are the top pairs of that softmax's scores
    model.config = ModelConfig(**cfg, coarse_temperature=0.02)
    sharp = model.register(b.image, b.points, b.K, b.depth, generator=gen())
    with torch.no_grad():
        e = model.encode(b.image, b.points, b.K, b.depth, torch.Generator().manual_seed(0))
        sim = e.coarse_2d @ e.coarse_3d.transpose(1, 2)
        assert e.patch_valid is not None
        sim = sim.masked_fill(~e.patch_valid[..., None], -10.0)
        top = dro.models.dual_softmax(sim, 0.02).flatten(1).topk(TINY["test_patches"]).indices
    nc = sim.shape[-1]
    assert torch.equal(sharp.patch_idx, top // nc) and torch.equal(sharp.node_idx, top % nc)
    assert not torch.equal(
        sharp.patch_idx * nc + sharp.node_idx, plain.patch_idx * nc + plain.node_idx
    )
    # training ignores it: the same weights give the same losses
    losses = []
    for t in (0.0, 0.02):
        model.config = ModelConfig(**cfg, coarse_temperature=t)
        out = model(b.image, b.points, b.K, b.depth, b.R, b.t, torch.Generator().manual_seed(0))
        losses.append(out.loss)
    assert torch.equal(losses[0], losses[1])
    assert ModelConfig(**cfg).ranking_temperature == ModelConfig(**cfg).temperature
    assert ModelConfig(**cfg, coarse_temperature=0.02).ranking_temperature == 0.02
    with pytest.raises(ValueError, match="coarse_temperature"):
        ModelConfig(coarse_temperature=-0.1)
