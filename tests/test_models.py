"""The reference model: encoders, matching ground truth, the CSD gradient path, checkpoints."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import pytest
import torch

import diffreg_ops as dro
from diffreg_ops import ShapeError
from diffreg_ops.data import SyntheticPairs
from diffreg_ops.models import (
    CoarseAttention,
    ModelConfig,
    ReferenceModel,
    StandInDepthPrior,
    farthest_point_sampling,
    knn,
    patch_overlaps,
    pose_prior_logits,
    set_features,
)
from diffreg_ops.models.evaluation import evaluate
from diffreg_ops.models.train import (
    PreparedPairs,
    load_checkpoint,
    load_pretrained,
    save_checkpoint,
)

TINY = {
    "coarse_dim": 16,
    "fine_dim": 8,
    "image_width": 8,
    "num_nodes": 16,
    "group_size": 8,
    "knn": 8,
    "train_patches": 8,
    "test_patches": 8,
    "per_patch": 2,
    "dct_hidden": 16,
    "train_hypotheses": 32,
    "ransac_hypotheses": 32,
}


@lru_cache(maxsize=1)
def _data() -> PreparedPairs:
    return PreparedPairs(SyntheticPairs(1, 2, seed=3, height=48, width=64), 256)


def _batch():  # type: ignore[no-untyped-def]
    return _data().batch([0, 1])


def test_knn_matches_brute_force() -> None:
    g = torch.Generator().manual_seed(0)
    q, r = torch.rand(2, 7, 3, generator=g), torch.rand(2, 20, 3, generator=g)
    idx = knn(q, r, 5)
    d = torch.cdist(q, r)
    ref = d.argsort(dim=-1)[..., :5]
    assert torch.equal(idx, ref)


def test_knn_tree_and_distance_matrix_pick_the_same_neighbours() -> None:
    # CPU input takes the k-d tree, CUDA and torch.func's transforms the distance matrix:
    # the nearest neighbours, nearest first, at a model's size, in both dtypes
    g = torch.Generator().manual_seed(4)
    for dtype in (torch.float32, torch.float64):
        q = (torch.rand(2, 3000, 3, generator=g) * 4).to(dtype)
        r = (torch.rand(2, 2000, 3, generator=g) * 4).to(dtype)
        idx = knn(q, r, 16)
        assert idx.shape == (2, 3000, 16) and idx.dtype == torch.int64
        picked = torch.gather(r.double(), 1, idx.flatten(1)[..., None].expand(-1, -1, 3))
        d = torch.linalg.vector_norm(q.double()[:, :, None] - picked.view(2, 3000, 16, 3), dim=-1)
        brute = torch.cdist(q.double(), r.double()).sort(dim=-1).values[..., :16]
        torch.testing.assert_close(d, brute, rtol=0, atol=1e-12)
        matrix = torch.cdist(q, r).topk(16, dim=-1, largest=False).indices
        assert (idx != matrix).double().mean() < 1e-3  # only near-ties may swap
    # k = 1, an empty batch, and a non-finite point (the distance matrix's path)
    assert knn(q[:, :5], r, 1).shape == (2, 5, 1)
    assert knn(q[:0], r[:0], 3).shape == (0, 3000, 3)
    bad = r.clone()
    bad[0, 0, 0] = float("nan")
    assert torch.equal(knn(q[:, :5], bad, 2)[1], knn(q[1:, :5], r[1:], 2)[0])
    # a compiled caller runs the tree eagerly: the same indices
    torch._dynamo.reset()
    compiled = torch.compile(lambda a, b: knn(a, b, 4) + 0, backend="eager")
    assert torch.equal(compiled(q, r), knn(q, r, 4))


def test_farthest_point_sampling_is_deterministic_and_distinct() -> None:
    pts = torch.rand(3, 100, 3, generator=torch.Generator().manual_seed(1))
    a, b = farthest_point_sampling(pts, 16), farthest_point_sampling(pts, 16)
    assert torch.equal(a, b)
    assert all(len(set(row.tolist())) == 16 for row in a)
    # the second pick is the point farthest from the first
    far = (pts - pts[:, :1]).norm(dim=-1).argmax(dim=1)
    assert torch.equal(a[:, 1], far)


def test_patch_overlaps_under_identity_pose() -> None:
    # a fronto-parallel wall at z = 2 seen by its own camera: every point is visible and
    # the overlaps of each point patch sum to one over the image patches.
    K = torch.tensor([[[20.0, 0, 15.5], [0, 20, 15.5], [0, 0, 1]]])
    v, u = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    pix = torch.stack((u, v), -1).reshape(1, -1, 2)
    z = torch.full((1, pix.shape[1]), 2.0)
    pts = torch.cat((((pix - 15.5) / 20.0) * z[..., None], z[..., None]), dim=-1)
    groups = torch.arange(pix.shape[1]).reshape(1, 16, 64)
    depth = torch.full((1, 1, 32, 32), 2.0)
    o = patch_overlaps(pts, groups, depth, K, torch.eye(3)[None], torch.zeros(1, 3))
    assert (o.point_pixel >= 0).all()
    assert torch.allclose(o.overlap_3d.sum(dim=1), torch.ones(1, 16))
    assert o.overlap_2d.max() <= 1.0 and o.overlap_2d.min() >= 0.0
    # every pixel of the wall back-projects onto the cloud: each image patch is shared out
    assert torch.allclose(o.overlap_2d.sum(dim=2), torch.ones(1, 16))
    # moved away by 1 m, nothing agrees with the depth map any more
    far = patch_overlaps(pts, groups, depth, K, torch.eye(3)[None], torch.tensor([[0, 0, 1.0]]))
    assert (far.point_pixel == -1).all() and far.overlap_3d.sum() == 0


def test_set_features_centre_each_set_and_normalise() -> None:
    torch.manual_seed(0)
    feats = torch.randn(2, 20, 6, dtype=torch.float64)
    sets = torch.randint(0, 20, (2, 3, 5))
    out = set_features(feats, sets)
    assert out.shape == (2, 3, 5, 6)
    torch.testing.assert_close(out.norm(dim=-1), torch.ones(2, 3, 5, dtype=torch.float64))
    # what every member of the set shares is removed: a common shift changes nothing
    shifted = set_features(feats + torch.randn(6, dtype=torch.float64) * 10, sets)
    torch.testing.assert_close(shifted, out)
    plain = set_features(feats, sets, centre=False)
    ref = torch.nn.functional.normalize(feats[torch.arange(2)[:, None, None], sets], dim=-1)
    torch.testing.assert_close(plain, ref)


def test_coarse_attention_is_permutation_equivariant_and_differentiable() -> None:
    torch.manual_seed(0)
    att = CoarseAttention(8, layers=1, heads=2).double()
    f2, r2 = torch.randn(2, 6, 8, dtype=torch.float64), torch.rand(2, 6, 2, dtype=torch.float64)
    f3 = torch.randn(2, 5, 8, dtype=torch.float64, requires_grad=True)
    g3 = torch.rand(2, 5, 3, dtype=torch.float64)
    o2, o3 = att(f2, r2, f3, g3)
    assert o2.shape == f2.shape and o3.shape == f3.shape
    perm2, perm3 = torch.randperm(6), torch.randperm(5)
    p2, p3 = att(f2[:, perm2], r2[:, perm2], f3[:, perm3], g3[:, perm3])
    torch.testing.assert_close(p2, o2[:, perm2])
    torch.testing.assert_close(p3, o3[:, perm3])
    (o2.sum() + o3.square().sum()).backward()
    assert f3.grad is not None and torch.isfinite(f3.grad).all() and f3.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="heads"):
        CoarseAttention(10, heads=4)


def test_standin_prior_pulls_depth_towards_the_ground_truth() -> None:
    prior = StandInDepthPrior()
    gt = torch.full((1, 1, 16, 16), 2.0)
    gt[..., 8:] = 3.0
    latents = prior.encode_depth(gt)
    t = torch.tensor([100])
    z_t = prior.alphas_cumprod[t].sqrt() * latents
    control = torch.zeros(1, 3, 16, 16)
    # its noise prediction from the right control is exact (zero residual for zero noise)
    from diffreg_ops import depth_control_image

    eps = prior(z_t, t, depth_control_image(gt))
    assert torch.allclose(eps, torch.zeros_like(eps), atol=1e-5)
    assert prior(z_t, t, control).abs().sum() > 0


@pytest.fixture(scope="module")
def csd_grads() -> tuple[ReferenceModel, torch.Tensor]:
    torch.manual_seed(0)
    # 32 correspondences per sample, so that RANSAC and BPnP converge on the untrained net
    options = {**TINY, "per_patch": 4, "train_hypotheses": 64}
    cfg = ModelConfig(**options, alpha=0.0, beta=0.0, gamma=1.0)
    model = ReferenceModel(cfg)
    b = _batch()
    out = model(
        b.image, b.points, b.K, b.depth, b.R, b.t, generator=torch.Generator().manual_seed(0)
    )
    out.loss.backward()
    return model, out.pose_converged


def test_training_step_handles_unconverged_poses_without_a_warning() -> None:
    """The CSD term's bpnp runs 10 iterations and keeps RANSAC's pose where they do not
    suffice, so bpnp's warning about zero gradients is not the user's concern there."""
    import warnings

    torch.manual_seed(0)
    options = {**TINY, "per_patch": 4, "train_hypotheses": 64}
    model = ReferenceModel(ModelConfig(**options, gamma=1.0, csd_prior="standin"))
    b = _batch()
    real = dro.bpnp
    calls: list[int] = []

    def few_iterations(*args, **kw):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(*args, **dict(kw, max_iters=1))  # surely unconverged

    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr("diffreg_ops.models.model.bpnp", few_iterations)
            out = model(b.image, b.points, b.K, b.depth, b.R, b.t,
                        generator=torch.Generator().manual_seed(0))  # fmt: skip
    assert calls and torch.isfinite(out.loss)


def test_csd_alone_reaches_every_encoder_parameter(
    csd_grads: tuple[ReferenceModel, torch.Tensor],
) -> None:
    model, converged = csd_grads
    assert float(converged) > 0
    for enc in (model.image_encoder, model.point_encoder):
        for name, p in enc.named_parameters():
            assert p.grad is not None, name
            assert torch.isfinite(p.grad).all(), name
            assert p.grad.abs().sum() > 0, name


def test_csd_uses_the_learned_prior_on_the_image_latents(
    csd_grads: tuple[ReferenceModel, torch.Tensor],
) -> None:
    model, _ = csd_grads
    assert model.config.csd_prior == "learned"
    (csd,) = model._csd
    assert isinstance(csd.noise_predictor, dro.DiffusersControlNetPrior)
    image = _batch().image
    latents = model._latent_fn(image, None)  # the image's own, the depth is not used
    torch.testing.assert_close(latents, 2 * torch.nn.functional.avg_pool2d(image, 4) - 1)


@pytest.mark.parametrize("jacobian", ["skip", "full"])
def test_csd_jacobian_is_the_model_key(jacobian: str) -> None:
    """``csd_jacobian`` reaches the CSD op, and "full" changes the gradient (the residual
    goes through the prior's Jacobian; the logged value, 0.5 ||grad||^2, changes with it)."""
    options = {**TINY, "per_patch": 4, "train_hypotheses": 64}
    grads, losses = [], []
    for jac in ("skip", jacobian):
        torch.manual_seed(0)
        cfg = ModelConfig(**options, alpha=0.0, beta=0.0, gamma=1.0, csd_prior="standin",
                          csd_jacobian=jac)  # fmt: skip
        model = ReferenceModel(cfg)
        b = _batch()
        out = model(
            b.image, b.points, b.K, b.depth, b.R, b.t, generator=torch.Generator().manual_seed(0)
        )
        out.loss.backward()
        assert model._csd[0].jacobian == jac and float(out.pose_converged) > 0
        losses.append(float(out.csd))
        used = [p.grad.flatten() for p in model.parameters() if p.grad is not None]
        grads.append(torch.cat(used))
    assert all(v > 0 and v < float("inf") for v in losses)
    assert (losses[0] == losses[1]) == (jacobian == "skip")
    same = torch.allclose(grads[0], grads[1])
    assert same == (jacobian == "skip")
    with pytest.raises(ValueError, match="csd_jacobian"):
        ModelConfig(csd_jacobian="partial")


def test_standin_prior_is_a_choice_and_inference_builds_no_prior() -> None:
    torch.manual_seed(0)
    options = {**TINY, "per_patch": 4, "train_hypotheses": 64}
    model = ReferenceModel(ModelConfig(**options, gamma=1.0, csd_prior="standin"))
    b = _batch()
    model.eval().register(b.image, b.points, b.K)
    assert model._csd == []  # registration never touches the prior
    model.train()(b.image, b.points, b.K, b.depth, b.R, b.t)
    assert isinstance(model._csd[0].noise_predictor, StandInDepthPrior)
    with pytest.raises(ValueError, match="csd_prior"):
        ModelConfig(csd_prior="sd15")


def test_loss_decreases_over_a_short_run() -> None:
    torch.manual_seed(0)
    model = ReferenceModel(ModelConfig(**TINY, gamma=0.0))  # the CSD path is tested above
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    b = _batch()
    losses = []
    for step in range(8):
        out = model(
            b.image, b.points, b.K, b.depth, b.R, b.t, generator=torch.Generator().manual_seed(step)
        )
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
        for term in out:
            assert torch.isfinite(term).all()
    assert sum(losses[-3:]) < sum(losses[:3])


def test_register_shapes_and_dct_switch() -> None:
    model = ReferenceModel(ModelConfig(**TINY)).eval()
    torch.nn.init.normal_(model.dct.out.weight, std=0.1)  # DCT starts at zero offsets
    b = _batch()
    g = torch.Generator().manual_seed(0)
    reg = model.register(b.image, b.points, b.K, generator=g)
    m = TINY["test_patches"] * TINY["per_patch"]
    assert reg.R.shape == (2, 3, 3) and reg.t.shape == (2, 3)
    assert reg.points_3d.shape == (2, m, 3) and reg.inliers.shape == (2, m)
    raw = model.register(b.image, b.points, b.K, use_dct=False, generator=g)
    idx = reg.pixels  # same matches, only the DCT offsets differ
    assert torch.equal(idx, raw.pixels) and not torch.equal(reg.points_3d, raw.points_3d)


def test_oracle_coarse_uses_the_ground_truth_patch_pairs() -> None:
    torch.manual_seed(0)
    model = ReferenceModel(ModelConfig(**TINY)).eval()
    b = _batch()
    pairs = (torch.tensor([[0, 3, 4, 9], [5, 1, 2, 6]]), torch.tensor([[2, 2, 1, 0], [7, 0, 3, 3]]))
    reg = model.register(b.image, b.points, b.K, patch_pairs=pairs)
    assert torch.equal(reg.patch_idx, pairs[0]) and torch.equal(reg.node_idx, pairs[1])
    assert reg.points_3d.shape == (2, 4 * TINY["per_patch"], 3)
    # the untrained model's own pairs are near chance; the ground-truth ones overlap
    predicted = evaluate(model, _data(), batch_size=2, progress=False).summary()
    oracle = evaluate(model, _data(), batch_size=2, progress=False, oracle_coarse=True).summary()
    assert oracle.patch_inlier_ratio > 0.5
    assert oracle.patch_inlier_ratio > predicted.patch_inlier_ratio


def test_pose_prior_logits_is_the_gaussian_ray_distance_under_the_pose() -> None:
    g = torch.Generator().manual_seed(0)
    nodes = torch.randn(2, 5, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 2.0])
    R, t = torch.eye(3).expand(2, 3, 3), torch.tensor([[0.1, 0.0, 0.2], [0.0, -0.1, 0.0]])
    x = nodes + t[:, None]
    rays = x[..., :2] / x[..., 2:]  # patches placed exactly on the nodes' rays
    logits = pose_prior_logits(rays, nodes, R, t, 0.05)
    assert logits.shape == (2, 5, 5)
    assert torch.allclose(logits.diagonal(dim1=1, dim2=2), torch.zeros(2, 5), atol=1e-12)
    d2 = (rays[:, :, None] - rays[:, None]).square().sum(-1)
    assert torch.allclose(logits, -d2 / (2 * 0.05**2), atol=1e-4)
    behind = pose_prior_logits(rays, nodes, R, t - torch.tensor([0.0, 0.0, 5.0]), 0.05)
    assert (behind < -1e3).all()  # nodes behind the camera are ruled out
    with pytest.raises(ValueError, match="sigma"):
        pose_prior_logits(rays, nodes, R, t, 0.0)
    with pytest.raises(ShapeError, match="nodes"):
        pose_prior_logits(rays, nodes[:1], R, t, 0.05)


