"""The pose from the coarse matches alone (``coarse_pnp``): 2-D / 3-D matches, PnP-RANSAC."""

from __future__ import annotations

import pytest
import torch

import diffreg_ops as dro
from diffreg_ops.data import SyntheticPairs
from diffreg_ops.models import ModelConfig, ReferenceModel, coarse_pnp, patch_centre_pixels
from diffreg_ops.models import model as model_module
from diffreg_ops.models.train import PreparedPairs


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


TINY = dict(
    image_input="rgbd",
    coarse_dim=16,
    fine_dim=8,
    image_width=8,
    num_nodes=16,
    group_size=8,
    knn=8,
    test_patches=8,
    per_patch=2,
    dct_hidden=16,
    ransac_hypotheses=32,
    verify_candidates=16,
)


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
    b = PreparedPairs(SyntheticPairs(1, 1, seed=3, height=48, width=64), 256).batch([0])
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
    with pytest.raises(ValueError, match="coarse_pnp"):
        ModelConfig(coarse_pnp=-1.0)
    with pytest.raises(ValueError, match="fine_subpixel"):
        ModelConfig(fine_subpixel=-1.0)
