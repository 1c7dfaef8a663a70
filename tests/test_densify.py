"""Tests of IP-Basic densification (diffreg_ops.densify)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

import diffreg_ops as dro
from diffreg_ops import _bilateral as bl
from diffreg_ops import _morphology as mo
from diffreg_ops._bilateral import bilateral, lut_error_bound

from .helpers import gradcheck
from .ipbasic_opencv import diamond, fill_in_fast_cv

THRESHOLD = np.float32(0.1)


# ---------------------------------------------------------------- references


def _window(x: torch.Tensor, mask: np.ndarray) -> torch.Tensor:
    """(B, H, W) -> (B, H, W, k): the zero-padded neighbours selected by ``mask``."""
    r = mask.shape[0] // 2
    H, W = x.shape[-2:]
    p = F.pad(x, (r, r, r, r), value=0.0)
    return torch.stack(
        [p[:, i : i + H, j : j + W] for i, j in zip(*np.nonzero(mask), strict=True)], -1
    )


def diff2i2p_reference(
    depth: torch.Tensor, max_depth: float, sigma: float, kernel: np.ndarray | None = None
) -> torch.Tensor:
    """The released Diff2I2P torch variant, written from its description: zero padding for
    morphology and median, erode 3x3 then dilate 5x5, reflect-padded 5x5 Gaussian."""
    x = depth[:, 0]
    x = torch.where(x > 0.1, max_depth - x, x)
    x = _window(x, diamond(3) if kernel is None else kernel).amax(-1)
    x = _window(x, np.ones((3, 3))).amin(-1)
    x = _window(x, np.ones((5, 5))).amax(-1)
    x = torch.where(x < 0.1, _window(x, np.ones((7, 7))).amax(-1), x)
    x = _window(x, np.ones((5, 5))).median(-1).values
    k = torch.exp(-0.5 * (torch.arange(-2.0, 3.0, dtype=x.dtype) / sigma) ** 2)
    k = k / k.sum()
    blurred = F.conv2d(
        F.pad(x[:, None], (2, 2, 2, 2), mode="reflect"), (k[:, None] * k)[None, None]
    )
    x = torch.where(x > 0.1, blurred[:, 0], x)
    return torch.where(x > 0.1, max_depth - x, x)[:, None]


# ---------------------------------------------------------------- inputs


def sparse_maps(
    B: int, H: int, W: int, density: float, seed: int, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Random sparse maps with depths in [0.5, 14] (float32-representable)."""
    rng = np.random.default_rng(seed)
    d = np.zeros((B, 1, H, W), np.float32)
    m = rng.random(d.shape) < density
    d[m] = rng.uniform(0.5, 14.0, int(m.sum()))
    return torch.from_numpy(d).to(dtype)


def scene_map(H: int = 120, W: int = 160) -> torch.Tensor:
    """A projected synthetic scene: a tilted wall and a box, seen by a pinhole camera."""
    g = torch.Generator().manual_seed(7)
    wall = torch.rand(20000, 3, generator=g) * torch.tensor([8.0, 6.0, 0.0]) - torch.tensor(
        [4.0, 3.0, -9.0]
    )
    wall[:, 2] += 0.3 * wall[:, 0]
    box = torch.rand(4000, 3, generator=g) * torch.tensor([1.5, 1.5, 0.2]) + torch.tensor(
        [-0.5, -0.2, 3.0]
    )
    pts = torch.cat([wall, box])[None]
    K = torch.tensor([[120.0, 0, W / 2 - 0.5], [0, 120.0, H / 2 - 0.5], [0, 0, 1]])
    return dro.project_depth(pts, torch.eye(3)[None], torch.zeros(1, 3), K, (H, W))


def _assert_parity(ours: torch.Tensor, depth: torch.Tensor, **kw: object) -> None:
    """Every pixel within 1e-5 of OpenCV and identical validity."""
    for b in range(depth.shape[0]):
        ref = fill_in_fast_cv(depth[b, 0].to(torch.float32).numpy(), **kw)  # type: ignore[arg-type]
        got = ours[b, 0].to(torch.float64).numpy()
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(got > 0.1, ref > 0.1)
        np.testing.assert_array_equal(got > 0, ref > 0)