def test_pose_prior_guides_the_coarse_matching() -> None:
    torch.manual_seed(0)
    model = ReferenceModel(ModelConfig(**TINY)).eval()
    b = _batch()
    g = torch.Generator().manual_seed(0)
    plain = model.register(b.image, b.points, b.K, generator=g)
    off = model.register(b.image, b.points, b.K, generator=g.manual_seed(0), prior_sigma=0.0)
    assert torch.equal(plain.patch_idx, off.patch_idx) and torch.equal(plain.R, off.R)
    groups = model.point_encoder(b.points).groups
    o = patch_overlaps(b.points, groups, b.depth, b.K, b.R, b.t)
    o = torch.minimum(o.overlap_2d, o.overlap_3d)
    rows = torch.arange(2)[:, None]
    # under the true pose, a sharp prior picks pairs that overlap (an untrained model's
    # features alone are near chance)
    guided = model.register(b.image, b.points, b.K, pose_prior=(b.R, b.t), prior_sigma=0.01)
    assert o[rows, guided.patch_idx, guided.node_idx].mean() > 0.2
    assert (
        o[rows, guided.patch_idx, guided.node_idx].mean()
        > 10 * o[rows, plain.patch_idx, plain.node_idx].mean()
    )
    with pytest.raises(ValueError, match="pose_prior"):
        model.register(b.image, b.points, b.K, pose_prior=(b.R, b.t))
    with pytest.raises(ValueError, match="prior_sigma"):
        model.register(b.image, b.points, b.K, prior_sigma=-1.0)
    with pytest.raises(ValueError, match="coarse_prior_sigma"):
        ModelConfig(coarse_prior_sigma=-0.1)


