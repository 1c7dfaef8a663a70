"""The reference model under torch.compile: the training step and ``register`` equal eager;
and its host synchronisations.

The model's graph holds every layer of the library (encoders, circle losses, DCT, PnP-RANSAC,
BPnP, render, CSD with the stand-in prior), so this is where layers meet inside one
compiled region. ``aot_eager`` (dynamo's tracing and the autograd graph, without inductor's
kernels) runs in CI in float32; inductor compiles the whole step for several minutes on a
CPU and runs, in float64, with ``DIFFREG_OPS_COMPILE_TESTS=1``. Inductor's one
mis-compilation found here, the farthest-point sampling's in-place index writes, is checked
always (it compiles in seconds).
"""

from __future__ import annotations

import dataclasses
import os
from functools import lru_cache
from importlib import resources
from typing import Any
from unittest import mock

import pytest
import torch

from diffreg_ops.data import SyntheticPairs
from diffreg_ops.metrics import relative_rotation_error
from diffreg_ops.models import ReferenceModel, encoders, farthest_point_sampling, load_config
from diffreg_ops.models._geometry import gather
from diffreg_ops.models.train import PreparedPairs, load_pretrained

from .helpers import count_syncs

VERIFIED = str(resources.files("diffreg_ops.models").joinpath("configs/reference_verified.toml"))

heavy_compile = pytest.mark.skipif(
    os.environ.get("DIFFREG_OPS_COMPILE_TESTS") != "1",
    reason="compiles for minutes; DIFFREG_OPS_COMPILE_TESTS=1 runs it",
)