# ---------------------------------------------------------------- OpenCV parity


@pytest.mark.parametrize("extrapolate", [False, True])
def test_freereg_matches_opencv_on_a_projected_scene(extrapolate: bool) -> None:
    depth = scene_map()
    assert 0.05 < (depth > 0).double().mean() < 0.95
    _assert_parity(
        dro.densify_depth(depth, extrapolate=extrapolate), depth, extrapolate=extrapolate
    )


@pytest.mark.parametrize("density", [0.01, 0.1])
@pytest.mark.parametrize("extrapolate", [False, True])
def test_freereg_matches_opencv_on_random_maps(density: float, extrapolate: bool) -> None:
    depth = sparse_maps(2, 96, 128, density, seed=int(density * 100))
    _assert_parity(
        dro.densify_depth(depth, extrapolate=extrapolate), depth, extrapolate=extrapolate
    )


def test_freereg_matches_opencv_with_empty_regions_touching_the_border() -> None:
    depth = sparse_maps(1, 80, 100, 0.05, seed=3)
    depth[:, :, :30, :40] = 0  # top-left corner
    depth[:, :, :, -25:] = 0  # right strip
    depth[:, :, -3:, :] = 0  # bottom rows
    for extrapolate in (False, True):
        out = dro.densify_depth(depth, extrapolate=extrapolate)
        _assert_parity(out, depth, extrapolate=extrapolate)


def test_freereg_matches_opencv_at_full_resolution() -> None:
    depth = sparse_maps(1, 480, 640, 0.05, seed=11)
    _assert_parity(dro.densify_depth(depth), depth)


@pytest.mark.parametrize(
    ("blur", "sigma", "max_depth"),
    [("none", None, 15.0), ("gaussian", 1.3, 15.0), ("gaussian", None, 10.0)],
)
def test_freereg_options_match_opencv(blur: str, sigma: float | None, max_depth: float) -> None:
    depth = sparse_maps(1, 60, 70, 0.08, seed=5).clamp_max(max_depth)
    out = dro.densify_depth(depth, blur=blur, sigma=sigma, max_depth=max_depth)
    _assert_parity(out, depth, blur=blur, sigma=sigma, max_depth=max_depth)


def _threshold_map(dtype: torch.dtype) -> torch.Tensor:
    """Depths exactly at 0.1 (not valid), one ulp either side, and exactly max_depth."""
    depth = sparse_maps(1, 40, 48, 0.1, seed=14, dtype=dtype)
    np_t = np.float32 if dtype == torch.float32 else np.float64
    t = np_t(0.1)
    depth[0, 0, 5, ::3] = float(t)
    depth[0, 0, 9, ::2] = float(np.nextafter(t, np_t(1)))
    depth[0, 0, 12, ::2] = float(np.nextafter(t, np_t(0)))
    depth[0, 0, 20, ::4] = 15.0
    depth[0, 0, 30, ::5] = float(np_t(14.9))
    return depth


@pytest.mark.parametrize("blur", ["gaussian", "none"])
def test_values_at_the_thresholds_match_opencv(blur: str) -> None:
    depth = _threshold_map(torch.float32)
    _assert_parity(dro.densify_depth(depth, blur=blur), depth, blur=blur)
    tracked = dro.densify_depth(depth.clone().requires_grad_(), blur=blur)
    assert torch.equal(tracked.detach(), dro.densify_depth(depth, blur=blur))


def test_values_at_the_thresholds_in_float64() -> None:
    depth = _threshold_map(torch.float64)
    out = dro.densify_depth(depth, preset="diff2i2p")
    torch.testing.assert_close(out, diff2i2p_reference(depth, 15.0, 1.0), atol=1e-10, rtol=0)
    tracked = dro.densify_depth(depth.clone().requires_grad_(), preset="diff2i2p")
    assert torch.equal(tracked.detach(), out)


