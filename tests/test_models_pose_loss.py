"""The pose loss (``delta``): the cloud's RMSE under the training BPnP pose."""

from __future__ import annotations

import math

import pytest
import torch

from diffreg_ops import axis_angle_to_matrix
from diffreg_ops.models import ModelConfig, ReferenceModel
from diffreg_ops.models import model as model_module

from .test_models import TINY, _batch

F64 = torch.float64


def test_pose_loss_is_the_rmse_of_the_counted_samples() -> None:
    g = torch.Generator().manual_seed(0)
    points = torch.randn(3, 50, 3, generator=g, dtype=F64)
    R_gt = axis_angle_to_matrix(torch.randn(3, 3, generator=g, dtype=F64))
    t_gt = torch.randn(3, 3, generator=g, dtype=F64)
    shift = torch.tensor([[0.03, 0.0, 0.04], [0.0, 0.1, 0.0], [2.0, 0.0, 0.0]], dtype=F64)
    t = (t_gt + shift).requires_grad_()
    ok = torch.tensor([True, False, True])
    loss = model_module._pose_loss(points, R_gt, t, R_gt, t_gt, ok)
    # a translation error d moves every point by d: RMSE |d|; sample 1 is not converged and
    # sample 2 (2 m off, a RANSAC failure) lies beyond the cutoff, so only sample 0 counts
    assert math.isclose(float(loss.detach()), 0.05, rel_tol=1e-9)
    loss.backward()
    assert t.grad is not None
    torch.testing.assert_close(t.grad[0], shift[0] / 0.05)
    assert bool((t.grad[1:] == 0).all())
    none = model_module._pose_loss(points, R_gt, t, R_gt, t_gt, torch.zeros(3, dtype=torch.bool))
    assert float(none.detach()) == 0.0


def test_delta_trains_the_matches_through_bpnp(monkeypatch: pytest.MonkeyPatch) -> None:
    # (the untrained tiny model's poses are metres off: count every converged sample)
    monkeypatch.setattr(model_module, "_POSE_LOSS_CUTOFF", float("inf"))
    torch.manual_seed(0)
    options = {**TINY, "per_patch": 4, "train_hypotheses": 64}
    model = ReferenceModel(ModelConfig(**options, gamma=0.0, delta=2.0))
    b = _batch()
    out = model(
        b.image, b.points, b.K, b.depth, b.R, b.t, generator=torch.Generator().manual_seed(0)
    )
    assert float(out.pose_converged) > 0 and float(out.pose.detach()) > 0
    torch.testing.assert_close(out.loss, out.coarse + out.fine + out.offset + 2.0 * out.pose)
    out.pose.backward()
    # through BPnP's weights and points: the fine features and the DCT head get gradients
    grads = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    assert any(n.startswith("dct") and bool((g != 0).any()) for n, g in grads.items())
    assert any(n.startswith("image_encoder") and bool((g != 0).any()) for n, g in grads.items())


def test_no_delta_no_training_pose(monkeypatch: pytest.MonkeyPatch) -> None:
    called: list[int] = []
    monkeypatch.setattr(
        ReferenceModel,
        "_training_pose",
        lambda *a, **k: called.append(1),  # type: ignore[misc]
    )
    torch.manual_seed(0)
    model = ReferenceModel(ModelConfig(**TINY, gamma=0.0, delta=0.0))
    b = _batch()
    out = model(b.image, b.points, b.K, b.depth, b.R, b.t)
    assert float(out.pose) == 0.0 and not called
    with pytest.raises(ValueError, match="delta"):
        ModelConfig(delta=-1.0)