def test_checkpoint_roundtrip_is_weights_only(tmp_path: Path) -> None:
    model = ReferenceModel(ModelConfig(**TINY)).eval()
    path = save_checkpoint(tmp_path / "m.pt", model, step=3)
    state = torch.load(path, weights_only=True)  # plain values and tensors only
    assert state["step"] == 3
    loaded, _ = load_checkpoint(path)
    assert loaded.config == model.config
    for (k, v), (k2, v2) in zip(
        model.state_dict().items(), loaded.state_dict().items(), strict=True
    ):
        assert k == k2 and torch.equal(v, v2)


def test_shipped_checkpoint_loads() -> None:
    model = load_pretrained()
    assert isinstance(model, ReferenceModel) and not model.training
    n = sum(p.numel() for p in model.parameters())
    assert 10_000 < n < 2_000_000


def test_bad_config_values_raise() -> None:
    with pytest.raises(ValueError, match="exact"):
        ModelConfig(hessian="newton")
    with pytest.raises(ValueError, match="valid"):
        ModelConfig.from_dict({"nope": 1})


def test_no_dct_model_trains_without_offsets() -> None:
    torch.manual_seed(0)
    model = ReferenceModel(ModelConfig(use_dct=False, gamma=0.01, **TINY))
    b = _batch()
    out = model(
        b.image, b.points, b.K, b.depth, b.R, b.t, generator=torch.Generator().manual_seed(0)
    )
    assert float(out.offset) == 0.0 and torch.isfinite(out.loss)
    out.loss.backward()
    assert all(p.grad is None for p in model.dct.parameters())  # the MLP takes no part
    assert model.image_encoder.stem[0].weight.grad is not None