def test_float64_matches_opencv() -> None:
    depth = sparse_maps(2, 50, 64, 0.1, seed=9, dtype=torch.float64)
    out = dro.densify_depth(depth)
    assert out.dtype == torch.float64
    _assert_parity(out, depth)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**16),
    H=st.integers(1, 20),
    W=st.integers(1, 20),
    density=st.sampled_from([0.0, 0.05, 0.3, 1.0]),
    extrapolate=st.booleans(),
)
def test_freereg_matches_opencv_on_any_size(
    seed: int, H: int, W: int, density: float, extrapolate: bool
) -> None:
    depth = sparse_maps(1, H, W, density, seed)
    _assert_parity(
        dro.densify_depth(depth, extrapolate=extrapolate), depth, extrapolate=extrapolate
    )


def test_median_network_equals_a_sort_on_ties() -> None:
    """The merge-network median on maps with many equal values (values in {0..3})."""
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 4, (3, 37, 41), generator=g).to(torch.float32)
    frame = mo.Frame(3, 37, 41, x.device)
    a, b = frame.new(x), frame.new(x)
    frame.interior(a).copy_(x)
    stage = mo.Stage(mo.median_band, 2, "replicate", even=True)
    mo.run_stage(frame, stage, a, b, mo.float_domain(x.dtype, 0.1))
    for i in range(3):
        ref = cv2.medianBlur(x[i].numpy(), 5)
        np.testing.assert_array_equal(frame.interior(b)[i].numpy(), ref)


# ---------------------------------------------------------------- the diff2i2p preset


@pytest.mark.parametrize("sigma", [None, 0.6])
def test_diff2i2p_matches_its_reference(sigma: float | None) -> None:
    depth = sparse_maps(2, 40, 52, 0.08, seed=4, dtype=torch.float64)
    depth[0, :, :12, :12] = 0
    out = dro.densify_depth(depth, preset="diff2i2p", sigma=sigma)
    ref = diff2i2p_reference(depth, 15.0, 1.0 if sigma is None else sigma)
    torch.testing.assert_close(out, ref, atol=1e-10, rtol=0)


def test_presets_differ_near_the_border() -> None:
    depth = sparse_maps(1, 40, 40, 0.2, seed=1)
    a = dro.densify_depth(depth, preset="freereg")
    b = dro.densify_depth(depth, preset="diff2i2p")
    assert not torch.allclose(a, b)


# ---------------------------------------------------------------- kernels and bilateral

# IP-Basic's named kernels, written out (depth_map_utils' FULL_/CROSS_/DIAMOND_KERNEL_*)
CROSS_5 = [
    [0, 0, 1, 0, 0],
    [0, 0, 1, 0, 0],
    [1, 1, 1, 1, 1],
    [0, 0, 1, 0, 0],
    [0, 0, 1, 0, 0],
]
DIAMOND_5 = [
    [0, 0, 1, 0, 0],
    [0, 1, 1, 1, 0],
    [1, 1, 1, 1, 1],
    [0, 1, 1, 1, 0],
    [0, 0, 1, 0, 0],
]
# an asymmetric element with holes (OpenCV anchors it at the centre all the same)
ODD_5 = [
    [1, 0, 0, 0, 0],
    [0, 0, 1, 1, 0],
    [1, 0, 1, 0, 1],
    [0, 0, 0, 1, 0],
    [0, 1, 1, 1, 1],
]


def test_structuring_elements_are_ip_basics() -> None:
    assert dro.structuring_element("cross", 5).int().tolist() == CROSS_5
    assert dro.structuring_element("diamond", 5).int().tolist() == DIAMOND_5
    assert torch.equal(dro.structuring_element("diamond", 7), torch.from_numpy(diamond(3) == 1))
    assert bool(dro.structuring_element("full", 3).all())
    assert dro.structuring_element("cross", 1).tolist() == [[True]]


@pytest.mark.parametrize("bad", [("ring", 5), ("full", 4), ("cross", 0), ("diamond", True)])
def test_bad_structuring_elements_raise(bad: tuple[object, object]) -> None:
    with pytest.raises(ValueError, match="shape|size"):
        dro.structuring_element(*bad)  # type: ignore[arg-type]


def _kernel_array(kernel: object) -> np.ndarray:
    if isinstance(kernel, tuple):
        return dro.structuring_element(*kernel).numpy().astype(np.uint8)
    return np.asarray(kernel, np.uint8)


KERNELS = [
    ("diamond", 5),
    ("diamond", 11),
    ("cross", 5),
    ("cross", 7),
    ("full", 3),
    ("full", 7),
    ("diamond", 1),
    ODD_5,
    torch.tensor(CROSS_5, dtype=torch.bool),
]


