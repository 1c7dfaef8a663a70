"""Tests of IP-Basic's fill_in_multiscale (diffreg_ops.densify_depth_multiscale)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import diffreg_ops as dro
from diffreg_ops._bilateral import lut_error_bound

from .helpers import gradcheck
from .ipbasic_opencv import fill_in_multiscale_cv
from .test_densify import CROSS_5, ODD_5, _distinct_sparse, scene_map


def far_maps(B: int, H: int, W: int, density: float, seed: int) -> torch.Tensor:
    """Sparse maps over all three bins (0.5 to 60 m), sparser far away, like a lidar."""
    rng = np.random.default_rng(seed)
    d = np.zeros((B, 1, H, W), np.float32)
    m = rng.random(d.shape) < density
    d[m] = rng.uniform(0.5, 60.0, int(m.sum()))
    return torch.from_numpy(d)


def _assert_parity(ours: torch.Tensor, depth: torch.Tensor, **kw: object) -> None:
    """Selections exact; the bilateral within its lookup bound (and 1e-4 m with IPP), the
    Gaussian within 4 ulp of 100 m; identical validity."""
    blur = kw.get("blur", "bilateral")
    for b in range(depth.shape[0]):
        seen: list[np.ndarray] = []
        ref = fill_in_multiscale_cv(depth[b, 0].numpy(), before_blur=seen, **kw)  # type: ignore[arg-type]
        got = ours[b, 0].numpy()
        err = np.abs(got.astype(np.float64) - ref)
        if blur == "bilateral":
            sc = float(kw.get("sigma_color", 0.5))  # type: ignore[arg-type]
            bound = lut_error_bound(torch.from_numpy(seen[0])[None], 2, sc, 2.0)[0].numpy()
            assert (err <= bound).all(), float((err - bound).max())
            if cv2.ipp.useIPP():
                assert err.max() <= 1e-4
        elif blur == "gaussian":
            assert err.max() <= 4 * 2.0**-23 * 100
        else:
            assert err.max() == 0
        np.testing.assert_array_equal(got > 0.1, ref > 0.1)


@pytest.mark.parametrize("extrapolate", [False, True])
@pytest.mark.parametrize("blur", ["bilateral", "gaussian", "none"])
def test_matches_opencv_on_three_bins(extrapolate: bool, blur: str) -> None:
    depth = far_maps(2, 80, 120, 0.06, seed=1)
    depth[:, :, :12] = 0  # empty rows at the top: the top mask and extrapolation matter
    out = dro.densify_depth_multiscale(depth, extrapolate=extrapolate, blur=blur)
    _assert_parity(out, depth, extrapolate=extrapolate, blur=blur)
    assert 0.5 < (out > 0).double().mean() < 1.0 or extrapolate


def test_matches_opencv_on_a_projected_scene() -> None:
    depth = scene_map()
    _assert_parity(dro.densify_depth_multiscale(depth), depth)


def test_matches_opencv_at_kitti_size() -> None:
    depth = far_maps(1, 375, 1242, 0.05, seed=2)
    _assert_parity(dro.densify_depth_multiscale(depth), depth)


def test_options_match_opencv() -> None:
    depth = far_maps(1, 60, 72, 0.1, seed=3)
    kernels = (np.array(CROSS_5), np.array(ODD_5), np.ones((3, 3)))
    out = dro.densify_depth_multiscale(
        depth,
        max_depth=80.0,
        kernel_near=("cross", 5),
        kernel_med=ODD_5,
        kernel_far=("full", 3),
        bins=(10.0, 40.0),
        sigma_color=1.5,
    )
    _assert_parity(out, depth, max_depth=80.0, kernels=kernels, bins=(10.0, 40.0), sigma_color=1.5)


def test_grad_mode_does_not_change_the_value() -> None:
    for dtype in (torch.float32, torch.float64):
        depth = far_maps(2, 40, 50, 0.08, seed=4).to(dtype)
        for extrapolate in (False, True):
            plain = dro.densify_depth_multiscale(depth, extrapolate=extrapolate)
            tracked = dro.densify_depth_multiscale(
                depth.clone().requires_grad_(), extrapolate=extrapolate
            )
            assert torch.equal(plain, tracked.detach())


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"extrapolate": True},
        {"blur": "gaussian"},
        {"blur": "none", "extrapolate": True},
        {"sigma_color": 2.0, "kernel_near": ODD_5},
    ],
)
def test_gradcheck(options: dict[str, object]) -> None:
    mask, values = _distinct_sparse(2, 12, 14, 0.25, seed=6)
    # spread over the three bins (0.5 to 45 m) with distinct values
    values = values * 3.2

    def fn(v: torch.Tensor) -> torch.Tensor:
        depth = torch.zeros(mask.shape, dtype=v.dtype).masked_scatter(mask, v)
        return dro.densify_depth_multiscale(depth, **options)  # type: ignore[arg-type]

    assert gradcheck(fn, (values,))


def test_gradient_routes_to_the_selected_pixel() -> None:
    depth = far_maps(1, 30, 30, 0.08, seed=7).double().requires_grad_()
    out = dro.densify_depth_multiscale(depth, blur="none")
    for r, c in [(3, 4), (15, 15), (29, 0)]:
        if out[0, 0, r, c] <= 0.1:
            continue
        (g,) = torch.autograd.grad(out[0, 0, r, c], depth, retain_graph=True)
        nz = g.nonzero()
        assert len(nz) == 1 and g[tuple(nz[0])] == 1.0
        assert depth[tuple(nz[0])] == out[0, 0, r, c]


def test_batched_equals_per_image() -> None:
    depth = far_maps(3, 30, 40, 0.1, seed=8)
    out = dro.densify_depth_multiscale(depth, extrapolate=True)
    for b in range(3):
        one = dro.densify_depth_multiscale(depth[b : b + 1], extrapolate=True)
        assert torch.equal(out[b : b + 1], one)


def test_module_equals_function() -> None:
    depth = far_maps(1, 30, 40, 0.1, seed=9)
    m = dro.MultiscaleDepthDensifier(extrapolate=True, blur="gaussian")
    assert torch.equal(m(depth), dro.densify_depth_multiscale(depth, **m.options))
    assert "extrapolate=True" in repr(m)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"bins": (30.0, 15.0)}, "bins"),
        ({"bins": (15.0,)}, "bins"),
        ({"blur": "median"}, "blur"),
        ({"kernel_near": ("ring", 3)}, "shape"),
        ({"max_depth": 0.0}, "max_depth"),
        ({"extrapolate": "yes"}, "extrapolate"),
        ({"sigma_color": -1.0}, "sigma_color"),
    ],
)
def test_bad_options_raise(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dro.densify_depth_multiscale(torch.zeros(1, 1, 4, 4), **kwargs)  # type: ignore[arg-type]


def test_empty_maps_stay_empty() -> None:
    zeros = torch.zeros(1, 1, 10, 12)
    assert torch.equal(dro.densify_depth_multiscale(zeros, extrapolate=True), zeros)
    assert dro.densify_depth_multiscale(torch.zeros(0, 1, 5, 5)).shape == (0, 1, 5, 5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cpu_and_cuda_agree() -> None:
    depth = far_maps(2, 40, 60, 0.08, seed=10)
    cpu = dro.densify_depth_multiscale(depth, extrapolate=True)
    gpu = dro.densify_depth_multiscale(depth.cuda(), extrapolate=True).cpu()
    torch.testing.assert_close(gpu, cpu, rtol=0, atol=1e-5)
