"""Clouds: voxel downsampling against a reference, fusion, and the two visibilities."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from diffreg_ops import ShapeError, pixel_rays
from diffreg_ops.data import (
    cloud_visibility,
    default_intrinsics,
    fuse_depth_frames,
    image_cloud_overlap,
    voxel_downsample,
)
from diffreg_ops.data.clouds import nearest_pixel_visibility

F64 = torch.float64
VOXEL = 0.025


def _voxel_reference(points: np.ndarray, v: float) -> dict[tuple[int, int, int], np.ndarray]:
    groups: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in points:
        groups.setdefault(tuple(np.floor(p / v).astype(int)), []).append(p)
    return {k: np.mean(g, 0) for k, g in groups.items()}


@settings(deadline=None, max_examples=25)
@given(st.integers(0, 10_000), st.integers(0, 200), st.sampled_from([0.02, 0.1, 0.5]))
def test_voxel_downsample_matches_a_reference(seed: int, n: int, v: float) -> None:
    pts = np.random.default_rng(seed).normal(size=(n, 3))
    out = voxel_downsample(torch.from_numpy(pts), v).numpy()
    ref = _voxel_reference(pts, v)
    assert len(out) == len(ref)
    for p in out:
        key = tuple(np.floor(p / v).astype(int))
        assert np.allclose(ref[key], p, atol=1e-12)


def test_voxel_downsample_dtypes_devices_and_errors(
    dtype: torch.dtype, device: torch.device
) -> None:
    pts = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.3, 0.2, 0.1]], dtype=dtype, device=device)
    out = voxel_downsample(pts, 0.025)
    assert out.dtype == dtype and out.device == pts.device and out.shape == (2, 3)
    assert voxel_downsample(pts[:0], 0.1).shape == (0, 3)
    with pytest.raises(ShapeError, match="points"):
        voxel_downsample(pts[:, :2], 0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_downsample(pts, 0.0)


def test_fuse_a_plane_gives_points_on_the_plane_one_per_voxel() -> None:
    H, W = 40, 50
    K = default_intrinsics(H, W)
    depth = torch.full((2, 1, H, W), 2.0, dtype=F64)
    depth[1, :, :5] = 0.0  # invalid pixels are skipped
    R = torch.eye(3, dtype=F64).expand(2, 3, 3)
    t = torch.tensor([[0.0, 0, 0], [0.1, 0, 0]], dtype=F64)  # the second camera moved
    pts = fuse_depth_frames(depth, K, R, t, VOXEL)
    assert torch.allclose(pts[:, 2], torch.full_like(pts[:, 2], 2.0))
    cells = torch.floor(pts / VOXEL)
    assert len(torch.unique(cells, dim=0)) == len(pts)


def test_visibility_and_overlap_properties(dtype: torch.dtype) -> None:
    H, W = 20, 30
    K = default_intrinsics(H, W, dtype)
    gv, gu = torch.meshgrid(
        torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij"
    )
    uv = torch.stack([gu, gv], -1).reshape(1, -1, 2)
    depth = (1.5 + 0.01 * gu + 0.02 * gv)[None, None]
    pts = depth.reshape(1, -1, 1) * pixel_rays(uv, K)
    eye, z = torch.eye(3, dtype=dtype)[None], torch.zeros(1, 3, dtype=dtype)
    assert cloud_visibility(pts, depth, K, eye, z).all()
    behind = pts * 1.1  # 15+ cm behind the surface: occluded
    assert not cloud_visibility(behind, depth, K, eye, z).any()
    # outside the image, behind the camera, invalid depth
    assert not cloud_visibility(pts, depth, K, eye, torch.tensor([[5.0, 0, 0]], dtype=dtype)).any()
    assert not cloud_visibility(-pts, depth, K, eye, z).any()
    assert not cloud_visibility(pts, torch.zeros_like(depth), K, eye, z).any()
    # overlap with padding: a batch of two, the second half-padded and half behind
    both = torch.cat([pts, torch.cat([pts[:, :300], behind[:, 300:]], 1)])
    mask = torch.ones(2, pts.shape[1], dtype=torch.bool)
    mask[1, 450:] = False
    ov = image_cloud_overlap(
        both, depth.expand(2, 1, H, W), K, eye.expand(2, 3, 3), z.expand(2, 3), points_mask=mask
    )
    assert ov.dtype == dtype and torch.allclose(ov, torch.tensor([1.0, 300 / 450], dtype=dtype))
    empty = image_cloud_overlap(pts[:, :0], depth, K, eye, z)
    assert empty.tolist() == [0.0]  # no NaN for a sample without points
    with pytest.raises(ShapeError, match="depth"):
        cloud_visibility(pts, depth[0], K, eye, z)
    with pytest.raises(ValueError, match="tolerance"):
        cloud_visibility(pts, depth, K, eye, z, tolerance=-1.0)
    with pytest.raises(ValueError, match="points_mask"):
        image_cloud_overlap(pts, depth, K, eye, z, points_mask=mask[:1].float())


def test_nearest_pixel_visibility_properties(dtype: torch.dtype) -> None:
    H, W = 20, 30
    K = default_intrinsics(H, W, dtype)[None]
    gv, gu = torch.meshgrid(
        torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij"
    )
    uv = torch.stack([gu, gv], -1).reshape(1, -1, 2)
    depth = torch.full((1, 1, H, W), 2.0, dtype=dtype)
    offset = torch.tensor([0.3, -0.4], dtype=dtype)  # off the pixel centres, inside the image
    pts = 2.0 * pixel_rays(uv + offset, K)
    eye, z = torch.eye(3, dtype=dtype)[None], torch.zeros(1, 3, dtype=dtype)
    vis = nearest_pixel_visibility(pts, depth, K, eye, z)
    assert vis.visible.all() and vis.pixel.dtype == torch.int64
    assert torch.equal(vis.pixel, uv.long())  # the nearest pixel centre of each projection
    # the depth must agree within the tolerance, strictly: 4 cm in front counts, 6 cm not
    assert nearest_pixel_visibility(pts * 0.98, depth, K, eye, z).visible.all()
    assert not nearest_pixel_visibility(pts * 1.03, depth, K, eye, z).visible.any()
    # outside the image, behind the camera, invalid depth
    shift = torch.tensor([[5.0, 0, 0]], dtype=dtype)
    assert not nearest_pixel_visibility(pts, depth, K, eye, shift).visible.any()
    assert not nearest_pixel_visibility(-pts, depth, K, eye, z).visible.any()
    assert not nearest_pixel_visibility(pts, torch.zeros_like(depth), K, eye, z).visible.any()
    # the pixel is clamped into the image even where the point is not seen
    far = nearest_pixel_visibility(pts, depth, K, eye, shift).pixel
    assert far[..., 0].min() >= 0 and far[..., 0].max() <= W - 1
    with pytest.raises(ShapeError, match="K"):
        nearest_pixel_visibility(pts, depth, K[0], eye, z)
    with pytest.raises(ShapeError, match="depth"):
        nearest_pixel_visibility(pts, depth[0], K, eye, z)
    with pytest.raises(ValueError, match="tolerance"):
        nearest_pixel_visibility(pts, depth, K, eye, z, tolerance=-1.0)


def test_a_grazing_plane_is_seen_by_cloud_visibility_not_at_the_nearest_pixel() -> None:
    # why the pairs' overlap does not use the nearest pixel: on a plane seen at a grazing
    # angle, 1/z is affine in the pixel coordinates and the depth changes by many
    # centimetres within a pixel
    H, W = 20, 30
    K = default_intrinsics(H, W)
    gv, gu = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    depth = (1.0 / (0.8 - 0.02 * gu - 0.001 * gv))[None, None]
    uv = torch.stack([gu, gv], -1)[:-1, :-1].reshape(1, -1, 2) + 0.4  # inside the pixel grid
    z_pts = 1.0 / (0.8 - 0.02 * uv[..., 0] - 0.001 * uv[..., 1])
    pts = z_pts[..., None] * pixel_rays(uv, K)
    eye, t = torch.eye(3, dtype=F64)[None], torch.zeros(1, 3, dtype=F64)
    assert cloud_visibility(pts, depth, K, eye, t, VOXEL).all()
    nearest = nearest_pixel_visibility(pts, depth, K[None], eye, t, VOXEL).visible
    assert nearest.double().mean() < 0.5