@pytest.mark.parametrize("kernel", KERNELS)
def test_any_kernel_matches_opencv(kernel: object) -> None:
    depth = sparse_maps(2, 50, 64, 0.08, seed=21)
    out = dro.densify_depth(depth, kernel=kernel)
    _assert_parity(out, depth, kernel=_kernel_array(kernel))
    tracked = dro.densify_depth(depth.clone().requires_grad_(), kernel=kernel)
    assert torch.equal(tracked.detach(), out)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**16),
    k=st.sampled_from([1, 3, 5, 7, 9]),
    fill=st.sampled_from([0.2, 0.5, 0.9]),
    H=st.integers(1, 24),
    W=st.integers(1, 24),
)
def test_random_kernels_match_opencv(seed: int, k: int, fill: float, H: int, W: int) -> None:
    """Any 0/1 element (with its centre) on any map size, against cv2.dilate's."""
    rng = np.random.default_rng(seed)
    kernel = (rng.random((k, k)) < fill).astype(np.uint8)
    kernel[k // 2, k // 2] = 1
    depth = sparse_maps(1, H, W, 0.2, seed)
    out = dro.densify_depth(depth, kernel=torch.from_numpy(kernel))
    _assert_parity(out, depth, kernel=kernel)


@pytest.mark.parametrize("kernel", [("cross", 5), ODD_5])
def test_any_kernel_in_the_diff2i2p_preset(kernel: object) -> None:
    depth = sparse_maps(2, 40, 44, 0.4, seed=22)
    out = dro.densify_depth(depth, preset="diff2i2p", kernel=kernel)
    ref = diff2i2p_reference(depth, 15.0, 1.0, _kernel_array(kernel))
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)
    assert 0.3 < (out > 0).double().mean()  # a dense enough map: the test says something


def _assert_bilateral_parity(ours: torch.Tensor, depth: torch.Tensor, **kw: object) -> None:
    """Within OpenCV's lookup-table error of the bilateral step (and 1e-4 m); identical
    validity."""
    sc, ss = float(kw.get("sigma_color", 1.5)), float(kw.get("sigma_space", 2.0))  # type: ignore[arg-type]
    for b in range(depth.shape[0]):
        seen: list[np.ndarray] = []
        ref = fill_in_fast_cv(depth[b, 0].numpy(), blur="bilateral", before_blur=seen, **kw)  # type: ignore[arg-type]
        bound = lut_error_bound(torch.from_numpy(seen[0])[None], 2, sc, ss)[0].numpy()
        err = np.abs(ours[b, 0].numpy().astype(np.float64) - ref)
        assert (err <= bound).all(), float((err - bound).max())
        if cv2.ipp.useIPP():  # OpenCV's own lookup table allows more (the bound)
            assert err.max() <= 1e-4
        np.testing.assert_array_equal(ours[b, 0].numpy() > 0.1, ref > 0.1)


@pytest.mark.parametrize("extrapolate", [False, True])
def test_ip_basic_preset_is_ip_basics_defaults(extrapolate: bool) -> None:
    """IP-Basic's fill_in_fast defaults: max_depth 100, the 5x5 diamond, the bilateral blur
    (d = 5, sigma_color 1.5, sigma_space 2.0) written everywhere."""
    depth = torch.cat([scene_map(), sparse_maps(1, 120, 160, 0.05, seed=23)])
    out = dro.densify_depth(depth, preset="ip_basic", extrapolate=extrapolate)
    _assert_bilateral_parity(
        out, depth, max_depth=100.0, kernel=np.array(DIAMOND_5, np.uint8), extrapolate=extrapolate
    )
    opts = dro.DepthDensifier(preset="ip_basic").options
    assert (opts["max_depth"], opts["kernel"], opts["blur"]) == (100.0, ("diamond", 5), "bilateral")
    assert (opts["sigma_color"], opts["sigma_space"]) == (1.5, 2.0)