@pytest.mark.parametrize("image_input", ["rgb", "rgbd"])
def test_encode_returns_the_documented_shapes(image_input: str) -> None:
    torch.manual_seed(0)
    model = ReferenceModel(ModelConfig(image_input=image_input, **TINY)).eval()
    b = _batch()
    with torch.no_grad():
        e = model.encode(b.image, b.points, b.K, b.depth)
    p, nc, c = 48 * 64 // 64, TINY["num_nodes"], TINY["coarse_dim"]
    assert e.coarse_2d.shape == (2, p, c) and e.coarse_3d.shape == (2, nc, c)
    torch.testing.assert_close(e.coarse_2d.norm(dim=-1), torch.ones(2, p))
    assert e.fine_shape == (24, 32) and e.fine_2d.shape == (2, 24 * 32, TINY["fine_dim"])
    assert e.fine_3d.shape == (2, b.points.shape[1], TINY["fine_dim"])
    assert e.groups.shape == (2, nc, TINY["group_size"]) and e.nodes.shape == (2, nc, 3)
    assert e.patch_rays.shape == (2, p, 2) and e.grid.shape == (24 * 32, 2)
    if image_input == "rgb":
        assert e.patch_valid is None and e.centres is None
    else:
        assert e.patch_valid is not None and e.patch_valid.shape == (2, p)
        assert e.centres is not None and e.centres.shape == (2, p, 3)
    reg = model.register(b.image, b.points, b.K, b.depth)
    assert torch.equal(reg.groups, e.groups)  # the nodes the patch pairs index