def test_farthest_point_sampling_compiled_with_its_gather() -> None:
    """Inductor once returned other samples' picks here (the picks were written into a
    preallocated index tensor, then gathered): the nodes were 0.95 off, relative."""
    pts = torch.rand(2, 256, 3, generator=torch.Generator().manual_seed(0))

    def nodes(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        idx = farthest_point_sampling(p, 16)
        return idx, gather(p, idx)

    torch._dynamo.reset()
    want, got = nodes(pts), torch.compile(nodes)(pts)
    assert torch.equal(want[0], got[0]) and torch.equal(want[1], got[1])


@lru_cache(maxsize=1)
def _pairs() -> PreparedPairs:
    """Two pairs, at a quarter of the shipped model's image size and half its cloud density
    (for speed: the same code paths; its pose still converges on them)."""
    return PreparedPairs(SyntheticPairs(1, 2, seed=7), 2048)


def _model(
    dtype: torch.dtype = torch.float32, verified: bool = False
) -> tuple[ReferenceModel, list[torch.Tensor]]:
    """The shipped model on two held-out-like pairs: trained, so that the training step's
    BPnP pose converges and the render / CSD terms enter the loss; with ``verified``, the
    inference settings of ``reference_verified.toml`` (the depth verification)."""
    torch.manual_seed(0)
    model = load_pretrained().to(dtype)
    if verified:
        model.config = model.config.with_inference_settings(load_config(VERIFIED)[0])
    model.config = dataclasses.replace(model.config, test_patches=32, ransac_hypotheses=256)
    b = _pairs().batch([0, 1])
    args = [b.image, b.points, b.K, b.depth, b.R, b.t]
    return model, [a.to(dtype) for a in args]


def _step(model: ReferenceModel, fn: Any, args: list[torch.Tensor]) -> tuple[Any, torch.Tensor]:
    out = fn(*args, generator=torch.Generator().manual_seed(0))
    model.zero_grad()
    out.loss.backward()
    grads = [p.grad.flatten() for p in model.parameters() if p.grad is not None]
    return out, torch.cat(grads)


def _check_training_step(backend: str, dtype: torch.dtype, rtol: float) -> None:
    model, args = _model(dtype)
    model.train()
    want, gw = _step(model, model, args)
    assert float(want.pose_converged) > 0 and float(want.csd) > 0  # every term is live
    torch._dynamo.reset()
    got, gg = _step(model, torch.compile(model, backend=backend), args)
    for name in ("loss", "coarse", "fine", "offset", "csd"):
        a, c = getattr(want, name), getattr(got, name)
        assert abs(float(a) - float(c)) <= rtol * abs(float(a)), (name, float(a), float(c))
    assert float((gw - gg).norm() / gw.norm()) < rtol


def _check_register(backend: str, dtype: torch.dtype, rtol: float, verified: bool) -> None:
    model, args = _model(dtype, verified)
    assert (model.config.coarse_verify > 0) == verified
    model.eval()
    gen = lambda: torch.Generator().manual_seed(0)
    want = model.register(*args[:4], generator=gen())
    torch._dynamo.reset()
    compiled = torch.compile(model.register, backend=backend)
    got = compiled(*args[:4], generator=gen())
    assert torch.equal(want.pixels, got.pixels)
    torch.testing.assert_close(got.points_3d, want.points_3d, rtol=rtol, atol=rtol)
    # where RANSAC keeps the same inliers, the poses agree to round-off; a match at the edge
    # of one of its inlier tests can flip under the compiled code's other round-off (seen
    # on one of ~90 inliers with the shipped weights), which moves that pose by a fraction
    # of a degree: at most one flip per pair, and a pose close to eager's
    flips = (want.inliers != got.inliers).sum(1)
    same = flips == 0
    assert int(flips.max()) <= 1
    torch.testing.assert_close(got.R[same], want.R[same], rtol=rtol, atol=rtol)
    torch.testing.assert_close(got.t[same], want.t[same], rtol=rtol, atol=rtol)
    assert float(relative_rotation_error(got.R, want.R).max()) < 0.5  # degrees
    assert float((got.t - want.t).norm(dim=-1).max()) < 0.02  # metres


def _model_syncs(B: int) -> dict[str, Any]:
    """Host reads of the shipped model's calls on ``B`` pairs: {call: Counter}, on the path
    that CUDA tensors take: ``knn``'s k-d tree, which reads eager CPU input into numpy, is
    turned off (on CPU a host read costs no device sync)."""
    with mock.patch.object(encoders, "_knn_tree", lambda *args: None):
        return _model_syncs_cuda_path(B)


def _model_syncs_cuda_path(B: int) -> dict[str, Any]:
    gen = lambda: torch.Generator().manual_seed(0)
    out: dict[str, Any] = {}
    for name, verified in (("register, verified", True), ("register", False)):
        model, args = _model(verified=verified)
        args = [a[:B] for a in args]
        model.eval()
        model.register(*args[:4], generator=gen())  # warm-up
        with count_syncs() as out[name]:
            model.register(*args[:4], generator=gen())
    model.train()
    model(*args, generator=gen())  # warm-up
    with count_syncs() as out["training forward"]:
        loss = model(*args, generator=gen()).loss
    with count_syncs() as out["training backward"]:
        loss.backward()
    return out


def test_host_synchronisations_of_the_model() -> None:
    """docs/compile.rst's counts: the verified ``register`` reads the host once (the lifted
    pixels' counts); elsewhere only the solvers' per-iteration stop test
    (``aten.is_nonzero``, one per LM iteration of the slowest sample) depends on the batch;
    the backward reads nothing."""
    one, two = _model_syncs(1), _model_syncs(2)
    for counts in (one, two):
        assert counts["register, verified"] == {"Tensor.tolist": 1}
        assert sum(counts["training backward"].values()) == 0
    # (the learnt path: the coarse PnP's RANSAC, then the fine level's seeded refinement)
    for name, fixed in (("register", 15), ("training forward", 12)):
        for counts in (one, two):
            c = counts[name]
            assert sum(c.values()) - c["aten.is_nonzero"] == fixed, (name, c)


def test_training_step_compiled_aot_eager() -> None:
    _check_training_step("aot_eager", torch.float32, 1e-4)


@pytest.mark.parametrize("verified", [True, False], ids=["verified", "learnt path"])
def test_register_compiled_aot_eager(verified: bool) -> None:
    _check_register("aot_eager", torch.float32, 1e-4, verified)


# Inductor in float64. In float32 its kernels round differently from eager's, and the
# model's discrete choices then flip at near-ties: 3 of 600 kNN groups of the lifted pixels
# changed, and with them the coarse features (1.4 % of their largest entry), the patch
# pairs and the pose. Such a flip is a different valid choice, not an error; in float64
# none happens on these pairs.
@heavy_compile
def test_training_step_compiled_inductor() -> None:
    """Losses and parameter gradient. With the image encoder inside the step's graph,
    inductor's gradient was 10-17 % off eager's; the encoder now runs eagerly in a compiled
    caller (``models.model._image_features``; docs/compile.rst, "The reference model")."""
    _check_training_step("inductor", torch.float64, 1e-6)


def test_the_image_encoder_stays_out_of_a_compiled_graph() -> None:
    """The work-around itself, checked in CI: the encoder is reached through
    ``torch.compiler.disable``, so dynamo never traces it into the step's graph."""
    from diffreg_ops.models import model as model_module

    assert getattr(model_module._image_features, "_torchdynamo_disable", False)
    model, args = _model()
    seen: list[bool] = []
    model.image_encoder.register_forward_pre_hook(
        lambda *_: seen.append(torch.compiler.is_compiling())
    )
    torch._dynamo.reset()
    torch.compile(model.encode, backend="eager")(*args[:4])
    assert seen == [False]


@heavy_compile
@pytest.mark.parametrize("verified", [True, False], ids=["verified", "learnt path"])
def test_register_compiled_inductor(verified: bool) -> None:
    _check_register("inductor", torch.float64, 1e-6, verified)