@pytest.mark.parametrize(("sigma_color", "sigma_space"), [(0.5, 2.0), (3.0, 1.0)])
def test_bilateral_option_matches_opencv(sigma_color: float, sigma_space: float) -> None:
    depth = sparse_maps(2, 60, 80, 0.06, seed=24)
    out = dro.densify_depth(
        depth, blur="bilateral", sigma_color=sigma_color, sigma_space=sigma_space
    )
    _assert_bilateral_parity(out, depth, sigma_color=sigma_color, sigma_space=sigma_space)


@pytest.mark.parametrize("ipp", [True, False])
def test_bilateral_filter_matches_opencv_within_its_lookup_error(ipp: bool) -> None:
    """The filter alone on smooth and on depth-like maps, against both of OpenCV's paths:
    Intel IPP's (the default where OpenCV is built with it: close to the exact Gaussian)
    and OpenCV's own 4096-bin lookup table. Within the a-priori bound on both; within 1e-4
    m on IPP's. The bound is not vacuous (the error reaches a fifth of it)."""
    g = torch.Generator().manual_seed(3)
    smooth = F.avg_pool2d(torch.rand(1, 1, 64, 84, generator=g) * 30, 5, 1)[:, 0]
    holes = torch.rand(1, 60, 80, generator=g) * 29 + 70
    holes[torch.rand(1, 60, 80, generator=g) < 0.3] = 0
    worst = 0.0
    was = cv2.ipp.useIPP()
    cv2.ipp.setUseIPP(ipp)
    try:
        for x in (smooth, holes):
            for sc in (0.5, 1.5):
                ref = cv2.bilateralFilter(x[0].numpy(), 5, sc, 2.0)
                err = np.abs(bilateral(x, 2, sc, 2.0)[0].numpy().astype(np.float64) - ref)
                bound = lut_error_bound(x, 2, sc, 2.0)[0].numpy()
                assert (err <= bound).all()
                if cv2.ipp.useIPP():
                    assert err.max() <= 1e-4
                worst = max(worst, float((err / bound).max()))
    finally:
        cv2.ipp.setUseIPP(was)
    assert worst > 0.2


def test_bilateral_gradcheck_through_the_range_weights() -> None:
    """Values spread over a few sigma_color: the range weights vary and carry gradient."""
    g = torch.Generator().manual_seed(4)
    x = torch.rand(2, 7, 9, generator=g, dtype=torch.float64) * 3
    for sc, ss, r in ((1.5, 2.0, 2), (0.5, 2.0, 2), (0.4, 1.0, 1)):
        assert gradcheck(lambda v, sc=sc, ss=ss, r=r: bilateral(v, r, sc, ss), (x,))
    tiny = torch.rand(1, 2, 3, generator=g, dtype=torch.float64)  # the border folds twice
    assert gradcheck(lambda v: bilateral(v, 2, 0.7, 2.0), (tiny,))


def test_bilateral_range_weights_carry_gradient() -> None:
    """Against a range-blind filter (huge sigma_color), the gradient differs: the range
    weights are part of it."""
    g = torch.Generator().manual_seed(5)
    x = (torch.rand(1, 6, 6, generator=g, dtype=torch.float64) * 2).requires_grad_()
    (ga,) = torch.autograd.grad(bilateral(x, 2, 0.5, 2.0)[0, 3, 3], x)
    (gb,) = torch.autograd.grad(bilateral(x, 2, 1e6, 2.0)[0, 3, 3], x)
    assert (ga - gb).abs().max() > 1e-3
    assert torch.allclose(gb.sum(), torch.ones((), dtype=torch.float64))  # a plain average


@pytest.mark.parametrize(
    ("preset", "options"),
    [
        ("ip_basic", {}),
        ("ip_basic", {"extrapolate": True, "kernel": ("cross", 5)}),
        ("freereg", {"blur": "bilateral", "sigma_color": 0.5}),
        ("freereg", {"kernel": ODD_5}),
        ("diff2i2p", {"kernel": ("full", 3), "blur": "bilateral"}),
    ],
)
def test_gradcheck_of_the_new_paths(preset: str, options: dict[str, object]) -> None:
    mask, values = _distinct_sparse(2, 11, 13, 0.2, seed=9)
    # spread the depths over a few bilateral sigmas, so that the range weights matter
    values = values * 0.4

    def fn(v: torch.Tensor) -> torch.Tensor:
        depth = torch.zeros(mask.shape, dtype=v.dtype).masked_scatter(mask, v)
        return dro.densify_depth(depth, preset=preset, **options)  # type: ignore[arg-type]

    assert gradcheck(fn, (values,))