def test_neighbour_dct_head_trains_moves_points_among_neighbours_and_round_trips(
    tmp_path: Path,
) -> None:
    torch.manual_seed(0)
    model = ReferenceModel(ModelConfig(dct_head="neighbours", dct_neighbours=5, **TINY))
    assert isinstance(model.dct, dro.NeighbourCorrespondenceTuning)
    b = _batch()
    out = model(
        b.image, b.points, b.K, b.depth, b.R, b.t, generator=torch.Generator().manual_seed(0)
    )
    assert torch.isfinite(out.loss) and float(out.offset.detach()) > 0
    out.loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.dct.parameters())
    model.eval()
    g = torch.Generator().manual_seed(0)
    reg = model.register(b.image, b.points, b.K, generator=g)
    raw = model.register(b.image, b.points, b.K, use_dct=False, generator=g)
    assert torch.equal(reg.pixels, raw.pixels)  # the same matches; only the points move
    moved = reg.points_3d - raw.points_3d
    assert moved.abs().sum() > 0
    # each moved point lies within its 5 nearest cloud points' reach
    for i in range(2):
        d = torch.cdist(raw.points_3d[i], b.points[i])
        reach = d.topk(5, largest=False).values[:, -1]
        assert (moved[i].norm(dim=-1) <= reach + 1e-5).all()
    path = save_checkpoint(tmp_path / "m.pt", model)
    back, _ = load_checkpoint(path)
    assert back.config.dct_head == "neighbours" and back.config.dct_neighbours == 5
    again = back.eval().register(b.image, b.points, b.K, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again.points_3d, reg.points_3d)
    with pytest.raises(ValueError, match="dct_head"):
        ModelConfig(dct_head="equivariant")