@pytest.mark.parametrize(
    ("kernel", "match"),
    [
        (("ring", 5), "shape"),
        (("full", 4), "size"),
        ([[1, 1], [1, 1]], "k odd"),
        ([[0, 0, 0], [0, 0, 0], [0, 0, 0]], "centre"),
        ([[1, 1, 1], [1, 0, 1], [1, 1, 1]], "centre"),
        ([[0, 2, 0], [1, 1, 1], [0, 1, 0]], "0/1"),
        ("diamond", "kernel"),
        (5, "kernel"),
    ],
)
def test_bad_kernels_raise(kernel: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dro.densify_depth(torch.zeros(1, 1, 8, 8), kernel=kernel)


# ---------------------------------------------------------------- gradients


def _distinct_sparse(
    B: int, H: int, W: int, density: float, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(B, 1, H, W, generator=g) < density
    n = int(mask.sum())
    values = torch.randperm(n, generator=g).to(torch.float64) * (13.0 / n) + 0.5
    return mask, values + torch.rand(n, generator=g, dtype=torch.float64) * (6.0 / n)


@pytest.mark.parametrize(
    ("preset", "blur", "extrapolate"),
    [
        ("freereg", "gaussian", False),
        ("freereg", "none", True),
        ("freereg", "gaussian", True),
        ("diff2i2p", "gaussian", False),
        ("diff2i2p", "none", False),
    ],
)
def test_gradcheck(preset: str, blur: str, extrapolate: bool) -> None:
    mask, values = _distinct_sparse(2, 11, 13, 0.2, seed=2)

    def fn(v: torch.Tensor) -> torch.Tensor:
        depth = torch.zeros(mask.shape, dtype=v.dtype).masked_scatter(mask, v)
        return dro.densify_depth(depth, preset=preset, blur=blur, extrapolate=extrapolate)

    assert gradcheck(fn, (values,))


def test_gradgradcheck() -> None:
    mask, values = _distinct_sparse(1, 8, 9, 0.3, seed=5)

    def fn(v: torch.Tensor) -> torch.Tensor:
        depth = torch.zeros(mask.shape, dtype=v.dtype).masked_scatter(mask, v)
        return dro.densify_depth(depth)

    v = values.clone().requires_grad_()
    assert torch.autograd.gradgradcheck(fn, (v,))


def test_gradient_routes_to_the_selected_pixel() -> None:
    """With the blur off, every output pixel's gradient is 1 at one source pixel (two
    inversions); empty input pixels get none."""
    depth = sparse_maps(1, 30, 30, 0.05, seed=8, dtype=torch.float64).requires_grad_()
    out = dro.densify_depth(depth, blur="none")
    for r, c in [(3, 4), (15, 15), (29, 0)]:
        (g,) = torch.autograd.grad(out[0, 0, r, c], depth, retain_graph=True)
        nz = g.nonzero()
        assert len(nz) == 1 and g[tuple(nz[0])] == 1.0  # -1 * -1
        assert depth[tuple(nz[0])] == out[0, 0, r, c]


def test_grad_mode_does_not_change_the_value() -> None:
    for dtype in (torch.float32, torch.float64):
        depth = sparse_maps(2, 45, 60, 0.07, seed=6, dtype=dtype)
        for preset in ("freereg", "ip_basic", "diff2i2p"):
            plain = dro.densify_depth(depth, preset=preset, extrapolate=True)
            tracked = dro.densify_depth(
                depth.clone().requires_grad_(), preset=preset, extrapolate=True
            )
            assert torch.equal(plain, tracked.detach())


# ---------------------------------------------------------------- batch, empties, errors


def test_batched_equals_per_image() -> None:
    depth = sparse_maps(3, 40, 50, 0.1, seed=12, dtype=torch.float64)
    depth[1] = 0
    out = dro.densify_depth(depth, extrapolate=True)
    for b in range(3):
        torch.testing.assert_close(
            out[b : b + 1], dro.densify_depth(depth[b : b + 1], extrapolate=True), atol=0, rtol=0
        )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("preset", ["freereg", "ip_basic", "diff2i2p", "multiscale"])
def test_band_seams_do_not_change_the_result(monkeypatch, preset: str, dtype: torch.dtype) -> None:
    """Bands of 8 rows (many seams, inside and between the maps of a batch) give the
    value (with and without a gradient) and the gradient of one band per stage, bit for
    bit (so the band heights may be chosen for speed alone)."""

    def densify(x: torch.Tensor) -> torch.Tensor:
        if preset == "multiscale":
            return dro.densify_depth_multiscale(x, extrapolate=True)
        return dro.densify_depth(x, preset=preset, extrapolate=True)

    def run() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = sparse_maps(2, 90, 70, 0.08, seed=4, dtype=dtype) * 4.0
        plain = densify(x)
        out = densify(x.requires_grad_())
        (g,) = torch.autograd.grad((out * torch.linspace(0, 1, out.numel()).view_as(out)).sum(), x)
        return plain, out.detach(), g

    for module, name in ((mo, "BAND_BYTES"), (bl, "_BAND_BYTES")):
        monkeypatch.setattr(module, name, 1 << 30)  # one band
    whole = run()
    for module, name in ((mo, "BAND_BYTES"), (bl, "_BAND_BYTES")):
        monkeypatch.setattr(module, name, 1)  # the minimum: 8 rows
    banded = run()
    for b, w in zip(banded, whole, strict=True):
        torch.testing.assert_close(b, w, atol=0, rtol=0)


def test_empty_maps_give_empty_maps(dtype: torch.dtype) -> None:
    zeros = torch.zeros(2, 1, 17, 23, dtype=dtype)
    for preset in ("freereg", "ip_basic", "diff2i2p"):
        assert torch.equal(dro.densify_depth(zeros, preset=preset, extrapolate=True), zeros)
    assert dro.densify_depth(torch.zeros(0, 1, 5, 5)).shape == (0, 1, 5, 5)
    g = zeros.clone().requires_grad_()
    dro.densify_depth(g).sum().backward()
    assert g.grad is not None and torch.equal(g.grad, torch.zeros_like(g))


def test_output_range() -> None:
    depth = sparse_maps(2, 50, 50, 0.05, seed=2)
    out = dro.densify_depth(depth)
    assert out.min() >= 0 and out.max() <= 15.0
    assert (out > 0.1).double().mean() > 0.9


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (torch.zeros(1, 8, 8), "depth"),
        (torch.zeros(1, 2, 8, 8), "depth"),
        (torch.zeros(1, 1, 8, 8, dtype=torch.int32), "depth"),
        (torch.full((1, 1, 8, 8), -1.0), "depth"),
        (torch.full((1, 1, 8, 8), math.nan), "depth"),
        (torch.full((1, 1, 8, 8), math.inf), "depth"),
    ],
)
def test_bad_depth_raises(bad: torch.Tensor, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dro.densify_depth(bad)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"preset": "fast"}, "freereg"),
        ({"blur": "median"}, "bilateral"),
        ({"sigma_color": 0.0}, "sigma_color"),
        ({"sigma_space": -1.0}, "sigma_space"),
        ({"sigma": 0.0}, "sigma"),
        ({"sigma": "1"}, "sigma"),
        ({"max_depth": -1.0}, "max_depth"),
        ({"max_depth": math.inf}, "max_depth"),
        ({"extrapolate": 1}, "extrapolate"),
    ],
)
def test_bad_options_raise(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dro.densify_depth(torch.zeros(1, 1, 4, 4), **kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=match):
        dro.DepthDensifier(**kwargs)  # type: ignore[arg-type]


def test_module_equals_function() -> None:
    depth = sparse_maps(2, 30, 40, 0.1, seed=3)
    m = dro.DepthDensifier(preset="diff2i2p", sigma=0.7, extrapolate=True)
    assert torch.equal(m(depth), dro.densify_depth(depth, **m.options))
    assert "diff2i2p" in repr(m)
    assert m.options == {
        "max_depth": 15.0,
        "preset": "diff2i2p",
        "blur": "gaussian",
        "sigma": 0.7,
        "extrapolate": True,
        "kernel": ("diamond", 7),
        "sigma_color": 1.5,
        "sigma_space": 2.0,
    }
    custom = dro.DepthDensifier(preset="ip_basic", kernel=ODD_5)
    assert torch.equal(custom(depth), dro.densify_depth(depth, preset="ip_basic", kernel=ODD_5))
    assert custom.options["kernel"] == tuple(tuple(row) for row in ODD_5)


def test_merge_programs_are_pruned() -> None:
    full = mo.merge_program(5, 5, tuple(range(10)))
    mid = mo.merge_program(10, 10, tuple(range(7, 13)))
    assert (len(full.ops), len(mid.ops)) == (26, 36)
    assert (full.n_buffers, mid.n_buffers) == (11, 8)  # buffers reused once their wire is dead


@pytest.mark.parametrize(("m", "n", "ranks"), [(5, 5, tuple(range(10))), (10, 10, (7, 8, 12))])
def test_merge_program_selects_the_ranks_of_the_merge(
    m: int, n: int, ranks: tuple[int, ...]
) -> None:
    g = torch.Generator().manual_seed(3)
    a = torch.randint(0, 6, (m, 40), generator=g).float().sort(0).values
    b = torch.randint(0, 6, (n, 40), generator=g).float().sort(0).values
    out = mo.run_program(mo.merge_program(m, n, ranks), [*a, *b], mo.NoScratch(a))
    ref = torch.cat([a, b]).sort(0).values[list(ranks)]
    assert torch.equal(torch.stack(out), ref)


@pytest.mark.parametrize(("radius", "then_square"), [(1, 1), (2, 2), (3, 2), (2, 3), (0, 2)])
def test_diamond_then_square_equals_crosses_then_the_square(radius: int, then_square: int) -> None:
    g = torch.Generator().manual_seed(radius * 5 + then_square)
    h = radius + then_square
    x = torch.rand(17 + 2 * h, 23 + 2 * h, generator=g)
    ws = mo.NoScratch(x)
    v = x
    for _ in range(radius):
        v = mo.cross(True, v, ws)
    ref = mo.square(True, v, then_square, ws)
    out = torch.empty(17, 23)
    mo.diamond_then_square(x, radius, then_square, ws, out)
    assert torch.equal(out, ref)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_squared_difference_rounds_as_sub_then_square(dtype: torch.dtype) -> None:
    """The bilateral weights' one-pass ``(b - a)^2`` (the ``mse_loss`` kernel) is bit for bit
    ``sub`` then ``square``."""
    g = torch.Generator().manual_seed(2)
    a = torch.rand(100_003, generator=g, dtype=dtype) * 100
    b = torch.rand(100_003, generator=g, dtype=dtype) * 100
    b[::2] = a[::2] + torch.randn(50_002, generator=g, dtype=dtype) * 1e-3
    ref = torch.sub(b, a).square_()
    assert torch.equal(bl._squared_difference(a, b), ref)
    assert torch.equal(bl._squared_difference(a, b, torch.empty_like(a)), ref)


# ---------------------------------------------------------------- devices


@pytest.mark.parametrize(
    "options",
    [{}, {"preset": "ip_basic"}, {"kernel": ODD_5, "blur": "bilateral", "preset": "diff2i2p"}],
)
def test_cpu_and_device_agree(device: torch.device, options: dict[str, object]) -> None:
    depth = sparse_maps(2, 64, 80, 0.05, seed=13)
    ref = dro.densify_depth(depth, extrapolate=True, **options)  # type: ignore[arg-type]
    out = dro.densify_depth(depth.to(device), extrapolate=True, **options)  # type: ignore[arg-type]
    torch.testing.assert_close(out.cpu(), ref, atol=1e-4, rtol=0)
    g = depth.detach().clone().to(device).requires_grad_()
    dro.densify_depth(g, **options).square().sum().backward()  # type: ignore[arg-type]
    g_cpu = depth.detach().clone().requires_grad_()
    dro.densify_depth(g_cpu, **options).square().sum().backward()  # type: ignore[arg-type]
    assert g.grad is not None and g_cpu.grad is not None
    torch.testing.assert_close(g.grad.cpu(), g_cpu.grad, atol=1e-3, rtol=1e-4)
